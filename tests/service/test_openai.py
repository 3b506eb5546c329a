"""The OpenAI-compatible endpoints with the real ``openai`` package against one real server (API key on).

Greedy answers through ``/v1/chat/completions`` must be the text ``/v1/scenes/{id}/answer`` gives for the
same question, streamed or not; errors keep the service's error shape and status codes.
"""

from __future__ import annotations

import json

import httpx
import openai
import pytest
from support import ServerProcess, error_of, lidar_scene, upload

KEY = "test-openai-key"
AUTH = {"Authorization": f"Bearer {KEY}"}
QUESTION = "What is the safe action of the ego car?"
CAPTION = "Describe the driving scene."


@pytest.fixture(scope="module")
def server():
    with ServerProcess("--no-warmup", "--api-key", KEY) as process:
        yield process


@pytest.fixture(scope="module")
def http(server):
    with server.client(headers=AUTH) as client:
        yield client


@pytest.fixture(scope="module")
def llm(server):
    with openai.OpenAI(base_url=server.url + "/v1", api_key=KEY, max_retries=0) as client:
        yield client


@pytest.fixture(scope="module")
def scene(http) -> str:
    return upload(http, lidar_scene(7100))


@pytest.fixture(scope="module")
def model_id(llm) -> str:
    return llm.models.list().data[0].id


def native(http, sid: str, question: str, **params) -> dict:
    response = http.post(f"/v1/scenes/{sid}/answer", json={"question": question, **params})
    assert response.status_code == 200, response.text
    return response.json()


def test_models_list_is_openai_shaped_and_keeps_the_card(llm, http):
    models = llm.models.list().data
    assert len(models) == 1
    entry = models[0]
    assert entry.id == "drivepi-tiny" and entry.object == "model" and entry.owned_by == "drivepi"
    assert isinstance(entry.created, int) and entry.created > 1_700_000_000
    card = http.get("/v1/models").json()["data"][0]
    assert card["preset"] == "tiny" and card["grid"]["shape"] == [200, 200, 16] and "trained" in card


def test_greedy_answer_equals_the_native_answer(llm, http, scene, model_id):
    for question, max_tokens in ((QUESTION, 12), (CAPTION, 20)):
        want = native(http, scene, question, max_new_tokens=max_tokens)
        reply = llm.chat.completions.create(model=model_id, messages=[{"role": "user", "content": question}],
                                            max_tokens=max_tokens, extra_body={"scene_id": scene})
        assert reply.object == "chat.completion" and reply.model == model_id and reply.id.startswith("chatcmpl-")
        choice = reply.choices[0]
        assert choice.message.role == "assistant" and choice.message.content == want["text"]
        assert choice.finish_reason == {"length": "length"}.get(want["finish_reason"], "stop")
        assert reply.usage.prompt_tokens == want["usage"]["prompt_tokens"]
        assert reply.usage.completion_tokens == want["usage"]["completion_tokens"]
        assert reply.usage.total_tokens == want["usage"]["total_tokens"]


def test_streamed_answer_equals_the_native_answer(llm, http, scene, model_id):
    want = native(http, scene, CAPTION, max_new_tokens=16)
    chunks = list(llm.chat.completions.create(
        model=model_id, messages=[{"role": "user", "content": CAPTION}], max_completion_tokens=16, stream=True,
        stream_options={"include_usage": True}, extra_body={"scene_id": scene}))
    assert all(chunk.object == "chat.completion.chunk" and chunk.id == chunks[0].id for chunk in chunks)
    assert chunks[0].choices[0].delta.role == "assistant"
    text = "".join(chunk.choices[0].delta.content or "" for chunk in chunks if chunk.choices)
    assert text == want["text"]
    assert len([c for c in chunks if c.choices and c.choices[0].delta.content]) >= 2  # token by token, not one blob
    finishes = [chunk.choices[0].finish_reason for chunk in chunks if chunk.choices and chunk.choices[0].finish_reason]
    assert finishes == [{"length": "length"}.get(want["finish_reason"], "stop")]
    assert chunks[-1].choices == [] and chunks[-1].usage.completion_tokens == want["usage"]["completion_tokens"]


def test_stream_ends_with_done_and_stop_strings_are_not_streamed(http, scene):
    full = native(http, scene, CAPTION, max_new_tokens=24)["text"]
    cut = next(i for i in range(1, len(full) - 2) if full[i:i + 2].strip() and full.find(full[i:i + 2]) == i)
    stop = full[cut:cut + 2]
    want = native(http, scene, CAPTION, max_new_tokens=24, stop=[stop])
    assert want["text"] == full[:cut] and want["finish_reason"] == "stop_sequence"
    body = {"messages": [{"role": "user", "content": CAPTION}], "scene_id": scene, "max_tokens": 24, "stop": stop,
            "stream": True}
    with http.stream("POST", "/v1/chat/completions", json=body) as response:
        assert response.status_code == 200 and response.headers["content-type"].startswith("text/event-stream")
        data = [line[len("data: "):] for line in response.iter_lines() if line.startswith("data: ")]
    assert data[-1] == "[DONE]"
    chunks = [json.loads(item) for item in data[:-1]]
    assert "".join(c["choices"][0]["delta"].get("content", "") for c in chunks) == want["text"]
    assert chunks[-1]["choices"][0]["finish_reason"] == "stop"
    reply = http.post("/v1/chat/completions", json={**body, "stream": False}).json()
    assert reply["choices"][0]["message"]["content"] == want["text"]


def test_scene_named_in_content_parts(llm, http, scene, model_id):
    want = native(http, scene, QUESTION, max_new_tokens=8)["text"]
    history = [{"role": "system", "content": "You are a careful driver."},
               {"role": "user", "content": "Hello"}, {"role": "assistant", "content": "Hi."}]
    for part in ({"type": "scene", "scene_id": scene}, {"type": "image_url", "image_url": {"url": f"drivepi://scenes/{scene}"}}):
        reply = llm.chat.completions.create(
            model=model_id, max_tokens=8,
            messages=[*history, {"role": "user", "content": [part, {"type": "text", "text": QUESTION}]}])
        assert reply.choices[0].message.content == want  # earlier turns are not part of the prompt


def test_bad_requests_name_the_field(http, scene):
    def post(**body) -> httpx.Response:
        return http.post("/v1/chat/completions", json={"messages": [{"role": "user", "content": QUESTION}], **body})

    error_of(post(), 422, "scene_id")
    error_of(post(scene_id=scene, max_tokens=5000), 422, "max_tokens")
    error_of(post(scene_id=scene, max_completion_tokens=0), 422, "max_completion_tokens")
    error_of(post(scene_id=scene, temperature=-1), 422, "temperature")
    error_of(post(scene_id=scene, n=2), 422, "n")
    error_of(post(scene_id=scene, frequency_penalty=0.5), 422, "frequency_penalty")  # refused, not ignored
    error_of(post(scene_id=scene, messages=[{"role": "system", "content": "hi"}]), 422, "messages")
    error_of(post(messages=[{"role": "user", "content": [
        {"type": "image_url", "image_url": {"url": "https://example.com/cam.jpg"}}, {"type": "text", "text": "Hi"}]}]),
        422, "messages[0].content[0].image_url.url")
    other = "0" * 64
    error_of(post(scene_id=scene, messages=[{"role": "user", "content": [
        {"type": "scene", "scene_id": other}, {"type": "text", "text": QUESTION}]}]), 422, other)
    assert error_of(post(scene_id=other), 404)["type"] == "scene_not_found"
    assert error_of(post(scene_id=other, stream=True), 404)["type"] == "scene_not_found"  # before the stream starts
    # One model is served, so any name asks for it (Hugging Face's InferenceClient sends "dummy"), as in vLLM.
    reply = post(scene_id=scene, model="dummy", max_tokens=1)
    assert reply.status_code == 200 and reply.json()["model"] == "drivepi-tiny"


def test_openai_package_sees_our_errors(server, scene, model_id):
    with openai.OpenAI(base_url=server.url + "/v1", api_key="wrong", max_retries=0) as stranger:
        with pytest.raises(openai.AuthenticationError):
            stranger.models.list()
    with openai.OpenAI(base_url=server.url + "/v1", api_key=KEY, max_retries=0) as client:
        with pytest.raises(openai.NotFoundError) as missing:
            client.chat.completions.create(model=model_id, messages=[{"role": "user", "content": QUESTION}],
                                           extra_body={"scene_id": "f" * 64})
        # The package reads our error shape: its type and message (naming the scene) come through.
        assert missing.value.type == "scene_not_found" and "f" * 64 in missing.value.message
        with pytest.raises(openai.UnprocessableEntityError) as invalid:
            client.chat.completions.create(model=model_id, messages=[{"role": "user", "content": QUESTION}],
                                           top_p=0, extra_body={"scene_id": scene})
        assert invalid.value.type == "invalid_parameter" and "top_p" in invalid.value.message
