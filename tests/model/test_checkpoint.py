"""Checkpoints: save/load round trip, preset sizes, the embedded default, and `drivepi init` from Qwen2."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
from transformers import PreTrainedTokenizerFast, Qwen2Config, Qwen2ForCausalLM

from drivepi.model import DrivePI, DrivePIConfig, load_default, load_model
from drivepi.model.checkpoint import DEFAULT_DIR
from drivepi.model.tokenizer import load_tokenizer

QUESTION = "What is the safe action of the ego car?"


def comparable(config: dict) -> dict:
    """A config dict without what loading itself records (where it came from, the dtype it was loaded in)."""
    skip = {"_name_or_path", "dtype"}
    return {k: comparable(v) if isinstance(v, dict) else v for k, v in config.items() if k not in skip}


def llm_parameters(model: DrivePI) -> int:
    """Backbone parameters, embeddings included; a tied lm_head is the embedding, so it is not counted again."""
    return sum(p.numel() for p in model.llm.parameters())


@pytest.mark.parametrize(("preset", "expected"), [("qwen2.5-0.5b", 494e6), ("qwen2.5-3b", 3.09e9)])
def test_preset_sizes_on_meta(preset, expected):
    config = DrivePIConfig.from_preset(preset)
    with torch.device("meta"):
        model = DrivePI(config)
    assert model.lm_head.weight is model.llm.embed_tokens.weight  # Qwen2.5 ties them
    assert abs(llm_parameters(model) - expected) / expected < 0.01
    text = config.text_config
    assert text.rope_parameters["rope_theta"] == 1e6 and text.tie_word_embeddings


def test_tiny_preset():
    config = DrivePIConfig.from_preset("tiny")
    assert config.num_vision_tokens == 400 and config.upsample_factor == 2
    with pytest.raises(ValueError, match="unknown preset"):
        DrivePIConfig.from_preset("qwen2.5-7b")


def test_default_model(model):
    assert model.config.preset == "tiny"
    assert model.config.trained is False or (DEFAULT_DIR / "model.safetensors").is_file()
    assert not model.training
    # A seeded init: loading twice gives the same weights.
    again = load_default()
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), again.state_dict().values()))


def test_save_and_load_round_trip(model, scenes, tmp_path):
    model.save_pretrained(tmp_path)
    files = {p.name for p in tmp_path.iterdir()}
    assert {"config.json", "model.safetensors", "tokenizer.json", "tokenizer_config.json"} <= files
    assert not any(name.endswith((".bin", ".pt", ".pth")) for name in files)  # safetensors only
    loaded = load_model(tmp_path)
    assert loaded.lm_head.weight.data_ptr() == loaded.llm.embed_tokens.weight.data_ptr()  # still tied
    for (name, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), name
    assert comparable(loaded.config.to_dict()) == comparable(model.config.to_dict())
    assert torch.equal(loaded.layout.prefix_ids, model.layout.prefix_ids)

    original, restored = model.predict(scenes[:1], [QUESTION], 6)[0], loaded.predict(scenes[:1], [QUESTION], 6)[0]
    assert (original.occupancy == restored.occupancy).all()
    assert (original.flow == restored.flow).all()
    assert (original.trajectory == restored.trajectory).all()
    assert original.answer == restored.answer


def test_load_model_refuses_a_non_checkpoint(tmp_path):
    with pytest.raises(FileNotFoundError, match="config.json"):
        load_model(tmp_path)


# ---------------------------------------------------------------------------------------------- drivepi init


def save_tiny_qwen(directory: Path, tie: bool) -> Qwen2ForCausalLM:
    """A tiny Qwen2 checkpoint with a byte-level BPE that lacks DrivePI's tokens, as a real one would."""
    bpe = Tokenizer(models.BPE())
    bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    bpe.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=400, special_tokens=["<|endoftext|>", "<|im_start|>", "<|im_end|>"],
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False,
    )
    bpe.train_from_iterator(["the ego car drives on the road", "is the position occupied? yes no"] * 50, trainer)
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=bpe, eos_token="<|im_end|>", pad_token="<|endoftext|>",
        additional_special_tokens=["<|im_start|>"],
    )
    # Tied: the vocabulary is exactly full, so DrivePI's new tokens must grow it. Untied: room to spare.
    vocab = len(tokenizer) if tie else len(tokenizer) + 16
    config = Qwen2Config(
        vocab_size=vocab, hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4,
        num_key_value_heads=2, max_position_embeddings=1024, tie_word_embeddings=tie,
    )
    torch.manual_seed(0)
    qwen = Qwen2ForCausalLM(config).eval()
    qwen.save_pretrained(directory)
    tokenizer.save_pretrained(directory)
    return qwen


@pytest.mark.parametrize("tie", [True, False], ids=["tied", "untied"])
def test_init_from_qwen_cli(tmp_path, scenes, capsys, tie):
    from drivepi.service.cli import main

    source, out = tmp_path / "qwen", tmp_path / "drivepi"
    qwen = save_tiny_qwen(source, tie)
    main(["init", "--llm", str(source), "--out", str(out)])
    assert "wrote" in capsys.readouterr().out

    model = load_model(out)
    source_state = load_file(str(source / "model.safetensors"))
    source_vocab = qwen.config.vocab_size
    for key, tensor in source_state.items():
        if key == "lm_head.weight":
            assert not tie
            assert torch.equal(model.lm_head.weight[:source_vocab], tensor)
            continue
        mine = model.llm.state_dict()[key.removeprefix("model.")]
        if key == "model.embed_tokens.weight":
            mine = mine[:source_vocab]  # DrivePI's tokens are rows beyond the source's
        assert torch.equal(mine, tensor), key
    assert model.config.text_config.tie_word_embeddings == tie
    if tie:
        assert model.config.text_config.vocab_size == source_vocab + 3  # <|vision|>, <OCC>, </OCC>

    tokenizer, original = model.tokenizer, load_tokenizer(source)
    for token in ("<|vision|>", "<OCC>", "</OCC>"):
        assert tokenizer.convert_tokens_to_ids(token) >= len(original)
    text = "the ego car is on the road"
    assert tokenizer(text).input_ids == original(text).input_ids  # the source's ids are kept

    prediction = model.predict(scenes[:1], [QUESTION], max_new_tokens=3)[0]
    assert prediction.occupancy.shape == (200, 200, 16) and isinstance(prediction.answer, str)


def test_checkpoint_without_the_bev_skip_loads_with_it_unchanged(scenes, tmp_path):
    """use_bev_skip starts at zero: a checkpoint trained without it, loaded with it on, predicts the same."""
    # (the dense neck reads F_bev too when the skip is on, so it is off here: its input width follows the skip)
    config = DrivePIConfig.from_preset("tiny", use_bev_skip=False, dense_neck_blocks=0)
    without = DrivePI(config)
    without.attach_tokenizer(load_tokenizer(DEFAULT_DIR))
    without.save_pretrained(tmp_path)
    assert not any(k.startswith("bev_decoder.skip") for k in load_file(tmp_path / "model.safetensors"))
    with_skip = load_model(tmp_path, use_bev_skip=True)  # (the neck stays off: it was saved without one)
    assert with_skip.bev_decoder.skip is not None and not with_skip.bev_decoder.skip.weight.any()
    before, after = without.eval().predict(scenes[:1])[0], with_skip.predict(scenes[:1])[0]
    assert (before.occupancy == after.occupancy).all() and (before.flow == after.flow).all()
    # The plan to float rounding: adding the skip's exact zeros reorders no sum, but its convolutions run apart.
    assert np.allclose(before.trajectory, after.trajectory, atol=1e-5)
    with pytest.raises(ValueError, match="use_bev_skpi: not a DrivePI config field"):
        load_model(tmp_path, use_bev_skpi=True)


def test_checkpoint_without_the_dense_neck_loads_with_it_unchanged(scenes, tmp_path):
    """The dense neck starts as the identity on F_out: a model saved without it predicts the same with it."""
    without = DrivePI(DrivePIConfig.from_preset("tiny", dense_neck_blocks=0))
    without.attach_tokenizer(load_tokenizer(DEFAULT_DIR))
    without.save_pretrained(tmp_path)
    with_neck = load_model(tmp_path, dense_neck_blocks=4)
    assert len(with_neck.dense_neck.blocks) == 4
    before, after = without.eval().predict(scenes[:1])[0], with_neck.predict(scenes[:1])[0]
    assert (before.occupancy == after.occupancy).all()
    assert torch.allclose(torch.as_tensor(before.flow), torch.as_tensor(after.flow), atol=1e-5)
    assert (before.trajectory == after.trajectory).all()
