"""Request models of the routes that take a body: one sampling model with one set of limits, shared by
``POST /v1/scenes/{id}/answer``, ``POST /v1/infer`` and chat completions (DESIGN §4).

Strict: a JSON or msgpack value of the wrong type is a 422 naming the field, never coerced (``"5"`` is
not 5, ``0`` is not ``false``) and never passed on to fail deeper down as a 500.

Example::

    body = AnswerRequest.model_validate({"question": "What is the safe action of the ego car?", "top_p": 0.9})
    params = body.sampling_params()      # the engine's SamplingParams
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

from drivepi.model.generation import SamplingParams

MAX_NEW_TOKENS = 1024
MAX_STOP_STRINGS, MAX_STOP_CHARS = 8, 64
MAX_TRAJECTORY_SAMPLES = 64


def _utf8(text: str) -> str:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:  # a lone surrogate (JSON "\ud800") has no UTF-8 form: no tokenizer takes it
        raise ValueError("must be valid Unicode (it holds a lone surrogate)") from None
    return text


Text = Annotated[str, AfterValidator(_utf8)]
Question = Annotated[Text, Field(min_length=1, description="the question, e.g. 'What is the safe action of the ego car?'")]
StopString = Annotated[Text, Field(min_length=1, max_length=MAX_STOP_CHARS)]


class Sampling(BaseModel):
    """How an answer's tokens are picked; every route that answers takes these fields with these limits."""

    model_config = ConfigDict(extra="forbid", strict=True)

    max_new_tokens: int = Field(64, ge=1, le=MAX_NEW_TOKENS, description="longest answer in tokens")
    temperature: float = Field(0.0, ge=0.0, le=2.0, allow_inf_nan=False, description="0 is greedy")
    top_p: float = Field(1.0, gt=0.0, le=1.0, allow_inf_nan=False)
    seed: int | None = Field(None, ge=0, lt=2**63, description="makes sampling reproducible")
    stop: list[StopString] = Field(default_factory=list, max_length=MAX_STOP_STRINGS,
                                   description="strings that end the answer")
    ignore_eos: bool = Field(False, description="generate all max_new_tokens, past the end of the answer (as vLLM's)")

    def sampling_params(self) -> SamplingParams:
        return SamplingParams(self.max_new_tokens, self.temperature, self.top_p, self.seed, tuple(self.stop),
                              self.ignore_eos)


class AnswerRequest(Sampling):
    """``POST /v1/scenes/{id}/answer``: a question about a stored scene."""

    question: Question
    stream: bool = Field(False, description="stream tokens as server-sent events")


class InferRequest(Sampling):
    """``POST /v1/infer`` (a msgpack map): the scene inline, every head, and an answer if a question is asked.

    ``seed`` seeds both the trajectory samples and the answer's sampling.
    """

    scene: bytes = Field(description="the bytes of a drivepi.scene/1 body")
    question: Question | None = None
    encoding: Literal["sparse", "dense"] = "sparse"
    flow: bool = True
    samples: int = Field(1, ge=1, le=MAX_TRAJECTORY_SAMPLES, description="trajectory samples to draw")
