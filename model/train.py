"""Training DrivePI on the synthetic world: the paper's two stages, after a stage that trains our encoder.

Stages (DESIGN §2; the paper starts from a pretrained UniLION encoder, ours starts from scratch):

- ``encoder`` — everything but the LM head learns the dense tasks (occupancy, flow, action), so the
  BEV encoder, projector and heads start from something that sees the scene;
- ``align`` — the paper's stage 1: only the projector (and our ego token) learns, on scene captions;
- ``finetune`` — the paper's stage 2: all but the vision encoder, on every task, λ = 1 for each loss.

Scenes come from the world generator on the fly (a loader worker process), seeded from ``seed`` and
the scene's index, so a run is reproducible and a resumed run sees the same scenes it would have.
Every QA pair of a scene shares one prefix forward: the prefix KV is repeated for the K questions, which
then run as one batch — the same layout the engine uses at inference.

Example::

    run = Trainer(TrainConfig(out_dir="runs/tiny", steps={"encoder": 300, "align": 30, "finetune": 470}))
    run.train()      # checkpoints in runs/tiny/checkpoint, the loss log and loss.png beside it
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch.utils.data import DataLoader, IterableDataset, get_worker_info
from transformers import DynamicCache

from .checkpoint import DEFAULT_DIR, build_model, load_model
from .config import DrivePIConfig
from .drivepi import DrivePI
from .losses import LM_IGNORE_INDEX, total_loss
from .preprocess import SceneBatch, preprocess
from .tokenizer import load_tokenizer
from .world import WorldConfig, generate_scene
from .world.dataengine import QAConfig, generate_qa, trajectory_steps
from .world.files import scene_seed

STAGES = ("encoder", "align", "finetune")
STAGE_TASKS = {"encoder": frozenset({"dense"}), "align": frozenset({"caption"}),
               "finetune": frozenset({"dense", "status", "class", "action", "trajectory", "caption"})}


@dataclass
class TrainConfig:
    """One training run; saved beside its checkpoints so ``resume`` continues the same run."""

    out_dir: str = "runs/drivepi-tiny"
    init: str | None = None  # checkpoint to start from; None: a fresh tiny model with the default tokenizer
    seed: int = 0
    steps: dict[str, int] = field(default_factory=lambda: {"encoder": 300, "align": 30, "finetune": 470})
    batch_size: int = 2
    lr: dict[str, float] = field(default_factory=lambda: {"encoder": 2e-3, "align": 1e-3, "finetune": 1e-3})
    warmup_steps: int = 20
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    questions_per_scene: int = 12  # QA pairs trained per scene and step (status and class mostly)
    checkpoint_every: int = 50
    threads: int = 1
    loader_workers: int = 1

    def __post_init__(self) -> None:
        unknown = set(self.steps) - set(STAGES)
        if unknown:
            raise ValueError(f"steps: unknown stages {sorted(unknown)}; expected some of {list(STAGES)}")

    @property
    def stages(self) -> list[tuple[str, int]]:
        return [(name, self.steps[name]) for name in STAGES if self.steps.get(name, 0) > 0]

    @property
    def total_steps(self) -> int:
        return sum(n for _, n in self.stages)


# ---------------------------------------------------------------------------------------------- data


@dataclass
class Sample:
    """One scene's model input and targets."""

    batch: SceneBatch
    labels: torch.Tensor  # uint8 [X, Y, Z]
    flow: torch.Tensor  # float32 [X, Y, Z, 2]
    steps: torch.Tensor  # float32 [6, 2] per-step displacements
    qa: list[dict]


class WorldStream(IterableDataset):
    """Scenes ``start, start+1, …`` of the world seeded by ``seed``, each with QA from its own rng."""

    def __init__(self, config: DrivePIConfig, seed: int, start: int, qa: QAConfig) -> None:
        self.config, self.seed, self.start, self.qa = config, seed, start, qa

    def __iter__(self) -> Iterator[Sample]:
        info = get_worker_info()
        workers, worker = (info.num_workers, info.id) if info is not None else (1, 0)
        torch.set_num_threads(1)
        index = self.start + worker
        while True:
            seed = scene_seed(self.seed, index)
            scene, truth = generate_scene(seed, WorldConfig(), name=f"train_{index:06d}")
            qa = generate_qa(truth, np.random.default_rng(seed), self.qa)
            yield Sample(preprocess([scene], self.config), torch.from_numpy(truth.labels),
                         torch.from_numpy(truth.flow), torch.tensor(trajectory_steps(truth.trajectory)), qa)
            index += workers


def collate(samples: list[Sample]) -> list[Sample]:
    return samples  # scenes are joined in the step, with SceneBatch.collate


def encode_qa(model: DrivePI, records: list[dict], count: int, rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """``count`` QA records → right-padded token ids [count, L] and labels (answers only) [count, L]."""
    tokenizer = model.tokenizer
    end = tokenizer.convert_tokens_to_ids("<|im_end|>")
    picks = [records[i] for i in rng.choice(len(records), size=count, replace=len(records) < count)]
    rows, targets = [], []
    for record in picks:
        question = model.question_ids(record["question"])
        answer = tokenizer(record["answer"], add_special_tokens=False).input_ids + [end]
        rows.append(question + answer)
        targets.append([LM_IGNORE_INDEX] * len(question) + answer)
    length = max(len(r) for r in rows)
    ids = torch.full((count, length), tokenizer.pad_token_id, dtype=torch.long)
    labels = torch.full((count, length), LM_IGNORE_INDEX, dtype=torch.long)
    for i, (row, target) in enumerate(zip(rows, targets)):
        ids[i, : len(row)], labels[i, : len(target)] = torch.tensor(row), torch.tensor(target)
    return ids, labels


def sequence_lm_loss(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Cross-entropy averaged per answer, then over answers: a "Yes." weighs as much as a caption."""
    shift_logits, shift_labels = logits[:, :-1].float(), labels[:, 1:]
    per_token = F.cross_entropy(shift_logits.transpose(1, 2), shift_labels, ignore_index=LM_IGNORE_INDEX,
                                reduction="none")  # (K, L−1)
    supervised = (shift_labels != LM_IGNORE_INDEX).float()
    return ((per_token * supervised).sum(1) / supervised.sum(1).clamp(min=1)).mean()


# ---------------------------------------------------------------------------------------------- steps


def training_step(model: DrivePI, samples: list[Sample], tasks: frozenset[str], questions: int,
                  rng: np.random.Generator) -> dict[str, torch.Tensor]:
    """Loss terms of one batch: one prefix forward, the dense heads, and K answers per scene."""
    batch = SceneBatch.collate([s.batch for s in samples])
    tokens, bev = model.scene_tokens(batch)
    embeds = model.prefix_embeddings(tokens)
    text_tasks = tasks - {"dense"}
    cache = DynamicCache(config=model.config.text_config) if text_tasks else None
    out = model.llm(inputs_embeds=embeds, cache=cache, use_cache=cache is not None,
                    output_hidden_states=model.layer_weights is not None)
    terms: dict[str, torch.Tensor] = {}
    if "dense" in tasks:
        features = model.bev_decoder(model.head_features(out.last_hidden_state, out.hidden_states), bev)
        labels = torch.stack([s.labels for s in samples]).long()
        occupancy = model.heads["occupancy"].loss(model.heads["occupancy"](features), labels)
        terms.update({f"occ/{k}": v for k, v in occupancy.items() if k != "occ"})
        terms["occ"] = occupancy["occ"]
        terms["flow"] = model.heads["flow"].loss(model.heads["flow"](features), torch.stack([s.flow for s in samples]), labels)
        terms["action"] = model.heads["action"].loss(features, batch.ego, batch.ego_mask, batch.command,
                                                     torch.stack([s.steps for s in samples]))
    if text_tasks:
        encoded = [encode_qa(model, [r for r in s.qa if r["task"] in text_tasks], questions, rng) for s in samples]
        length = max(ids.shape[1] for ids, _ in encoded)
        pad = model.tokenizer.pad_token_id
        ids = torch.cat([F.pad(i, (0, length - i.shape[1]), value=pad) for i, _ in encoded])  # (B·K, L)
        labels = torch.cat([F.pad(t, (0, length - t.shape[1]), value=LM_IGNORE_INDEX) for _, t in encoded])
        # Right padding needs no attention mask: pads come after every real token of their row.
        cache.batch_repeat_interleave(questions)
        text = model.llm(inputs_embeds=model.text_embeddings(ids), cache=cache, use_cache=True)
        terms["lm"] = sequence_lm_loss(model.lm_head(text.last_hidden_state), labels)
    return terms


def trainable_parameters(model: DrivePI, stage: str) -> list[torch.nn.Parameter]:
    """What each stage trains; everything else is frozen (requires_grad off, so no gradients are kept)."""
    if stage == "encoder":
        frozen = {id(model.lm_head.weight)} | {id(p) for p in model.llm.embed_tokens.parameters()}
        chosen = [p for p in model.parameters() if id(p) not in frozen]
    elif stage == "align":
        chosen = list(model.projector.parameters())
        if model.ego_embed is not None:
            chosen += list(model.ego_embed.parameters())
    else:
        encoder = {id(p) for p in model.encoder.parameters()}
        chosen = [p for p in model.parameters() if id(p) not in encoder]
    chosen_ids = {id(p) for p in chosen}
    for p in model.parameters():
        p.requires_grad_(id(p) in chosen_ids)
    return chosen


def learning_rate(step: int, total: int, peak: float, warmup: int) -> float:
    """Linear warm-up, then cosine decay to 10% of the peak, within a stage."""
    if step < warmup:
        return peak * (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return peak * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0))))


# ---------------------------------------------------------------------------------------------- trainer


class Trainer:
    """Runs the stages, checkpointing (model, optimizer, position) every ``checkpoint_every`` steps."""

    def __init__(self, config: TrainConfig) -> None:
        self.config = config
        self.out_dir = Path(config.out_dir)
        self.checkpoint_dir = self.out_dir / "checkpoint"
        self.log_path = self.out_dir / "losses.jsonl"
        torch.set_num_threads(config.threads)
        state_path = self.checkpoint_dir / "trainer_state.json"
        self.state = json.loads(state_path.read_text()) if state_path.is_file() else {"step": 0}
        if self.state["step"]:
            self.model = load_model(self.checkpoint_dir)
        elif config.init is not None:
            self.model = load_model(config.init)
        else:
            model_config = DrivePIConfig.from_pretrained(DEFAULT_DIR)
            self.model = build_model(model_config, load_tokenizer(DEFAULT_DIR), seed=config.seed)

    def stage_at(self, step: int) -> tuple[str, int, int]:
        """(stage, step within it, its length) of global ``step``."""
        start = 0
        for name, length in self.config.stages:
            if step < start + length:
                return name, step - start, length
            start += length
        raise ValueError(f"step {step} is past the last stage")

    def train(self) -> DrivePI:
        config, model = self.config, self.model
        self.out_dir.mkdir(parents=True, exist_ok=True)
        (self.out_dir / "train_config.json").write_text(json.dumps(asdict(config), indent=2))
        start = self.state["step"]
        self._forget_steps_after(start)
        stream = WorldStream(model.config, config.seed, start * config.batch_size, QAConfig())
        loader = DataLoader(stream, batch_size=config.batch_size, collate_fn=collate, num_workers=config.loader_workers,
                            prefetch_factor=2 if config.loader_workers else None, persistent_workers=False)
        progress = _progress_bar(config.total_steps, start)
        optimizer, current_stage = None, None
        model.train()
        step = start
        for samples in loader:
            if step >= config.total_steps:
                break
            stage, stage_step, stage_length = self.stage_at(step)
            if stage != current_stage:
                optimizer = torch.optim.AdamW(trainable_parameters(model, stage), lr=config.lr[stage],
                                              weight_decay=config.weight_decay)
                if stage_step > 0:
                    _load_optimizer(optimizer, model, self.checkpoint_dir / "optimizer.safetensors")
                current_stage = stage
            for group in optimizer.param_groups:
                group["lr"] = learning_rate(stage_step, stage_length, config.lr[stage], config.warmup_steps)
            rng = np.random.default_rng([config.seed, step])
            # The action head draws its diffusion timesteps and noise from torch's global RNG: seed it per
            # step too, or a resumed run would not repeat the uninterrupted one.
            torch.manual_seed(int(rng.integers(1 << 62)))
            started = time.perf_counter()
            terms = training_step(model, samples, STAGE_TASKS[stage], config.questions_per_scene, rng)
            loss = total_loss(terms)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(optimizer.param_groups[0]["params"], config.grad_clip)
            optimizer.step()
            step += 1
            record = {"step": step, "stage": stage, "loss": loss.item(), "seconds": time.perf_counter() - started,
                      **{k: v.item() for k, v in terms.items()}}
            with self.log_path.open("a") as log:
                log.write(json.dumps(record) + "\n")
            progress(stage, record)
            last_of_stage = stage_step + 1 == stage_length
            if step % config.checkpoint_every == 0 or last_of_stage or step == config.total_steps:
                self.save(step, optimizer)
        plot_losses(self.log_path, self.out_dir / "loss.png")
        model.eval()
        return model

    def _forget_steps_after(self, step: int) -> None:
        """Drop log records past the checkpoint: a killed run logged steps it will now train again."""
        if not self.log_path.is_file():
            return
        lines = [line for line in self.log_path.read_text().splitlines() if line.strip()]
        kept = [line for line in lines if json.loads(line)["step"] <= step]
        if len(kept) != len(lines):
            self.log_path.write_text("".join(line + "\n" for line in kept))

    def save(self, step: int, optimizer: torch.optim.Optimizer) -> None:
        """Model, optimizer state (safetensors, never pickle) and position, written then swapped in."""
        partial = self.checkpoint_dir.with_name("checkpoint.partial")
        self.model.config.trained = True
        self.model.save_pretrained(partial)
        _save_optimizer(optimizer, self.model, partial / "optimizer.safetensors")
        (partial / "trainer_state.json").write_text(json.dumps({"step": step}))
        if self.checkpoint_dir.exists():
            old = self.checkpoint_dir.with_name("checkpoint.old")
            self.checkpoint_dir.rename(old)
            partial.rename(self.checkpoint_dir)
            for path in old.iterdir():
                path.unlink()
            old.rmdir()
        else:
            partial.rename(self.checkpoint_dir)


def _save_optimizer(optimizer: torch.optim.Optimizer, model: DrivePI, path: Path) -> None:
    names = {id(p): n for n, p in model.named_parameters()}
    tensors = {}
    for group in optimizer.param_groups:
        for p in group["params"]:
            for key, value in optimizer.state.get(p, {}).items():
                tensors[f"{names[id(p)]}::{key}"] = torch.as_tensor(value).detach().clone().contiguous()
    save_file(tensors, str(path))


def _load_optimizer(optimizer: torch.optim.Optimizer, model: DrivePI, path: Path) -> None:
    if not path.is_file():
        return
    saved = load_file(str(path))
    for name, p in model.named_parameters():
        state = {key.split("::", 1)[1]: value for key, value in saved.items() if key.split("::", 1)[0] == name}
        if state and p.requires_grad:
            optimizer.state[p] = state


def _progress_bar(total: int, start: int):
    """A tqdm bar with the latest losses when tqdm is installed, else one line per step on stderr."""
    try:
        from tqdm import tqdm
    except ImportError:
        def report(stage: str, record: dict) -> None:
            print(f"step {record['step']}/{total} {stage} loss {record['loss']:.3f}", file=sys.stderr, flush=True)
        return report
    bar = tqdm(total=total, initial=start, unit="step", file=sys.stderr, dynamic_ncols=True)

    def update(stage: str, record: dict) -> None:
        shown = {k: f"{record[k]:.3f}" for k in ("loss", "lm", "occ", "flow", "action") if k in record}
        bar.set_description(stage)
        bar.set_postfix(shown, refresh=False)
        bar.update(1)
    return update


def plot_losses(log_path: Path, out_path: Path) -> None:
    """Loss curves per term over the steps (smoothed), one colour band per stage."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = [json.loads(line) for line in log_path.read_text().splitlines() if line.strip()]
    if not records:
        return
    steps = np.array([r["step"] for r in records])
    fig, ax = plt.subplots(figsize=(9, 4.5))
    for term in ("loss", "lm", "occ", "flow", "action"):
        values = np.array([r.get(term, np.nan) for r in records], dtype=float)
        if np.isfinite(values).any():
            ax.plot(steps, _smooth(values), label=term)
    for stage, colour in zip(STAGES, ("#eef", "#efe", "#fee")):
        at = steps[[r["stage"] == stage for r in records]]
        if len(at):
            ax.axvspan(at.min() - 1, at.max(), color=colour, zorder=0)
            ax.text(at.min(), ax.get_ylim()[1], stage, va="top", fontsize=8)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss (smoothed)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out_path, dpi=100)
    plt.close(fig)


def _smooth(values: np.ndarray, window: int = 15) -> np.ndarray:
    """Running mean over finite values (NaN where a term was absent stays NaN)."""
    out = np.full_like(values, np.nan)
    for i in range(len(values)):
        chunk = values[max(0, i - window + 1) : i + 1]
        chunk = chunk[np.isfinite(chunk)]
        if len(chunk) and np.isfinite(values[i]):
            out[i] = chunk.mean()
    return out

