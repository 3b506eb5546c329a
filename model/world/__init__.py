"""Synthetic driving world and the paper's data engine (numpy only; Pillow for image files).

    scene, truth = generate_scene(0)                 # wire.Scene + GroundTruth
    qa = generate_qa(truth, np.random.default_rng(0))
    write_world("out/", n=100, seed=0)               # msgpack scenes, npz truth, qa.jsonl
"""

from drivepi.model.world.config import AgentSpec, CameraConfig, LidarConfig, WorldConfig
from drivepi.model.world.generate import generate_scene
from drivepi.model.world.groundtruth import GroundTruth, load_ground_truth, save_ground_truth

__all__ = [
    "AgentSpec",
    "CameraConfig",
    "GroundTruth",
    "LidarConfig",
    "WorldConfig",
    "generate_scene",
    "load_ground_truth",
    "save_ground_truth",
]
