"""Security properties, checked on the app and the source tree (no server process, no model: quick, so
in the default run). See docs/security.md for the threat model these belong to.

- every ``/v1`` route, including routes added later, refuses a missing or wrong API key (the test walks
  the app's routes rather than a list) and only an allow-listed few routes are open;
- limits on body size, points, cameras, image bytes and pixels are on by default;
- nothing unpickles, ``torch.load``s, ``eval``s or fetches URLs; checkpoints are local safetensors only;
- CORS is off unless origins are configured, and then only for those origins.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import httpx
import pytest
from fastapi.routing import iter_route_contexts
from reliability_support import run

from drivepi.clients.wire import SceneLimits
from drivepi.service.app import create_app
from drivepi.service.runtime import Runtime
from drivepi.service.settings import Settings

ROOT = Path(__file__).resolve().parents[2]
KEY = "correct horse battery staple"
# Open on purpose: probes and scrapes (an orchestrator has no key), the API description and its page
# assets, the viewer page and its static files (the page asks for a key; everything it shows comes from /v1).
OPEN_PATHS = {"/livez", "/readyz", "/health", "/metrics", "/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc",
              "/static-offline-docs", "/", "/static"}


def _app(**settings):
    config = Settings(warmup=False, **settings)
    return create_app(config, Runtime(config))  # not loaded: auth must answer before anything needs the model


def _requests(app) -> list[tuple[str, str]]:
    """(method, concrete URL) for every route of the app, path parameters filled in."""
    found = []
    for route in iter_route_contexts(app.routes):
        methods = sorted(route.methods or {"GET"})  # a mount has no methods
        url = re.sub(r"\{[^}]+\}", "f" * 64, route.path)
        found += [(method, url) for method in methods if method != "HEAD"]
    return found


async def _call(app, method: str, url: str, headers: dict | None = None) -> httpx.Response:
    async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://test") as client:
        return await client.request(method, url, headers=headers or {})


def test_every_v1_route_requires_the_api_key():
    app = _app(api_key=KEY)
    guarded = [(method, url) for method, url in _requests(app) if url.startswith("/v1")]
    assert len(guarded) >= 10  # the scene, answer, infer and model routes at least
    for method, url in guarded:
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": KEY}, {"Authorization": f"Basic {KEY}"},
                        {"Authorization": f"Bearer {KEY} "}, {"Authorization": f"Bearer {KEY[:-1]}"}):
            response = run(_call(app, method, url, headers))
            assert response.status_code == 401, (method, url, headers, response.status_code)
            assert response.json()["error"]["type"] == "unauthorized"
            assert response.headers["www-authenticate"] == "Bearer"
        authorised = run(_call(app, method, url, {"Authorization": f"Bearer {KEY}"}))
        assert authorised.status_code != 401, (method, url)


def test_only_allow_listed_routes_are_open():
    """A new route outside /v1 is open to anyone: it must be added here on purpose, or moved under /v1."""
    app = _app(api_key=KEY)
    open_routes = {url for _method, url in _requests(app) if not url.startswith("/v1")}
    assert open_routes <= OPEN_PATHS, open_routes - OPEN_PATHS
    for path in ("/livez", "/metrics", "/openapi.json"):
        assert run(_call(app, "GET", path)).status_code == 200


def test_the_key_is_compared_in_constant_time():
    source = (ROOT / "service" / "auth.py").read_text()
    body = source[source.index("def is_authorised"):]
    assert "hmac.compare_digest" in body and "== key" not in body and "token ==" not in body


def test_limits_are_on_by_default():
    settings = Settings()
    limits = settings.scene_limits()
    assert settings.max_body_bytes <= 64 << 20
    assert limits.max_points <= 2_000_000 and limits.max_cameras <= 12
    assert limits.max_image_pixels <= 4096 * 4096 and limits.max_image_bytes <= settings.max_body_bytes
    assert settings.max_question_chars <= 4000 and settings.request_timeout_s <= 120
    defaults = SceneLimits()
    assert defaults.max_points and defaults.max_image_pixels and defaults.max_coordinate


def test_static_files_do_not_escape_their_folder():
    app = _app()
    for url in ("/static/..%2f..%2fsettings.py", "/static/../settings.py", "/static/%2e%2e/deps.py"):
        response = run(_call(app, "GET", url))
        assert response.status_code == 404 and b"SecretStr" not in response.content, url


# ------------------------------------------------------------------------------------------ the source tree

SOURCE = [path for folder in ("service", "clients", "model") for path in (ROOT / folder).rglob("*.py")]


def _calls_and_imports(path: Path) -> list[tuple[int, str]]:
    """Every dotted name called or imported in a file, e.g. (12, 'torch.load'), (3, 'import pickle')."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, f"import {alias.name}") for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            module = "." * node.level + (node.module or "")  # relative imports keep their dots
            found += [(node.lineno, f"import {module}.{alias.name}") for alias in node.names]
            found.append((node.lineno, f"import {module}"))
        elif isinstance(node, ast.Call):
            name, target = [], node.func
            while isinstance(target, ast.Attribute):
                name.append(target.attr)
                target = target.value
            if isinstance(target, ast.Name):
                name.append(target.id)
            found.append((node.lineno, ".".join(reversed(name))))
            for keyword in node.keywords:  # np.load(..., allow_pickle=True), from_pretrained(trust_remote_code=True)
                if keyword.arg in ("allow_pickle", "trust_remote_code", "weights_only", "shell") and \
                        not (isinstance(keyword.value, ast.Constant) and keyword.value.value is False):
                    found.append((node.lineno, f"{keyword.arg}=…"))
    return found


FORBIDDEN = {
    "import pickle", "import cPickle", "import dill", "import marshal", "import shelve", "import joblib",
    "torch.load", "pickle.load", "pickle.loads", "eval", "exec", "yaml.load", "np.load", "numpy.load",
    "allow_pickle=…", "trust_remote_code=…", "weights_only=…", "shell=…", "hf_hub_download", "snapshot_download",
}
# Reviewed exceptions: (file, name). np.load with allow_pickle=False is fine, so its call is allowed there.
ALLOWED = {("model/world/groundtruth.py", "np.load")}


def test_no_unpickling_eval_or_remote_code_in_the_source():
    found = []
    for path in SOURCE:
        relative = str(path.relative_to(ROOT))
        for line, name in _calls_and_imports(path):
            if name in FORBIDDEN and (relative, name) not in ALLOWED:
                found.append(f"{relative}:{line}: {name}")
    assert not found, "unsafe deserialisation / code execution:\n" + "\n".join(found)
    assert len(SOURCE) > 30  # the scan saw the tree


def test_the_service_makes_no_outbound_requests():
    """No HTTP client in the server side: no request field can make it fetch a URL (no SSRF)."""
    clients = {"import httpx", "import requests", "import urllib.request", "import aiohttp", "import http.client"}
    found = [f"{path.relative_to(ROOT)}:{line}: {name}"
             for path in SOURCE if path.relative_to(ROOT).parts[0] != "clients"
             for line, name in _calls_and_imports(path) if name in clients]
    assert not found, found


def test_checkpoints_load_from_local_safetensors_only(tmp_path):
    source = (ROOT / "model" / "drivepi.py").read_text()
    loader = source[source.index("def from_pretrained"):][:600]
    assert 'setdefault("local_files_only", True)' in loader and 'setdefault("use_safetensors", True)' in loader
    assert "local_files_only=True" in (ROOT / "model" / "tokenizer.py").read_text()
    from drivepi.model.checkpoint import load_model

    # A hub id or a URL is not a directory: refused before transformers could try the network or a cache.
    for where in ("Qwen/Qwen2.5-0.5B-Instruct", "https://huggingface.co/Qwen/Qwen2.5-0.5B", str(tmp_path)):
        with pytest.raises(FileNotFoundError):
            load_model(where)
    # A directory holding only a pickled checkpoint is refused too.
    (tmp_path / "config.json").write_text((ROOT / "model" / "default" / "config.json").read_text())
    (tmp_path / "pytorch_model.bin").write_bytes(b"\x80\x04not really a pickle")
    with pytest.raises((OSError, ValueError, FileNotFoundError)):
        load_model(tmp_path)


# ------------------------------------------------------------------------------------------ CORS

PREFLIGHT = {"Origin": "https://viewer.example", "Access-Control-Request-Method": "POST",
             "Access-Control-Request-Headers": "authorization, content-type"}


def test_cors_is_off_by_default():
    app = _app()
    preflight = run(_call(app, "OPTIONS", "/v1/scenes", PREFLIGHT))
    assert "access-control-allow-origin" not in preflight.headers
    assert preflight.status_code in (401, 405)
    simple = run(_call(app, "GET", "/livez", {"Origin": "https://viewer.example"}))
    assert simple.status_code == 200 and "access-control-allow-origin" not in simple.headers


def test_cors_allows_only_the_configured_origins():
    app = _app(cors_origins=["https://viewer.example"])
    preflight = run(_call(app, "OPTIONS", "/v1/scenes", PREFLIGHT))
    assert preflight.status_code == 200
    assert preflight.headers["access-control-allow-origin"] == "https://viewer.example"
    assert run(_call(app, "GET", "/livez", {"Origin": "https://viewer.example"})).headers[
        "access-control-allow-origin"] == "https://viewer.example"
    other = {**PREFLIGHT, "Origin": "https://evil.example"}
    refused = run(_call(app, "OPTIONS", "/v1/scenes", other))
    assert refused.status_code == 400 and "access-control-allow-origin" not in refused.headers
    simple = run(_call(app, "GET", "/livez", {"Origin": "https://evil.example"}))
    assert "access-control-allow-origin" not in simple.headers
    # Credentials are not allowed, so a browser never sends cookies cross-origin (there are none anyway).
    assert preflight.headers.get("access-control-allow-credentials") != "true"
