"""Building, loading and converting DrivePI checkpoints (safetensors only; nothing is ever unpickled).

- :func:`load_default` — the embedded default model shipped in ``model/default/``.
- :func:`load_model` — any DrivePI checkpoint directory.
- :func:`init_from_qwen` — a DrivePI checkpoint from a local Qwen2.5 checkpoint directory: its LLM
  weights and tokenizer (plus DrivePI's tokens), fresh vision parts and heads.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file
from transformers import PreTrainedTokenizerBase, Qwen2Config

from .config import DrivePIConfig
from .drivepi import DrivePI
from .tokenizer import add_drivepi_tokens, load_tokenizer

DEFAULT_DIR = Path(__file__).parent / "default"


def build_model(config: DrivePIConfig, tokenizer: PreTrainedTokenizerBase, seed: int = 0) -> DrivePI:
    """A freshly initialised DrivePI, deterministic for ``seed``, with ``tokenizer`` attached."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = DrivePI(config)
    model.attach_tokenizer(tokenizer)
    return model.eval()


def load_model(path: str | Path, device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32,
               **config_overrides: Any) -> DrivePI:
    """Load a checkpoint directory onto ``device`` in ``dtype``.

    ``config_overrides`` change config fields first, e.g. ``use_feature_grounding=True`` to add a part
    the checkpoint predates (such parts start at zero, so the loaded model predicts what it did).
    """
    path = Path(path)
    if not (path / "config.json").is_file():
        raise FileNotFoundError(f"{path} is not a DrivePI checkpoint (no config.json)")
    if not config_overrides:
        return DrivePI.from_pretrained(path, dtype=dtype).to(device)
    config = DrivePIConfig.from_pretrained(path)
    for name, value in config_overrides.items():
        if not hasattr(config, name):
            raise ValueError(f"{name}: not a DrivePI config field")
        setattr(config, name, value)
    return DrivePI.from_pretrained(path, config=config, dtype=dtype).to(device)


def load_default(device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32) -> DrivePI:
    """The embedded default: the tiny preset, trained weights if shipped, else a seeded init (trained=False)."""
    if (DEFAULT_DIR / "model.safetensors").is_file():
        return load_model(DEFAULT_DIR, device, dtype)
    config = DrivePIConfig.from_pretrained(DEFAULT_DIR)
    config.trained = False
    return build_model(config, load_tokenizer(DEFAULT_DIR)).to(device, dtype)


def _qwen_state_dict(llm_dir: Path) -> dict[str, torch.Tensor]:
    """All tensors of a (possibly sharded) safetensors checkpoint."""
    index = llm_dir / "model.safetensors.index.json"
    if index.is_file():
        files = sorted(set(json.loads(index.read_text())["weight_map"].values()))
    elif (llm_dir / "model.safetensors").is_file():
        files = ["model.safetensors"]
    else:
        raise FileNotFoundError(f"{llm_dir} holds no model.safetensors (only safetensors checkpoints are read)")
    state: dict[str, torch.Tensor] = {}
    for name in files:
        state.update(load_file(str(llm_dir / name)))
    return state


def init_from_qwen(llm_dir: str | Path, out_dir: str | Path | None = None, seed: int = 0, **vision: object) -> DrivePI:
    """DrivePI from a local Qwen2.5 checkpoint: its LLM weights and tokenizer, fresh vision parts and heads.

    ``vision`` overrides DrivePIConfig fields of the vision side (e.g. ``bev_channels=128``).
    """
    llm_dir = Path(llm_dir)
    text_config = Qwen2Config.from_pretrained(str(llm_dir), local_files_only=True)
    tokenizer = add_drivepi_tokens(load_tokenizer(llm_dir))
    if len(tokenizer) > text_config.vocab_size:
        text_config.vocab_size = len(tokenizer)
    config = DrivePIConfig(text_config=text_config, preset=f"custom:{llm_dir.name}", **{"use_bev_skip": True, "use_feature_grounding": True, **vision})
    model = build_model(config, tokenizer, seed)

    state = _qwen_state_dict(llm_dir)
    mapped = {}
    for key, tensor in state.items():
        if key.startswith("model."):
            mapped["llm." + key.removeprefix("model.")] = tensor
        elif key == "lm_head.weight" and not text_config.tie_word_embeddings:
            mapped[key] = tensor
    with torch.no_grad():
        # New tokens get rows beyond the checkpoint's vocabulary: keep their fresh init there.
        for name in ("llm.embed_tokens.weight", "lm_head.weight"):
            if name in mapped and mapped[name].shape[0] < text_config.vocab_size:
                grown = model.state_dict()[name].clone()
                grown[: mapped[name].shape[0]] = mapped[name]
                mapped[name] = grown
        missing, unexpected = model.load_state_dict(mapped, strict=False)
    llm_missing = [k for k in missing if k.startswith("llm.")]
    if llm_missing or unexpected:
        raise ValueError(f"{llm_dir} does not fit a Qwen2 backbone: missing {llm_missing[:3]}, unexpected {unexpected[:3]}")
    if config.tie_word_embeddings:
        model.tie_weights()
    if out_dir is not None:
        model.save_pretrained(out_dir)
    return model
