"""The tiny preset's tokenizer: digits, special tokens, <OCC> in decoded text, the chat layout."""

from __future__ import annotations

import pytest

from drivepi.model import prompts
from drivepi.model.checkpoint import DEFAULT_DIR
from drivepi.model.tokenizer import load_tokenizer, stop_token_ids, template_corpus, train_tokenizer

SPECIAL = (prompts.IM_START, prompts.IM_END, prompts.END_OF_TEXT, prompts.VISION_TOKEN)


@pytest.fixture(scope="module")
def tokenizer():
    """The shipped tokenizer of the embedded default model."""
    return load_tokenizer(DEFAULT_DIR)


def pieces(tokenizer, text: str) -> list[str]:
    return [tokenizer.decode([i]) for i in tokenizer(text, add_special_tokens=False).input_ids]


def test_shipped_tokenizer_loads(tokenizer, model):
    assert len(tokenizer) <= model.config.text_config.vocab_size
    assert tokenizer.eos_token == prompts.IM_END and tokenizer.pad_token == prompts.END_OF_TEXT
    assert len(model.tokenizer) == len(tokenizer)


def test_special_tokens_exist(tokenizer):
    ids = [tokenizer.convert_tokens_to_ids(t) for t in prompts.SPECIAL_TOKENS]
    assert None not in ids and tokenizer.unk_token_id not in ids
    assert len(set(ids)) == len(ids)
    for token, token_id in zip(prompts.SPECIAL_TOKENS, ids):
        assert tokenizer(token, add_special_tokens=False).input_ids == [token_id], token
    # The chat markers and <|vision|> are special; <OCC>/</OCC> are plain added tokens.
    assert set(SPECIAL) <= set(tokenizer.all_special_tokens)
    assert not {prompts.OCC_OPEN, prompts.OCC_CLOSE} & set(tokenizer.all_special_tokens)
    assert stop_token_ids(tokenizer) == {tokenizer.convert_tokens_to_ids(t) for t in (prompts.IM_END, prompts.END_OF_TEXT)}


@pytest.mark.parametrize("text", ["1234567890", "<OCC>(83, 99, 5)</OCC>", "{vx: -12.06, vy: 0.10}", "x2024y"])
def test_digits_split_one_per_token(tokenizer, text):
    split = pieces(tokenizer, text)
    digits = [p for p in split if any(c.isdigit() for c in p)]
    assert digits == [c for c in text if c.isdigit()]


def test_occ_kept_in_decoded_text(tokenizer):
    answer = "The car at " + prompts.format_position(83, 99, 5) + " moves."
    ids = tokenizer(prompts.VISION_TOKEN + answer + prompts.IM_END, add_special_tokens=False).input_ids
    assert tokenizer.decode(ids, skip_special_tokens=True) == answer
    assert prompts.parse_positions(tokenizer.decode(ids, skip_special_tokens=True)) == [(83, 99, 5)]


@pytest.mark.parametrize("text", [
    prompts.format_class(0, 3.456, -0.06),
    prompts.format_trajectory([(3.42, -0.03)] * 6),
    prompts.CLASS_QUESTION.format(pos=prompts.format_position(0, 199, 15)),
    "Turn left.",
])
def test_data_engine_text_round_trips(tokenizer, text):
    ids = tokenizer(text, add_special_tokens=False).input_ids
    assert tokenizer.decode(ids, skip_special_tokens=True) == text


def test_chat_template_matches_the_model_prompt(tokenizer, model):
    question = prompts.ACTION_QUESTION
    n = model.config.num_scene_tokens
    messages = [
        {"role": "system", "content": prompts.SYSTEM_PREAMBLE},
        {"role": "user", "content": prompts.VISION_TOKEN * n + "\n" + question},
    ]
    rendered = tokenizer.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
    assert rendered.startswith(prompts.IM_START + "system\n") and rendered.endswith(prompts.IM_START + "assistant\n")
    assert rendered == prompts.chat_prefix(n) + prompts.chat_question(question)
    # The model tokenises the cached prefix and the question apart; the ids must equal the whole prompt's.
    whole = tokenizer(rendered, add_special_tokens=False).input_ids
    assert model.layout.prefix_ids.tolist() + model.layout.question_ids(question) == whole


def test_train_tokenizer_is_deterministic():
    a = train_tokenizer(vocab_size=400, corpus=template_corpus(num_lines=300))
    b = train_tokenizer(vocab_size=400, corpus=template_corpus(num_lines=300))
    assert a.get_vocab() == b.get_vocab()
    assert len(a) <= 400
    assert pieces(a, "(183, 7)") == ["(", "1", "8", "3", ",", " ", "7", ")"]
    assert a(prompts.OCC_OPEN, add_special_tokens=False).input_ids == [a.convert_tokens_to_ids(prompts.OCC_OPEN)]
