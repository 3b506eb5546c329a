"""The network on the tiny preset: head outputs, prefix reuse, batching, missing modalities, gradients."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from drivepi.clients.wire import CLASSES, FREE_LABEL, GRID_SHAPE, Camera, Scene, WireError
from drivepi.model import DrivePIConfig, Prediction, prompts
from drivepi.model.checkpoint import DEFAULT_DIR, build_model
from drivepi.model.drivepi import PrefixState, plan_noise
from drivepi.model.generation import DEFAULT_PLAN_SEED, SamplingParams
from drivepi.model.heads import DenseTargets, HeadInputs
from drivepi.model.losses import lm_loss
from drivepi.model.preprocess import SceneBatch, preprocess
from drivepi.model.tokenizer import load_tokenizer

QUESTION = "What is the safe action of the ego car?"
TOL = 1e-4


def encode(model, scenes: list[Scene]) -> PrefixState:
    return model.encode(preprocess(scenes, model.config))


def max_diff(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.float() - b.float()).abs().max())


# ---------------------------------------------------------------------------------------------- heads


def test_prefix_state_layout(model, prefix):
    config, text = model.config, model.config.text_config
    n = config.num_vision_tokens
    assert n == 400 and config.num_scene_tokens == n + 1
    layout = model.layout
    assert prefix.length == layout.prefix_ids.numel()
    # [system tokens][<|vision|> × N, ego] and nothing after them: the question follows in the decode.
    scene = (layout.prefix_ids == config.vision_token_id).nonzero().flatten()
    assert scene.tolist() == list(range(layout.vision_start, layout.vision_start + n + 1))
    assert layout.vision_start + n + 1 == prefix.length
    assert prefix.vision_hidden.shape == (1, n, text.hidden_size)
    head_dim = text.hidden_size // text.num_attention_heads
    assert len(prefix.keys) == len(prefix.values) == text.num_hidden_layers
    for k, v in zip(prefix.keys, prefix.values):
        assert k.shape == v.shape == (1, text.num_key_value_heads, prefix.length, head_dim)
    assert prefix.nbytes > 0


def test_head_outputs(model, prefix):
    heads = model.run_heads(prefix, seed=0)
    assert heads.occupancy.shape == (1, *GRID_SHAPE) and heads.occupancy.dtype == torch.uint8
    assert int(heads.occupancy.max()) <= FREE_LABEL
    assert heads.flow.shape == (1, *GRID_SHAPE, 2) and heads.flow.dtype == torch.float32
    assert torch.isfinite(heads.flow).all()
    # Free voxels carry no velocity.
    assert (heads.flow[heads.occupancy == FREE_LABEL] == 0).all()
    assert heads.trajectory.shape == (1, 1, 6, 2) and heads.trajectory.dtype == torch.float32
    assert torch.isfinite(heads.trajectory).all()


def test_the_object_head_decodes_its_peaks_to_agent_boxes_where_the_heatmap_puts_them():
    from drivepi.model.heads import ObjectHead

    head = ObjectHead(DrivePIConfig.from_preset("tiny"))
    raw = torch.full((1, 16, 100, 100), -9.0)
    raw[:, 8:10] = 0.25  # every centre a quarter cell in
    raw[:, 10] = 0.8  # z
    raw[:, 11:14] = torch.tensor([4.5, 1.9, 1.6]).log()[:, None, None]
    raw[:, 14], raw[:, 15] = 1.0, 0.0  # yaw π/2
    raw[0, 0, 52, 45], raw[0, 0, 52, 46] = 3.0, 1.0  # a car's peak and its weaker neighbour (not a peak)
    raw[0, 7, 37, 59] = 2.0  # a pedestrian
    found = head.decode(raw)
    assert found.shape == (1, ObjectHead.max_objects, 9)
    strong = found[0, found[0, :, 3] > 0.5]
    assert strong[:, 2].tolist() == [0.0, 7.0]
    assert torch.allclose(strong[:, :2], torch.tensor([[1.8, -3.8], [-10.2, 7.4]]), atol=1e-5)
    assert torch.allclose(strong[0, 4:], torch.tensor([0.8, 4.5, 1.9, 1.6, torch.pi / 2]), atol=1e-5)
    assert (found[0, 2:, 3] < 0.01).all()
    moving = ObjectHead(DrivePIConfig.from_preset("tiny", object_velocity=True))
    with_velocity = torch.cat([raw, torch.zeros(1, 2, 100, 100)], dim=1)
    with_velocity[0, 16:, 52, 45] = torch.tensor([6.0, -1.5])  # the car drives; the pedestrian stands
    found = moving.decode(with_velocity)
    assert found.shape == (1, ObjectHead.max_objects, 11)
    assert found[0, :2, 9:].tolist() == [[6.0, -1.5], [0.0, 0.0]]


def test_agent_boxes_complete_the_free_voxels_they_hold_as_the_answers_about_one_voxel_read_them():
    from drivepi.model.heads import agents_at, complete_agents, voxel_centres

    labels = torch.full((1, *GRID_SHAPE), FREE_LABEL, dtype=torch.uint8)
    labels[0, 110:112, 95:100, 2:5] = 0  # a car's near side, as the LiDAR saw it
    labels[0, 110:122, 95:100, 0] = 10  # the road under it stays road
    # A car 4–8.8 m ahead along x (x, y, class, score, z, length, width, height, yaw), and a weak box elsewhere.
    agents = torch.tensor([[[6.4, -1.0, 0.0, 0.9, 0.6, 4.8, 2.0, 1.6, 0.0],
                            [6.4, 9.0, 1.0, 0.2, 0.6, 4.8, 2.0, 1.6, 0.0]]])
    filled = complete_agents(labels, agents, threshold=0.5)
    assert (filled[0, 110:112, 95:100, 2:5] == 0).all() and (filled[0, 110:122, 95:100, 0] == 10).all()
    assert (filled[0, 113:120, 96:99, 2:4] == 0).all()  # the far side, which no ray reached, is now car
    assert (filled[0, 100:108] == labels[0, 100:108]).all() and (filled[0, :, 115:] == FREE_LABEL).all()
    voxels = torch.cartesian_prod(torch.arange(105, 130), torch.arange(90, 105), torch.arange(0, 6))
    at = agents_at(voxel_centres(voxels), agents[0][None].expand(len(voxels), -1, -1), 0.5)
    expected = torch.where(labels[0][tuple(voxels.T)] == FREE_LABEL, at, labels[0][tuple(voxels.T)].long())
    expected = torch.where(expected < 0, FREE_LABEL, expected)
    assert torch.equal(filled[0][tuple(voxels.T)].long(), expected)  # one voxel at a time, the same map


def test_a_filled_agent_voxel_moves_as_the_voxels_of_its_box_the_heads_drew():
    from drivepi.model.heads import agent_velocities, complete_agents, fill_agent_flow

    labels = torch.full((1, *GRID_SHAPE), FREE_LABEL, dtype=torch.uint8)
    labels[0, 110:112, 95:100, 2:5] = 0  # a car's near side, as the LiDAR saw it
    flow = torch.zeros(1, *GRID_SHAPE, 2)
    flow[0, 110:112, 95:100, 2:5] = torch.tensor([5.0, 0.5])
    flow[0, 110, 95, 2] = torch.tensor([40.0, 40.0])  # one wild voxel: the median ignores it
    flow[0, 113:120, 95:100] = torch.tensor([-3.0, 0.0])  # what the flow head says where it saw no car
    agents = torch.tensor([[[6.4, -1.0, 0.0, 0.9, 0.6, 4.8, 2.0, 1.6, 0.0],
                            [20.0, 9.0, 7.0, 0.8, 0.6, 0.6, 0.6, 1.7, 0.0]]])  # a pedestrian the heads did not draw
    velocities = agent_velocities(labels, flow, agents, threshold=0.5)
    assert velocities.tolist() == [[[5.0, 0.5], [0.0, 0.0]]]
    agents = torch.cat([agents, velocities], dim=-1)
    filled = complete_agents(labels, agents, threshold=0.5)
    moved = fill_agent_flow(flow, labels, filled, agents, threshold=0.5)
    assert (moved[0, 113:120, 96:99, 2:4] == torch.tensor([5.0, 0.5])).all()  # the far side moves with the car
    drawn = labels[0] == 0
    assert torch.equal(moved[0][drawn], flow[0][drawn])  # what the heads drew keeps its own flow
    assert (moved[0, 113:120, 95:100, 6:] == torch.tensor([-3.0, 0.0])).all()  # above the box: not filled, untouched


def test_the_voxels_behind_a_drawn_agent_or_cone_take_its_class_and_flow():
    from drivepi.model.heads import fill_behind

    car, cone, building = CLASSES.index("car"), CLASSES.index("traffic_cone"), CLASSES.index("manmade")
    drawn = torch.full((1, *GRID_SHAPE), FREE_LABEL, dtype=torch.uint8)
    flow = torch.zeros(1, *GRID_SHAPE, 2)
    drawn[0, 120, 100, 3] = car  # straight ahead (x 8.2 m, y 0.2 m): behind it is +x
    flow[0, 120, 100, 3] = torch.tensor([4.0, 0.0])
    drawn[0, 100, 130, 2] = cone  # to the left (y 12.2 m): behind it is +y
    drawn[0, 150, 60, 4] = building  # static structure is left as drawn
    labels = drawn.clone()
    labels[0, 122, 100, 3] = CLASSES.index("truck")  # a voxel completion already gave a class keeps it
    filled, moved = fill_behind(labels, flow, drawn, depth=2)
    assert filled[0, 121:124, 100, 3].tolist() == [car, CLASSES.index("truck"), FREE_LABEL]
    assert moved[0, 121, 100, 3].tolist() == [4.0, 0.0]  # the far side moves with the voxel it is filled from
    assert filled[0, 100, 131:134, 2].tolist() == [cone, cone, FREE_LABEL]
    assert int((filled != labels).sum()) == 3  # nothing else: not behind the building, not at other heights
    assert fill_behind(labels, flow, drawn, depth=0)[0].equal(labels)
    seen = torch.zeros(1, GRID_SHAPE[2], *GRID_SHAPE[:2], dtype=torch.bool)
    seen[0, 2, 100, 132] = True  # a ray passed through the cone's second voxel behind: it stays free
    assert fill_behind(labels, flow, drawn, 2, seen)[0][0, 100, 131:134, 2].tolist() == [cone, FREE_LABEL, FREE_LABEL]


def test_the_voxels_two_rays_passed_through_are_seen_through_and_clear_away_from_returns_and_the_road():
    from drivepi.clients.wire import RANGE_MIN, VOXEL_SIZE
    from drivepi.model.encoder import (
        GROUND_LAYER,
        LIDAR_ORIGIN,
        SEEN_BEYOND,
        SEEN_CLEAR,
        SEEN_THROUGH,
        seen_through,
    )
    from drivepi.model.world.config import LidarConfig

    def index(x: float, axis: int) -> int:
        return int((x - RANGE_MIN[axis]) // VOXEL_SIZE)

    x0, z0 = LIDAR_ORIGIN[0], LIDAR_ORIGIN[2]
    ahead = [[x0 + 10.0, 0.1, z0], [x0 + 10.0, 0.15, z0]]  # two returns 10 m ahead at the LiDAR's height, one voxel
    beside = [x0 + 5.0, 0.5, z0]  # a surface next to their path, 5 m on: the path's voxels beside it are not clear
    alone = [x0, -10.0, z0]  # one ray to the right: too little evidence
    road = [[x0 + 20.0, -5.0, 0.0], [x0 + 20.0, -5.05, 0.0]]  # two rays down to the road
    behind = [x0 - 10.0, 0.1, z0]  # an older sweep's: its ray is not the newest sweep's
    newest = [*ahead, beside, alone, *road]
    points = np.array([[*p, 10.0, 0.0] for p in newest] + [[*behind, 10.0, 0.1]], dtype=np.float32)
    seen = seen_through(preprocess([Scene(lidar_points=points)], DrivePIConfig(use_cameras=False)), GRID_SHAPE)[0]
    assert LIDAR_ORIGIN == LidarConfig().origin
    row = seen[index(z0, 2), :, index(0.1, 1)]  # the two rays' height level and column, along x
    way = row[index(x0 + 0.5, 0) : index(x0 + 10.0 - SEEN_BEYOND - 0.5, 0)]
    near = index(beside[0], 0) - index(x0 + 0.5, 0)  # the voxel of the path beside the surface
    assert (way[near - 1 : near + 2] == SEEN_THROUGH).all()  # seen through, next to a return
    assert (way[: near - 1] == SEEN_CLEAR).all() and (way[near + 2 :] == SEEN_CLEAR).all()
    assert not row[index(x0 + 10.0 - SEEN_BEYOND + VOXEL_SIZE, 0) :].any()  # short of the return, its voxel, beyond
    assert not row[: index(x0, 0)].any()
    assert not (seen[: GROUND_LAYER + 1] == SEEN_CLEAR).any() and (seen[GROUND_LAYER] == SEEN_THROUGH).any()
    assert not seen[:, :, index(-9.0, 1)].any()  # the lone ray's column, 9 m to the right
    # And nothing off the two-ray bundles: every voxel seen through holds a point of one of their rays.
    z, x, y = torch.nonzero(seen).T
    centres = torch.tensor(RANGE_MIN) + VOXEL_SIZE * (torch.stack([x, y, z], dim=1) + 0.5)
    origin = torch.tensor(LIDAR_ORIGIN)
    ends = torch.tensor([ahead[0], road[0]])
    along = ((centres[:, None] - origin) * (ends - origin)).sum(-1) / ((ends - origin) ** 2).sum(-1)
    nearest = origin + along.clamp(0, 1)[..., None] * (ends - origin)
    assert ((centres[:, None] - nearest).abs().max(dim=-1).values.min(dim=1).values <= VOXEL_SIZE / 2 + 0.05).all()


def test_forward_output_and_loss_terms(model, scenes):
    batch = preprocess(scenes[:1], model.config)
    with torch.no_grad():
        out = model(batch)
        assert out.lm_logits is None and out.losses == {} and out.text == []
        assert out.features.shape == (1, model.config.bev_channels, model.config.bev_size, model.config.bev_size)
        # The heads read what the forward gives them (F_out, and the dense neck's map of it), and say what the
        # serving path says.
        dense = None if model.dense_neck is None else model.dense_neck(out.features, encode(model, scenes[:1]).bev)
        images = model.lidar_images(batch)
        inputs = HeadInputs(out.features, batch.ego, batch.ego_mask, batch.command, dense, **model.lidar_maps(images),
                            **model.count_images(images, tracks=True))
        labels = drawn = model.heads["occupancy"].decode(model.heads["occupancy"](inputs), inputs)
        if model.config.agent_fill_threshold is not None:  # the route completes the agents the object head finds
            from drivepi.model.heads import complete_agents

            labels = complete_agents(drawn, model.agents(inputs), model.config.agent_fill_threshold)
        if model.config.fill_behind_depth:  # and fills behind them where the LiDAR did not see through
            from drivepi.model.heads import fill_behind

            labels = fill_behind(labels, torch.zeros(*labels.shape, 2), drawn, model.config.fill_behind_depth,
                                 model.seen_image(batch))[0]
        if model.config.carve_seen_through:  # and carves what the LiDAR saw clear through
            from drivepi.model.heads import carve_seen

            labels = carve_seen(labels, model.seen_image(batch))
        assert torch.equal(labels, model.dense_heads(encode(model, scenes[:1]))[0])
        targets = DenseTargets(labels.long(), torch.zeros(1, *GRID_SHAPE, 2), torch.zeros(1, 6, 2))
        terms = model(batch, targets=targets).losses
    assert {"occ", "occ/focal", "occ/geo_scal", "occ/sem_scal", "occ/lovasz", "flow", "flow/l1", "flow/direction",
            "action"} == set(terms)
    assert torch.allclose(terms["flow"], terms["flow/l1"] + terms["flow/direction"])
    assert all(torch.isfinite(v) for v in terms.values())


def test_trajectory_samples_are_seeded(model, prefix):
    a = model.run_heads(prefix, num_samples=3, seed=7).trajectory
    b = model.run_heads(prefix, num_samples=3, seed=7).trajectory
    c = model.run_heads(prefix, num_samples=3, seed=8).trajectory
    assert a.shape == (1, 3, 6, 2)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    assert not torch.equal(a[0, 0], a[0, 1])  # samples differ from one another


def test_predict(model, scenes):
    predictions = model.predict(scenes[:2], [QUESTION, None], max_new_tokens=6)
    assert len(predictions) == 2 and all(isinstance(p, Prediction) for p in predictions)
    for p in predictions:
        assert p.occupancy.shape == GRID_SHAPE and p.occupancy.dtype == np.uint8
        assert p.occupancy.min() >= 0 and p.occupancy.max() <= FREE_LABEL
        assert p.flow.shape == (*GRID_SHAPE, 2) and p.flow.dtype == np.float32
        assert p.trajectory.shape == (6, 2) and p.trajectory.dtype == np.float32
        assert np.isfinite(p.flow).all() and np.isfinite(p.trajectory).all()
    assert isinstance(predictions[0].answer, str)
    assert predictions[1].answer is None
    with pytest.raises(ValueError, match="questions"):
        model.predict(scenes[:2], [QUESTION])


# ---------------------------------------------------------------------------------------------- prefix reuse


def test_cached_prefix_matches_full_forward(model, scenes, prefix):
    """Logits from prefix.cache() + question (+ each generated token) equal one full forward's."""
    result = model.generate(prefix, QUESTION, SamplingParams(max_new_tokens=4))
    question = model.layout.question_ids(QUESTION)
    text = question + result.token_ids
    vocab = len(model.tokenizer)

    cache = prefix.cache()
    with torch.no_grad():
        cached = [model.start_answer(prefix, question, cache)[0][None]]
        for token in result.token_ids[:-1]:
            cached.append(model.decode_tokens(torch.tensor([[token]]), cache))
        slots = torch.tensor([len(question) - 1])
        full = model(preprocess(scenes[:1], model.config), torch.tensor([text]), slots,
                     noise=plan_noise(DEFAULT_PLAN_SEED, 1)).lm_logits
    assert full.shape == (1, len(text), model.config.text_config.vocab_size)
    for step, logits in enumerate(cached):
        position = len(question) - 1 + step  # the answer slot predicts the first answer token
        assert max_diff(logits[0, :vocab], full[0, position, :vocab]) <= TOL, f"step {step}"
        if step < len(result.token_ids):
            assert int(logits[0].argmax()) == result.token_ids[step]


def test_prefix_unchanged_by_generate(model, prefix):
    before = [t.clone() for t in (*prefix.keys, *prefix.values, prefix.vision_hidden)]
    first = model.generate(prefix, QUESTION, SamplingParams(max_new_tokens=8))
    model.generate(prefix, "Describe the driving scene.", SamplingParams(max_new_tokens=8, temperature=1.0, seed=3))
    after = [*prefix.keys, *prefix.values, prefix.vision_hidden]
    assert all(torch.equal(a, b) for a, b in zip(before, after))
    # And the next question on the same prefix sees the same prefix: same greedy answer.
    assert model.generate(prefix, QUESTION, SamplingParams(max_new_tokens=8)).token_ids == first.token_ids


def test_batch_of_three_equals_single_runs(model, scenes):
    batched = encode(model, scenes)
    batched_heads = model.run_heads(batched, seed=0)
    singles = [encode(model, [scene]) for scene in scenes]
    for i, single in enumerate(singles):
        chosen = batched.select(i)
        assert max_diff(chosen.vision_hidden, single.vision_hidden) <= TOL
        for layer in range(len(single.keys)):
            assert max_diff(chosen.keys[layer], single.keys[layer]) <= TOL
            assert max_diff(chosen.values[layer], single.values[layer]) <= TOL
        heads = model.run_heads(single, seed=0)
        assert max_diff(batched_heads.flow[i], heads.flow[0]) <= TOL
        # Seeded noise is drawn per scene, so the plan does not depend on the batch either.
        assert max_diff(batched_heads.trajectory[i], heads.trajectory[0]) <= TOL
        # Labels are an argmax: allow the odd voxel whose top two logits tie within rounding.
        assert (batched_heads.occupancy[i] != heads.occupancy[0]).float().mean() < 1e-4
    # Stacking single states back gives a batch the heads accept.
    stacked = PrefixState.concat(singles)
    assert stacked.batch_size == 3 and stacked.length == batched.length


# ---------------------------------------------------------------------------------------------- generation


def test_generation_controls(model, prefix):
    pieces: list[str] = []
    params = SamplingParams(max_new_tokens=5, temperature=1.0, top_p=0.9, seed=11)
    a = model.generate(prefix, QUESTION, params, on_token=lambda token, piece: pieces.append(piece))
    b = model.generate(prefix, QUESTION, params)
    assert a.token_ids == b.token_ids and a.text == b.text  # seeded sampling is reproducible
    assert a.generated_tokens <= 5 and a.finish_reason in ("length", "eos_token")
    assert "".join(pieces) == a.text
    assert a.prompt_tokens == prefix.length + len(model.layout.question_ids(QUESTION))
    with pytest.raises(ValueError, match="single scene"):
        model.generate(PrefixState.concat([prefix, prefix]), QUESTION)


# ---------------------------------------------------------------------------------------------- modalities


def test_camera_only_and_lidar_only(model, scene_factory):
    camera_only = scene_factory(10, lidar=False, cameras=6, ego=False)
    lidar_only = scene_factory(11, lidar=True, cameras=0)
    predictions = model.predict([camera_only, lidar_only], [QUESTION, QUESTION], max_new_tokens=4)
    for p in predictions:
        assert p.occupancy.shape == GRID_SHAPE and p.occupancy.max() <= FREE_LABEL
        assert np.isfinite(p.flow).all() and np.isfinite(p.trajectory).all()
        assert isinstance(p.answer, str)
    # A missing modality is exact zeros, whatever the scene is batched with.
    together = encode(model, [camera_only, lidar_only])
    for i, scene in enumerate((camera_only, lidar_only)):
        alone = encode(model, [scene])
        assert max_diff(together.vision_hidden[i : i + 1], alone.vision_hidden) <= TOL
    # Each modality changes what the model sees.
    assert max_diff(together.vision_hidden[0], together.vision_hidden[1]) > 1e-3


def test_collated_batches_equal_one_preprocess(model, scenes, scene_factory):
    """The engine preprocesses scenes apart and collates them; that must equal preprocessing them together."""
    mixed = [scenes[0], scene_factory(13, cameras=0), scene_factory(14, lidar=False, cameras=2)]
    collated = SceneBatch.collate([preprocess([scene], model.config) for scene in mixed])
    together = preprocess(mixed, model.config)
    for name in ("points", "point_batch", "images", "intrinsics", "cam_to_ego", "camera_mask", "ego", "command"):
        assert torch.equal(getattr(collated, name), getattr(together, name)), name
    assert max_diff(model.encode(collated).vision_hidden, model.encode(together).vision_hidden) <= TOL


def test_returns_on_the_ego_car_itself_are_dropped_and_the_world_has_none(model):
    from support import NUSCENES_SAMPLE

    from drivepi.clients.nuscenes import scene_from_frame
    from drivepi.model.world import generate_scene

    real = scene_from_frame(NUSCENES_SAMPLE)
    points = preprocess([real], model.config).points
    near_sensor = np.linalg.norm(real.lidar_points[:, :3] - [0.94, 0.0, 1.84], axis=1) < 1.0  # its LIDAR_TOP
    assert near_sensor.sum() > 8000 and len(points) < len(real.lidar_points) - 8000  # the housing's returns
    assert not (np.linalg.norm(points[:, :3].numpy() - [0.94, 0.0, 1.84], axis=1) < 1.0).any()
    assert (points[:, 2] < 0.3).any()  # the road in front of the car stays
    world, _ = generate_scene(3)
    kept = preprocess([world], model.config).points
    x, y, z = world.lidar_points[:, 0], world.lidar_points[:, 1], world.lidar_points[:, 2]
    over_grid = (x >= -40) & (x < 40) & (y >= -40) & (y < 40) & (z >= -2.0) & (z < 6.4)  # 80 m, a metre of margin
    assert len(kept) == int(over_grid.sum())  # the crop alone: nothing of a world scene is on the ego's body


def test_bad_image_bytes_name_the_camera(model, scene_factory):
    scene = scene_factory(12, cameras=2)
    good = scene.cameras[1]
    # A valid JPEG header (so the wire check passes) with the entropy-coded body cut off.
    scene.cameras[1] = Camera(good.name, good.image[:200], good.intrinsics, good.cam_to_ego)
    with pytest.raises(WireError) as error:
        preprocess([scene], model.config)
    assert error.value.field == "cameras[1].image"


# ---------------------------------------------------------------------------------------------- training


# Parameters that may legitimately get no gradient from one batch. Embedding tables get sparse row
# gradients (only the tokens present), but the tensor as a whole is nonzero, so none is needed here.
# The grounding probe learns only from train.grounding_loss (tests/model/test_train.py), not from these losses.
NO_GRAD_EXPECTED: set[str] = {"grounding.probe.weight", "grounding.probe.bias"}


def waits_for_its_zero_output(name: str) -> bool:
    """Parts added at zero (the head readouts' and the adapter's output layers): the layers before them get a
    gradient only once the output layer has moved off zero, which one backward pass does not do; the answer
    context reads the answer slot's (zero) output; a dense neck block's layers wait for its last conv, and a
    head's LiDAR branch for its projection."""
    return (name.startswith(("head_readout.mlp.0.", "answer_slot.mlp.0.", "answer_context."))
            or (name.startswith("text_adapter.") and ".down." in name)
            or (name.startswith("dense_neck.blocks.") and ".out." not in name)
            or (".lidar." in name and name.startswith("heads.") and ".lidar.projection." not in name))


def test_gradients_reach_every_trainable_part(model, scenes):
    torch.manual_seed(0)
    config = DrivePIConfig.from_preset("tiny", use_hidden_weighting=True)
    net = build_model(config, model.tokenizer, seed=1).train()
    batch = preprocess(scenes[:1], config)
    answer = model.tokenizer("Yes.", add_special_tokens=False).input_ids
    # A question naming a voxel, so the position grounding is on the path too.
    question = prompts.STATUS_QUESTION.format(pos=prompts.format_position(120, 87, 5))
    question_ids = model.layout.question_ids(question)
    text_ids = torch.tensor([question_ids + answer])

    generator = torch.Generator().manual_seed(0)
    labels = torch.full((1, *GRID_SHAPE), FREE_LABEL, dtype=torch.long)
    occupied = torch.rand(labels.shape, generator=generator) < 0.05
    labels[occupied] = torch.randint(0, FREE_LABEL, (int(occupied.sum()),), generator=generator)
    targets = DenseTargets(labels, torch.randn(1, *GRID_SHAPE, 2, generator=generator), torch.tensor([[[2.0, 0.0]] * 6]))
    out = net(batch, text_ids, torch.tensor([len(question_ids) - 1]), targets)
    lm_labels = torch.cat([torch.full((1, len(question_ids)), -100), torch.tensor([answer])], dim=1)
    loss = sum(out.losses[name] for name in ("occ", "flow", "action")) + lm_loss(out.lm_logits, lm_labels)
    assert torch.isfinite(loss)
    loss.backward()

    trainable = {name: p for name, p in net.named_parameters() if p.requires_grad}
    assert net.layer_weights is not None and "layer_weights" in trainable
    assert any(name.startswith("encoder.camera.") for name in trainable)
    assert any(name.startswith("encoder.lidar.") for name in trainable)
    assert any(name.startswith("text_adapter.") for name in trainable)
    missing = sorted(name for name, p in trainable.items()
                     if (p.grad is None or not p.grad.abs().sum() > 0) and not waits_for_its_zero_output(name))
    assert set(missing) == NO_GRAD_EXPECTED, f"no gradient reaches: {missing}"


def test_written_positions_get_the_grounding_of_their_voxel(model, prefix):
    layout, inputs = model.layout, model.head_inputs(prefix)

    def embeddings(position: tuple[int, int, int]) -> torch.Tensor:
        question = prompts.STATUS_QUESTION.format(pos=prompts.format_position(*position))
        return model.text_embeddings(torch.tensor([layout.question_ids(question)]), inputs)[0][0]

    action = torch.tensor([layout.question_ids(prompts.ACTION_QUESTION)])
    assert torch.equal(model.text_embeddings(action)[0][0], model.llm.embed_tokens(action)[0])
    a, b = embeddings((123, 45, 6)), embeddings((150, 45, 6))
    close = layout.question_ids(prompts.STATUS_QUESTION.format(pos=prompts.format_position(123, 45, 6))).index(
        layout.occ_close_id)
    changed = (a - b).abs().sum(-1).nonzero().flatten().tolist()
    # The numbers' own tokens differ, and the closing tag carries the place: nothing else moves.
    assert close in changed and all(i < close for i in changed if i != close)
    assert torch.allclose(embeddings((200, 45, 6))[close], model.llm.embed_tokens(torch.tensor(layout.occ_close_id)))


def test_two_lanes_asking_for_a_new_scenes_maps_at_once_compute_them_once(model, prefix, monkeypatch):
    import threading
    import time

    fresh = dataclasses.replace(prefix, heads=None)  # no maps kept yet
    computed, entered = [], threading.Event()
    decode = model.bev_decoder.forward

    def slow_decode(*args):
        computed.append(1)
        entered.set()
        time.sleep(0.2)  # the second lane asks while the first is still computing
        return decode(*args)

    monkeypatch.setattr(model.bev_decoder, "forward", slow_decode)
    got: list[HeadInputs] = []

    @torch.no_grad()  # as the engine's lanes run (no_grad is per thread)
    def lane() -> None:
        got.append(model.head_inputs(fresh))

    first = threading.Thread(target=lane)
    first.start()
    entered.wait(timeout=5)
    lane()
    first.join()
    assert len(computed) == 1 and got[0] is got[1] is fresh.heads


def test_occupancy_never_fills_the_ego_car(model, prefix):
    from drivepi.model.heads import ego_clearance

    labels, _ = model.dense_heads(prefix)
    region = labels[(slice(None), *ego_clearance(GRID_SHAPE))]
    assert region.numel() == 10 * 4 * 5 and (region == FREE_LABEL).all()
    x, y, z = ego_clearance(GRID_SHAPE)
    # The road voxel under the car (z index 2, −0.2…0.2 m) stays; the LiDAR's voxel (1.84 m → 7) is cleared.
    assert (z.start, z.stop) == (3, 8) and x.start <= 100 < x.stop and y.start <= 100 < y.stop


def test_feature_grounding_adds_f_out_of_the_written_voxels_cell():
    config = DrivePIConfig.from_preset("tiny")
    assert config.use_feature_grounding and config.use_bev_skip
    net = build_model(config, load_tokenizer(DEFAULT_DIR), seed=0).eval()
    assert not net.grounding.features.weight.any()  # starts at zero: older checkpoints load unchanged
    torch.nn.init.normal_(net.grounding.features.weight, std=0.1)
    i, j, k = 123, 45, 6
    ids = torch.tensor([net.layout.question_ids(prompts.STATUS_QUESTION.format(pos=prompts.format_position(i, j, k)))])
    close = ids[0].tolist().index(net.layout.occ_close_id)
    ego = dict(ego=torch.zeros(1, 5), ego_mask=torch.zeros(1, dtype=torch.bool), command=torch.full((1,), 3))
    empty = torch.zeros(1, config.bev_channels, config.bev_size, config.bev_size)
    # The head readout is zero at first too: this test sees the F_out projection alone.
    with torch.no_grad():
        base = net.text_embeddings(ids, HeadInputs(empty, **ego))[0]
        elsewhere, here = empty.clone(), empty.clone()
        elsewhere[0, :, 10, 10] = 1.0
        here[0, :, i // 2, j // 2] = 1.0  # two voxels per BEV cell along x and y
        assert torch.equal(net.text_embeddings(ids, HeadInputs(elsewhere, **ego))[0], base)
        moved = net.text_embeddings(ids, HeadInputs(here, **ego))[0] - base
    assert torch.allclose(moved[0, close], net.grounding.features.weight.sum(dim=1), atol=1e-5)
    assert not moved[0, :close].any() and not moved[0, close + 1 :].any()
    with pytest.raises(ValueError, match="head inputs"):
        net.text_embeddings(ids)
    # A question without a position needs no scene (so decode steps skip the BEV decoder).
    net.text_embeddings(torch.tensor([net.layout.question_ids(QUESTION)]))


def test_start_answers_batches_questions_over_their_own_prefixes_as_start_answer_does(model, scenes):
    """Joiners in one forward: each row's first-token logits and head facts are its own start_answer's."""
    prefixes = [encode(model, scenes[i : i + 1]) for i in (0, 1)]
    questions = [model.layout.question_ids(q) for q in (
        prompts.ACTION_QUESTION, prompts.STATUS_QUESTION.format(pos=prompts.format_position(120, 87, 5)),
        prompts.TRAJECTORY_QUESTION)]
    rows = [(prefixes[0], questions[0], 0), (prefixes[1], questions[1], 0), (prefixes[0], questions[2], 7)]
    cache, real, logits, facts = model.start_answers(*map(list, zip(*rows)))
    assert real.sum(dim=1).tolist() == [len(q) for _, q, _ in rows]
    # The cache holds the questions alone: the prefixes are read where they are, never copied.
    assert cache.layers[0].keys.shape[2] == max(map(len, questions))
    for row, (prefix, question, seed) in enumerate(rows):
        alone, alone_facts = model.start_answer(prefix, question, prefix.cache(), seed)
        finite = torch.isfinite(alone)
        torch.testing.assert_close(logits[row][finite], alone[finite], atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(facts.plan[row], alone_facts.plan[0])
        assert facts.row(row).label == alone_facts.row(0).label
