"""Grounding: what a question's text reads of the scene, and the numbers the heads write into answers.

A question is answered from what the model itself predicts for the thing asked about (docs/model.md,
"Grounded answers"):

- a written position ``<OCC>(i, j, k)</OCC>`` gets, at its ``</OCC>``, the place embedding of the vision
  token it names (:class:`PositionGrounding`), F_out of its BEV cell, and an embedding of the
  occupancy and flow heads' outputs at that voxel (:class:`HeadReadout`);
- the answer slot (the question's last token, whose output is the answer's first token) gets the same
  voxel readout of the question's last position, the action head's plan, the command and the ego
  status (:class:`AnswerSlot`);
- the text positions run through a low-rank adapter of the LLM's projections (:class:`TextAdapter`),
  off for the prefix, so the vision hidden states (and with them every dense output) stay exactly as
  the frozen model made them;
- the numbers the heads produce (a voxel's velocity, the planned waypoints) are not generated: when an
  answer reaches the place for them, :class:`AnswerWriter` writes them from the heads, so the text and
  the msgpack/JSON outputs of the same request cannot disagree.
"""

from __future__ import annotations

import contextlib
import functools
import re
import threading
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn
from transformers import PreTrainedTokenizerBase

if TYPE_CHECKING:
    from .generation import TokenSampler

from drivepi.clients.wire import COMMANDS, FREE_LABEL, NUM_WAYPOINTS, WAYPOINT_DT

from . import prompts
from .config import DrivePIConfig
from .preprocess import EGO_FEATURES, NO_COMMAND
from .projector import VoxelFeatureProjection, sincos_embedding
from .world.dataengine import (
    ACTION_PHRASES,
    LAYOUT_PHRASES,
    describe_detections,
    describe_layout,
    describe_occupancy,
    format_contents,
)
from .world.ego import COMMAND_LATERAL, STOP_ACTION, STOP_DISTANCE

# Typical magnitudes of vx, vy (m/s), ax, ay (m/s²) and yaw rate (rad/s), so inputs are O(1).
EGO_SCALE = (10.0, 10.0, 3.0, 3.0, 0.5)
FLOW_SCALE = 5.0  # m/s
STEP_SCALE = 4.0  # m per 0.5 s step
NUM_ACTIONS = 4  # prompts.ACTIONS


def plan_action(waypoints: torch.Tensor) -> torch.Tensor:
    """The safe action [B] (index into ``prompts.ACTIONS``) a plan [B, 6, 2] of cumulative waypoints implies.

    The rule the world labels its scenes with (world/ego.py): "Stop." under 2 m in 3 s, else the turn
    its final sideways offset makes, else straight.
    """
    end = waypoints[:, -1]
    action = torch.full(end.shape[:1], COMMANDS.index("straight"), dtype=torch.long, device=end.device)
    action[end[:, 1] > COMMAND_LATERAL] = COMMANDS.index("left")
    action[end[:, 1] < -COMMAND_LATERAL] = COMMANDS.index("right")
    action[end.norm(dim=1) < STOP_DISTANCE] = STOP_ACTION
    return action


@dataclass
class VoxelReadout:
    """The occupancy and flow heads at N voxels: class probabilities [N, 17], decoded label [N], flow [N, 2].

    ``label`` is what the occupancy route returns there and ``flow`` what the flow route returns (zero
    where the label is not an agent's class).
    """

    probs: torch.Tensor
    label: torch.Tensor
    flow: torch.Tensor

    @property
    def width(self) -> int:
        return self.probs.shape[1] * 2 + 3

    def vector(self) -> torch.Tensor:
        """[N, 2·classes + 3]: probabilities, one-hot label, flow and speed (scaled)."""
        one_hot = nn.functional.one_hot(self.label.long(), self.probs.shape[1]).to(self.probs)
        flow = self.flow.to(self.probs) / FLOW_SCALE
        return torch.cat([self.probs, one_hot, flow, flow.norm(dim=1, keepdim=True)], dim=1)


@dataclass
class HeadFacts:
    """What the heads say about each of R question rows, computed when the question starts.

    ``plan`` [R, 6, 2] per-step displacements of the plan for the row's seed (cumulated, exactly the
    trajectory route's waypoints); ``readout`` the heads at the question's last written position, and
    ``has_voxel`` [R] whether it has one (rows without read zeros and free).
    """

    plan: torch.Tensor
    has_voxel: torch.Tensor
    readout: VoxelReadout
    ego: torch.Tensor  # [R, 5]
    ego_mask: torch.Tensor  # [R]
    command: torch.Tensor  # [R]
    context: torch.Tensor | None = None  # [R, C_l]: added to every later answer token (DrivePI.answer_context)

    def row(self, index: int) -> RowFacts:
        """Plain Python values of one row, for the answer writer."""
        steps = [(float(dx), float(dy)) for dx, dy in self.plan[index].tolist()]
        has_voxel = bool(self.has_voxel[index])
        flow = tuple(float(v) for v in self.readout.flow[index].tolist()) if has_voxel else None
        label = int(self.readout.label[index]) if has_voxel else None
        named = int(self.readout.probs[index, :FREE_LABEL].argmax()) if has_voxel else None
        # The ego's speed as its status gives it, else as the plan's first step implies it.
        given = bool(self.ego_mask[index])
        speed = float(self.ego[index, :2].norm() if given else self.plan[index, 0].norm() / WAYPOINT_DT)
        action = int(plan_action(self.plan[index].cumsum(dim=0)[None])[0])
        return RowFacts(steps, label, flow, speed, named, action)


@dataclass(frozen=True)
class RowFacts:
    """What the heads say about one question: the plan's steps, the asked voxel's label and flow, the ego speed,
    the object class the occupancy head finds likeliest at the voxel (``named``: what a class answer names
    when the answer says an object is there) and the safe action the plan implies."""

    steps: list[tuple[float, float]]
    label: int | None
    flow: tuple[float, float] | None
    ego_speed: float = 0.0
    named: int | None = None
    action: int | None = None


class PositionGrounding(nn.Module):
    """The place embedding of a written grid position ``<OCC>(i, j, k)</OCC>``, added to its ``</OCC>`` token.

    It is the very sin-cos embedding the vision token of the voxel's patch carries, plus learned
    embeddings of where the voxel sits inside that patch and of its height. So a question's position and
    the token that sees it share a feature an attention head can match directly, instead of the model
    having to learn to read three multi-digit numbers and turn them into a place on the grid first.

    With ``use_feature_grounding`` it also adds a projection of F_out at the voxel's BEV cell — what the
    occupancy and flow heads decode there — as region-grounded LLMs insert a region's features at its
    token. The projection starts at zero.
    """

    def __init__(self, config: DrivePIConfig) -> None:
        super().__init__()
        self.voxels_per_patch = config.upsample_factor * config.patch_size  # along x and y
        self.width = config.text_config.hidden_size
        self.within_patch = nn.Embedding(self.voxels_per_patch**2, self.width)
        self.height = nn.Embedding(config.occupancy_grid[2], self.width)
        self.features = VoxelFeatureProjection(config.bev_channels, self.width) if config.use_feature_grounding else None
        # Training only: the voxel's class read from the LLM's last hidden state at </OCC> (train.grounding_loss).
        self.probe = nn.Linear(self.width, config.num_classes) if config.use_feature_grounding else None

    def forward(self, voxels: torch.Tensor, cells: torch.Tensor | None = None) -> torch.Tensor:
        """Grid indices [N, 3] (long), and with feature grounding F_out at each one's BEV cell [N, C] → [N, C_l]."""
        p = self.voxels_per_patch
        i, j, k = voxels.unbind(dim=1)
        place = sincos_embedding(i // p, j // p, self.width).to(self.height.weight)
        grounding = place + self.within_patch((i % p) * p + j % p) + self.height(k)
        if self.features is None or cells is None:
            return grounding
        return grounding + self.features(cells.to(grounding.dtype))


class ZeroLinear(nn.Linear):
    """A Linear that DrivePI's weight init starts at zero, so a part added to a trained model changes nothing."""


def _mlp(inputs: int, width: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inputs, width), nn.SiLU(), ZeroLinear(width, width))


class HeadReadout(nn.Module):
    """The occupancy and flow heads' outputs at a voxel (:meth:`VoxelReadout.vector`) → one LLM embedding."""

    def __init__(self, config: DrivePIConfig) -> None:
        super().__init__()
        self.mlp = _mlp(2 * config.num_classes + 3, config.text_config.hidden_size)

    def forward(self, readout: VoxelReadout) -> torch.Tensor:
        return self.mlp(readout.vector().to(self.mlp[0].weight.dtype))


class AnswerSlot(nn.Module):
    """The embedding added at a question's answer slot: voxel readout, plan, command and ego status.

    The plan enters as its per-step displacements, its end point and the action it implies
    (:func:`plan_action`, one-hot), so "What is the safe action?" reads the planner instead of guessing.
    """

    def __init__(self, config: DrivePIConfig) -> None:
        super().__init__()
        voxel = 2 * config.num_classes + 3 + 1
        plan = NUM_WAYPOINTS * 2 + 3 + NUM_ACTIONS
        ego = EGO_FEATURES + 1 + NO_COMMAND + 1
        self.mlp = _mlp(voxel + plan + ego, config.text_config.hidden_size)

    def forward(self, facts: HeadFacts) -> torch.Tensor:
        dtype = self.mlp[0].weight.dtype
        has = facts.has_voxel.to(dtype)[:, None]
        voxel = torch.cat([facts.readout.vector().to(dtype) * has, has], dim=1)
        steps = facts.plan.to(dtype)
        end = steps.sum(dim=1)
        implied = nn.functional.one_hot(plan_action(steps.cumsum(dim=1)), NUM_ACTIONS).to(dtype)
        plan = torch.cat([steps.flatten(1) / STEP_SCALE, end / (NUM_WAYPOINTS * STEP_SCALE),
                          end.norm(dim=1, keepdim=True) / (NUM_WAYPOINTS * STEP_SCALE), implied], dim=1)
        mask = facts.ego_mask.to(dtype)[:, None]
        status = facts.ego.to(dtype) / torch.tensor(EGO_SCALE, dtype=dtype, device=steps.device) * mask
        command = nn.functional.one_hot(facts.command, NO_COMMAND + 1).to(dtype)
        return self.mlp(torch.cat([voxel, plan, status, mask, command], dim=1))


class LowRankDelta(nn.Module):
    """``B·A·x`` for one Linear of the LLM (LoRA); B starts at zero."""

    def __init__(self, inputs: int, outputs: int, rank: int) -> None:
        super().__init__()
        self.down = nn.Linear(inputs, rank, bias=False)
        self.up = ZeroLinear(rank, outputs, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.up(self.down(x))


class TextAdapter(nn.Module):
    """A low-rank adapter on every attention and MLP projection of the LLM, active for text positions only.

    Written here rather than with PEFT: PEFT renames the wrapped weights (``base_layer``), which would break
    every checkpoint saved so far, and the adapter must be off for the prefix forward (scene tokens), on
    for question and decode forwards — a switch (:meth:`active`) around the forward. Each projection's own
    ``forward`` is replaced (its parameters keep their names). Without gradients (serving) a text forward
    multiplies by ``W + B·A``, merged once per weight version, instead of adding the delta's two small
    products: on the tiny preset the deltas and their hooks were an eighth of a decode step.
    """

    projections = ("self_attn.q_proj", "self_attn.k_proj", "self_attn.v_proj", "self_attn.o_proj",
                   "mlp.gate_proj", "mlp.up_proj", "mlp.down_proj")

    def __init__(self, config: DrivePIConfig, llm: nn.Module) -> None:
        super().__init__()
        rank = config.text_adapter_rank
        self.deltas = nn.ModuleDict()
        # Per thread: the engine's background lane runs a prefix forward (adapter off) while its decode
        # lane runs text forwards (on) on the same model.
        self._switch = threading.local()
        self._merged: dict[str, tuple[tuple[int, ...], torch.Tensor]] = {}
        for index, layer in enumerate(llm.layers):
            for name in self.projections:
                linear = layer.get_submodule(name)
                key = f"{index}_{name.replace('.', '_')}"
                self.deltas[key] = LowRankDelta(linear.in_features, linear.out_features, rank)
                linear.forward = self._adapted(key, linear)

    @property
    def on(self) -> bool:
        """Whether text forwards of the calling thread are running (the adapter applies)."""
        return getattr(self._switch, "on", False)

    def _adapted(self, key: str, linear: nn.Linear) -> Callable[[torch.Tensor], torch.Tensor]:
        delta = self.deltas[key]

        def forward(x: torch.Tensor) -> torch.Tensor:
            if not self.on:
                return nn.functional.linear(x, linear.weight, linear.bias)
            if torch.is_grad_enabled():
                return nn.functional.linear(x, linear.weight, linear.bias) + delta(x)
            return nn.functional.linear(x, self.merged_weight(key, linear), linear.bias)
        return forward

    def merged_weight(self, key: str, linear: nn.Linear) -> torch.Tensor:
        """``W + B·A`` of one projection, recomputed when any of the three changes (a load, a training step)."""
        delta = self.deltas[key]
        parts = (linear.weight, delta.up.weight, delta.down.weight)
        version = tuple(p._version for p in parts) + tuple(p.data_ptr() for p in parts)
        cached = self._merged.get(key)
        if cached is None or cached[0] != version:
            with torch.inference_mode(False), torch.no_grad():  # a plain tensor, usable outside inference mode
                weight = linear.weight.float() + delta.up.weight.float() @ delta.down.weight.float()
            cached = self._merged[key] = (version, weight.to(linear.weight.dtype))
        return cached[1]

    @contextlib.contextmanager
    def active(self) -> Iterator[None]:
        previous, self._switch.on = self.on, True
        try:
            yield
        finally:
            self._switch.on = previous


# ---------------------------------------------------------------------------------------------- writing


def _pairs(steps: list[tuple[float, float]]) -> str:
    return ", ".join(f"({dx:.2f}, {dy:.2f})" for dx, dy in steps)


# Where an answer's head-written parts start (the cue) and end (inclusive; None: the answer's end), in the
# data engine's formats: a trajectory's waypoints, a class answer's object class and velocity, a caption's
# ego speed and its account of the surroundings. Whether a voxel holds an object at all (a status answer's
# "Yes"/"No", a class answer's "free" or "{label:") is the occupancy head's call too (AnswerWriter.constrain).
TRAJECTORY_CUE = f"Future {NUM_WAYPOINTS}-frame trajectory:"
LABEL_CUE = "{label:"
SPEED_CUE = "The ego car is driving at"
NEARBY_CUE = "Nearby:"
WRITTEN = ((TRAJECTORY_CUE, "]"), (LABEL_CUE, None), (SPEED_CUE, " m/s"), (NEARBY_CUE, None))


def written_spans(answer: str) -> list[tuple[str, bool]]:
    """An answer (as the data engine writes it) cut into (text, written by the heads) pieces.

    Training tokenises each piece on its own, so the model sees its cue end a token exactly where
    :class:`AnswerWriter` takes over at inference.
    """
    pieces, start = [], 0
    for cue, closing in WRITTEN:
        at = answer.find(cue, start)
        if at < 0:
            continue
        begin = at + len(cue)
        end = len(answer) if closing is None else answer.index(closing, begin) + len(closing)
        pieces += [(answer[start:begin], False), (answer[begin:end], True)]
        start = end
    if start < len(answer):
        pieces.append((answer[start:], False))
    return [piece for piece in pieces if piece[0]]


ACTION_CHOICES = tuple(f" {phrase}." for phrase in ACTION_PHRASES)
LAYOUT_CHOICES = tuple(f" {phrase}." for phrase in LAYOUT_PHRASES.values())
LAYOUTS = tuple(LAYOUT_PHRASES)  # LAYOUT_CHOICES' layouts, in order

# Where a caption must say one of a few phrases: the model still picks, but only among them (as vLLM's
# guided "choice" decoding), so a tiny LM cannot blend "four-way intersection" and "T-junction".
CHOICES = (
    (re.compile(r"^The ego car is (?:driving at \d+\.\d m/s|standing still)$"),
     LAYOUT_CHOICES),
    (re.compile(r"\. It should$"), ACTION_CHOICES),
)


@functools.lru_cache(maxsize=4)
def _class_openings(tokenizer: PreTrainedTokenizerBase) -> tuple[int, list[int]]:
    """A class answer's first token when the voxel is free ("free"), and the tokens of its opening otherwise."""
    free = tokenizer(prompts.format_class(FREE_LABEL), add_special_tokens=False).input_ids
    return free[0], tokenizer(LABEL_CUE, add_special_tokens=False).input_ids


@functools.lru_cache(maxsize=4)
def _status_answers(tokenizer: PreTrainedTokenizerBase) -> tuple[list[int], list[int]]:
    """A status answer's tokens when the voxel is occupied ("Yes.") and when it is free ("No.")."""
    yes, no = (tokenizer(prompts.format_status(occupied), add_special_tokens=False).input_ids
               for occupied in (True, False))
    return yes, no


@functools.lru_cache(maxsize=4)
def _token_texts(tokenizer: PreTrainedTokenizerBase) -> tuple[str, ...]:
    """Every token's text on its own (for guided choices: which tokens keep an option open)."""
    return tuple(tokenizer.decode([index]) for index in range(len(tokenizer)))


@functools.lru_cache(maxsize=256)
def _choice_tokens(tokenizer: PreTrainedTokenizerBase, so_far: str, options: tuple[str, ...]) -> torch.Tensor:
    """The tokens that keep one of ``options`` open after ``so_far``: a scan of the whole vocabulary, so kept
    (a caption's choices meet the same few prefixes in every answer, and the scan was 7 % of a decode step)."""
    return torch.tensor([i for i, piece in enumerate(_token_texts(tokenizer))
                         if piece and any(option.startswith(so_far + piece) for option in options)], dtype=torch.long)


class AnswerWriter:
    """Writes the heads' numbers into one answer: after a cue, the next tokens are the heads', not sampled;
    at a caption's choice points the sampled token is kept to the allowed phrases.

    Example::

        writer = AnswerWriter(tokenizer, facts.row(0))
        token = writer.next(sampler, logits)
        writer.observe(text_so_far)
    """

    def __init__(self, tokenizer: PreTrainedTokenizerBase, facts: RowFacts,
                 describe: Callable[[], SceneAccount] | None = None) -> None:
        """``describe`` gives the caption's account of the scene from the dense heads (run only when a caption
        reaches its road layout, since it needs the whole occupancy map; once per answer)."""
        self.tokenizer, self.facts, self._describe = tokenizer, facts, describe
        self._account: SceneAccount | None = None
        self.pending: deque[int] = deque()
        self.written: set[str] = set()
        self.choice: tuple[str, tuple[str, ...]] | None = None  # (text so far in the choice, its options)
        self.chosen: set[int] = set()
        self.started = False  # whether the answer has its first token
        self.opening: list[int] = []  # the rest of an answer's opening once its first token is chosen

    def next(self, sampler: TokenSampler, logits: torch.Tensor) -> int:
        """The next token: a pending written one, else the sampler's pick from ``logits`` (within a choice's options)."""
        forced = self.forced()
        return forced if forced is not None else sampler.sample(self.constrain(logits))

    def forced(self) -> int | None:
        """The next of the heads' written tokens, if one is pending (then nothing is sampled)."""
        return self.pending.popleft() if self.pending else None

    def constrain(self, logits: torch.Tensor) -> torch.Tensor:
        """``logits`` [V] kept to the tokens that leave a choice's options open (unchanged outside a choice).

        An answer about a voxel opens as the occupancy head reads it, whenever the text would open it so: a
        status answer is the head's "Yes." or "No." (its first token here, the rest written), a class
        answer's first token its "free" or the "{" of "{label:". The answer then says exactly what the
        occupancy route returns there.
        """
        if not self.started and self.facts.label is not None:
            occupied = self.facts.label != FREE_LABEL
            likeliest = int(logits.argmax())
            yes, no = _status_answers(self.tokenizer)
            free, opening = _class_openings(self.tokenizer)
            chosen = None
            if likeliest in (yes[0], no[0]):
                answer = yes if occupied else no
                chosen, self.opening = answer[0], answer[1:]
            elif likeliest in (free, opening[0]) and self.facts.named is not None:
                chosen = opening[0] if occupied else free
                self.opening = opening[1:] if occupied else []
            if chosen is not None:
                masked = torch.full_like(logits, float("-inf"))
                masked[chosen] = logits[chosen]
                return masked
        if self.choice is None:
            return logits
        so_far, options = self.choice
        allowed = _choice_tokens(self.tokenizer, so_far, options).to(logits.device)
        masked = torch.full_like(logits, float("-inf"))
        masked[allowed] = logits[allowed]
        return masked

    def observe(self, text: str) -> None:
        """Look at the answer so far; queue the heads' numbers when it has just reached a cue, follow a choice."""
        if not self.started:
            self.started = True
            self.pending.extend(self.opening)
        if self.pending:
            return
        if self.choice is not None:
            start = self._choice_start
            so_far, options = text[start:], self.choice[1]
            self.choice = None if so_far in options else (so_far, options)
            if self.choice is None and so_far in ACTION_CHOICES and self._describe is not None:
                # The action closes the caption's own words: its surroundings follow at once, cue and all, so
                # a tiny LM thrown by an action it would not have chosen cannot wander off before "Nearby:".
                self._write(NEARBY_CUE, " " + NEARBY_CUE)
            return
        for index, (pattern, options) in enumerate(CHOICES):
            if index not in self.chosen and pattern.search(text):
                self.chosen.add(index)
                if options is ACTION_CHOICES and self.facts.action is not None:
                    options = (options[self.facts.action],)  # the caption's action is the plan's, as the action answer's
                elif options is LAYOUT_CHOICES and self._describe is not None:
                    options = (options[LAYOUTS.index(self.account().layout)],)  # the road the occupancy head lays out
                self.choice, self._choice_start = ("", options), len(text)
                return
        cue = next((cue for cue, _ in WRITTEN if text.endswith(cue) and cue not in self.written), None)
        if cue is None or (cue == NEARBY_CUE and self._describe is None) or (cue == LABEL_CUE and self.facts.named is None):
            return
        self._write(cue)

    def _write(self, cue: str, lead: str = "") -> None:
        """Queue the heads' piece that follows ``cue`` (after ``lead``, tokenised on its own as training does)."""
        self.written.add(cue)
        if lead:
            self.pending.extend(self.tokenizer(lead, add_special_tokens=False).input_ids)
        if cue == TRAJECTORY_CUE:
            piece = f" [{_pairs(self.facts.steps)}]"
        elif cue == LABEL_CUE:
            vx, vy = self.facts.flow if self.facts.flow is not None else (0.0, 0.0)
            piece = prompts.format_class(self.facts.named, vx, vy).removeprefix(LABEL_CUE)
        elif cue == SPEED_CUE:
            piece = f" {self.facts.ego_speed:.1f} m/s"
        else:
            piece = " " + self.account().surroundings.removeprefix(NEARBY_CUE).lstrip()
        self.pending.extend(self.tokenizer(piece, add_special_tokens=False).input_ids)
        if cue == NEARBY_CUE:
            # A caption ends with its surroundings, as the data engine writes it: the turn closes there. Left
            # open, the tiny LM wrote a second "In the grid: 1 cars, 1 trucks, 1 trucks, …" and "Traffic cones
            # and barriers are on the road." after the heads' own, and a caption's facts read both.
            self.pending.append(self.tokenizer.convert_tokens_to_ids(prompts.IM_END))

    def account(self) -> SceneAccount:
        """The dense heads' account of the scene, asked of ``describe`` once."""
        if self._account is None:
            assert self._describe is not None
            self._account = self._describe()
        return self._account


@dataclass(frozen=True)
class SceneAccount:
    """What a caption says of a scene from its occupancy and flow heads' maps: the road layout (a
    ``LAYOUT_PHRASES`` key) and the "Nearby: … In the grid: …" part."""

    layout: str
    surroundings: str


def describe_scene(labels: np.ndarray, flow: np.ndarray, objects: np.ndarray | None = None,
                   threshold: float = 0.0, counts: np.ndarray | None = None) -> SceneAccount:
    """A caption's account of one scene as its occupancy [X, Y, Z] and flow [X, Y, Z, 2] maps show it, its agents
    the object head's agents ``objects`` [K, 11] (``DrivePI.agents``) scoring ``threshold`` or more when given (else the
    occupancy's groups), counted as ``counts`` [C] says (``DrivePI.agent_counts``) when given."""
    contents = (describe_occupancy(labels, flow) if objects is None
                else describe_detections(objects, labels, threshold, counts=counts))
    return SceneAccount(describe_layout(labels), format_contents(*contents))


def head_answer_text(task: str, facts: RowFacts, action: int | None = None) -> str | None:
    """The answer the heads alone give to a task (status, class, action, trajectory), in the data engine's format.

    Used for the text-vs-head consistency term in training and the agreement figures in ``drivepi eval``.
    """
    if task == "status" and facts.label is not None:
        return prompts.format_status(facts.label != FREE_LABEL)
    if task == "class" and facts.label is not None:
        vx, vy = facts.flow if facts.flow is not None else (0.0, 0.0)
        return prompts.format_class(facts.label, vx, vy)
    if task == "action" and action is not None:
        return prompts.format_action(action)
    if task == "trajectory":
        return prompts.format_trajectory(facts.steps)
    return None
