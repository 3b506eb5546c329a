"""Synthetic driving world and the paper's data engine (numpy only; Pillow for image files).

    scene, truth = generate_scene(0)                 # wire.Scene + GroundTruth
    qa = generate_qa(truth, np.random.default_rng(0))
    write_world("out/", n=100, seed=0)               # msgpack scenes, npz truth, qa.jsonl

See docs/world.md.
"""

from drivepi.model.world.config import AgentSpec, CameraConfig, LidarConfig, WorldConfig
from drivepi.model.world.dataengine import QAConfig, generate_qa
from drivepi.model.world.files import add_world_arguments, load_world, run_world, world_command, write_world
from drivepi.model.world.generate import generate_scene
from drivepi.model.world.groundtruth import GroundTruth, load_ground_truth, save_ground_truth

__all__ = [
    "AgentSpec",
    "CameraConfig",
    "GroundTruth",
    "LidarConfig",
    "QAConfig",
    "WorldConfig",
    "add_world_arguments",
    "generate_qa",
    "generate_scene",
    "load_ground_truth",
    "load_world",
    "run_world",
    "save_ground_truth",
    "world_command",
    "write_world",
]
