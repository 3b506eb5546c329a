"""Per-sequence sampling and stop handling, shared by the reference generator (here) and the batching engine.

A request's sampling parameters are its own configuration (STYLE §3): checked once, never edited.
Each sequence owns a seeded ``torch.Generator``, so a seeded answer does not depend on what else was
in the batch.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import torch
from tokenizers.decoders import DecodeStream
from transformers import PreTrainedTokenizerBase
from transformers.generation.logits_process import LogitsProcessor, TemperatureLogitsWarper, TopPLogitsWarper

from .grounding import AnswerWriter

if TYPE_CHECKING:
    from .drivepi import DrivePI, PrefixState

DEFAULT_PLAN_SEED = 0  # the plan a request gets without a seed: the trajectory route's, its answers' and the BEV's
# Finish reasons, named as TGI names them (the stream format is TGI's).
FINISH_EOS, FINISH_STOP, FINISH_LENGTH = "eos_token", "stop_sequence", "length"


@dataclass(frozen=True)
class SamplingParams:
    """How to pick tokens for one answer; ``temperature == 0`` is greedy.

    Example::

        SamplingParams(max_new_tokens=32, temperature=0.7, top_p=0.9, seed=1, stop=("\\n",))
    """

    max_new_tokens: int = 64
    temperature: float = 0.0
    top_p: float = 1.0
    seed: int | None = None
    stop: tuple[str, ...] = ()
    # As vLLM's: generate all max_new_tokens even past the end-of-answer token (benchmarks, load tests).
    ignore_eos: bool = False

    def __post_init__(self) -> None:
        # Types first: comparing a str or None would raise TypeError instead of naming the field.
        if isinstance(self.max_new_tokens, bool) or not isinstance(self.max_new_tokens, int):
            raise ValueError("max_new_tokens: must be an integer")
        for name, value in (("temperature", self.temperature), ("top_p", self.top_p)):
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"{name}: must be a number")
        if self.seed is not None and (isinstance(self.seed, bool) or not isinstance(self.seed, int)):
            raise ValueError("seed: must be an integer")
        if not isinstance(self.stop, tuple) or not all(isinstance(s, str) for s in self.stop):
            raise ValueError("stop: must be a tuple of strings")
        if not 1 <= self.max_new_tokens <= 4096:
            raise ValueError("max_new_tokens: must be between 1 and 4096")
        if not 0.0 <= self.temperature <= 10.0:
            raise ValueError("temperature: must be between 0 and 10")
        if not 0.0 < self.top_p <= 1.0:
            raise ValueError("top_p: must be in (0, 1]")
        if self.seed is not None and not 0 <= self.seed < 2**63:
            raise ValueError("seed: must be a non-negative 64-bit integer")
        if len(self.stop) > 8 or any(not s or len(s) > 64 for s in self.stop):
            raise ValueError("stop: at most 8 non-empty strings of at most 64 characters")

    @property
    def is_greedy(self) -> bool:
        return self.temperature == 0.0


class TokenSampler:
    """Picks the next token of one sequence from its logits [V], using transformers' warpers."""

    def __init__(self, params: SamplingParams) -> None:
        self.params = params
        self.warpers: list[LogitsProcessor] = []
        if not params.is_greedy:
            self.warpers.append(TemperatureLogitsWarper(float(params.temperature)))  # it refuses an int
            if params.top_p < 1.0:
                self.warpers.append(TopPLogitsWarper(params.top_p))
        self.generator = torch.Generator()
        if params.seed is not None:
            self.generator.manual_seed(params.seed)
        else:
            self.generator.seed()

    def sample(self, logits: torch.Tensor) -> int:
        if self.params.is_greedy:
            return int(logits.argmax())
        return self.draw(self.probabilities(logits[None])[0], logits)

    def probabilities(self, logits: torch.Tensor) -> torch.Tensor:
        """Warped probabilities [N, V] of rows ``logits`` [N, V] that share this sampler's parameters."""
        scores = logits.float().cpu()
        for warper in self.warpers:
            scores = warper(None, scores)
        return scores.softmax(dim=-1)

    def draw(self, probs: torch.Tensor, logits: torch.Tensor) -> int:
        """One token from ``probs`` [V] with this sequence's generator."""
        if not torch.isfinite(probs).all() and not torch.isnan(logits).any():
            # A tiny temperature overflows logits / T to inf (and inf - inf is NaN): its limit is greedy. Masked
            # logits (-inf: the vocabulary's padding rows, a choice's closed options) are no reason to fail.
            return int(logits.argmax())
        return int(torch.multinomial(probs, 1, generator=self.generator))


def sample_rows(samplers: Sequence[TokenSampler], logits: torch.Tensor) -> list[int]:
    """One token per row of ``logits`` [B, V], row r by ``samplers[r]``, as ``samplers[r].sample(logits[r])`` gives.

    Vectorised where rows share the work: one argmax for every greedy row, one warp and softmax per group
    of rows with the same temperature and top-p; each sampled row still draws with its own generator,
    so a seeded answer does not depend on its batch.
    """
    tokens = logits.argmax(dim=-1).tolist()
    groups: dict[tuple[float, float], list[int]] = {}
    for row, sampler in enumerate(samplers):
        if not sampler.params.is_greedy:
            groups.setdefault((sampler.params.temperature, sampler.params.top_p), []).append(row)
    for rows in groups.values():
        probs = samplers[rows[0]].probabilities(logits[rows])
        for row, row_probs in zip(rows, probs):
            tokens[row] = samplers[row].draw(row_probs, logits[row])
    return tokens


@dataclass
class SequenceText:
    """Incremental detokenisation and stop conditions for one sequence.

    ``add(token)`` returns the text the token completes ("" while a multi-byte character is still
    partial) and sets ``finish_reason`` when the sequence must end.
    """

    tokenizer: PreTrainedTokenizerBase
    params: SamplingParams
    stop_token_ids: frozenset[int]
    token_ids: list[int] = field(default_factory=list)
    text: str = ""
    finish_reason: str | None = None

    def __post_init__(self) -> None:
        self._stream = DecodeStream(skip_special_tokens=True)

    def add(self, token: int) -> str:
        if token in self.stop_token_ids and not self.params.ignore_eos:
            self.finish_reason = FINISH_EOS
            return ""
        self.token_ids.append(token)
        piece = self._stream.step(self.tokenizer.backend_tokenizer, token) or ""
        self.text += piece
        for stop in self.params.stop:
            cut = self.text.find(stop)
            if cut >= 0:
                self.text = self.text[:cut]  # the stop string itself is not part of the answer
                self.finish_reason = FINISH_STOP
                break
        if self.finish_reason is None and len(self.token_ids) >= self.params.max_new_tokens:
            self.finish_reason = FINISH_LENGTH
        return piece


@dataclass
class GenerationResult:
    text: str
    token_ids: list[int]
    finish_reason: str
    prompt_tokens: int

    @property
    def generated_tokens(self) -> int:
        return len(self.token_ids)


def plan_seed(params: SamplingParams) -> int:
    """The plan seed an answer reads: the request's seed, else the trajectory route's default."""
    return params.seed if params.seed is not None else DEFAULT_PLAN_SEED


@torch.no_grad()
def generate(model: DrivePI, prefix: PrefixState, question: str, params: SamplingParams = SamplingParams(),
             on_token: Callable[[int, str], None] | None = None) -> GenerationResult:
    """The reference one-sequence generator: continues from a copy of one scene's prefix KV.

    The batching engine must give the same tokens for the same request (tests/service/test_engine_answers.py).
    """
    if prefix.batch_size != 1:
        raise ValueError("generate() takes the prefix of a single scene; see PrefixState.select")
    layout, tokenizer = model.layout, model.tokenizer
    if layout is None or tokenizer is None:
        raise ValueError("the model has no tokenizer: load it with from_pretrained or build_model")
    question_ids = layout.question_ids(question)
    limit = model.context_length
    if prefix.length + len(question_ids) + params.max_new_tokens > limit:
        raise ValueError(f"question: too long ({len(question_ids)} tokens) for the {limit}-token context")
    cache = prefix.cache()
    logits, facts = model.start_answer(prefix, question_ids, cache, plan_seed(params))
    text = SequenceText(tokenizer, params, layout.stop_ids)
    sampler = TokenSampler(params)
    writer = AnswerWriter(tokenizer, facts.row(0), describe=lambda: model.describe_scene(prefix))
    while True:
        token = writer.next(sampler, logits)
        piece = text.add(token)
        writer.observe(text.text)
        if on_token is not None and text.finish_reason != FINISH_EOS:
            on_token(token, piece)
        if text.finish_reason is not None:
            break
        logits = model.decode_tokens(torch.tensor([[token]], device=model.device), cache, context=facts.context)[0]
    return GenerationResult(text.text, text.token_ids, text.finish_reason, prefix.length + len(question_ids))
