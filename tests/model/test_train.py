"""Training and evaluation: losses fall, stages freeze what they should, runs resume and reproduce,
checkpoints hold no pickle, and the evaluation prints the paper's tables.

A smaller-than-tiny model (50×50 BEV, small images) keeps every step around a second on two cores.
"""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from drivepi.clients.wire import Ego
from drivepi.model.checkpoint import DEFAULT_DIR, build_model, load_model
from drivepi.model.config import DrivePIConfig
from drivepi.model.evaluate import EvalConfig, evaluate, format_tables, future_obstacles
from drivepi.model.losses import total_loss
from drivepi.model.metrics.qa import CAPTION_FACT_KINDS
from drivepi.model.preprocess import preprocess
from drivepi.model.tokenizer import load_tokenizer
from drivepi.model.train import (
    STAGE_TASKS,
    PrefixCache,
    TrainConfig,
    Trainer,
    WorldStream,
    action_weights,
    grounding_loss,
    text_stage_step,
    trainable_parameters,
    training_step,
)
from drivepi.model.world import QAConfig, generate_scene


@pytest.fixture(scope="module")
def small_config() -> DrivePIConfig:
    return DrivePIConfig.from_preset("tiny", bev_size=50, bev_channels=32, camera_channels=16, image_size=[48, 88],
                                     pillar_channels=16, action_hidden=64)


@pytest.fixture(scope="module")
def small_checkpoint(tmp_path_factory, small_config) -> Path:
    path = tmp_path_factory.mktemp("small") / "init"
    build_model(small_config, load_tokenizer(DEFAULT_DIR), seed=0).save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def samples(small_config):
    stream = iter(WorldStream(small_config, seed=0, start=0, qa=QAConfig()))
    return [next(stream), next(stream)]


def test_world_stream_is_reproducible_and_covers_every_task(small_config, samples):
    again = next(iter(WorldStream(small_config, seed=0, start=0, qa=QAConfig())))
    assert torch.equal(again.labels, samples[0].labels) and again.qa == samples[0].qa
    assert {r["task"] for r in samples[0].qa} == {"status", "class", "action", "trajectory", "caption"}
    other = next(iter(WorldStream(small_config, seed=1, start=0, qa=QAConfig())))
    assert not torch.equal(other.labels, samples[0].labels)


def test_repeated_steps_on_one_batch_lower_every_loss(small_checkpoint, samples):
    torch.manual_seed(0)
    model = load_model(small_checkpoint).train()
    optimizer = torch.optim.AdamW(trainable_parameters(model, "finetune"), lr=3e-3)
    history = []
    for _ in range(8):  # lm, occ and ground fall below 0.7 of their start by the 7th step (0.8 asked)
        terms = training_step(model, samples, STAGE_TASKS["finetune"], 6, np.random.default_rng(0))
        optimizer.zero_grad()
        total_loss(terms).backward()
        optimizer.step()
        history.append({k: float(v.detach()) for k, v in terms.items()})
    for term in ("lm", "occ", "ground"):
        assert history[-1][term] < 0.8 * history[0][term], (term, history[0][term], history[-1][term])
    assert history[-1]["flow"] < history[0]["flow"]


def has_grad(module: torch.nn.Module) -> bool:
    return any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters())


@pytest.mark.parametrize("stage", ["encoder", "align", "finetune"])
def test_stages_train_what_the_paper_says(small_checkpoint, samples, stage):
    model = load_model(small_checkpoint).train()
    trainable_parameters(model, stage)
    total_loss(training_step(model, samples[:1], STAGE_TASKS[stage], 2, np.random.default_rng(0))).backward()
    assert has_grad(model.projector)
    assert has_grad(model.encoder) == (stage == "encoder")
    assert has_grad(model.llm.layers) == (stage != "align")
    assert has_grad(model.heads) == (stage != "align")
    assert has_grad(model.lm_head) == (stage == "finetune")  # tied to the embeddings


@pytest.fixture(scope="module")
def prefix_cache(tmp_path_factory, small_checkpoint) -> PrefixCache:
    cache = PrefixCache(tmp_path_factory.mktemp("prefixes"))
    cache.build(load_model(small_checkpoint), seed=1, count=2, workers=0)
    return cache


def test_the_prefix_cache_holds_what_encode_gives(prefix_cache, small_checkpoint):
    model = load_model(small_checkpoint)
    assert len(prefix_cache) == 2
    state, (qa, _) = prefix_cache.load(1, torch.device("cpu")), prefix_cache.load_records(1)
    sample = list(zip(range(2), WorldStream(model.config, seed=1, start=0, qa=QAConfig(num_status=32, num_class=32))))[1][1]
    assert [r for r in qa if r["task"] != "caption"] == [r for r in sample.qa if r["task"] != "caption"]
    assert sum(r["task"] == "status" for r in qa) == 32
    # The caption's account of the surroundings is the heads' own, as the writer gives it at inference.
    (caption,) = [r["answer"] for r in qa if r["task"] == "caption"]
    (truth,) = [r["answer"] for r in sample.qa if r["task"] == "caption"]
    assert caption.split("Nearby:")[0] == truth.split("Nearby:")[0]
    assert caption.endswith(model.describe_scene(model.encode(sample.batch)).surroundings)
    fresh = model.encode(sample.batch)
    for a, b in zip([*state.keys, *state.values, state.vision_hidden, state.bev], [*fresh.keys, *fresh.values,
                                                                                  fresh.vision_hidden, fresh.bev]):
        assert torch.equal(a, b)
    names = prefix_cache.tensor_names(1)  # what a run checks before training reads it, from the header alone
    assert {"keys.0", "values.0", "vision_hidden", "ego", "command"} <= names
    assert all((name in names) == (getattr(state, name) is not None) for name in ("bev", "motion", "returns"))
    prefix_cache.build(model, seed=1, count=2, workers=0)  # already built: nothing is redone
    assert len(prefix_cache) == 2


def test_the_text_stage_trains_the_text_side_alone_and_leaves_every_dense_output(prefix_cache, small_checkpoint):
    model = load_model(small_checkpoint).train()
    chosen = {id(p) for p in trainable_parameters(model, "text")}
    state, (qa, _) = prefix_cache.load(0, torch.device("cpu")), prefix_cache.load_records(0)
    before = model.run_heads(state, seed=0)
    optimizer = torch.optim.AdamW([p for p in model.parameters() if id(p) in chosen], lr=1e-2)
    for step in range(3):
        terms = text_stage_step(model, state, [qa], {"status": 2, "class": 2, "action": 1, "trajectory": 1},
                                np.ones(4), np.random.default_rng(step))
        optimizer.zero_grad()
        total_loss(terms).backward()
        optimizer.step()
    assert set(terms) == {"lm"} and torch.isfinite(terms["lm"])
    for part in (model.text_adapter, model.head_readout, model.answer_slot):
        assert has_grad(part)
    for part in (model.llm, model.lm_head, model.heads, model.bev_decoder, model.projector, model.encoder):
        assert not has_grad(part)
    after = model.run_heads(state, seed=0)
    assert torch.equal(before.occupancy, after.occupancy) and torch.equal(before.trajectory, after.trajectory)
    assert model.text_adapter.deltas["0_self_attn_q_proj"].up.weight.abs().sum() > 0  # the adapter has moved


def test_action_weights_balance_the_rare_actions():
    weights = action_weights(np.array([70.0, 10.0, 15.0, 5.0]))
    assert weights[0] < 1.0 < weights[2] < weights[1] < weights[3] <= 8.0
    assert action_weights(np.array([10.0, 0.0, 10.0, 10.0]))[1] == 1.0  # an action never seen gets the plain weight


def test_a_run_resumes_where_it_stopped_and_reproduces(tmp_path, small_checkpoint):
    def config(out: Path, steps: dict[str, int]) -> TrainConfig:
        return TrainConfig(out_dir=str(out), init=str(small_checkpoint), steps=steps, batch_size=1,
                           questions_per_scene=2, checkpoint_every=1, loader_workers=0, warmup_steps=1,
                           text_scenes=2, text_batch_size=2, text_mix={"status": 1, "action": 1})

    all_stages = {"encoder": 1, "align": 1, "finetune": 1, "text": 1}
    Trainer(config(tmp_path / "a", {"encoder": 1, "align": 1})).train()
    with (tmp_path / "a" / "losses.jsonl").open("a") as log:  # a step logged, then killed before its checkpoint
        log.write(json.dumps({"step": 3, "stage": "finetune", "loss": 99.0}) + "\n")
    resumed = Trainer(config(tmp_path / "a", all_stages))
    assert resumed.state["step"] == 2
    resumed.train()
    straight = Trainer(config(tmp_path / "b", all_stages))
    straight.train()

    def records(run: str) -> list[dict]:
        return [json.loads(line) for line in (tmp_path / run / "losses.jsonl").read_text().splitlines()]

    a, b = records("a"), records("b")
    assert [r["step"] for r in a] == [1, 2, 3, 4] and [r["stage"] for r in a] == ["encoder", "align", "finetune", "text"]
    for x, y in zip(a, b):  # the same seed gives the same run, interrupted or not
        assert x["loss"] == pytest.approx(y["loss"], rel=1e-6)
    checkpoint = tmp_path / "a" / "checkpoint"
    assert load_model(checkpoint).config.trained
    assert (tmp_path / "a" / "loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for path in checkpoint.iterdir():  # safetensors and JSON only: nothing that unpickles
        assert path.suffix in {".safetensors", ".json", ".jinja"}, path


def test_ego_token_reaches_the_text_but_not_the_dense_heads(small_checkpoint):
    model = load_model(small_checkpoint)
    scene, _ = generate_scene(3)
    states = []
    for command in ("left", "right"):
        ego = dataclasses.replace(scene.ego or Ego(), command=command)
        states.append(model.encode(preprocess([dataclasses.replace(scene, ego=ego)], model.config)))
    assert torch.equal(states[0].vision_hidden, states[1].vision_hidden)  # causal: vision comes first
    assert not torch.allclose(states[0].keys[0][:, :, -1], states[1].keys[0][:, :, -1])


def test_future_obstacles_move_with_the_agents():
    _, truth = generate_scene(5)
    maps = future_obstacles(truth)
    assert maps.shape == (6, 200, 200) and maps.any()
    moving = np.linalg.norm(truth.boxes[:, 7:9], axis=1) > 1.0
    if moving.any():
        assert not np.array_equal(maps[0], maps[-1])


def test_evaluation_reports_the_three_tables(small_checkpoint):
    report = evaluate(load_model(small_checkpoint), EvalConfig(num_scenes=1, max_new_tokens=4, num_status=2, num_class=2))
    assert {"RayIoU", "RayIoU@1", "RayIoU@2", "RayIoU@4", "mAVE", "OccScore", "mIoU", "AVE/car", "AVE/pedestrian"} \
        <= set(report["occupancy"])
    assert 0.0 <= report["occupancy"]["RayIoU"] <= 100.0
    assert 0.0 <= report["occupancy"]["agents_found"] <= 100.0 and "agents_phantoms" in report["occupancy"]
    assert {"L2@1s", "L2@2s", "L2@3s", "L2_avg", "Collision_avg"} <= set(report["planning"])
    text = report["text"]
    assert text["num/status"] == 2 and text["num/action"] == 1
    for task in ("status", "class", "action", "trajectory", "flow"):
        assert f"agreement/{task}" in text
    # Status split by the asked voxel (free; occupied near the LiDAR's returns or beyond them): all the questions.
    shares = [text[f"status/{kind}_share"] for kind in ("free", "occupied_near_returns", "occupied_beyond_returns")]
    assert sum(shares) == pytest.approx(100.0) and "status/occupied_beyond_returns_accuracy" in text
    tables = format_tables(report)
    assert tables.count("\n|---:") == 4 and "RayIoU@2" in tables and "action acc." in tables and "agreement" in tables
    assert "mAVE by class (m/s): car " in tables and "Status accuracy by the asked voxel: free" in tables
    # The caption's facts by kind (the untrained model's caption may not parse: then each is NaN).
    assert "by kind (the kind's share of the facts): ego_speed " in tables
    assert 0.0 <= report["occupancy"]["status_expected"] <= 100.0 and "every voxel the data engine could ask" in tables
    assert 0.0 <= report["occupancy"]["class_expected"] <= report["occupancy"]["status_expected"]
    assert all(f"caption/facts/{kind}" in text and f"caption/share/{kind}" in text for kind in CAPTION_FACT_KINDS)


def test_eval_command_writes_json(tmp_path, small_checkpoint):
    out = tmp_path / "report.json"
    result = subprocess.run(
        [sys.executable, "-c", "from drivepi.service.cli import main; main()", "eval", "--model", str(small_checkpoint), "--scenes", "1",
         "--no-text", "--json", str(out)],
        capture_output=True, text=True, timeout=300,
    )
    assert result.returncode == 0, result.stderr
    assert "| RayIoU |" in result.stdout
    assert set(json.loads(out.read_text())) == {"occupancy", "planning", "text", "scenes"}


def train_refusal(argv: list[str]) -> str:
    """The message ``drivepi train argv`` exits with (in-process: the refusals come before any training, and a
    ``SystemExit`` message is what the console script prints to stderr with status 1)."""
    from drivepi.service.cli import main

    with pytest.raises(SystemExit) as refused:
        main(["train", *argv])
    return str(refused.value.code)


def test_train_command_rejects_unknown_stages(tmp_path):
    assert "warmup" in train_refusal(["--out", str(tmp_path), "--steps", "warmup=3"])


@pytest.mark.parametrize(("rates", "message"), [("heads=fast", "'heads=fast' is not STAGE=RATE"),
                                                ("heads=0", "must be positive"), ("warmup=1e-3", "warmup")])
def test_train_command_names_a_bad_learning_rate(tmp_path, rates, message):
    assert message in train_refusal(["--out", str(tmp_path), "--lr", rates])


def test_learning_rates_are_read_by_stage():
    from drivepi.model.cli import parse_rates

    assert parse_rates("heads=3e-4, plan=1e-4") == {"heads": 3e-4, "plan": 1e-4}
    assert parse_rates("") == {}


def test_train_command_trains_on_the_named_device(tmp_path, small_checkpoint):
    command = [sys.executable, "-c", "from drivepi.service.cli import main; main()", "train", "--out", str(tmp_path / "run"),
               "--init", str(small_checkpoint), "--steps", "encoder=1", "--batch-size", "1", "--loader-workers", "0"]
    result = subprocess.run([*command, "--device", "cpu"], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert json.loads((tmp_path / "run" / "checkpoint" / "trainer_state.json").read_text()) == {"step": 1, "next_scene": 1}
    fresh = [*command, "--out", str(tmp_path / "fresh")]  # the last --out wins: a run that has not started
    refused = subprocess.run([*fresh, "--init-set", "use_bev_skpi=true"], capture_output=True, text=True, timeout=120)
    assert refused.returncode != 0 and "use_bev_skpi: not a DrivePI config field" in refused.stderr
    refusals = [("gpu0", "not a torch device")] + ([] if torch.cuda.is_available() else [("cuda", "no CUDA device")])
    for device, reason in refusals:
        message = train_refusal([*command[4:], "--device", device])
        assert f"device: '{device}'" in message and reason in message


def test_the_grounding_probe_reads_the_written_voxels_class(small_checkpoint, samples):
    model = load_model(small_checkpoint)
    layout = model.layout
    ids = torch.tensor([layout.question_ids("Is the position <OCC>(120, 34, 5)</OCC> occupied?"),
                        layout.question_ids("Is the position <OCC>(210, 34, 5)</OCC> occupied?")])  # off the grid
    slots = torch.full((2,), ids.shape[1] - 1)
    with torch.no_grad():
        model.grounding.probe.weight.zero_()
        model.grounding.probe.bias.copy_(torch.nn.functional.one_hot(torch.tensor(3), model.config.num_classes) * 10.0)
        both, off_grid = model(samples[0].batch, ids, slots).text[0], model(samples[0].batch, ids[1:], slots[1:]).text[0]
    assert both.probe_rows.tolist() == [0] and both.probe_voxels.tolist() == [[120, 34, 5]]
    labels = torch.full((1, *model.config.occupancy_grid), 16)
    labels[0, 120, 34, 5] = 3
    assert grounding_loss(both, labels) < 1e-3  # the probe names class 3, the voxel's class
    labels[0, 120, 34, 5] = 16
    assert grounding_loss(both, labels) > 5.0
    assert grounding_loss(off_grid, labels) is None  # no in-grid position: no term


def test_torchrun_trains_on_two_processes_and_resumes_on_one(tmp_path, small_checkpoint):
    """DistributedDataParallel over gloo: one log and one checkpoint, the processes' scenes apart, and a
    resume with another process count that carries on with the scenes nobody has drawn."""
    out = tmp_path / "run"
    train = [sys.executable, "-c", "from drivepi.service.cli import main; main()", "train", "--out", str(out),
             "--init", str(small_checkpoint), "--batch-size", "1", "--loader-workers", "0", "--questions", "2",
             "--text-scenes", "2", "--text-batch-size", "1", "--checkpoint-every", "1"]
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", "--no-python"]
    result = subprocess.run([*torchrun, *train, "--steps", "encoder=2,text=1"], capture_output=True, text=True,
                            timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    records = [json.loads(line) for line in (out / "losses.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [1, 2, 3]  # written by process 0 alone
    state = json.loads((out / "checkpoint" / "trainer_state.json").read_text())
    assert state == {"step": 3, "next_scene": 4}  # 2 steps × 2 processes × 1 scene
    assert len(PrefixCache(out / "prefixes")) == 2  # each process built its share
    resumed = subprocess.run([*train, "--steps", "encoder=4"], capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert json.loads((out / "checkpoint" / "trainer_state.json").read_text()) == {"step": 4, "next_scene": 5}


def test_each_process_draws_its_own_scenes(small_config):
    def indices(start: int, stride: int) -> list[int]:
        stream = WorldStream(small_config, seed=0, start=start, qa=QAConfig(), stride=stride)
        return [int(sample.qa[0]["scene"].split("_")[-1]) for _, sample in zip(range(3), stream)]

    assert indices(10, 2) == [10, 12, 14] and indices(11, 2) == [11, 13, 15]


def test_the_plan_stage_trains_the_planner_alone_from_cached_prefixes(prefix_cache, small_checkpoint):
    from drivepi.model.heads import DenseTargets

    model = load_model(small_checkpoint).train()
    optimizer = torch.optim.AdamW(trainable_parameters(model, "plan"), lr=1e-3)
    state = prefix_cache.load(0, torch.device("cpu"))
    steps = torch.tensor([prefix_cache.load_records(0)[1]])
    before = model.run_heads(state, seed=0)
    history = []
    for _ in range(4):
        torch.manual_seed(0)  # the same noise levels each step: the loss then falls as the planner learns
        terms = model(state, targets=DenseTargets(None, None, steps, draws=8)).losses
        assert set(terms) == {"action"}
        optimizer.zero_grad()
        terms["action"].backward()
        optimizer.step()
        history.append(terms["action"].item())
    assert has_grad(model.heads["action"]) and not has_grad(model.heads["occupancy"]) and not has_grad(model.llm)
    assert model.heads["action"].layout[-1].weight.abs().sum() > 0  # the spatial condition learns from zero
    after = model.run_heads(state, seed=0)
    assert torch.equal(before.occupancy, after.occupancy) and not torch.equal(before.trajectory, after.trajectory)
    assert history[-1] < history[0]


def test_the_heads_stage_trains_the_dense_heads_alone_from_the_stored_truth(prefix_cache, small_checkpoint):
    from drivepi.model.dataset import world_truth
    from drivepi.model.heads import DenseTargets

    prefix_cache.build_truth(seed=1, count=2, workers=0)
    labels, flow = prefix_cache.load_truth(1)
    truth_labels, truth_flow, truth_boxes, truth_classes = world_truth(1, 1)
    assert torch.equal(labels, truth_labels) and torch.equal(flow, truth_flow)  # round-trips, flow stored sparse
    boxes, classes = prefix_cache.load_boxes(1)
    assert torch.equal(boxes, truth_boxes) and torch.equal(classes, truth_classes) and len(boxes)
    model = load_model(small_checkpoint).train()
    assert model.dense_neck is not None
    flow_only = {id(p) for p in trainable_parameters(model, "heads", ["flow"])}
    assert flow_only == {id(p) for p in model.heads["flow"].parameters()}
    optimizer = torch.optim.AdamW(trainable_parameters(model, "heads"), lr=1e-3)
    state = prefix_cache.load(1, torch.device("cpu"))
    before = model.run_heads(state, seed=0)
    terms = model(state, targets=DenseTargets(labels[None], flow[None], None)).losses
    assert {"occ", "flow", "flow/direction"} <= set(terms) and "action" not in terms
    optimizer.zero_grad()
    (terms["occ"] + terms["flow"]).backward()
    optimizer.step()
    assert has_grad(model.dense_neck) and has_grad(model.heads["occupancy"]) and not has_grad(model.heads["action"])
    assert not has_grad(model.llm) and not has_grad(model.encoder)
    after = model.run_heads(state.select(0), seed=0)
    assert torch.equal(before.trajectory, after.trajectory)  # the planner reads F_out, which did not change
    with pytest.raises(ValueError, match="heads_parts"):
        TrainConfig(heads_parts=["lidar"])
    with pytest.raises(ValueError, match="object_targets"):
        TrainConfig(object_targets="hidden")
    with pytest.raises(ValueError, match="use_object_head"):
        trainable_parameters(model, "heads", ["objects"])


def test_boxes_hit_are_those_holding_a_return_within_half_a_voxel() -> None:
    from drivepi.model.train import boxes_hit

    returns = torch.zeros(16, 200, 200, dtype=torch.uint8)
    returns[5, 105, 100] = 3  # one voxel with returns, centred at (2.2, 0.2, 1.2) m
    boxes = torch.tensor([[2.0, 0.0, 1.0, 4.5, 1.9, 1.7, 0.0],  # holds it
                          [4.35, 0.2, 1.2, 4.0, 1.0, 1.0, 0.0],  # its rear face 0.15 m on: half a voxel reaches it
                          [4.5, 0.2, 1.2, 4.0, 1.0, 1.0, 0.0],  # 0.3 m on: beyond half a voxel
                          [2.2, 3.0, 1.2, 4.0, 1.0, 1.0, 0.0],  # beside it, 2.5 m across
                          [2.2, 2.2, 1.2, 4.0, 1.0, 1.0, math.pi / 2],  # turned across its line: 2 m long in y, reaches it
                          [2.2, 0.2, 4.0, 4.0, 1.0, 1.0, 0.0]])  # above it
    assert boxes_hit(boxes, returns).tolist() == [True, True, False, False, True, False]
    assert not boxes_hit(boxes, torch.zeros_like(returns)).any()


def test_the_heads_stage_trains_an_object_head_on_the_stored_boxes_alone(prefix_cache, small_checkpoint):
    from drivepi.model.heads import DenseTargets

    prefix_cache.build_truth(seed=1, count=2, workers=0, boxes=True)
    model = load_model(small_checkpoint, use_object_head=True).train()
    optimizer = torch.optim.AdamW(trainable_parameters(model, "heads", ["objects"]), lr=3e-3)
    state = prefix_cache.load(1, torch.device("cpu"))
    labels, flow = prefix_cache.load_truth(1)
    boxes, classes = prefix_cache.load_boxes(1)
    targets = DenseTargets(labels[None], flow[None], None, boxes=[boxes], box_labels=[classes])
    before = model.run_heads(state, seed=0)
    history = []
    for _ in range(5):
        terms = model(state, targets=targets, loss_heads=["objects"]).losses
        assert set(terms) == {"objects", "objects/heatmap", "objects/box"}
        optimizer.zero_grad()
        terms["objects"].backward()
        optimizer.step()
        history.append(terms["objects"].item())
    assert history[-1] < history[0]
    assert has_grad(model.heads["objects"]) and not has_grad(model.heads["occupancy"]) and not has_grad(model.dense_neck)
    empty = DenseTargets(labels[None], flow[None], None, boxes=[boxes[:0]], box_labels=[classes[:0]])
    terms = model(state, targets=empty, loss_heads=["objects"]).losses  # a scene without agents: empty cells only
    assert torch.isfinite(terms["objects"]) and terms["objects/box"] == 0
    terms["objects"].backward()
    after = model.run_heads(state, seed=0)
    assert torch.equal(before.occupancy, after.occupancy) and torch.equal(before.flow, after.flow)


def test_an_object_head_with_velocity_learns_the_boxes_velocities(prefix_cache, small_checkpoint):
    from drivepi.model.heads import DenseTargets

    prefix_cache.build_truth(seed=1, count=2, workers=0, boxes=True)
    model = load_model(small_checkpoint, use_object_head=True, object_velocity=True).train()
    optimizer = torch.optim.AdamW(trainable_parameters(model, "heads", ["objects"]), lr=3e-3)
    state = prefix_cache.load(1, torch.device("cpu"))
    labels, flow = prefix_cache.load_truth(1)
    boxes, classes = prefix_cache.load_boxes(1)
    assert boxes[:, 7:9].abs().sum() > 0  # some agent moves
    targets = DenseTargets(labels[None], flow[None], None, boxes=[boxes], box_labels=[classes])
    history = []
    for _ in range(5):
        terms = model(state, targets=targets, loss_heads=["objects"]).losses
        assert set(terms) == {"objects", "objects/heatmap", "objects/box", "objects/velocity"}
        optimizer.zero_grad()
        terms["objects"].backward()
        optimizer.step()
        history.append(terms["objects/velocity"].item())
    assert history[-1] < history[0]
    assert model.objects(state).shape[-1] == 11
