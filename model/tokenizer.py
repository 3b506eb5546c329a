"""Tokenizers for DrivePI: a byte-level BPE for the tiny preset, or a Qwen2.5 tokenizer plus our tokens.

The tiny tokenizer is trained with `tokenizers` on a corpus written from the data engine's templates;
like Qwen2 it splits digits one per token, so grid indices and velocities are read digit by digit.
``<OCC>``/``</OCC>`` are ordinary added tokens (kept in decoded text); the chat markers and
``<|vision|>`` are special (dropped when decoding with ``skip_special_tokens``).
"""

from __future__ import annotations

import random
from collections.abc import Iterator
from pathlib import Path

from tokenizers import AddedToken, Regex, Tokenizer, decoders, models, pre_tokenizers, trainers
from transformers import AutoTokenizer, PreTrainedTokenizerBase, PreTrainedTokenizerFast

from drivepi.clients.wire import CLASSES, GRID_SHAPE

from . import prompts

# Qwen2's pre-tokenizer pattern: words, single digits (\p{N} without +), punctuation runs, spaces.
_QWEN2_SPLIT = (
    r"(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*|\s*[\r\n]+|\s+(?!\S)|\s+"
)

CHAT_TEMPLATE = (
    "{% for message in messages %}"
    "{{ '<|im_start|>' + message['role'] + '\n' + message['content'] + '<|im_end|>' + '\n' }}"
    "{% endfor %}"
    "{% if add_generation_prompt %}{{ '<|im_start|>assistant\n' }}{% endif %}"
)

_SPECIAL = (prompts.END_OF_TEXT, prompts.IM_START, prompts.IM_END, prompts.VISION_TOKEN)
_PLAIN_ADDED = (prompts.OCC_OPEN, prompts.OCC_CLOSE)


def template_corpus(num_lines: int = 20_000, seed: int = 0) -> Iterator[str]:
    """Lines shaped like the data engine's questions and answers, for training the tiny BPE."""
    rng = random.Random(seed)
    words = (
        "the ego car is driving on a road with an intersection ahead; there is a parked moving stopped "
        "vehicle in front behind on the left right side of lane sidewalk crossing near far at metres "
        "and no objects around it, several two three four many waiting turning approaching"
    ).split()
    names = [c.replace("_", " ") for c in CLASSES] + list(CLASSES)
    yield prompts.SYSTEM_PREAMBLE
    for _ in range(num_lines):
        pos = prompts.format_position(*(rng.randrange(n) for n in GRID_SHAPE))
        kind = rng.randrange(6)
        if kind == 0:
            yield prompts.STATUS_QUESTION.format(pos=pos) + " " + prompts.format_status(rng.random() < 0.5)
        elif kind == 1:
            label = rng.randrange(len(CLASSES))
            answer = prompts.format_class(label, rng.uniform(-15, 15), rng.uniform(-15, 15))
            yield prompts.CLASS_QUESTION.format(pos=pos) + " " + answer
        elif kind == 2:
            yield prompts.ACTION_QUESTION + " " + rng.choice(prompts.ACTIONS)
        elif kind == 3:
            steps = [(rng.uniform(0, 8), rng.uniform(-1, 1)) for _ in range(6)]
            yield prompts.TRAJECTORY_QUESTION + " " + prompts.format_trajectory(steps)
        else:
            sentence = [rng.choice(words if rng.random() < 0.8 else names) for _ in range(rng.randint(6, 20))]
            yield prompts.CAPTION_QUESTION + " " + " ".join(sentence).capitalize() + "."


def train_tokenizer(vocab_size: int = 1024, corpus: Iterator[str] | None = None) -> PreTrainedTokenizerFast:
    """Train the tiny preset's byte-level BPE (deterministic for a given corpus)."""
    tokenizer = Tokenizer(models.BPE())
    tokenizer.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(_QWEN2_SPLIT), behavior="isolated"),
        pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
    ])
    tokenizer.decoder = decoders.ByteLevel()
    special = [AddedToken(t, special=True, normalized=False) for t in _SPECIAL]
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size - len(_PLAIN_ADDED),
        special_tokens=special,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tokenizer.train_from_iterator(corpus if corpus is not None else template_corpus(), trainer=trainer)
    tokenizer.add_tokens([AddedToken(t, special=False, normalized=False) for t in _PLAIN_ADDED])
    return _wrap(tokenizer)


def _wrap(tokenizer: Tokenizer) -> PreTrainedTokenizerFast:
    return PreTrainedTokenizerFast(
        tokenizer_object=tokenizer,
        bos_token=None,
        eos_token=prompts.IM_END,
        pad_token=prompts.END_OF_TEXT,
        additional_special_tokens=[prompts.IM_START, prompts.VISION_TOKEN],
        chat_template=CHAT_TEMPLATE,
        model_max_length=32768,
    )


def add_drivepi_tokens(tokenizer: PreTrainedTokenizerBase) -> PreTrainedTokenizerBase:
    """Give a Qwen2.5 tokenizer the tokens DrivePI needs (it already has the chat markers)."""
    tokenizer.add_special_tokens(
        {"additional_special_tokens": [prompts.VISION_TOKEN]}, replace_extra_special_tokens=False
    )
    tokenizer.add_tokens([AddedToken(t, special=False, normalized=False) for t in _PLAIN_ADDED])
    if tokenizer.pad_token is None:
        tokenizer.pad_token = prompts.END_OF_TEXT
    return tokenizer


def load_tokenizer(path: str | Path) -> PreTrainedTokenizerBase:
    """A tokenizer from a local directory only (never the hub)."""
    return AutoTokenizer.from_pretrained(str(path), local_files_only=True)


def stop_token_ids(tokenizer: PreTrainedTokenizerBase) -> set[int]:
    """Token ids that end an answer: the end of the assistant turn, or of the text."""
    ids = {tokenizer.convert_tokens_to_ids(t) for t in (prompts.IM_END, prompts.END_OF_TEXT)}
    return {i for i in ids if i is not None and i != tokenizer.unk_token_id}
