"""Python clients for DrivePI Serve: :class:`Client` (sync) and :class:`AsyncClient`, httpx underneath.

Both have the same verbs (``upload_scene``, ``world_scene``, ``answer``, ``stream_answer``, ``chat``,
``occupancy``, ``trajectory``, ``bev_png``, ``infer``, ``models``, ``health``, ``wait_ready``), retry
429/503 with backoff, honouring ``Retry-After``, and recover a scene transparently on 404: an upload
is sent again (ids are content hashes, so any replica can rebuild a scene it lost or never had) and
a world scene is generated again from its seed. Every request about a scene carries its id in the
path or in ``X-DrivePI-Scene-Id``, so a proxy hashing on it (docs/deploy.md) sends it to one replica.

Example::

    from drivepi.clients import Client

    with Client("http://localhost:8000") as client:
        sid = client.upload_scene(scene)             # or client.world_scene(seed=3)
        print(client.answer(sid, "What is the safe action of the ego car?"))
        for token in client.stream_answer(sid, "Describe the driving scene."):
            print(token, end="", flush=True)
        grid = client.occupancy(sid).labels          # uint8 [200, 200, 16]
        plan = client.trajectory(sid).waypoints      # [6, 2] m, the plan the BEV picture draws
"""

from __future__ import annotations

import asyncio
import json
import random
import time
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass
from typing import Any

import httpx
import msgpack

from .wire import Occupancy, Scene, Trajectory, decode_occupancy, encode_scene, scene_id

MSGPACK = "application/msgpack"
RETRY_STATUSES = (429, 503)
# Sent with every scene body, so a proxy hashing on the scene id (deploy/nginx/scene-affinity.conf)
# routes an upload, or a re-upload after a 404, to the replica that will be asked about the scene.
SCENE_ID_HEADER = "X-DrivePI-Scene-Id"


class DrivePIError(Exception):
    """An error answer from the server: ``status``, ``type`` and the server's message."""

    def __init__(self, status: int, type_: str, message: str) -> None:
        super().__init__(f"{status} {type_}: {message}")
        self.status, self.type, self.message = status, type_, message


@dataclass
class Answer:
    text: str
    finish_reason: str
    usage: dict[str, int]


@dataclass
class InferResult:
    scene_id: str
    occupancy: Occupancy
    trajectory: Trajectory
    answer: Answer | None


def _raise_for(response: httpx.Response) -> None:
    if response.is_success:
        return
    try:
        error = response.json()["error"]
        raise DrivePIError(response.status_code, error["type"], error["message"])
    except (ValueError, KeyError, TypeError):
        raise DrivePIError(response.status_code, "http_error", response.text[:200]) from None


def _retry_delay(response: httpx.Response, attempt: int, backoff: float) -> float:
    header = response.headers.get("retry-after")
    if header is not None and header.replace(".", "", 1).isdigit():
        return float(header)
    return backoff * (2**attempt) * (0.5 + random.random())


def _answer_body(question: str, stream: bool, params: dict[str, Any]) -> dict[str, Any]:
    return {"question": question, "stream": stream, **{k: v for k, v in params.items() if v is not None}}


def _chat_body(sid: str, messages: str | list[dict[str, Any]], params: dict[str, Any]) -> dict[str, Any]:
    if isinstance(messages, str):
        messages = [{"role": "user", "content": messages}]
    return {"messages": messages, "scene_id": sid, **{k: v for k, v in params.items() if v is not None}}


def _scene_headers(sid: str) -> dict[str, str]:
    return {"content-type": MSGPACK, SCENE_ID_HEADER: sid}


def _sse_data(line: str) -> dict[str, Any] | None:
    if not line.startswith("data:"):
        return None
    event = json.loads(line[5:].strip())
    if "error" in event:
        raise DrivePIError(200, event.get("error_type", "stream_error"), event["error"])
    return event


def _infer_result(content: bytes) -> InferResult:
    body = msgpack.unpackb(content, raw=False)
    answer = body.get("answer")
    return InferResult(
        scene_id=body["scene_id"],
        occupancy=decode_occupancy(body["occupancy"]),
        trajectory=Trajectory.from_json(body["trajectory"]),
        answer=Answer(answer["text"], answer["finish_reason"], answer["usage"]) if answer else None,
    )


def _trajectory_params(samples: int, seed: int | None) -> dict[str, int]:
    return {"samples": samples, **({"seed": seed} if seed is not None else {})}


def _bev_params(z_min: float | None, z_max: float | None) -> dict[str, float]:
    return {key: value for key, value in (("z_min", z_min), ("z_max", z_max)) if value is not None}


def _infer_request(body: bytes, question: str | None, params: dict[str, Any]) -> bytes:
    request = {"scene": body, **({"question": question} if question else {}), **params}
    return msgpack.packb(request, use_bin_type=True)


class _Base:
    def __init__(self, base_url: str, api_key: str | None, max_retries: int, backoff: float) -> None:
        self.base_url = base_url.rstrip("/")
        self.headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.max_retries, self.backoff = max_retries, backoff
        self._scenes: dict[str, bytes] = {}  # what we uploaded, to re-upload on 404
        self._world_seeds: dict[str, int] = {}  # world scenes we made, to make again on 404

    def _scene_body(self, scene: Scene | bytes) -> tuple[str, bytes]:
        body = scene if isinstance(scene, bytes) else encode_scene(scene)
        sid = scene_id(body)
        self._scenes[sid] = body
        return sid, body

    def _rebuild(self, sid: str | None) -> tuple[str, dict[str, Any]] | None:
        """The request that puts a lost scene back on the replica its id routes to, if we can."""
        if sid in self._scenes:
            return "/v1/scenes", {"content": self._scenes[sid], "headers": _scene_headers(sid)}
        if sid in self._world_seeds:
            return "/v1/world/scenes", {"json": {"seed": self._world_seeds[sid]}, "headers": {SCENE_ID_HEADER: sid}}
        return None


class Client(_Base):
    """Synchronous client (see the module docstring)."""

    def __init__(self, base_url: str = "http://127.0.0.1:8000", api_key: str | None = None, timeout: float = 60.0,
                 max_retries: int = 3, backoff: float = 0.25) -> None:
        super().__init__(base_url, api_key, max_retries, backoff)
        self._http = httpx.Client(base_url=self.base_url, headers=self.headers, timeout=timeout)

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _recover(self, response: httpx.Response, sid: str | None, attempt: int) -> bool:
        """Rebuild a lost scene or wait out a 429/503; True when the request is worth sending again."""
        if attempt >= self.max_retries:
            return False
        rebuild = self._rebuild(sid) if response.status_code == 404 else None
        if rebuild is not None:
            self._request("POST", rebuild[0], **rebuild[1])
            return True
        if response.status_code in RETRY_STATUSES:
            time.sleep(_retry_delay(response, attempt, self.backoff))
            return True
        return False

    def _request(self, method: str, path: str, sid: str | None = None, **kwargs: Any) -> httpx.Response:
        for attempt in range(self.max_retries + 1):
            response = self._http.request(method, path, **kwargs)
            if not self._recover(response, sid, attempt):
                break
        _raise_for(response)
        return response

    def upload_scene(self, scene: Scene | bytes) -> str:
        """Upload a scene (a Scene or encoded bytes); returns its id."""
        sid, body = self._scene_body(scene)
        return self._request("POST", "/v1/scenes", content=body, headers=_scene_headers(sid)).json()["scene_id"]

    def world_scene(self, seed: int) -> str:
        """Have the server generate the synthetic world scene of ``seed`` and store it; returns its id."""
        sid = self._request("POST", "/v1/world/scenes", json={"seed": seed}).json()["scene_id"]
        self._world_seeds[sid] = seed
        return sid

    def answer(self, sid: str, question: str, **params: Any) -> str:
        """The whole answer text. ``params``: max_new_tokens, temperature, top_p, seed, stop, ignore_eos."""
        body = _answer_body(question, False, params)
        return self._request("POST", f"/v1/scenes/{sid}/answer", sid=sid, json=body).json()["text"]

    def stream_answer(self, sid: str, question: str, **params: Any) -> Iterator[str]:
        """Token texts as they are generated (recovers the scene on 404, retries 429/503 before the stream starts)."""
        body = _answer_body(question, True, params)
        for attempt in range(self.max_retries + 1):
            with self._http.stream("POST", f"/v1/scenes/{sid}/answer", json=body) as response:
                if self._recover(response, sid, attempt):
                    continue
                if not response.is_success:
                    response.read()
                    _raise_for(response)
                for line in response.iter_lines():
                    event = _sse_data(line)
                    if event is not None and event.get("token", {}).get("text"):
                        yield event["token"]["text"]
                return

    def chat(self, sid: str, messages: str | list[dict[str, Any]], **params: Any) -> dict[str, Any]:
        """An OpenAI ``chat.completion`` about a scene (``messages``: OpenAI's list, or the question alone).

        Sent with ``X-DrivePI-Scene-Id``, so a proxy routes it to the scene's replica."""
        body = _chat_body(sid, messages, params)
        return self._request("POST", "/v1/chat/completions", sid=sid, json=body,
                             headers={SCENE_ID_HEADER: sid}).json()

    def occupancy(self, sid: str, encoding: str = "sparse", flow: bool = True) -> Occupancy:
        params = {"encoding": encoding, "flow": str(flow).lower()}
        response = self._request("GET", f"/v1/scenes/{sid}/occupancy", sid=sid, params=params)
        return decode_occupancy(response.content)

    def trajectory(self, sid: str, samples: int = 1, seed: int | None = None) -> Trajectory:
        """The plan (seed 0 unless given: the one the BEV picture draws); ``samples > 1`` adds alternatives."""
        response = self._request("GET", f"/v1/scenes/{sid}/trajectory", sid=sid, params=_trajectory_params(samples, seed))
        return Trajectory.from_json(response.json())

    def agents(self, sid: str, min_score: float | None = None) -> dict[str, Any]:
        """The object head's agents and per-class counts (``drivepi.agents/1``): what a caption's "Nearby" and
        "In the grid" are written from; ``min_score`` defaults to the score from which a caption names one."""
        params = {} if min_score is None else {"min_score": min_score}
        return self._request("GET", f"/v1/scenes/{sid}/agents", sid=sid, params=params).json()

    def bev_png(self, sid: str, z_min: float | None = None, z_max: float | None = None) -> bytes:
        """The bird's-eye picture of the predicted occupancy, flow and plan (PNG bytes), height-sliced."""
        return self._request("GET", f"/v1/scenes/{sid}/bev.png", sid=sid, params=_bev_params(z_min, z_max)).content

    def infer(self, scene: Scene | bytes, question: str | None = None, **params: Any) -> InferResult:
        """Every head (and an answer) for a scene in one round trip."""
        sid, body = self._scene_body(scene)
        response = self._request("POST", "/v1/infer", content=_infer_request(body, question, params),
                                 headers=_scene_headers(sid))
        return _infer_result(response.content)

    def models(self) -> dict[str, Any]:
        return self._request("GET", "/v1/models").json()["data"][0]

    def health(self) -> bool:
        """True when the server is ready to serve."""
        return self._http.get("/readyz").status_code == 200

    def wait_ready(self, timeout: float = 180.0, interval: float = 0.2) -> Client:
        """Wait until the server is ready (loaded, warmed, not draining); TimeoutError after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                if self.health():
                    return self
            except httpx.TransportError:
                pass  # not listening yet
            if time.monotonic() >= deadline:
                raise TimeoutError(f"{self.base_url} not ready after {timeout:g} s")
            time.sleep(interval)


class AsyncClient(_Base):
    """The asyncio twin of :class:`Client`: the same verbs, awaited (``stream_answer`` is an async iterator)."""

    def __init__(self, base_url: str = "http://127.0.0.1:8000", api_key: str | None = None, timeout: float = 60.0,
                 max_retries: int = 3, backoff: float = 0.25) -> None:
        super().__init__(base_url, api_key, max_retries, backoff)
        self._http = httpx.AsyncClient(base_url=self.base_url, headers=self.headers, timeout=timeout)

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        await self._http.aclose()

    async def _recover(self, response: httpx.Response, sid: str | None, attempt: int) -> bool:
        """Rebuild a lost scene or wait out a 429/503; True when the request is worth sending again."""
        if attempt >= self.max_retries:
            return False
        rebuild = self._rebuild(sid) if response.status_code == 404 else None
        if rebuild is not None:
            await self._request("POST", rebuild[0], **rebuild[1])
            return True
        if response.status_code in RETRY_STATUSES:
            await asyncio.sleep(_retry_delay(response, attempt, self.backoff))
            return True
        return False

    async def _request(self, method: str, path: str, sid: str | None = None, **kwargs: Any) -> httpx.Response:
        for attempt in range(self.max_retries + 1):
            response = await self._http.request(method, path, **kwargs)
            if not await self._recover(response, sid, attempt):
                break
        _raise_for(response)
        return response

    async def upload_scene(self, scene: Scene | bytes) -> str:
        sid, body = self._scene_body(scene)
        return (await self._request("POST", "/v1/scenes", content=body, headers=_scene_headers(sid))).json()["scene_id"]

    async def world_scene(self, seed: int) -> str:
        sid = (await self._request("POST", "/v1/world/scenes", json={"seed": seed})).json()["scene_id"]
        self._world_seeds[sid] = seed
        return sid

    async def answer(self, sid: str, question: str, **params: Any) -> str:
        body = _answer_body(question, False, params)
        return (await self._request("POST", f"/v1/scenes/{sid}/answer", sid=sid, json=body)).json()["text"]

    async def stream_answer(self, sid: str, question: str, **params: Any) -> AsyncIterator[str]:
        """Token texts as they are generated (recovers the scene on 404, retries 429/503 before the stream starts)."""
        body = _answer_body(question, True, params)
        for attempt in range(self.max_retries + 1):
            async with self._http.stream("POST", f"/v1/scenes/{sid}/answer", json=body) as response:
                if await self._recover(response, sid, attempt):
                    continue
                if not response.is_success:
                    await response.aread()
                    _raise_for(response)
                async for line in response.aiter_lines():
                    event = _sse_data(line)
                    if event is not None and event.get("token", {}).get("text"):
                        yield event["token"]["text"]
                return

    async def chat(self, sid: str, messages: str | list[dict[str, Any]], **params: Any) -> dict[str, Any]:
        body = _chat_body(sid, messages, params)
        return (await self._request("POST", "/v1/chat/completions", sid=sid, json=body,
                                    headers={SCENE_ID_HEADER: sid})).json()

    async def occupancy(self, sid: str, encoding: str = "sparse", flow: bool = True) -> Occupancy:
        params = {"encoding": encoding, "flow": str(flow).lower()}
        return decode_occupancy((await self._request("GET", f"/v1/scenes/{sid}/occupancy", sid=sid, params=params)).content)

    async def trajectory(self, sid: str, samples: int = 1, seed: int | None = None) -> Trajectory:
        response = await self._request("GET", f"/v1/scenes/{sid}/trajectory", sid=sid,
                                       params=_trajectory_params(samples, seed))
        return Trajectory.from_json(response.json())

    async def agents(self, sid: str, min_score: float | None = None) -> dict[str, Any]:
        params = {} if min_score is None else {"min_score": min_score}
        return (await self._request("GET", f"/v1/scenes/{sid}/agents", sid=sid, params=params)).json()

    async def bev_png(self, sid: str, z_min: float | None = None, z_max: float | None = None) -> bytes:
        return (await self._request("GET", f"/v1/scenes/{sid}/bev.png", sid=sid, params=_bev_params(z_min, z_max))).content

    async def infer(self, scene: Scene | bytes, question: str | None = None, **params: Any) -> InferResult:
        sid, body = self._scene_body(scene)
        response = await self._request("POST", "/v1/infer", content=_infer_request(body, question, params),
                                       headers=_scene_headers(sid))
        return _infer_result(response.content)

    async def models(self) -> dict[str, Any]:
        return (await self._request("GET", "/v1/models")).json()["data"][0]

    async def health(self) -> bool:
        return (await self._http.get("/readyz")).status_code == 200

    async def wait_ready(self, timeout: float = 180.0, interval: float = 0.2) -> AsyncClient:
        deadline = time.monotonic() + timeout
        while True:
            try:
                if await self.health():
                    return self
            except httpx.TransportError:
                pass
            if time.monotonic() >= deadline:
                raise TimeoutError(f"{self.base_url} not ready after {timeout:g} s")
            await asyncio.sleep(interval)
