"""The object head's calibrated counts: each peak counts as its chance of being an agent, and captions say so."""

from __future__ import annotations

import argparse
import shutil

import numpy as np
import pytest
import torch

from drivepi.clients.wire import MOVABLE_CLASSES
from drivepi.model.calibration import COUNT_BINS, fit_count_chances
from drivepi.model.checkpoint import DEFAULT_DIR, load_model
from drivepi.model.cli import run_calibrate
from drivepi.model.config import DrivePIConfig
from drivepi.model.heads import calibrated_counts
from drivepi.model.preprocess import preprocess
from drivepi.model.world.dataengine import expected_counts, parse_caption

BINS = (0.1, 0.5, 1.0)
CHANCES = [[0.2, 0.9]] + [[0.0, 0.5]] * (len(MOVABLE_CLASSES) - 1)


def test_a_peak_counts_as_the_chance_of_its_score_bin():
    peaks = torch.zeros(2, len(MOVABLE_CLASSES), 6, 6)
    peaks[0, 0, 1, 1], peaks[0, 0, 3, 3], peaks[0, 0, 5, 5] = 0.3, 0.7, 0.05  # cars: 0.2 + 0.9, and one too weak
    peaks[0, 7, 2, 2] = 1.0  # a pedestrian at the top edge: the last bin
    counts = calibrated_counts(peaks, BINS, CHANCES)
    assert counts.shape == (2, len(MOVABLE_CLASSES))
    assert counts[0, 0].item() == pytest.approx(1.1) and counts[0, 7].item() == pytest.approx(0.5)
    assert counts[0, 1:7].abs().sum().item() == 0 and counts[1].abs().sum().item() == 0  # scene 1 holds no peak


def caption_counts(model, prefix) -> dict[str, int]:
    labels, flow = (t.cpu().numpy() for t in model.dense_heads(prefix))
    (account,) = model.scene_accounts(prefix, labels, flow)
    caption = parse_caption(f"The ego car is standing still on a straight road. It should stop. {account.surroundings}")
    assert caption is not None, account.surroundings
    return caption.counts


def test_a_caption_states_the_calibrated_counts_and_without_them_the_summed_scores(model, prefix, scenes):
    assert model.config.object_count_chances is not None  # the shipped model is calibrated
    counts = np.rint(model.agent_counts(prefix)[0].numpy()).astype(int)
    assert caption_counts(model, prefix) == {n: int(c) for n, c in zip(MOVABLE_CLASSES, counts) if c}
    plain = load_model(DEFAULT_DIR, object_count_bins=None, object_count_chances=None).eval()
    own = plain.encode(preprocess(scenes[:1], plain.config))  # a prefix keeps the heads' maps of its own model
    assert plain.agent_counts(own) is None
    summed = expected_counts(plain.objects(own)[0].numpy())
    assert caption_counts(plain, own) == {n: int(c) for n, c in zip(MOVABLE_CLASSES, summed) if c}


def test_calibration_measures_chances_and_writes_them_into_the_checkpoint(tmp_path, monkeypatch):
    monkeypatch.setattr(torch, "set_num_threads", lambda n: None)  # the command's --threads would outlive the test
    checkpoint = tmp_path / "model"
    shutil.copytree(DEFAULT_DIR, checkpoint)
    run_calibrate(argparse.Namespace(model=str(checkpoint), scenes=2, seed=3001, threads=1))
    config = DrivePIConfig.from_pretrained(checkpoint)
    assert config.object_count_bins == list(COUNT_BINS)
    chances = np.array(config.object_count_chances)
    assert chances.shape == (len(MOVABLE_CLASSES), len(COUNT_BINS) - 1) and ((chances >= 0) & (chances <= 1)).all()
    model = load_model(checkpoint).eval()
    assert np.allclose(fit_count_chances(model, seed=3001, num_scenes=2), chances, atol=1e-4)  # the same scenes
    with pytest.raises(SystemExit, match="--seed"):
        run_calibrate(argparse.Namespace(model=str(checkpoint), scenes=2, seed=1000, threads=1))


def test_count_chances_are_checked():
    with pytest.raises(ValueError, match="object_count_bins"):
        DrivePIConfig(object_count_bins=[0.1, 1.0])
    with pytest.raises(ValueError, match="rising"):
        DrivePIConfig(object_count_bins=[0.5, 0.1], object_count_chances=[[0.5]] * len(MOVABLE_CLASSES))
    with pytest.raises(ValueError, match="object_count_chances"):
        DrivePIConfig(object_count_bins=[0.1, 0.5, 1.0], object_count_chances=[[0.5]] * len(MOVABLE_CLASSES))
