"""DrivePI: BEV encoder → spatial projector → Qwen2 decoder → text, occupancy, flow and trajectory heads.

Vision tokens come before the question, so their hidden states (and so occupancy, flow and the
trajectory) depend on the scene alone: one prefix forward per scene gives everything the dense heads
need, and its KV cache is reused, as a copy, by every question on that scene.

Example::

    model = load_default()
    prediction = model.predict([scene], ["What is the safe action of the ego car?"])[0]
    prediction.answer, prediction.occupancy.shape, prediction.trajectory
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from transformers import DynamicCache, PreTrainedModel, PreTrainedTokenizerBase, Qwen2Model
from transformers import initialization as init

from drivepi.clients.wire import FREE_LABEL, NUM_WAYPOINTS, Scene

from . import prompts
from .config import DrivePIConfig
from .encoder import BEVEncoder
from .generation import GenerationResult, SamplingParams, SequenceText, TokenSampler
from .heads import ActionDiffusionHead, FlowHead, OccupancyHead
from .preprocess import EGO_FEATURES, NO_COMMAND, SceneBatch, preprocess
from .projector import BEVDecoder, BEVSkip, PositionGrounding, SpatialProjector, VoxelFeatureProjection
from .tokenizer import load_tokenizer, stop_token_ids


@dataclass
class PrefixState:
    """What one prefix forward leaves behind for a batch of B scenes.

    ``keys``/``values`` hold the KV cache of the system + vision tokens per layer, [B, kv_heads, T, head_dim];
    ``vision_hidden`` [B, N, C_l] is what the dense heads read, with F_bev [B, C, X, Y] as ``bev`` when the
    model's heads read the encoder's map too (``use_bev_skip``; else None). Ego status rides along for the planner.
    """

    keys: list[torch.Tensor]
    values: list[torch.Tensor]
    vision_hidden: torch.Tensor
    ego: torch.Tensor
    ego_mask: torch.Tensor
    command: torch.Tensor
    bev: torch.Tensor | None = None

    @property
    def length(self) -> int:
        return self.keys[0].shape[2]

    @property
    def batch_size(self) -> int:
        return self.vision_hidden.shape[0]

    @property
    def nbytes(self) -> int:
        tensors = [*self.keys, *self.values, self.vision_hidden, self.ego, self.ego_mask, self.command, self.bev]
        return sum(t.numel() * t.element_size() for t in tensors if t is not None)

    def select(self, index: int) -> PrefixState:
        """Scene ``index`` alone, in its own storage (so the batch's tensors can be freed)."""
        def take(t: torch.Tensor) -> torch.Tensor:
            return t[index : index + 1].clone()

        return PrefixState([take(k) for k in self.keys], [take(v) for v in self.values], take(self.vision_hidden),
                           take(self.ego), take(self.ego_mask), take(self.command),
                           None if self.bev is None else take(self.bev))

    @staticmethod
    def concat(states: Sequence[PrefixState]) -> PrefixState:
        """Stack single-scene states into one batch (for batched heads or decode)."""
        layers = range(len(states[0].keys))
        return PrefixState(
            [torch.cat([s.keys[i] for s in states]) for i in layers],
            [torch.cat([s.values[i] for s in states]) for i in layers],
            *(torch.cat([getattr(s, name) for s in states]) for name in ("vision_hidden", "ego", "ego_mask", "command")),
            None if states[0].bev is None else torch.cat([s.bev for s in states]),
        )

    def cache(self) -> DynamicCache:
        """A fresh KV cache holding a *copy* of the prefix: forward mutates the cache it is given."""
        return DynamicCache(ddp_cache_data=[(k.clone(), v.clone()) for k, v in zip(self.keys, self.values)])


def row_scenes(rows: torch.Tensor, num_rows: int, num_scenes: int) -> torch.Tensor:
    """Scene index of each of ``rows``, when ``num_rows`` rows hold ``num_scenes`` scenes' questions scene by scene."""
    if num_rows % num_scenes:
        raise ValueError(f"{num_rows} question rows cannot be split evenly over {num_scenes} scenes")
    return rows // (num_rows // num_scenes)


@dataclass
class HeadOutputs:
    occupancy: torch.Tensor  # [B, X, Y, Z] uint8 labels
    flow: torch.Tensor  # [B, X, Y, Z, 2] float32 m/s
    trajectory: torch.Tensor  # [B, S, 6, 2] float32 cumulative ego-frame metres


@dataclass
class Prediction:
    """Everything DrivePI says about one scene (numpy, CPU)."""

    occupancy: np.ndarray  # uint8 [200, 200, 16], free = 16
    flow: np.ndarray  # float32 [200, 200, 16, 2]
    trajectory: np.ndarray  # float32 [6, 2], cumulative (x, y) in the ego frame
    answer: str | None = None


class EgoEmbedding(nn.Module):
    """Ego status (masked), whether it was given, and the one-hot command → one LLM input embedding."""

    # Typical magnitudes of vx, vy (m/s), ax, ay (m/s²) and yaw rate (rad/s), so inputs are O(1).
    scale = (10.0, 10.0, 3.0, 3.0, 0.5)

    def __init__(self, config: DrivePIConfig) -> None:
        super().__init__()
        hidden = config.text_config.hidden_size
        self.mlp = nn.Sequential(nn.Linear(EGO_FEATURES + 1 + NO_COMMAND + 1, hidden), nn.SiLU(), nn.Linear(hidden, hidden))

    def forward(self, ego: torch.Tensor, ego_mask: torch.Tensor, command: torch.Tensor) -> torch.Tensor:
        dtype = self.mlp[0].weight.dtype
        mask = ego_mask.to(dtype)[:, None]
        status = ego.to(dtype) / torch.tensor(self.scale, dtype=dtype, device=ego.device) * mask
        one_hot = nn.functional.one_hot(command, NO_COMMAND + 1).to(dtype)
        return self.mlp(torch.cat([status, mask, one_hot], dim=1))[:, None]  # (B, 1, C_l)


class DrivePI(PreTrainedModel):
    """The whole model. ``tokenizer`` is attached by :meth:`from_pretrained` / :func:`build_model`."""

    config_class = DrivePIConfig
    config: DrivePIConfig
    base_model_prefix = "drivepi"
    main_input_name = "input_ids"
    _tied_weights_keys = {"lm_head.weight": "llm.embed_tokens.weight"}
    _supports_sdpa = True
    _no_split_modules = ["Qwen2DecoderLayer"]

    def __init__(self, config: DrivePIConfig) -> None:
        super().__init__(config)
        text = config.text_config
        self.encoder = BEVEncoder(config)
        self.projector = SpatialProjector(config)
        self.llm = Qwen2Model(text)
        self.lm_head = nn.Linear(text.hidden_size, text.vocab_size, bias=False)
        self.ego_embed = EgoEmbedding(config) if config.use_ego_token else None
        self.grounding = PositionGrounding(config) if config.use_position_grounding else None
        # The paper's ablation: heads read h = Σ softmax(w)_i F_i over all hidden states, or the last one.
        self.layer_weights = nn.Parameter(torch.zeros(text.num_hidden_layers + 1)) if config.use_hidden_weighting else None
        self.bev_decoder = BEVDecoder(config)
        self.heads = nn.ModuleDict({
            "occupancy": OccupancyHead(config),
            "flow": FlowHead(config),
            "action": ActionDiffusionHead(config),
        })
        self.tokenizer: PreTrainedTokenizerBase | None = None
        self.post_init()

    def _init_weights(self, module: nn.Module) -> None:
        super()._init_weights(module)
        if isinstance(module, (BEVSkip, VoxelFeatureProjection)):
            init.zeros_(module.weight)
            init.zeros_(module.bias)
        elif isinstance(module, nn.Conv2d):
            init.kaiming_normal_(module.weight, nonlinearity="relu")
        elif isinstance(module, SpatialProjector):
            init.normal_(module.within_patch, std=0.02)
        elif isinstance(module, DrivePI) and module.layer_weights is not None:
            init.zeros_(module.layer_weights)

    # ------------------------------------------------------------------------------------------ tokens

    def attach_tokenizer(self, tokenizer: PreTrainedTokenizerBase) -> None:
        vision_id = tokenizer.convert_tokens_to_ids(prompts.VISION_TOKEN)
        if vision_id is None or vision_id == tokenizer.unk_token_id:
            raise ValueError(f"the tokenizer has no {prompts.VISION_TOKEN} token; see tokenizer.add_drivepi_tokens")
        if len(tokenizer) > self.config.text_config.vocab_size:
            raise ValueError(f"tokenizer has {len(tokenizer)} tokens, more than the model's vocab {self.config.text_config.vocab_size}")
        self.config.vision_token_id = vision_id
        self.tokenizer = tokenizer
        ids = tokenizer(prompts.chat_prefix(self.config.num_scene_tokens), add_special_tokens=False).input_ids
        self.prefix_ids = torch.tensor(ids, dtype=torch.long)
        positions = (self.prefix_ids == vision_id).nonzero().flatten()
        self.vision_start = int(positions[0])
        self.stop_ids = frozenset(stop_token_ids(tokenizer))
        self.occ_open_id, self.occ_close_id = tokenizer.convert_tokens_to_ids([prompts.OCC_OPEN, prompts.OCC_CLOSE])

    def text_embeddings(self, input_ids: torch.Tensor,
                        scene_features: Callable[[], torch.Tensor] | None = None) -> torch.Tensor:
        """Token embeddings [B, L, C_l], each ``</OCC>`` closing a valid position plus that voxel's grounding.

        ``scene_features`` gives F_out [S, C, X, Y] of the rows' scenes, for feature grounding: one per row,
        or per B / S rows laid out scene by scene (as ``DynamicCache.batch_repeat_interleave`` lays out a
        scene's questions). It is only called when a row has a position (decode steps almost never do, so
        they skip the BEV decoder).
        """
        embeds = self.llm.embed_tokens(input_ids)
        if self.grounding is None:
            return embeds
        rows, cols, voxels = self.written_positions(input_ids)
        if not len(rows):
            return embeds
        cells = None
        if self.grounding.features is not None:
            if scene_features is None:
                raise ValueError("this model grounds positions in the scene's features: pass scene_features")
            features = scene_features()
            up = self.config.upsample_factor  # voxels per BEV cell along x and y
            scenes = row_scenes(rows, input_ids.shape[0], features.shape[0])
            cells = features[scenes, :, voxels[:, 0] // up, voxels[:, 1] // up]  # (N, C): only the cells asked about
        grounding = self.grounding(voxels, cells)
        return embeds.index_put((rows, cols), embeds[rows, cols] + grounding)

    def written_positions(self, input_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Every ``</OCC>`` closing one in-grid ``<OCC>(i, j, k)``: its row [N], column [N] and voxel [N, 3]."""
        closes = (input_ids == self.occ_close_id).nonzero().tolist()  # decode steps: almost always none
        found, places = [], []
        for row, col in closes:
            opens = (input_ids[row, :col] == self.occ_open_id).nonzero()
            if len(opens) == 0:
                continue
            span = self.tokenizer.decode(input_ids[row, int(opens[-1]) : col + 1].tolist())
            voxels = prompts.parse_positions(span)
            if len(voxels) == 1 and all(0 <= v < n for v, n in zip(voxels[0], self.config.occupancy_grid)):
                found.append((row, col))
                places.append(voxels[0])
        device = input_ids.device
        if not found:
            empty = torch.zeros(0, dtype=torch.long, device=device)
            return empty, empty, torch.zeros(0, 3, dtype=torch.long, device=device)
        rows, cols = torch.tensor(found, device=device).T
        return rows, cols, torch.tensor(places, device=device)

    def question_ids(self, question: str) -> list[int]:
        return self.tokenizer(prompts.chat_question(question), add_special_tokens=False).input_ids

    # ------------------------------------------------------------------------------------------ forward

    def scene_tokens(self, batch: SceneBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """Scenes → (vision tokens [B, N, C_l], then the ego token if the model has one; F_bev [B, C, X, Y])."""
        bev = self.encoder(batch)
        vision = self.projector(bev)
        if self.ego_embed is not None:
            vision = torch.cat([vision, self.ego_embed(batch.ego, batch.ego_mask, batch.command)], dim=1)
        return vision, bev

    def prefix_embeddings(self, scene: torch.Tensor) -> torch.Tensor:
        """[system tokens][scene tokens] embeddings [B, T, C_l]."""
        ids = self.prefix_ids.to(scene.device)
        embeds = self.llm.embed_tokens(ids)[None].expand(scene.shape[0], -1, -1)  # (B, T, C_l)
        n = scene.shape[1]
        return torch.cat([embeds[:, : self.vision_start], scene, embeds[:, self.vision_start + n :]], dim=1)

    def head_features(self, last_hidden: torch.Tensor, all_hidden: tuple[torch.Tensor, ...] | None) -> torch.Tensor:
        """Hidden states at the vision positions (last layer, or the learned mix) → [B, N, C_l]."""
        span = slice(self.vision_start, self.vision_start + self.config.num_vision_tokens)
        if self.layer_weights is None:
            return last_hidden[:, span]
        weights = self.layer_weights.softmax(dim=0)
        return sum(w * h[:, span] for w, h in zip(weights, all_hidden))

    @torch.no_grad()
    def encode(self, batch: SceneBatch) -> PrefixState:
        """One prefix forward for a batch of scenes (all prefixes have the same length)."""
        batch = batch.to(self.device)
        tokens, bev = self.scene_tokens(batch)
        embeds = self.prefix_embeddings(tokens)
        cache = DynamicCache(config=self.config.text_config)
        out = self.llm(inputs_embeds=embeds, cache=cache, use_cache=True,
                       output_hidden_states=self.layer_weights is not None)
        return PrefixState(
            keys=[layer.keys for layer in cache.layers],
            values=[layer.values for layer in cache.layers],
            vision_hidden=self.head_features(out.last_hidden_state, out.hidden_states),
            ego=batch.ego, ego_mask=batch.ego_mask, command=batch.command,
            bev=bev if self.bev_decoder.skip is not None else None,
        )

    def decode_tokens(self, input_ids: torch.Tensor, cache: DynamicCache, attention_mask: torch.Tensor | None = None,
                      position_ids: torch.Tensor | None = None, prefix: PrefixState | None = None) -> torch.Tensor:
        """Extend ``cache`` by ``input_ids`` [B, L]; next-token logits [B, V] of the last position.

        ``prefix`` is the rows' scene state, for feature grounding of a written position (questions).
        """
        scene_features = None if prefix is None else lambda: self.bev_decoder(prefix.vision_hidden, prefix.bev)
        out = self.llm(inputs_embeds=self.text_embeddings(input_ids, scene_features), cache=cache, use_cache=True,
                       attention_mask=attention_mask, position_ids=position_ids)
        logits = self.lm_head(out.last_hidden_state[:, -1])
        # Embedding rows past the tokenizer (padding to a round vocab size) are never valid tokens.
        logits[:, len(self.tokenizer):] = float("-inf")
        return logits

    @torch.no_grad()
    def dense_heads(self, prefix: PrefixState) -> tuple[torch.Tensor, torch.Tensor]:
        """Occupancy labels [B, X, Y, Z] and flow [B, X, Y, Z, 2] from cached vision hidden states."""
        features = self.bev_decoder(prefix.vision_hidden, prefix.bev)  # (B, C, X, Y)
        labels = self.heads["occupancy"].decode(self.heads["occupancy"](features))
        return labels, self.heads["flow"].decode(self.heads["flow"](features), labels, FREE_LABEL)

    @torch.no_grad()
    def plan(self, prefix: PrefixState, num_samples: int = 1, seed: int | None = None) -> torch.Tensor:
        """Trajectory samples [B, S, 6, 2] (cumulative ego-frame metres); ``seed`` makes them reproducible.

        Each scene's noise comes from its own generator seeded with ``seed``, so a seeded trajectory does
        not depend on what the scene was batched with (one generator's stream would: torch draws the
        same seed's normals differently for 12 and for 36 numbers).
        """
        features = self.bev_decoder(prefix.vision_hidden, prefix.bev)
        noise = None
        if seed is not None:
            noise = torch.stack([
                torch.randn(num_samples, NUM_WAYPOINTS, 2, generator=torch.Generator().manual_seed(seed))
                for _ in range(prefix.batch_size)
            ])  # (B, S, 6, 2)
        action = self.heads["action"]
        steps = action(features, prefix.ego.to(features.dtype), prefix.ego_mask, prefix.command, num_samples,
                       noise=noise)
        return action.decode(steps)

    def run_heads(self, prefix: PrefixState, num_samples: int = 1, seed: int | None = None) -> HeadOutputs:
        """All three dense heads of a batch, from the same cached vision hidden states."""
        labels, flow = self.dense_heads(prefix)
        return HeadOutputs(occupancy=labels, flow=flow, trajectory=self.plan(prefix, num_samples, seed))

    @torch.no_grad()
    def generate(self, prefix: PrefixState, question: str, params: SamplingParams = SamplingParams(),
                 on_token: Callable[[int, str], None] | None = None) -> GenerationResult:
        """The reference one-sequence generator: continues from a copy of one scene's prefix KV."""
        if prefix.batch_size != 1:
            raise ValueError("generate() takes the prefix of a single scene; see PrefixState.select")
        question_ids = self.question_ids(question)
        limit = self.config.text_config.max_position_embeddings
        if prefix.length + len(question_ids) + params.max_new_tokens > limit:
            raise ValueError(f"question: too long ({len(question_ids)} tokens) for the {limit}-token context")
        cache = prefix.cache()
        logits = self.decode_tokens(torch.tensor([question_ids], device=self.device), cache, prefix=prefix)
        text = SequenceText(self.tokenizer, params, self.stop_ids)
        sampler = TokenSampler(params)
        while True:
            token = sampler.sample(logits[0])
            piece = text.add(token)
            if on_token is not None and text.finish_reason != "eos_token":
                on_token(token, piece)
            if text.finish_reason is not None:
                break
            logits = self.decode_tokens(torch.tensor([[token]], device=self.device), cache)
        return GenerationResult(text.text, text.token_ids, text.finish_reason, prefix.length + len(question_ids))

    def forward(self, batch: SceneBatch, text_ids: torch.Tensor | None = None) -> dict[str, Any]:
        """The full training forward: prefix + optional text [B, L] in one pass; raw head outputs.

        Returns ``lm_logits`` [B, L, V] for the text positions (None without text), ``occupancy``
        logits, ``flow``, ``features`` (F_out, for the action head's loss).
        """
        tokens, bev = self.scene_tokens(batch)
        # Prefix, then text over its cache: the text's feature grounding reads F_out, which the prefix makes.
        cache = DynamicCache(config=self.config.text_config) if text_ids is not None else None
        out = self.llm(inputs_embeds=self.prefix_embeddings(tokens), cache=cache, use_cache=cache is not None,
                       output_hidden_states=self.layer_weights is not None)
        features = self.bev_decoder(self.head_features(out.last_hidden_state, out.hidden_states), bev)
        lm_logits = None
        if text_ids is not None:
            text = self.llm(inputs_embeds=self.text_embeddings(text_ids, lambda: features), cache=cache, use_cache=True)
            # The last prefix position predicts the first text token, so keep it.
            lm_logits = self.lm_head(torch.cat([out.last_hidden_state[:, -1:], text.last_hidden_state], dim=1))
        return {
            "lm_logits": lm_logits,
            "occupancy": self.heads["occupancy"](features),
            "flow": self.heads["flow"](features),
            "features": features,
        }

    # ------------------------------------------------------------------------------------------ high level

    @torch.no_grad()
    def predict(self, scenes: Sequence[Scene], questions: Sequence[str | None] | None = None,
                max_new_tokens: int = 64) -> list[Prediction]:
        """All heads for each scene, plus a greedy answer where a question is given."""
        prefix = self.encode(preprocess(list(scenes), self.config))
        heads = self.run_heads(prefix, seed=0)
        questions = list(questions) if questions is not None else [None] * len(scenes)
        if len(questions) != len(scenes):
            raise ValueError("questions: give one (or None) per scene")
        predictions = []
        for i, question in enumerate(questions):
            answer = None
            if question is not None:
                answer = self.generate(prefix.select(i), question, SamplingParams(max_new_tokens=max_new_tokens)).text
            predictions.append(Prediction(
                occupancy=heads.occupancy[i].cpu().numpy(),
                flow=heads.flow[i].cpu().numpy().astype(np.float32),
                trajectory=heads.trajectory[i, 0].cpu().numpy().astype(np.float32),
                answer=answer,
            ))
        return predictions

    # ------------------------------------------------------------------------------------------ checkpoints

    def save_pretrained(self, save_directory: str | Path, **kwargs: Any) -> None:  # type: ignore[override]
        super().save_pretrained(save_directory, safe_serialization=True, **kwargs)
        if self.tokenizer is not None:
            self.tokenizer.save_pretrained(str(save_directory))

    @classmethod
    def from_pretrained(cls, path: str | Path, *args: Any, **kwargs: Any) -> DrivePI:  # type: ignore[override]
        """Load a DrivePI checkpoint directory (config.json, model.safetensors, tokenizer); local files only."""
        kwargs.setdefault("local_files_only", True)
        kwargs.setdefault("use_safetensors", True)
        model = super().from_pretrained(str(path), *args, **kwargs)
        model.attach_tokenizer(load_tokenizer(path))
        return model.eval()
