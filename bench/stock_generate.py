"""DrivePI's LLM as a stock transformers model, continuing a cached scene prefix with ``generate()``: what the
baselines in bench/engine.py (sequential) and bench/static_batching.py (static batches) run.

Kept apart from both so that the baselines import only the model, not the serving engine.
"""

from __future__ import annotations

import contextlib

import torch
from transformers import DynamicCache, Qwen2ForCausalLM
from transformers.generation.streamers import BaseStreamer

from drivepi.model import DrivePI
from drivepi.model.drivepi import PrefixState, plan_noise
from drivepi.model.generation import DEFAULT_PLAN_SEED


def transformers_llm(model: DrivePI) -> Qwen2ForCausalLM:
    """A stock ``Qwen2ForCausalLM`` around DrivePI's own LLM and LM head (the same modules, so the text
    adapter's hooks run in it too)."""
    llm = Qwen2ForCausalLM(model.config.text_config)
    llm.model, llm.lm_head = model.llm, model.lm_head
    return llm.to(model.device, model.dtype).eval()


def question_embeddings(model: DrivePI, prefix: PrefixState, question: str) -> torch.Tensor:
    """The grounded embeddings [1, L, C_l] of a question (and the answer's opening) about one cached scene,
    as DrivePI feeds them to its LLM: what a stock ``generate()`` continues the prefix cache with."""
    question_ids = model.layout.question_ids(question)
    slots = torch.tensor([len(question_ids) - 1], device=model.device)
    embeds, _ = model.text_embeddings(torch.tensor([question_ids], device=model.device), model.head_inputs(prefix),
                                      slots, plan_noise(DEFAULT_PLAN_SEED, 1))
    return embeds


def continue_prefix(model: DrivePI, llm: Qwen2ForCausalLM, embeds: torch.Tensor, cache: DynamicCache,
                    mask: torch.Tensor, max_new_tokens: int, streamer: BaseStreamer | None = None) -> torch.Tensor:
    """Greedy ``generate()`` of exactly ``max_new_tokens`` (no end-of-sequence stop) past a prefix ``cache``.

    ``embeds`` [B, T + L, C_l] covers the whole sequence; generate() feeds only the part past its cache, so
    the first T (the prefix) are placeholders that are never read. Returns the new ids [B, max_new_tokens]
    (with inputs_embeds only the generated ids come back).
    """
    with model.text_adapter.active() if model.text_adapter is not None else contextlib.nullcontext():
        return llm.generate(inputs_embeds=embeds, past_key_values=cache, attention_mask=mask,
                            max_new_tokens=max_new_tokens, do_sample=False, pad_token_id=0, eos_token_id=None,
                            streamer=streamer)
