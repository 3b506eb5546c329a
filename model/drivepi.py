"""DrivePI, the network: BEV encoder → spatial projector → Qwen2 decoder → text, occupancy, flow and trajectory heads.

Vision tokens come before the question, so their hidden states (and so occupancy, flow and the
trajectory) depend on the scene alone: one prefix forward per scene gives everything the dense heads
need, and its KV cache is reused, as a copy, by every question on that scene. A question's forward reads
what the heads predict for it (``grounding.py``); its text positions run through the text adapter.

Prompt layout and tokenizer state live in ``layout.py``, the reference generator in ``generation.py``,
``predict`` in ``predict.py``.

Example::

    model = load_default()
    prediction = model.predict([scene], ["What is the safe action of the ego car?"])[0]
    prediction.answer, prediction.occupancy.shape, prediction.trajectory
"""

from __future__ import annotations

import contextlib
import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from transformers import DynamicCache, PreTrainedModel, PreTrainedTokenizerBase, Qwen2Model
from transformers import initialization as init
from transformers.cache_utils import Cache

from drivepi.clients.wire import FREE_LABEL, MOVABLE_CLASSES, NUM_WAYPOINTS, Scene

from .attention import ATTENTION, SharedPrefix
from .config import DrivePIConfig
from .encoder import SEEN_CLEAR, BEVEncoder, motion_image, seen_through, voxel_returns
from .generation import DEFAULT_PLAN_SEED, GenerationResult, SamplingParams, generate
from .grounding import (
    EGO_SCALE,
    AnswerSlot,
    HeadFacts,
    HeadReadout,
    PositionGrounding,
    SceneAccount,
    TextAdapter,
    VoxelReadout,
    ZeroLinear,
    describe_scene,
)
from .heads import (
    BEHIND_CLASSES,
    ActionDiffusionHead,
    BranchBlock,
    BranchProjection,
    CentreHeatmap,
    DenseNeck,
    DenseTargets,
    FlowHead,
    HeadInputs,
    NeckFuse,
    NeckOutput,
    ObjectHead,
    OccupancyHead,
    SpatialCondition,
    agent_index_at,
    agent_velocities,
    behind_sources,
    box_columns,
    box_medians,
    calibrated_counts,
    carve_seen,
    column_tracks,
    column_tracks_at,
    column_voxels,
    complete_agents,
    fill_agent_flow,
    fill_behind,
    in_ego_clearance,
    track_velocities,
    voxel_centres,
    walk_flow,
    walking,
)
from .layout import PromptLayout
from .predict import Prediction, predict
from .preprocess import EGO_FEATURES, NO_COMMAND, SceneBatch
from .projector import BEVDecoder, BEVSkip, SpatialProjector, VoxelFeatureProjection
from .tokenizer import load_tokenizer

MAX_KEPT_PLANS = 8  # plan seeds a prefix keeps plans for (requests may name any seed; the default is the common one)
# Box columns beyond which a scene's agents read their velocities from both whole maps: the heads at each column
# cost ~0.12 ms on one thread, the two maps ~250–370 ms (a weak fill threshold's boxes cover 2,000–5,000 columns).
WHOLE_MAP_COLUMNS = 2000


@dataclass
class PrefixState:
    """What one prefix forward leaves behind for a batch of B scenes.

    ``keys``/``values`` hold the KV cache of the system + vision tokens per layer, [B, kv_heads, T, head_dim];
    ``vision_hidden`` [B, N, C_l] is what the dense heads read, with F_bev [B, C, X, Y] as ``bev`` when the
    model's heads read the encoder's map too (``use_bev_skip``; else None); the LiDAR images the heads' branches
    read, uint8: ``motion`` [B, T, X, Y] for the flow head (``motion_time_bins``) and ``returns`` [B, Z, X, Y]
    for the occupancy head (``use_voxel_returns``); ``seen`` [B, Z, X, Y], how the newest sweep saw through each
    voxel (``encoder.seen_through``), which :func:`heads.fill_behind` leaves free and :func:`heads.carve_seen`
    empties. Ego status rides along for the planner.
    """

    keys: list[torch.Tensor]
    values: list[torch.Tensor]
    vision_hidden: torch.Tensor
    ego: torch.Tensor
    ego_mask: torch.Tensor
    command: torch.Tensor
    bev: torch.Tensor | None = None
    motion: torch.Tensor | None = None
    returns: torch.Tensor | None = None
    seen: torch.Tensor | None = None
    # What the heads read, kept once computed outside autograd (DrivePI.head_inputs): the dense neck is a few
    # convolutions over the whole map, too dear to rerun for every question about the same scene.
    heads: HeadInputs | None = field(default=None, repr=False, compare=False)
    # Held while ``heads`` is computed: two engine lanes asking for a new scene's maps at once compute them once.
    heads_lock: threading.Lock = field(default_factory=threading.Lock, init=False, repr=False, compare=False)
    # The planner's plan [6, 2] per plan seed, kept by the questions' forwards (start_answers): the planner's
    # diffusion is a third of a one-question forward, and a scene's questions share their seed's plan.
    plans: dict[int, torch.Tensor] = field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def length(self) -> int:
        return self.keys[0].shape[2]

    @property
    def batch_size(self) -> int:
        return self.vision_hidden.shape[0]

    @property
    def nbytes(self) -> int:
        tensors = [*self.keys, *self.values, *(getattr(self, name) for name in _SCENE_TENSORS)]
        heads = self.heads  # read once: the scene cache may shed it from another thread
        return sum(t.numel() * t.element_size() for t in tensors if t is not None) + (
            0 if heads is None else head_maps_nbytes(heads))

    def select(self, index: int) -> PrefixState:
        """Scene ``index`` alone, in its own storage (so the batch's tensors can be freed)."""
        def take(t: torch.Tensor) -> torch.Tensor:
            return t[index : index + 1].clone()

        return PrefixState([take(k) for k in self.keys], [take(v) for v in self.values],
                           *(None if t is None else take(t) for t in (getattr(self, n) for n in _SCENE_TENSORS)))

    @staticmethod
    def concat(states: Sequence[PrefixState]) -> PrefixState:
        """Stack single-scene states into one batch (for batched heads or decode), with their kept head maps
        when every state has them (read once each: the scene cache may shed them from another thread)."""
        layers = range(len(states[0].keys))
        kept = [s.heads for s in states]
        return PrefixState(
            [torch.cat([s.keys[i] for s in states]) for i in layers],
            [torch.cat([s.values[i] for s in states]) for i in layers],
            *(None if getattr(states[0], name) is None else torch.cat([getattr(s, name) for s in states])
              for name in _SCENE_TENSORS),
            heads=HeadInputs.concat(kept) if all(h is not None for h in kept) else None,
        )

    @property
    def lidar_images(self) -> dict[str, torch.Tensor | None]:
        """The LiDAR images the heads' branches read, by field (as :meth:`DrivePI.lidar_images` makes them)."""
        return {"motion": self.motion, "returns": self.returns}

    def cache(self) -> DynamicCache:
        """A fresh KV cache holding a *copy* of the prefix: forward mutates the cache it is given."""
        return DynamicCache(ddp_cache_data=[(k.clone(), v.clone()) for k, v in zip(self.keys, self.values)])


# The per-scene tensors of a PrefixState after its KV, in field order (a new field is stacked, selected and
# counted with the rest).
_SCENE_TENSORS = tuple(f.name for f in fields(PrefixState) if f.init and f.name not in ("keys", "values", "heads"))


def agents_only(flow: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """``flow`` [..., 2] zeroed wherever ``labels`` [...] is not an agent's class: free space and the static
    world (road, buildings, …) do not move, as in the ground truth, and zeros keep the payload sparse."""
    return flow * (labels < len(MOVABLE_CLASSES))[..., None]


def row_scenes(rows: torch.Tensor, num_rows: int, num_scenes: int) -> torch.Tensor:
    """Scene index of each of ``rows``, when ``num_rows`` rows hold ``num_scenes`` scenes' questions scene by scene."""
    if num_rows % num_scenes:
        raise ValueError(f"{num_rows} question rows cannot be split evenly over {num_scenes} scenes")
    return rows // (num_rows // num_scenes)


def head_maps_nbytes(heads: HeadInputs) -> int:
    """Bytes of the maps a prefix keeps once its heads have read it (``PrefixState.heads``): F_out, the dense
    neck's map, the LiDAR branches' maps and the decoded agents and their counts (the ego status, the command, the seen-through image
    and the motion image the tracks read are the prefix's own tensors)."""
    return sum(t.numel() * t.element_size()
               for t in (heads.features, heads.dense, heads.motion, heads.returns, heads.agents, heads.agent_counts)
               if t is not None)


def share_prefixes(prefixes: Sequence[PrefixState]) -> SharedPrefix:
    """The prefixes of rows whose scene prefixes are ``prefixes`` (one per row, single-scene states), each once
    with the rows that read it: what shared-prefix attention takes (attention.py)."""
    scenes: dict[int, tuple[PrefixState, list[int]]] = {}
    for row, prefix in enumerate(prefixes):
        scenes.setdefault(id(prefix), (prefix, []))[1].append(row)
    return SharedPrefix.build([p.keys for p, _ in scenes.values()], [p.values for p, _ in scenes.values()],
                              [rows for _, rows in scenes.values()])


@dataclass
class HeadOutputs:
    occupancy: torch.Tensor  # [B, X, Y, Z] uint8 labels
    flow: torch.Tensor  # [B, X, Y, Z, 2] float32 m/s
    trajectory: torch.Tensor  # [B, S, 6, 2] float32 cumulative ego-frame metres


class EgoEmbedding(nn.Module):
    """Ego status (masked), whether it was given, and the one-hot command → one LLM input embedding."""

    scale = EGO_SCALE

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


def plan_noise(seed: int | None, batch: int, samples: int = 1) -> torch.Tensor | None:
    """Initial noise [B, S, 6, 2] for the action head: each scene's from its own generator seeded with ``seed``.

    So a seeded plan does not depend on what the scene was batched with (one generator's stream would:
    torch draws the same seed's normals differently for 12 and for 36 numbers). None: fresh noise.
    """
    if seed is None:
        return None
    return torch.stack([torch.randn(samples, NUM_WAYPOINTS, 2, generator=torch.Generator().manual_seed(seed))
                        for _ in range(batch)])


@dataclass
class TextOutput:
    """One group of text rows of a forward: logits, last hidden states, what the heads said about each row,
    and the grounding probe's class logits at each written position (``probe_rows``/``probe_voxels``)."""

    lm_logits: torch.Tensor  # [R, L, V], R = B·K text rows, scene by scene
    text_hidden: torch.Tensor  # [R, L, C_l]
    facts: HeadFacts | None
    probe: torch.Tensor | None = None  # [N, classes]
    probe_rows: torch.Tensor | None = None  # [N]
    probe_voxels: torch.Tensor | None = None  # [N, 3]


@dataclass
class DrivePIOutput:
    """One forward's results: F_out, the loss terms (when targets were given) and each group of text rows."""

    features: torch.Tensor  # F_out [B, C, X, Y]
    losses: dict[str, torch.Tensor] = field(default_factory=dict)
    text: list[TextOutput] = field(default_factory=list)

    @property
    def lm_logits(self) -> torch.Tensor | None:
        """The logits of the (first) group of text rows, None without text."""
        return self.text[0].lm_logits if self.text else None


class DrivePI(PreTrainedModel):
    """The whole model. ``tokenizer`` (and its ``layout``) is attached by :meth:`from_pretrained` / :func:`build_model`."""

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
        self.head_readout = HeadReadout(config) if config.use_head_grounding else None
        self.answer_slot = AnswerSlot(config) if config.use_head_grounding else None
        # The answer slot's embedding, projected, is added to every later token of the answer too, so a class
        # name four tokens in still reads the heads directly (zero at first: checkpoints before it load unchanged).
        self.answer_context = ZeroLinear(text.hidden_size, text.hidden_size) if config.use_head_grounding else None
        self.text_adapter = TextAdapter(config, self.llm) if config.text_adapter_rank else None
        # The paper's ablation: heads read h = Σ softmax(w)_i F_i over all hidden states, or the last one.
        self.layer_weights = nn.Parameter(torch.zeros(text.num_hidden_layers + 1)) if config.use_hidden_weighting else None
        self.bev_decoder = BEVDecoder(config)
        self.dense_neck = DenseNeck(config) if config.dense_neck_blocks else None
        self.heads = nn.ModuleDict({
            "occupancy": OccupancyHead(config),
            "flow": FlowHead(config),
            "action": ActionDiffusionHead(config),
        })
        if config.use_object_head:
            self.heads["objects"] = ObjectHead(config)
        self.tokenizer: PreTrainedTokenizerBase | None = None
        self.layout: PromptLayout | None = None
        self.post_init()
        # SDPA, plus decode steps whose rows share their scenes' prefixes (attention.py).
        self.llm.config._attn_implementation = ATTENTION

    def _init_weights(self, module: nn.Module) -> None:
        super()._init_weights(module)
        if isinstance(module, (BEVSkip, VoxelFeatureProjection, ZeroLinear, SpatialCondition, NeckOutput,
                               BranchBlock, BranchProjection)):
            init.zeros_(module.weight)
            if module.bias is not None:
                init.zeros_(module.bias)
        elif isinstance(module, NeckFuse):  # F_out passes through; F_bev joins as training finds it useful
            init.zeros_(module.weight)
            init.zeros_(module.bias)
            with torch.no_grad():
                module.weight[:, : module.out_channels, 0, 0].copy_(torch.eye(module.out_channels))
        elif isinstance(module, CentreHeatmap):
            init.normal_(module.weight, std=0.01)
            init.constant_(module.bias, -math.log(9.0))  # sigmoid = 0.1
        elif isinstance(module, nn.Conv2d):
            init.kaiming_normal_(module.weight, nonlinearity="relu")
        elif isinstance(module, SpatialProjector):
            init.normal_(module.within_patch, std=0.02)
        elif isinstance(module, DrivePI) and module.layer_weights is not None:
            init.zeros_(module.layer_weights)

    @property
    def context_length(self) -> int:
        """Positions the LLM takes: prefix, question and answer together."""
        return int(self.config.text_config.max_position_embeddings)

    def attach_tokenizer(self, tokenizer: PreTrainedTokenizerBase) -> None:
        self.layout = PromptLayout(tokenizer, self.config)
        self.config.vision_token_id = self.layout.vision_id
        self.tokenizer = tokenizer

    # ------------------------------------------------------------------------------------------ scene

    def scene_tokens(self, batch: SceneBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """Scenes → (vision tokens [B, N, C_l], then the ego token if the model has one; F_bev [B, C, X, Y])."""
        bev = self.encoder(batch)
        vision = self.projector(bev)
        if self.ego_embed is not None:
            vision = torch.cat([vision, self.ego_embed(batch.ego, batch.ego_mask, batch.command)], dim=1)
        return vision, bev

    def prefix_embeddings(self, scene: torch.Tensor) -> torch.Tensor:
        """[system tokens][scene tokens] embeddings [B, T, C_l]."""
        ids, start = self.layout.prefix_ids.to(scene.device), self.layout.vision_start
        embeds = self.llm.embed_tokens(ids)[None].expand(scene.shape[0], -1, -1)  # (B, T, C_l)
        return torch.cat([embeds[:, :start], scene, embeds[:, start + scene.shape[1] :]], dim=1)

    def head_features(self, last_hidden: torch.Tensor, all_hidden: tuple[torch.Tensor, ...] | None) -> torch.Tensor:
        """Hidden states at the vision positions (last layer, or the learned mix) → [B, N, C_l]."""
        span = slice(self.layout.vision_start, self.layout.vision_start + self.config.num_vision_tokens)
        if self.layer_weights is None:
            return last_hidden[:, span]
        weights = self.layer_weights.softmax(dim=0)
        return sum(w * h[:, span] for w, h in zip(weights, all_hidden))

    def _prefix(self, batch: SceneBatch, cache: DynamicCache | None) -> tuple[Any, torch.Tensor, torch.Tensor]:
        """The prefix forward: (LLM output, vision hidden states [B, N, C_l], F_bev)."""
        tokens, bev = self.scene_tokens(batch)
        out = self.llm(inputs_embeds=self.prefix_embeddings(tokens), cache=cache, use_cache=cache is not None,
                       output_hidden_states=self.layer_weights is not None)
        return out, self.head_features(out.last_hidden_state, out.hidden_states), bev

    @torch.no_grad()
    def encode(self, batch: SceneBatch) -> PrefixState:
        """One prefix forward for a batch of scenes (all prefixes have the same length)."""
        batch = batch.to(self.device)
        cache = DynamicCache(config=self.config.text_config)
        _, vision, bev = self._prefix(batch, cache)
        images = self.lidar_images(batch)
        return PrefixState(
            keys=[layer.keys for layer in cache.layers], values=[layer.values for layer in cache.layers],
            vision_hidden=vision, ego=batch.ego, ego_mask=batch.ego_mask, command=batch.command,
            bev=bev if self.bev_decoder.skip is not None else None, **images,
            seen=self.seen_image(batch, images["returns"]),
        )

    def lidar_images(self, batch: SceneBatch) -> dict[str, torch.Tensor | None]:
        """The LiDAR images the heads' branches read (``encoder.motion_image``, ``encoder.voxel_returns``), by
        PrefixState field; None for a head without a branch."""
        config, grid = self.config, tuple(self.config.occupancy_grid)
        return {"motion": motion_image(batch, grid[:2], config.motion_time_bins, config.max_time_lag)
                if config.motion_time_bins else None,
                "returns": voxel_returns(batch, grid) if config.use_voxel_returns else None}

    def seen_image(self, batch: SceneBatch, returns: torch.Tensor | None = None) -> torch.Tensor | None:
        """How the LiDAR saw through each voxel (``encoder.seen_through``, from the batch's voxel ``returns``
        when :meth:`lidar_images` made them), which the fill behind leaves free and the carve empties; None
        without ``fill_behind_depth`` or ``carve_seen_through``. Only the answers read it (:meth:`read_voxels`,
        :meth:`dense_heads`)."""
        wanted = self.config.fill_behind_depth or self.config.carve_seen_through
        return seen_through(batch, tuple(self.config.occupancy_grid), returns) if wanted else None

    def lidar_maps(self, images: dict[str, torch.Tensor | None]) -> dict[str, torch.Tensor | None]:
        """The heads' LiDAR branch maps of ``images`` (by field), as :class:`HeadInputs` carries them."""
        heads = (self.heads["flow"], self.heads["occupancy"])
        return {head.image: head.lidar_map(images.get(head.image)) for head in heads}

    def count_images(self, images: dict[str, torch.Tensor | None], tracks: bool) -> dict[str, torch.Tensor | None]:
        """The LiDAR images ``images`` (by PrefixState field) that :class:`HeadInputs` carries as counts: the motion
        image for the object head's LiDAR branch, and for the agent tracks when ``tracks``; the voxel returns for
        the branch."""
        branch = bool(self.config.object_lidar_channels)
        return {"motion_counts": images.get("motion") if branch or (tracks and self.config.track_agents) else None,
                "returns_counts": images.get("returns") if branch else None}

    def head_inputs(self, prefix: PrefixState) -> HeadInputs:
        """What the dense heads read for a prefix: F_out, the dense neck's map, the ego status and the command.

        Outside autograd the result is kept on the prefix (a prefix never changes once encoded), so every
        question about a cached scene reads the same maps without recomputing them.
        """
        kept = prefix.heads  # read once: the scene cache may shed it from another thread meanwhile
        if kept is not None:
            return kept
        if torch.is_grad_enabled():
            return self._compute_head_inputs(prefix)
        with prefix.heads_lock:
            kept = prefix.heads
            if kept is None:  # not computed by another lane while this one waited
                kept = prefix.heads = self._compute_head_inputs(prefix)
            return kept

    def _compute_head_inputs(self, prefix: PrefixState) -> HeadInputs:
        features = self.bev_decoder(prefix.vision_hidden, prefix.bev)
        dense = None if self.dense_neck is None else self.dense_neck(features, prefix.bev)
        return HeadInputs(features, prefix.ego, prefix.ego_mask, prefix.command, dense,
                          **self.lidar_maps(prefix.lidar_images), seen=prefix.seen,
                          **self.count_images(prefix.lidar_images, tracks=True))

    # ------------------------------------------------------------------------------------------ heads

    @torch.no_grad()
    def dense_heads(self, prefix: PrefixState) -> tuple[torch.Tensor, torch.Tensor]:
        """Occupancy labels [B, X, Y, Z] and flow [B, X, Y, Z, 2] from cached vision hidden states."""
        inputs = self.head_inputs(prefix)
        return self.completed_maps(inputs, *self.drawn_maps(inputs), self.config.agent_fill_threshold)

    def completed_maps(self, inputs: HeadInputs, drawn: torch.Tensor, flow: torch.Tensor,
                       threshold: float | None) -> tuple[torch.Tensor, torch.Tensor]:
        """The route's labels and flow from the heads' ``drawn`` labels and ``flow`` (:meth:`drawn_maps`): agent
        boxes scoring ``threshold`` or more completed (None: none), then the fill behind and the carve as the
        config says, the walkers' voxels moving at their columns' tracks (``config.track_agents``), and flow kept
        on agents alone. ``threshold`` is the config's for the route; a tuning bench
        tries others."""
        labels = drawn
        if threshold is not None and "objects" in self.heads:
            agents = self.agents(inputs, drawn, flow)
            labels = complete_agents(drawn, agents, threshold)
            flow = fill_agent_flow(flow, drawn, labels, agents, threshold)
        if self.config.fill_behind_depth:
            labels, flow = fill_behind(labels, flow, drawn, self.config.fill_behind_depth, inputs.seen)
        if self.config.carve_seen_through and inputs.seen is not None:
            labels = carve_seen(labels, inputs.seen)
        if self.config.track_agents and inputs.motion_counts is not None:
            flow = walk_flow(labels, flow, column_tracks(inputs.motion_counts, self.config.max_time_lag))
        return labels, agents_only(flow, labels)

    def drawn_maps(self, inputs: HeadInputs) -> tuple[torch.Tensor, torch.Tensor]:
        """The occupancy head's labels and the flow head's flow at every voxel, before any completion."""
        occupancy, flow = self.heads["occupancy"], self.heads["flow"]
        return occupancy.decode(occupancy(inputs), inputs), flow.decode(flow(inputs), inputs)

    @torch.no_grad()
    def plan(self, prefix: PrefixState, num_samples: int = 1, seed: int | None = None) -> torch.Tensor:
        """Trajectory samples [B, S, 6, 2] (cumulative ego-frame metres); ``seed`` makes them reproducible."""
        inputs = self.head_inputs(prefix)
        action = self.heads["action"]
        return action.decode(action(inputs, num_samples, noise=plan_noise(seed, prefix.batch_size, num_samples)), inputs)

    def run_heads(self, prefix: PrefixState, num_samples: int = 1, seed: int | None = None) -> HeadOutputs:
        """All three dense heads of a batch, from the same cached vision hidden states."""
        labels, flow = self.dense_heads(prefix)
        return HeadOutputs(occupancy=labels, flow=flow, trajectory=self.plan(prefix, num_samples, seed))

    def answer_inputs(self, prefix: PrefixState) -> HeadInputs:
        """What every answer about a single-scene ``prefix`` reads, computed once and kept on it: its head maps
        (:meth:`head_inputs`) and, when answers complete the occupancy with the object head, its agents. The
        engine's background lane calls it after a prefill, so a question's join on the decode lane finds them."""
        inputs = self.head_inputs(prefix)
        if self.config.agent_fill_threshold is not None:
            self.agents(inputs)
        return inputs

    def agents(self, inputs: HeadInputs, drawn: torch.Tensor | None = None,
               flow: torch.Tensor | None = None) -> torch.Tensor | None:
        """The object head's strongest agents [B, K, 11] (``heads.AGENT_FIELDS``), kept on ``inputs`` once decoded
        (a scene's kept inputs then answer every question with them); None without an object head. Their velocity
        is the head's own with ``config.object_velocity``, else the box's as the occupancy and flow heads draw it
        (``heads.agent_velocities``, from ``drawn`` labels and ``flow``, the dense heads' maps of ``inputs``
        when the caller has them, else computed here: at the boxes' columns alone, or as both whole maps where the
        boxes cover more than ``WHOLE_MAP_COLUMNS``, whichever costs less); with ``config.track_agents``, a pedestrian's whose returns
        show a walk is its track's (``heads.track_velocities``)."""
        if "objects" not in self.heads:
            return None
        if inputs.agents is None:
            head = self.heads["objects"]
            # Only the boxes that fill voxels or are named need a velocity: the weakest threshold that uses them.
            threshold = self.config.box_velocity_threshold
            threshold = math.inf if threshold is None else threshold
            with torch.no_grad():
                raw = head(inputs)
                found = head.decode(raw, inputs)
                if self.config.object_count_chances is not None:
                    inputs.agent_counts = calibrated_counts(head.peaks(raw), self.config.object_count_bins,
                                                            self.config.object_count_chances)
                if not self.config.object_velocity:
                    columns = None
                    if drawn is None or flow is None:
                        grid = tuple(self.config.occupancy_grid[:2])
                        columns = [box_columns(scene, threshold, grid).to(found.device) for scene in found]
                        if sum(map(len, columns)) > WHOLE_MAP_COLUMNS:
                            drawn, flow = self.drawn_maps(inputs)
                    velocities = (self._box_velocities(inputs, found, threshold, columns) if drawn is None or flow is None
                                  else agent_velocities(drawn, flow, found, threshold))
                    found = torch.cat([found, velocities], dim=-1)
                if self.config.track_agents and inputs.motion_counts is not None:
                    found = track_velocities(found, inputs.motion_counts, threshold, self.config.max_time_lag)
            inputs.agents = found
        return inputs.agents

    def _box_velocities(self, inputs: HeadInputs, agents: torch.Tensor, threshold: float,
                        scene_columns: list[torch.Tensor]) -> torch.Tensor:
        """:func:`heads.agent_velocities` without the whole maps: the occupancy and flow heads run only at the
        voxel columns ``scene_columns`` (per scene, :func:`heads.box_columns`) the boxes scoring ``threshold`` or
        more may cover (a few hundred of the grid's 40 000), so a new scene's prefill decodes its agents in tens of
        milliseconds instead of drawing both maps."""
        occupancy, flow_head = self.heads["occupancy"], self.heads["flow"]
        grid = tuple(self.config.occupancy_grid)
        velocities = torch.zeros(*agents.shape[:2], 2, device=agents.device)
        for scene, columns in enumerate(scene_columns):
            if not len(columns):
                continue
            scenes = torch.full((len(columns),), scene, device=agents.device)
            labels = occupancy.at(inputs, scenes, columns).argmax(dim=-1)  # (N, Z), as decode
            flow = flow_head.at(inputs, scenes, columns).float()  # (N, Z, 2)
            voxels = column_voxels(columns, grid[2])
            agent = (labels.reshape(-1) < len(MOVABLE_CLASSES)) & ~in_ego_clearance(voxels, grid)
            velocities[scene] = box_medians(voxels[agent], flow.reshape(-1, 2)[agent], agents[scene], threshold)
        return velocities

    def objects(self, prefix: PrefixState) -> torch.Tensor | None:
        """:meth:`agents` of a prefix's scenes."""
        return self.agents(self.head_inputs(prefix))

    def agent_counts(self, prefix: PrefixState) -> torch.Tensor | None:
        """[B, C]: the agents per movable class a caption states, with ``config.object_count_chances``
        (``heads.calibrated_counts``); None without them (a caption then sums its agents' scores,
        ``dataengine.expected_counts``) or without an object head."""
        inputs = self.head_inputs(prefix)
        self.agents(inputs)
        return inputs.agent_counts

    def scene_accounts(self, prefix: PrefixState, labels: np.ndarray, flow: np.ndarray) -> list[SceneAccount]:
        """A caption's account of each scene of ``prefix`` (road layout, "Nearby: …") from its occupancy ``labels``
        [B, X, Y, Z] and ``flow`` (what its routes return) and, with an object head and ``object_threshold``, the
        agents it finds."""
        threshold = self.config.object_threshold
        objects = None if threshold is None else self.objects(prefix)
        if threshold is None or objects is None:  # the occupancy's connected groups
            return [describe_scene(labels[i], flow[i]) for i in range(len(labels))]
        found, counts = objects.float().cpu().numpy(), self.agent_counts(prefix)
        counts = None if counts is None else counts.cpu().numpy()
        return [describe_scene(labels[i], flow[i], found[i], threshold, None if counts is None else counts[i])
                for i in range(len(labels))]

    def describe_scene(self, prefix: PrefixState) -> SceneAccount:
        """A caption's account of one scene (:meth:`scene_accounts`)."""
        labels, flow = self.dense_heads(prefix)
        return self.scene_accounts(prefix, labels.cpu().numpy(), flow.cpu().numpy())[0]

    def read_voxels(self, inputs: HeadInputs, scenes: torch.Tensor, voxels: torch.Tensor) -> VoxelReadout:
        """The occupancy and flow heads at ``voxels`` [N, 3] of scenes ``scenes`` [N]: what their routes return there."""
        n = torch.arange(len(voxels), device=voxels.device)
        logits, label, flow = self._drawn_at(inputs, scenes, voxels)
        clear = in_ego_clearance(voxels, tuple(self.config.occupancy_grid))
        probs = logits.softmax(dim=-1)
        threshold = self.config.agent_fill_threshold
        if threshold is not None and "objects" in self.heads:  # as dense_heads completes the map (complete_agents)
            agents = self.agents(inputs)[scenes]
            index = agent_index_at(voxel_centres(voxels), agents, threshold)
            box = agents[n, index.clamp(min=0)]  # (N, 11): each voxel's box, where it has one
            fill = (index >= 0) & (label == FREE_LABEL) & ~clear
            found = box[:, 2].long()
            label = torch.where(fill, found, label)
            flow = torch.where(fill[:, None], box[:, 9:11].to(flow.dtype), flow)  # as fill_agent_flow
            probs = torch.where(fill[:, None], nn.functional.one_hot(found, probs.shape[1]).to(probs), probs)
        seen = None if inputs.seen is None else inputs.seen[scenes, voxels[:, 2], voxels[:, 0], voxels[:, 1]]
        if self.config.fill_behind_depth:  # as dense_heads goes on (fill_behind)
            open_ = (label == FREE_LABEL) & ~clear
            if seen is not None:  # what the LiDAR saw through stays free
                open_ &= seen == 0
            open_rows = torch.nonzero(open_)[:, 0]
            source_label, source_flow = self._behind_at(inputs, scenes[open_rows], voxels[open_rows])
            fill = source_label >= 0
            rows, found = open_rows[fill], source_label[fill]
            label[rows], flow[rows] = found, source_flow[fill]
            probs[rows] = nn.functional.one_hot(found, probs.shape[1]).to(probs)
        if self.config.carve_seen_through and seen is not None:  # as dense_heads ends (carve_seen)
            carved = seen == SEEN_CLEAR
            label = label.masked_fill(carved, FREE_LABEL)
            probs[carved] = nn.functional.one_hot(label[carved], probs.shape[1]).to(probs)
        if self.config.track_agents and inputs.motion_counts is not None:  # as dense_heads ends (walk_flow)
            tracks = column_tracks_at(inputs.motion_counts, scenes, voxels[:, :2], self.config.max_time_lag)
            flow = torch.where(walking(label, tracks)[:, None], tracks.to(flow.dtype), flow)
        return VoxelReadout(probs, label, agents_only(flow, label))

    def _drawn_at(self, inputs: HeadInputs, scenes: torch.Tensor,
                  voxels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`drawn_maps` at ``voxels`` [N, 3] of scenes ``scenes`` [N] alone: the occupancy head's logits
        [N, classes] and labels [N] (free in the ego's clearance, as its decode) and the flow head's flow [N, 2]."""
        n = torch.arange(len(voxels), device=voxels.device)
        logits = self.heads["occupancy"].at(inputs, scenes, voxels[:, :2])[n, voxels[:, 2]].float()
        flow = self.heads["flow"].at(inputs, scenes, voxels[:, :2])[n, voxels[:, 2]].float()
        label = logits.argmax(dim=-1)
        label[in_ego_clearance(voxels, tuple(self.config.occupancy_grid))] = FREE_LABEL
        return logits, label, flow

    def _behind_at(self, inputs: HeadInputs, scenes: torch.Tensor, voxels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The class and flow :func:`heads.fill_behind` gives each of ``voxels`` [N, 3] (free so far): those of the
        voxel it is filled from, found among :func:`heads.behind_sources` by the occupancy head's labels there; −1
        (and zero flow) where none fills it."""
        grid = tuple(self.config.occupancy_grid)
        candidates, priority = behind_sources(voxels, self.config.fill_behind_depth, grid)  # (N, W, 3), (N, W)
        valid = priority >= 0
        none = torch.full((len(voxels),), -1, dtype=torch.long, device=voxels.device)
        no_flow = torch.zeros(len(voxels), 2, device=voxels.device)
        if not valid.any():
            return none, no_flow
        cells = candidates[valid]
        _, drawn, flow = self._drawn_at(inputs, scenes[:, None].expand_as(priority)[valid], cells)
        never = torch.iinfo(priority.dtype).max
        ranked = torch.full_like(priority, never)  # the priority of each candidate that is a source
        ranked[valid] = torch.where(torch.isin(drawn, torch.tensor(BEHIND_CLASSES, device=drawn.device)),
                                    priority[valid], never)
        index = torch.full_like(priority, 0)
        index[valid] = torch.arange(len(cells), device=voxels.device)
        best = index[torch.arange(len(voxels), device=voxels.device), ranked.argmin(dim=1)]
        found = ranked.min(dim=1).values < never
        return torch.where(found, drawn[best], none), torch.where(found[:, None], flow[best], no_flow)

    # ------------------------------------------------------------------------------------------ text

    def text_embeddings(self, input_ids: torch.Tensor, inputs: HeadInputs | None = None,
                        answer_slots: torch.Tensor | None = None, noise: torch.Tensor | None = None,
                        row_scene: torch.Tensor | None = None, row_sample: torch.Tensor | None = None,
                        row_plans: torch.Tensor | None = None) -> tuple[torch.Tensor, HeadFacts | None]:
        """Token embeddings [R, L, C_l] of text rows with their grounding, and what the heads say about each row.

        ``inputs`` are the head inputs of the rows' S scenes (R / S rows per scene, scene by scene, as
        ``DynamicCache.batch_repeat_interleave`` lays out a scene's questions, unless ``row_scene`` [R] names
        each row's); ``answer_slots`` [R] the column of each row's answer slot (a question forward; None for
        decode steps, which carry no grounding); ``noise`` the action head's noise [S, K, 6, 2] for the plans,
        row r's plan being sample ``row_sample[r]`` (default 0) of its scene (the scene's BEV read once for all);
        ``row_plans`` [R, 6, 2] the rows' plans when they are known already (the planner then does not run).
        """
        embeds = self.llm.embed_tokens(input_ids)
        rows, cols, voxels = self.layout.written_positions(input_ids)
        if len(rows) and inputs is None and (self.head_readout is not None or self.config.use_feature_grounding):
            raise ValueError("this model grounds written positions in the scene: pass the scene's head inputs")
        scenes = row_scene if row_scene is not None or inputs is None else row_scenes(
            torch.arange(len(input_ids), device=input_ids.device), len(input_ids), inputs.features.shape[0])
        readout = None
        if inputs is not None and len(rows):
            with torch.no_grad():  # the text reads what the heads predict; the heads learn from their own losses
                readout = self.read_voxels(inputs, scenes[rows], voxels)
        if len(rows) and self.grounding is not None:
            cells = None
            if self.grounding.features is not None:
                up = self.config.upsample_factor  # voxels per BEV cell along x and y
                cells = inputs.features[scenes[rows], :, voxels[:, 0] // up, voxels[:, 1] // up]  # (N, C)
            added = self.grounding(voxels, cells)
            if self.head_readout is not None:
                added = added + self.head_readout(readout)
            embeds = embeds.index_put((rows, cols), embeds[rows, cols] + added)
        if answer_slots is None or inputs is None:
            return embeds, None
        facts = self._facts(inputs, scenes, rows, cols, readout, answer_slots, noise, row_sample, row_plans)
        if self.answer_slot is not None:
            slots = torch.arange(len(input_ids), device=input_ids.device)
            slot = self.answer_slot(facts)  # (R, C_l)
            embeds = embeds.index_put((slots, answer_slots), embeds[slots, answer_slots] + slot)
            facts.context = self.answer_context(slot)
            # Training rows carry their answer after the slot: every answer token gets the context.
            after = torch.arange(input_ids.shape[1], device=input_ids.device)[None] > answer_slots[:, None]  # (R, L)
            embeds = embeds + after[..., None].to(embeds.dtype) * facts.context[:, None]
        return embeds, facts

    @torch.no_grad()
    def _facts(self, inputs: HeadInputs, scenes: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor,
               readout: VoxelReadout | None, answer_slots: torch.Tensor, noise: torch.Tensor | None,
               row_sample: torch.Tensor | None, row_plans: torch.Tensor | None = None) -> HeadFacts:
        """Each row's plan, and the heads at the question's last written position (before its answer slot)."""
        count, device = len(answer_slots), answer_slots.device
        last = torch.full((count,), -1, dtype=torch.long, device=device)
        for index, (row, col) in enumerate(zip(rows.tolist(), cols.tolist())):  # row-major: later columns win
            if col <= int(answer_slots[row]):
                last[row] = index
        has = last >= 0
        classes = self.config.num_classes
        probs = torch.zeros(count, classes, device=device)
        label = torch.full((count,), FREE_LABEL, dtype=torch.long, device=device)
        flow = torch.zeros(count, 2, device=device)
        if readout is not None and bool(has.any()):
            picked = last[has]
            probs[has], label[has], flow[has] = readout.probs[picked], readout.label[picked], readout.flow[picked]
        if row_plans is None:
            samples = 1 if noise is None else noise.shape[1]
            steps = self.heads["action"](inputs, samples, noise=noise).float()  # (S, K, 6, 2)
            row_plans = steps[scenes, torch.zeros_like(scenes) if row_sample is None else row_sample]
        return HeadFacts(plan=row_plans, has_voxel=has, readout=VoxelReadout(probs, label, flow),
                         ego=inputs.ego[scenes], ego_mask=inputs.ego_mask[scenes], command=inputs.command[scenes])

    def _text_positions(self) -> contextlib.AbstractContextManager:
        return self.text_adapter.active() if self.text_adapter is not None else contextlib.nullcontext()

    def text_forward(self, input_ids: torch.Tensor, cache: DynamicCache, inputs: HeadInputs | None = None,
                     answer_slots: torch.Tensor | None = None, noise: torch.Tensor | None = None,
                     attention_mask: torch.Tensor | None = None, position_ids: torch.Tensor | None = None,
                     context: torch.Tensor | None = None, row_scene: torch.Tensor | None = None,
                     shared_prefix: SharedPrefix | None = None, row_sample: torch.Tensor | None = None,
                     row_plans: torch.Tensor | None = None) -> tuple[torch.Tensor, HeadFacts | None]:
        """Extend ``cache`` by text rows ``input_ids`` [R, L]: their last hidden states [R, L, C_l] and head facts.

        ``context`` [R, C_l] is each row's answer context (``HeadFacts.context``), for decode steps;
        ``shared_prefix`` the scenes' prefixes when ``cache`` holds only the rows' own tokens (attention.py).
        """
        embeds, facts = self.text_embeddings(input_ids, inputs, answer_slots, noise, row_scene, row_sample, row_plans)
        if context is not None:
            embeds = embeds + context[:, None].to(embeds.dtype)
        extra = {} if shared_prefix is None else {"shared_prefix": shared_prefix}
        with self._text_positions():
            out = self.llm(inputs_embeds=embeds, cache=cache, use_cache=True, attention_mask=attention_mask,
                           position_ids=position_ids, **extra)
        return out.last_hidden_state, facts

    def next_token_logits(self, hidden: torch.Tensor) -> torch.Tensor:
        """Logits [B, V] from last hidden states [B, C_l]; rows past the tokenizer (vocab padding) are never valid."""
        logits = self.lm_head(hidden)
        logits[:, len(self.tokenizer):] = float("-inf")
        return logits

    def decode_tokens(self, input_ids: torch.Tensor, cache: Cache, attention_mask: torch.Tensor | None = None,
                      position_ids: torch.Tensor | None = None, context: torch.Tensor | None = None,
                      shared_prefix: SharedPrefix | None = None) -> torch.Tensor:
        """A decode step: extend ``cache`` by ``input_ids`` [B, L]; next-token logits [B, V] of the last position.

        ``context`` [B, C_l]: each row's answer context from its question (``start_answer``'s facts);
        ``shared_prefix``: the rows' scene prefixes, when ``cache`` holds only what follows them.
        """
        hidden, _ = self.text_forward(input_ids, cache, attention_mask=attention_mask, position_ids=position_ids,
                                      context=context, shared_prefix=shared_prefix)
        return self.next_token_logits(hidden[:, -1])

    @torch.no_grad()
    def start_answer(self, prefix: PrefixState, question_ids: Sequence[int], cache: DynamicCache,
                     plan_seed: int | None = DEFAULT_PLAN_SEED) -> tuple[torch.Tensor, HeadFacts]:
        """A question's forward over ``cache`` (a copy of one scene's prefix KV): first-token logits [V] and head facts.

        The plan it reads is the one :meth:`plan` gives for ``plan_seed``, so a trajectory written into the
        answer is the trajectory route's for the same seed.
        """
        if prefix.batch_size != 1:
            raise ValueError("start_answer() takes the prefix of a single scene; see PrefixState.select")
        ids = torch.tensor([list(question_ids)], device=self.device)
        slots = torch.tensor([len(question_ids) - 1], device=self.device)
        hidden, facts = self.text_forward(ids, cache, self.head_inputs(prefix), slots, plan_noise(plan_seed, 1))
        return self.next_token_logits(hidden[:, -1])[0], facts

    @torch.no_grad()
    def start_answers(self, prefixes: Sequence[PrefixState], questions: Sequence[Sequence[int]],
                      plan_seeds: Sequence[int | None]) -> tuple[DynamicCache, torch.Tensor, torch.Tensor, HeadFacts]:
        """Several questions' forwards in one batch, each over its own single-scene prefix (all prefixes have the
        same length P): the rows' KV cache of their questions alone [R, kv_heads, T, head_dim] (each question
        right-padded to the longest, T), which of those columns are real tokens [R, T], first-token logits
        [R, V] and the rows' head facts.

        The prefixes are read in place (shared-prefix attention, each scene's once for all its rows), not
        copied into the cache; the questions sit at positions P … P + T − 1. Row r equals
        :meth:`start_answer` of ``prefixes[r]``, ``questions[r]`` and ``plan_seeds[r]``. The heads run once per
        scene, each row's plan one sample of its scene's (one per distinct seed).
        """
        count, device = len(questions), self.device
        longest = max(len(q) for q in questions)
        pad = self.tokenizer.pad_token_id
        ids = torch.tensor([list(q) + [pad] * (longest - len(q)) for q in questions], device=device)
        lengths = torch.tensor([len(q) for q in questions], device=device)
        columns = torch.arange(longest, device=device)
        real = columns[None] < lengths[:, None]  # (R, T)
        causal = columns[None, :] <= columns[:, None]  # (T, T): query, key
        mask = causal[None, None] & real[:, None, None, :]  # (R, 1, T, T); a pad query still sees its real tokens
        positions = (prefixes[0].length + columns).expand(count, -1)
        cache = DynamicCache(config=self.config.text_config)
        # The heads read each scene once; each row's plan is one of its scene's samples: one per distinct seed,
        # and one for each seedless row (which draws its own noise, so it shares its plan with no one).
        scene_index: dict[int, int] = {}
        row_scene = torch.tensor([scene_index.setdefault(id(p), len(scene_index)) for p in prefixes], device=device)
        scene_of = list({id(p): p for p in prefixes}.values())  # in scene_index's order: first appearance
        plans: list[list[int | tuple[str, int]]] = [[] for _ in scene_of]
        row_sample = []
        for row, (scene, seed) in enumerate(zip(row_scene.tolist(), plan_seeds)):
            key = seed if seed is not None else ("row", row)
            if key not in plans[scene]:
                plans[scene].append(key)
            row_sample.append(plans[scene].index(key))
        noise = torch.zeros(len(scene_of), max(len(keys) for keys in plans), NUM_WAYPOINTS, 2)
        for scene, keys in enumerate(plans):
            for sample, key in enumerate(keys):
                noise[scene, sample] = (plan_noise(key, 1)[0, 0] if isinstance(key, int)
                                        else torch.randn(NUM_WAYPOINTS, 2))
        row_scenes = row_scene.tolist()
        row_keys = [plans[scene][sample] for scene, sample in zip(row_scenes, row_sample)]
        known = all(key in scene_of[scene].plans for scene, key in zip(row_scenes, row_keys))
        row_plans = torch.stack([scene_of[scene].plans[key] for scene, key in zip(row_scenes, row_keys)]) \
            if known else None
        batch_inputs = HeadInputs.concat([self.answer_inputs(prefix) for prefix in scene_of])
        hidden, facts = self.text_forward(ids, cache, batch_inputs, lengths - 1, noise, attention_mask=mask,
                                          position_ids=positions, row_scene=row_scene,
                                          shared_prefix=share_prefixes(prefixes),
                                          row_sample=torch.tensor(row_sample, device=device), row_plans=row_plans)
        if not known:
            for row, (scene, key) in enumerate(zip(row_scenes, row_keys)):
                kept = scene_of[scene].plans
                if isinstance(key, int) and (key in kept or len(kept) < MAX_KEPT_PLANS):
                    kept[key] = facts.plan[row].clone()
        logits = self.next_token_logits(hidden[torch.arange(count, device=device), lengths - 1])
        return cache, real, logits, facts

    def forward(self, scenes: SceneBatch | PrefixState, text_ids: torch.Tensor | Sequence[torch.Tensor] | None = None,
                answer_slots: torch.Tensor | Sequence[torch.Tensor] | None = None, targets: DenseTargets | None = None,
                detach_dense: bool = False, noise: torch.Tensor | None = None,
                loss_heads: Sequence[str] | None = None) -> DrivePIOutput:
        """The training forward: what serving runs (prefix, heads, question rows over the prefix's cache), in one call.

        ``scenes`` is a batch of B scenes, or their cached :class:`PrefixState` (the text stage: the
        prefix is frozen, so it is read instead of recomputed). ``text_ids`` [B·K, L] are K right-padded
        question + answer rows per scene (scene by scene) with their ``answer_slots`` [B·K] — or a list of
        such groups, each run over its own copy of the prefix's cache (so short answers are not padded to a
        caption's length, and one call stays one forward for DistributedDataParallel). ``targets`` add the
        dense heads' loss terms (of the heads named in ``loss_heads``; None: all); ``detach_dense`` stops them
        at the LLM's output. ``noise`` [B, 1, 6, 2] is
        the action head's noise for the rows' plans.
        """
        groups = [] if text_ids is None else [text_ids] if isinstance(text_ids, torch.Tensor) else list(text_ids)
        slots = [answer_slots] if isinstance(answer_slots, torch.Tensor) or answer_slots is None else list(answer_slots)
        if isinstance(scenes, PrefixState):
            prefix, bev, images, seen = scenes, scenes.bev, scenes.lidar_images, scenes.seen
            features = self.bev_decoder(scenes.vision_hidden, bev)
        else:
            images = self.lidar_images(scenes)
            seen = self.seen_image(scenes, images["returns"]) if groups else None
            cache = DynamicCache(config=self.config.text_config) if groups else None
            _, vision, bev = self._prefix(scenes, cache)
            features = self.bev_decoder(vision.detach() if detach_dense else vision, bev)
            if groups:
                prefix = PrefixState([layer.keys for layer in cache.layers], [layer.values for layer in cache.layers],
                                     vision, scenes.ego, scenes.ego_mask, scenes.command)
        dense = None if self.dense_neck is None else self.dense_neck(features, bev if self.bev_decoder.skip else None)
        inputs = HeadInputs(features, scenes.ego, scenes.ego_mask, scenes.command, dense, **self.lidar_maps(images),
                            **self.count_images(images, tracks=False))
        output = DrivePIOutput(features)
        if targets is not None:
            for name, head in self.heads.items():
                if loss_heads is None or name in loss_heads:
                    output.losses.update(head.loss(inputs, targets))
        text_inputs = HeadInputs(features.detach(), scenes.ego, scenes.ego_mask, scenes.command,
                                 *(None if t is None else t.detach() for t in (dense, inputs.motion, inputs.returns)),
                                 seen=seen)
        for ids, group_slots in zip(groups, slots * len(groups) if len(slots) == 1 else slots):
            output.text.append(self._text_rows(prefix, ids, group_slots, text_inputs, noise))
        return output

    def _text_rows(self, prefix: PrefixState, ids: torch.Tensor, slots: torch.Tensor | None, inputs: HeadInputs,
                   noise: torch.Tensor | None) -> TextOutput:
        """One group of training rows over a copy of the prefix's cache (gradients flow into the copy's source)."""
        cache = DynamicCache(ddp_cache_data=list(zip(prefix.keys, prefix.values)))
        cache.batch_repeat_interleave(ids.shape[0] // prefix.batch_size)
        # Right padding needs no attention mask: pads come after every real token of their row.
        hidden, facts = self.text_forward(ids, cache, inputs, slots, noise)
        out = TextOutput(self.lm_head(hidden), hidden, facts)
        if self.grounding is not None and self.grounding.probe is not None:
            rows, cols, voxels = self.layout.written_positions(ids)
            if len(rows):
                out.probe, out.probe_rows, out.probe_voxels = self.grounding.probe(hidden[rows, cols]), rows, voxels
        return out

    # ------------------------------------------------------------------------------------------ high level

    def generate(self, prefix: PrefixState, question: str, params: SamplingParams = SamplingParams(),
                 on_token: Callable[[int, str], None] | None = None) -> GenerationResult:
        """The reference one-sequence generator (``generation.generate``)."""
        return generate(self, prefix, question, params, on_token)

    def predict(self, scenes: Sequence[Scene], questions: Sequence[str | None] | None = None,
                max_new_tokens: int = 64) -> list[Prediction]:
        """All heads for each scene, plus a greedy answer where a question is given (``predict.predict``)."""
        return predict(self, scenes, questions, max_new_tokens)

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
