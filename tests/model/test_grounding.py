"""Grounding: the heads answer for single voxels exactly as for the map, the text adapter never touches the
prefix, answers are cut where the heads write, and the writer puts the heads' own numbers there."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from drivepi.clients.wire import FREE_LABEL
from drivepi.model import prompts
from drivepi.model.checkpoint import DEFAULT_DIR, build_model
from drivepi.model.config import DrivePIConfig
from drivepi.model.generation import SamplingParams, SequenceText, TokenSampler
from drivepi.model.grounding import (
    TRAJECTORY_CUE,
    AnswerWriter,
    RowFacts,
    SceneAccount,
    head_answer_text,
    plan_action,
    written_spans,
)
from drivepi.model.tokenizer import load_tokenizer
from drivepi.model.world.dataengine import parse_caption

# The map's corners and edges (where the windows are padded), the ego's cells, and a few inside.
VOXELS = [[0, 0, 3], [199, 199, 15], [0, 150, 2], [199, 3, 9], [100, 100, 2], [101, 99, 5], [57, 143, 7], [1, 198, 0]]


@pytest.fixture(scope="module")
def two_scenes(model, scenes):
    from drivepi.model.preprocess import preprocess

    return model.encode(preprocess(scenes[:2], model.config))


def test_heads_at_a_few_voxels_equal_the_whole_map(model, two_scenes):
    inputs = model.head_inputs(two_scenes)
    voxels = torch.tensor(VOXELS)
    scenes = torch.tensor([0, 1] * (len(VOXELS) // 2))
    for name in ("occupancy", "flow"):
        head = model.heads[name]
        full = head(inputs)[scenes, voxels[:, 0], voxels[:, 1]]  # (N, Z, channels)
        assert torch.allclose(head.at(inputs, scenes, voxels[:, :2]), full, atol=1e-4, rtol=1e-4), name
    labels, flow = model.dense_heads(two_scenes)
    readout = model.read_voxels(inputs, scenes, voxels)
    index = (scenes, *voxels.T)
    assert torch.equal(readout.label.to(torch.uint8), labels[index])  # the ego's own voxels read free, as the map says
    assert torch.allclose(readout.flow, flow[index], atol=1e-5)
    assert torch.allclose(readout.probs.sum(dim=1), torch.ones(len(VOXELS)))


def test_the_text_adapter_leaves_the_prefix_and_moves_the_text(scenes):
    from drivepi.model.preprocess import preprocess

    config = DrivePIConfig.from_preset("tiny")
    net = build_model(config, load_tokenizer(DEFAULT_DIR), seed=0).eval()
    batch = preprocess(scenes[:1], config)
    question = net.layout.question_ids(prompts.ACTION_QUESTION)
    before = net.encode(batch)
    logits_before = net.start_answer(before, question, before.cache())[0]
    with torch.no_grad():
        for delta in net.text_adapter.deltas.values():
            torch.nn.init.normal_(delta.up.weight, std=0.05)
    after = net.encode(batch)
    assert all(torch.equal(a, b) for a, b in zip([*before.keys, before.vision_hidden], [*after.keys, after.vision_hidden]))
    assert not net.text_adapter.on  # the switch is off again after every text forward
    assert not torch.allclose(net.start_answer(after, question, after.cache())[0], logits_before)


def test_answers_are_cut_where_the_heads_write(model):
    trajectory = prompts.format_trajectory([(1.0, 0.5)] * 6)
    assert written_spans(trajectory) == [(TRAJECTORY_CUE, False), (" [" + trajectory.split("[", 1)[1], True)]
    car = prompts.format_class(0, 1.25, -0.5)
    assert written_spans(car) == [("{label:", False), (" car}, {vx: 1.25, vy: -0.50}", True)]
    assert written_spans("Yes.") == [("Yes.", False)]
    ids = model.layout.answer_ids(trajectory)
    assert ids[-1] == model.layout.end_id and model.tokenizer.decode(ids[:-1]) == trajectory


def feed(model, writer: AnswerWriter, text: SequenceText, piece: str) -> None:
    for token in model.tokenizer(piece, add_special_tokens=False).input_ids:
        text.add(token)
        writer.observe(text.text)


def drain(writer: AnswerWriter, text: SequenceText) -> None:
    sampler = TokenSampler(SamplingParams())
    while writer.pending:
        text.add(writer.next(sampler, torch.zeros(1)))
        writer.observe(text.text)


def test_the_writer_puts_the_plan_after_its_cue(model):
    steps = [(4.123, 0.011), (4.2, -0.004), (4.25, 0.1), (4.3, 0.2), (4.31, 0.35), (4.4, 0.5)]
    facts = RowFacts(steps, label=0, flow=(1.234, -0.5))
    text = SequenceText(model.tokenizer, SamplingParams(max_new_tokens=200), model.layout.stop_ids)
    writer = AnswerWriter(model.tokenizer, facts)
    feed(model, writer, text, "Future 6-frame")
    assert not writer.pending  # not at the cue yet
    feed(model, writer, text, " trajectory:")
    drain(writer, text)
    assert text.text == prompts.format_trajectory(steps)
    assert prompts.parse_trajectory(text.text) == [(round(x, 2), round(y, 2)) for x, y in steps]
    feed(model, writer, text, " Future 6-frame trajectory:")
    assert not writer.pending  # each cue is written once



def greedy_answer(model, writer: AnswerWriter, logits: torch.Tensor) -> str:
    """Greedy tokens from the writer with the same ``logits`` [V] at every step, to the end of the answer."""
    text = SequenceText(model.tokenizer, SamplingParams(max_new_tokens=60), model.layout.stop_ids)
    sampler = TokenSampler(SamplingParams())
    while text.finish_reason is None:
        text.add(writer.next(sampler, logits))
        writer.observe(text.text)
        logits = torch.full_like(logits, -10.0)
        logits[model.layout.end_id] = 0.0  # after the first token the text would stop: the writer fills in
    return text.text


def test_a_class_answer_names_the_object_and_velocity_the_heads_find_there(model):
    """Free or an object, which object and how it moves: all the heads' at the asked voxel."""
    free, brace = (model.tokenizer(piece, add_special_tokens=False).input_ids[0] for piece in ("free", "{"))
    leaning_free = torch.full((len(model.tokenizer),), -5.0)
    leaning_free[free], leaning_free[brace] = 3.0, 1.0
    facts = RowFacts([(1.0, 0.0)] * 6, label=3, flow=(1.234, -0.5), named=3)
    answer = greedy_answer(model, AnswerWriter(model.tokenizer, facts), leaning_free)
    assert prompts.parse_class(answer) == prompts.ClassAnswer(3, 1.23, -0.5)
    assert answer == head_answer_text("class", facts)
    # The head thinks the voxel free and the text leans to an object: the answer is the head's "free".
    leaning_object = torch.full_like(leaning_free, -5.0)
    leaning_object[free], leaning_object[brace] = 1.0, 3.0
    facts = RowFacts([], label=FREE_LABEL, flow=(0.0, 0.0), named=7)
    assert greedy_answer(model, AnswerWriter(model.tokenizer, facts), leaning_object) == "free"
    # An answer about no voxel ("Go straight.") is left to the text.
    go = torch.full((len(model.tokenizer),), -5.0)
    go[model.tokenizer("Go", add_special_tokens=False).input_ids[0]] = 3.0
    facts = RowFacts([(1.0, 0.0)] * 6, label=None, flow=None)
    assert greedy_answer(model, AnswerWriter(model.tokenizer, facts), go).startswith("Go")


@pytest.mark.parametrize("label", [3, FREE_LABEL])
def test_a_status_answer_says_what_the_occupancy_head_reads_at_its_voxel(model, label):
    """Whichever way the text leans, "Yes" or "No" is the head's call at the asked voxel."""
    yes, no = (model.tokenizer(piece, add_special_tokens=False).input_ids[0] for piece in ("Yes", "No"))
    facts = RowFacts([(1.0, 0.0)] * 6, label=label, flow=(0.0, 0.0), named=3)
    for leaning in ((3.0, 1.0), (1.0, 3.0)):
        logits = torch.full((len(model.tokenizer),), -5.0)
        logits[yes], logits[no] = leaning
        answer = greedy_answer(model, AnswerWriter(model.tokenizer, facts), logits)
        assert prompts.parse_status(answer) == (label != FREE_LABEL)
        assert answer == head_answer_text("status", facts)


def test_the_heads_answers_and_the_plans_action():
    facts = RowFacts([(1.0, 0.0)] * 6, label=FREE_LABEL, flow=(0.0, 0.0))
    assert head_answer_text("status", facts) == "No." and head_answer_text("class", facts) == "free"
    assert head_answer_text("action", facts, action=2) == "Turn right."
    assert head_answer_text("status", RowFacts([], None, None)) is None  # no position asked: no head answer
    plans = torch.tensor([
        [[0.2 * t, 0.0] for t in range(1, 7)],  # 1.2 m in 3 s: stop
        [[5.0 * t, 0.0] for t in range(1, 7)],  # straight
        [[4.0 * t, 0.6 * t] for t in range(1, 7)],  # ends 3.6 m to the left
        [[4.0 * t, -0.5 * t] for t in range(1, 7)],  # ends 3 m to the right
    ])
    assert plan_action(plans).tolist() == [3, 0, 1, 2]


def test_a_caption_is_cut_at_the_ego_speed_and_the_surroundings():
    caption = ("The ego car is driving at 5.2 m/s at a T-junction. It should turn left. Nearby: a car 6.0 m right, "
               "parked. In the grid: 1 car.")
    assert written_spans(caption) == [
        ("The ego car is driving at", False), (" 5.2 m/s", True), (" at a T-junction. It should turn left. Nearby:", False),
        (" a car 6.0 m right, parked. In the grid: 1 car.", True)]


def test_the_writer_states_the_ego_speed_and_the_heads_surroundings(model):
    described = []

    def describe() -> SceneAccount:
        described.append(True)
        return SceneAccount("t_junction", "Nearby: a pedestrian 3.5 m ahead, walking at 1.2 m/s. In the grid: 1 pedestrian.")

    text = SequenceText(model.tokenizer, SamplingParams(max_new_tokens=300), model.layout.stop_ids)
    writer = AnswerWriter(model.tokenizer, RowFacts([(1.0, 0.0)] * 6, None, None, ego_speed=7.04), describe)
    feed(model, writer, text, "The ego car is driving at")
    assert not described  # the dense heads run only once the caption reaches its road layout
    drain(writer, text)
    assert described == [True] and writer.choice == ("", (" at a T-junction.",))  # the layout is the heads'
    feed(model, writer, text, " at a T-junction. It should go straight.")
    drain(writer, text)  # the action said, the surroundings follow at once, "Nearby:" and all
    parsed = parse_caption(text.text)
    assert described == [True] and parsed is not None and parsed.layout == "t_junction"
    assert text.text.endswith("It should go straight. Nearby: a pedestrian 3.5 m ahead, walking at 1.2 m/s. "
                              "In the grid: 1 pedestrian.")
    assert parsed.ego_speed == 7.0 and parsed.objects[0].name == "pedestrian" and parsed.counts == {"pedestrian": 1}
    assert text.finish_reason == "eos_token"  # the surroundings close the caption: the LM adds nothing after them


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_caption_says_one_of_its_layouts_and_actions_whatever_the_logits(model, seed):
    """Guided choices: random logits (temperature 1) still give a valid layout phrase and action phrase."""
    from drivepi.model.world.dataengine import ACTION_PHRASES, LAYOUT_PHRASES

    params = SamplingParams(max_new_tokens=300, temperature=1.0, seed=seed)
    text = SequenceText(model.tokenizer, params, model.layout.stop_ids)
    writer = AnswerWriter(model.tokenizer, RowFacts([(1.0, 0.0)] * 6, None, None))
    sampler, generator = TokenSampler(params), torch.Generator().manual_seed(seed)
    feed(model, writer, text, "The ego car is standing still")
    for piece in ("", " It should"):  # the layout choice opens at once; the action's after "It should"
        feed(model, writer, text, piece)
        assert writer.choice is not None
        while writer.choice is not None:
            token = writer.next(sampler, torch.randn(model.config.text_config.vocab_size, generator=generator))
            text.add(token)
            writer.observe(text.text)
    layout = text.text.removeprefix("The ego car is standing still ").split(".")[0]
    action = text.text.split("It should ", 1)[1].rstrip(".")
    assert layout in LAYOUT_PHRASES.values() and action in ACTION_PHRASES, text.text


@pytest.mark.parametrize("action", range(4))
def test_a_caption_states_the_action_the_plan_implies(model, action):
    from drivepi.model.world.dataengine import ACTION_PHRASES

    params = SamplingParams(max_new_tokens=300, temperature=1.0, seed=action)
    text = SequenceText(model.tokenizer, params, model.layout.stop_ids)
    writer = AnswerWriter(model.tokenizer, RowFacts([(1.0, 0.0)] * 6, None, None, action=action))
    sampler, generator = TokenSampler(params), torch.Generator().manual_seed(action)
    feed(model, writer, text, "The ego car is standing still on a straight road. It should")
    while writer.choice is not None:
        token = writer.next(sampler, torch.randn(model.config.text_config.vocab_size, generator=generator))
        text.add(token)
        writer.observe(text.text)
    assert text.text.endswith(f"It should {ACTION_PHRASES[action]}.")


def test_a_vanishing_temperature_samples_the_greedy_token_even_with_masked_logits():
    """logits / 5e-324 overflows; its limit is the argmax, also when rows are -inf (vocabulary padding,
    guided choices). NaN logits still fail: they are a broken sequence, not a limit."""
    logits = torch.randn(768, generator=torch.Generator().manual_seed(0))
    logits[713:] = float("-inf")
    sampler = TokenSampler(SamplingParams(temperature=5e-324, top_p=0.9, seed=1))
    assert sampler.sample(logits) == int(logits.argmax())
    broken = logits.clone()
    broken[3] = float("nan")
    with pytest.raises(RuntimeError):
        sampler.sample(broken)


def test_a_served_text_forward_multiplies_by_the_merged_adapter_weight():
    config = DrivePIConfig.from_preset("tiny")
    net = build_model(config, load_tokenizer(DEFAULT_DIR), seed=0)
    adapter, linear = net.text_adapter, net.llm.layers[1].mlp.down_proj
    delta = adapter.deltas["1_mlp_down_proj"]
    torch.nn.init.normal_(delta.up.weight, std=0.05)
    x = torch.randn(3, linear.in_features)
    with adapter.active():
        trained = linear(x)  # grad enabled: base + the delta's own products, so the delta learns
        with torch.inference_mode():
            served = linear(x)
        with torch.no_grad():
            delta.up.weight.mul_(2)  # a training step moves the delta: the merged weight follows
        with torch.inference_mode():
            moved = linear(x)
    assert trained.requires_grad
    torch.testing.assert_close(served, trained.detach(), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(moved, (linear(x) + delta(x)).detach(), atol=1e-5, rtol=1e-5)  # off + the new delta
    with torch.inference_mode():
        torch.testing.assert_close(linear(x), torch.nn.functional.linear(x, linear.weight, linear.bias))  # off: the base


def test_completed_agents_read_the_same_at_a_few_voxels_as_in_the_whole_map(scenes, monkeypatch):
    """With agent completion on, the status and class answers' voxels (read_voxels) say what the occupancy route's
    completed map says there, for every voxel of the agents the object head finds."""
    from drivepi.model.checkpoint import load_model
    from drivepi.model.preprocess import preprocess

    model = load_model(DEFAULT_DIR, use_object_head=True, agent_fill_threshold=0.0, fill_behind_depth=0).eval()
    with torch.no_grad():
        torch.nn.init.constant_(model.heads["objects"].box.bias, 0.0)
        model.heads["objects"].box.bias[3:6] = torch.tensor([1.6, 0.7, 0.5])  # untrained: 5 × 2 × 1.6 m boxes
    prefix = model.encode(preprocess(scenes[:2], model.config))
    unfilled = load_model(DEFAULT_DIR, fill_behind_depth=0).eval().dense_heads(prefix)[0]  # the boxes' fill alone
    labels, flow = model.dense_heads(prefix)
    changed = torch.argwhere(labels != unfilled)
    assert len(changed) > 100 and (unfilled[tuple(changed.T)] == FREE_LABEL).all()  # only free voxels were filled
    picked = changed[torch.randperm(len(changed), generator=torch.Generator().manual_seed(0))[:200]]
    voxels = torch.cat([picked[:, 1:], torch.tensor(VOXELS)])
    scenes_of = torch.cat([picked[:, 0], torch.tensor([0, 1] * (len(VOXELS) // 2))])
    readout = model.read_voxels(model.head_inputs(prefix), scenes_of, voxels)
    index = (scenes_of, *voxels.T)
    assert torch.equal(readout.label.to(torch.uint8), labels[index])
    assert torch.allclose(readout.flow, flow[index], atol=1e-5)
    assert (readout.probs[: len(picked)].argmax(dim=1) == readout.label[: len(picked)]).all()
    # A new scene's agents, decoded with its prefill before any map is drawn, move as the whole maps say: both
    # when the heads run at the boxes' columns alone and when so many boxes make both whole maps the cheaper way.
    from drivepi.model import drivepi as network

    for whole_map_columns in (10**9, 0):
        monkeypatch.setattr(network, "WHOLE_MAP_COLUMNS", whole_map_columns)
        alone, drawn = (model.encode(preprocess(scenes[:2], model.config)) for _ in range(2))
        model.dense_heads(drawn)  # its agents decoded with its whole maps
        assert torch.allclose(model.objects(alone), model.objects(drawn), atol=1e-5)
        assert (model.objects(alone)[..., 9:].abs().sum(dim=-1) > 0).any()  # some box moves


def _assert_voxels_read_as_the_map(model, prefix, labels: torch.Tensor, flow: torch.Tensor, changed: torch.Tensor):
    """read_voxels says what the whole map (``labels``, ``flow``) says at 200 of the ``changed`` voxels [N, 4]
    (scene, i, j, k), at voxels up to 2 cells beside them and at ``VOXELS``; returns the readout."""
    generator = torch.Generator().manual_seed(0)
    picked = changed[torch.randperm(len(changed), generator=generator)[:200]]
    beside = picked.clone()
    beside[:, 1:3] = (beside[:, 1:3] + torch.randint(-2, 3, (len(beside), 2), generator=generator)).clamp(0, 199)
    anywhere = torch.cat([torch.tensor([[0, 1] * (len(VOXELS) // 2)]).T, torch.tensor(VOXELS)], dim=1)
    voxels = torch.cat([picked, beside, anywhere])
    readout = model.read_voxels(model.head_inputs(prefix), voxels[:, 0], voxels[:, 1:])
    index = tuple(voxels.T)
    assert torch.equal(readout.label.to(torch.uint8), labels[index])
    assert torch.allclose(readout.flow, flow[index], atol=1e-5)
    return readout


def test_voxels_filled_behind_read_the_same_at_a_few_voxels_as_in_the_whole_map(scenes):
    """With fill_behind_depth, the answers' voxels (read_voxels) say what the completed map says: at filled voxels,
    next to them (where a step's rounding decides) and anywhere."""
    from drivepi.model.checkpoint import load_model
    from drivepi.model.preprocess import preprocess

    model = load_model(DEFAULT_DIR, fill_behind_depth=2).eval()
    prefix = model.encode(preprocess(scenes[:2], model.config))
    unfilled = load_model(DEFAULT_DIR, fill_behind_depth=0).eval().dense_heads(prefix)[0]
    labels, flow = model.dense_heads(prefix)
    changed = torch.argwhere(labels != unfilled)
    assert len(changed) > 100 and (unfilled[tuple(changed.T)] == FREE_LABEL).all()
    _assert_voxels_read_as_the_map(model, prefix, labels, flow, changed)


def test_voxels_carved_where_the_lidar_saw_clear_through_read_free_at_a_few_voxels_as_in_the_whole_map(scenes):
    """With carve_seen_through, what the heads draw where the newest sweep saw clear through is free in the map, and
    the answers' voxels (read_voxels) say so too: at carved voxels, next to them and anywhere."""
    from drivepi.model.checkpoint import load_model
    from drivepi.model.encoder import SEEN_CLEAR
    from drivepi.model.preprocess import preprocess

    model = load_model(DEFAULT_DIR, carve_seen_through=True).eval()
    prefix = model.encode(preprocess(scenes[:2], model.config))
    uncarved = load_model(DEFAULT_DIR, carve_seen_through=False).eval().dense_heads(prefix)[0]
    labels, flow = model.dense_heads(prefix)
    changed = torch.argwhere(labels != uncarved)
    assert len(changed) > 100 and (labels[tuple(changed.T)] == FREE_LABEL).all()  # occupied voxels made free
    assert (prefix.seen.permute(0, 2, 3, 1)[tuple(changed.T)] == SEEN_CLEAR).all()  # only where seen clear through
    readout = _assert_voxels_read_as_the_map(model, prefix, labels, flow, changed)
    assert (readout.probs.argmax(dim=1) == readout.label).all()


def test_walking_pedestrians_move_as_their_returns_do_in_the_caption_the_map_and_the_answers():
    """With track_agents, a world scene's walking pedestrians, which the flow head reads as standing, walk as the
    truth says: in the agents a caption names (their boxes' tracks) and in the map, where the voxels drawn as
    pedestrians move as their columns' returns do; the answers' voxels (read_voxels) say so too, at moved
    voxels, next to them and anywhere."""
    from drivepi.clients.wire import MOVABLE_CLASSES
    from drivepi.model.checkpoint import load_model
    from drivepi.model.evaluate import scene_seed
    from drivepi.model.heads import voxel_centres
    from drivepi.model.preprocess import preprocess
    from drivepi.model.world import generate_scene
    from drivepi.model.world.config import WorldConfig

    (scene, truth), other = (generate_scene(scene_seed(2000, index), WorldConfig()) for index in (0, 1))  # two walkers in the first
    # The fill from 0.6, as the tracks were measured: from the shipped 0.3 the weak pedestrian boxes filled near
    # standing bodies move too (in this scene 70 % of the moved voxels lie within 2 m of a walker; docs/model.md).
    model = load_model(DEFAULT_DIR, track_agents=True, agent_fill_threshold=0.6).eval()
    untracked = load_model(DEFAULT_DIR, track_agents=False, agent_fill_threshold=0.6).eval()
    # One prefix each: a prefix keeps the head inputs (and agents) of the model that first read it.
    prefix, untracked_prefix = (m.encode(preprocess([scene, other[0]], m.config)) for m in (model, untracked))
    agents, before = model.objects(prefix)[0], untracked.objects(untracked_prefix)[0]
    pedestrian = MOVABLE_CLASSES.index("pedestrian")
    walkers = truth.boxes[(truth.box_labels == pedestrian) & (np.hypot(truth.boxes[:, 7], truth.boxes[:, 8]) > 0.5)]
    is_named = (agents[:, 3] >= model.config.object_threshold) & (agents[:, 2] == pedestrian)
    named, named_before = agents[is_named].numpy(), before[is_named].numpy()
    assert (np.hypot(*named_before[:, 9:11].T) < 0.2).all()  # the flow head alone: every named pedestrian stands
    # The named pedestrians on a true walker walk, nearer the truth than standing: a box a few tenths off its body
    # reads a skewed track (in this scene one of two walkers moves 1.3 m/s off), so the errors are compared.
    nearest = np.array([walkers[np.argmin(np.hypot(*(walkers[:, :2] - row[:2]).T))] for row in named])
    on_walker = np.hypot(*(nearest[:, :2] - named[:, :2]).T) < 1.0
    assert on_walker.sum() >= 2 and (np.hypot(*named[on_walker, 9:11].T) > 0.5).all()
    tracked_error = np.hypot(*(nearest[on_walker, 7:9] - named[on_walker, 9:11]).T)
    standing_error = np.hypot(*nearest[on_walker, 7:9].T)
    assert tracked_error.min() < 0.5 and tracked_error.mean() < standing_error.mean()
    labels, flow = model.dense_heads(prefix)
    old_labels, old_flow = untracked.dense_heads(untracked_prefix)
    assert torch.equal(labels, old_labels)  # the tracks move voxels; they draw none
    changed = torch.argwhere((flow - old_flow).abs().amax(dim=-1) > 1e-6)
    assert len(changed) >= 10 and (labels[tuple(changed.T)] == pedestrian).all()
    # The first scene's moved voxels are its walkers' (all but a column the head drew as a pedestrian 7 m from any
    # agent and a standing pedestrian's two, their returns shifting as the ego's view of them does), moving their
    # way: within 2 m of one, at its velocity.
    first = changed[changed[:, 0] == 0]
    distance = torch.cdist(voxel_centres(first[:, 1:])[:, :2], torch.from_numpy(walkers[:, :2]))
    near = distance.min(dim=1).values < 2.0
    assert len(first) >= 10 and near.float().mean() >= 0.8
    truth_velocity = torch.from_numpy(walkers[distance.argmin(dim=1), 7:9])
    error, old_error = ((f[tuple(first.T)] - truth_velocity).norm(dim=1)[near] for f in (flow, old_flow))
    assert error.median() < 0.6 * old_error.median()  # the flow head's error is about their speed
    _assert_voxels_read_as_the_map(model, prefix, labels, flow, changed)

