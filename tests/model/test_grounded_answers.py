"""The shipped model's answers follow its heads: the same question on another scene's prefix gets that
scene's answer, the safe action follows the plan, and ``drivepi eval`` meets the text targets."""

from __future__ import annotations

import numpy as np
import pytest

from drivepi.clients.wire import FREE_LABEL
from drivepi.model import prompts
from drivepi.model.evaluate import EvalConfig, evaluate
from drivepi.model.generation import SamplingParams
from drivepi.model.grounding import plan_action
from drivepi.model.preprocess import preprocess
from drivepi.model.world import generate_scene
from drivepi.model.world.files import scene_seed


@pytest.fixture(scope="module")
def world_prefixes(model):
    scenes = [generate_scene(scene_seed(1000, index))[0] for index in range(2)]
    return [model.encode(preprocess([scene], model.config)) for scene in scenes]


def test_a_status_answer_follows_the_scene_its_prefix_comes_from(model, world_prefixes):
    """Swap the scene under the same question: the answer flips where that scene's heads flip."""
    a, b = (model.dense_heads(prefix)[0][0].numpy() for prefix in world_prefixes)
    near = np.zeros(a.shape, dtype=bool)
    near[60:140, 60:140] = True  # within 16 m, where the data engine's questions mostly are
    occupied_a = np.argwhere((a < FREE_LABEL) & (b == FREE_LABEL) & near)
    occupied_b = np.argwhere((b < FREE_LABEL) & (a == FREE_LABEL) & near)
    assert len(occupied_a) and len(occupied_b)
    voxels = [*occupied_a[:: len(occupied_a) // 3][:3], *occupied_b[:: len(occupied_b) // 3][:3]]
    for voxel in voxels:
        question = prompts.STATUS_QUESTION.format(pos=prompts.format_position(*(int(v) for v in voxel)))
        answers = [model.generate(prefix, question, SamplingParams(max_new_tokens=4)).text for prefix in world_prefixes]
        expected = [prompts.format_status(labels[tuple(voxel)] != FREE_LABEL) for labels in (a, b)]
        assert answers == expected, (voxel.tolist(), answers)
        assert answers[0] != answers[1]


def test_the_safe_action_follows_the_plan(model):
    """On held-out scenes the action answer is the one the plan implies (the trajectory route's plan)."""
    followed, actions = [], set()
    for index in range(8):
        scene = generate_scene(scene_seed(1000, index))[0]
        prefix = model.encode(preprocess([scene], model.config))
        implied = int(plan_action(model.plan(prefix, seed=0)[:, 0])[0])
        answer = model.generate(prefix, prompts.ACTION_QUESTION, SamplingParams(max_new_tokens=6)).text
        followed.append(prompts.parse_action(answer) == implied)
        actions.add(implied)
    assert sum(followed) >= 7, followed
    assert len(actions) > 1  # the scenes asked for more than one action


@pytest.mark.slow
def test_drivepi_eval_meets_the_grounded_answer_targets(model):
    text = evaluate(model, EvalConfig(num_scenes=6))["text"]
    # The targets the shipped model meets on 30 scenes (README), with a margin for 6 scenes' noise.
    assert text["agreement/status"] >= 95.0 and text["agreement/action"] >= 80.0, text
    assert text["agreement/class"] >= 85.0 and text["class_accuracy"] >= 50.0, text
    assert text["trajectory/parsed"] == 100.0 and text["agreement/trajectory"] == 100.0
    assert text["caption/parsed"] == 100.0 and text["class_occupied_accuracy"] >= 75.0


def test_eval_checks_a_real_frame_against_its_own_lidar(model, capsys):
    from support import NUSCENES_SAMPLE

    from drivepi.model.cli import run_frame_check

    run_frame_check(model, str(NUSCENES_SAMPLE / "frame.json"))
    line = capsys.readouterr().out
    recall = float(line.split("LiDAR recall ")[1].split(" %")[0])
    violation = float(line.split("violation ")[1].split(" %")[0])
    assert 50.0 < recall <= 100.0 and 0.0 <= violation < 20.0, line
    # The frame's annotated boxes are checked too: the 12 agents with ≥ 5 returns in the grid.
    assert "% of 12 found" in line and "stand where no agent is annotated" in line, line
    if model.config.use_object_head:  # and the object head's centres against the 40 agents the LiDAR hits
        assert "the object head: " in line and "of the 40 annotated agents with a LiDAR return found" in line, line
    with pytest.raises(SystemExit, match="--frame"):
        run_frame_check(model, str(NUSCENES_SAMPLE / "no-such-frame.json"))
