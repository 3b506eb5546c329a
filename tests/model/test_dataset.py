"""Shards: written once, read back to exactly what generating on the fly gives, and trained from."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch

from drivepi.model.config import DrivePIConfig
from drivepi.model.dataset import ShardStream, WorldStream, write_shards
from drivepi.model.world import QAConfig


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    directory = tmp_path_factory.mktemp("shards")
    write_shards(DrivePIConfig.from_preset("tiny"), directory, num_scenes=5, seed=3, shard_size=2, workers=0)
    return directory


def test_shards_hold_what_the_world_generator_gives(shards):
    config = DrivePIConfig.from_preset("tiny")
    assert sorted(p.name for p in shards.glob("shard_*")) == [f"shard_0000{i}.safetensors" for i in range(3)]
    on_the_fly = WorldStream(config, seed=3, start=1, qa=QAConfig(), stride=2)
    from_disk = ShardStream(shards, start=1, stride=2)
    for _, fresh, stored in zip(range(3), on_the_fly, from_disk):  # scenes 1, 3, then 5 → wraps to 0
        if stored.qa[0]["scene"] != fresh.qa[0]["scene"]:
            assert stored.qa[0]["scene"] == "train_000000"  # the epoch wrapped around
            continue
        assert stored.qa == fresh.qa
        for name in ("points", "point_batch", "images", "intrinsics", "cam_to_ego", "camera_mask", "ego", "ego_mask",
                     "command"):
            assert torch.equal(getattr(stored.batch, name), getattr(fresh.batch, name)), name
        assert torch.equal(stored.labels, fresh.labels) and torch.equal(stored.flow, fresh.flow)
        assert torch.equal(stored.steps, fresh.steps)


def test_a_dataset_resumes_and_refuses_to_mix(shards):
    config = DrivePIConfig.from_preset("tiny")
    (shards / "shard_00001.safetensors").unlink()  # a killed run: this shard is written again, the others kept
    kept = (shards / "shard_00000.safetensors").stat().st_mtime_ns
    write_shards(config, shards, num_scenes=5, seed=3, shard_size=2, workers=0)
    assert (shards / "shard_00001.safetensors").is_file()
    assert (shards / "shard_00000.safetensors").stat().st_mtime_ns == kept
    with pytest.raises(ValueError, match="another dataset"):
        write_shards(config, shards, num_scenes=5, seed=4, shard_size=2, workers=0)


def test_train_reads_its_scenes_from_shards(tmp_path, shards):
    command = [sys.executable, "-c", "from drivepi.service.cli import main; main()", "train", "--out",
               str(tmp_path / "run"), "--steps", "encoder=1", "--batch-size", "1", "--loader-workers", "0",
               "--data", str(shards)]
    refused = subprocess.run([*command, "--seed", "0"], capture_output=True, text=True, timeout=300)
    assert refused.returncode != 0 and "holds world seed 3" in refused.stderr
    result = subprocess.run([*command, "--seed", "3"], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    assert json.loads((tmp_path / "run" / "checkpoint" / "trainer_state.json").read_text())["next_scene"] == 1
