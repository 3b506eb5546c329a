"""The client subcommands of ``drivepi`` against one real server (API key on): what a user types and sees.

Most commands run in-process through the real dispatcher (``drivepi.service.cli.main``); the exit code
and the no-traceback promise are checked on the installed ``drivepi`` script itself.
"""

from __future__ import annotations

import hashlib
import io
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest
from support import NUSCENES_SAMPLE, ServerProcess, lidar_scene

from drivepi.clients.wire import CLASSES, FREE_LABEL, GRID_SHAPE, decode_scene, encode_scene, image_size
from drivepi.service.cli import main

KEY = "test-cli-key"
QUESTION = "What is the safe action of the ego car?"
CAPTION = "Describe the driving scene."  # a long answer: several tokens to stream
DRIVEPI = Path(sys.executable).parent / "drivepi"


@pytest.fixture(scope="module")
def server():
    with ServerProcess("--no-warmup", "--api-key", KEY) as process:
        yield process


@pytest.fixture(scope="module")
def http(server):
    with server.client(headers={"Authorization": f"Bearer {KEY}"}) as client:
        yield client


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("scenes") / "scene.msgpack"
    path.write_bytes(encode_scene(lidar_scene(8100)))
    return path


def drivepi(server, *args: str) -> None:
    """``drivepi ARGS --url … --api-key …`` in this process."""
    main([*args, "--url", server.url, "--api-key", KEY])


def fails(capsys, server, *args: str) -> str:
    """Run a command that must fail: exit 1, an error line on stderr, no traceback; returns stderr."""
    with pytest.raises(SystemExit) as exit_:
        drivepi(server, *args)
    assert exit_.value.code == 1
    err = capsys.readouterr().err
    assert "error: " in err and "Traceback" not in err
    return err


class Recorder(io.StringIO):
    """stdout that remembers each write, to see tokens arrive one by one."""

    def __init__(self) -> None:
        super().__init__()
        self.writes: list[str] = []

    def write(self, text: str) -> int:
        self.writes.append(text)
        return super().write(text)


# ------------------------------------------------------------------------------------------ commands


def test_ask_streams_the_answer(server, http, scene_file, monkeypatch):
    sid = hashlib.sha256(scene_file.read_bytes()).hexdigest()
    out = Recorder()
    monkeypatch.setattr(sys, "stdout", out)
    drivepi(server, "ask", str(scene_file), CAPTION, "--max-tokens", "6")
    want = http.post(f"/v1/scenes/{sid}/answer", json={"question": CAPTION, "max_new_tokens": 6}).json()["text"]
    assert out.getvalue() == want + "\n"
    assert len([w for w in out.writes if w.strip()]) >= 2  # written token by token, as they arrived
    out.writes.clear()
    drivepi(server, "ask", sid, CAPTION, "--max-tokens", "6", "--no-stream")  # by id, whole answer at once
    assert out.writes[0] == want


def test_session_on_the_real_nuscenes_frame(server, http, tmp_path, capsys):
    """Convert the real frame, upload it, then ask, fetch occupancy, plan and the BEV picture by its id."""
    if not (NUSCENES_SAMPLE / "frame.json").exists():
        pytest.skip(f"the nuScenes sample is not at {NUSCENES_SAMPLE}")
    scene = tmp_path / "nuscenes.msgpack"
    main(["scene", "from-nuscenes", "--frame", str(NUSCENES_SAMPLE / "frame.json"), "--out", str(scene)])
    assert len(decode_scene(scene.read_bytes()).cameras) == 6
    capsys.readouterr()

    drivepi(server, "upload", str(scene))
    sid, name = capsys.readouterr().out.split()
    assert sid == hashlib.sha256(scene.read_bytes()).hexdigest() and name == str(scene)
    assert http.get(f"/v1/scenes/{sid}").json()["num_cameras"] == 6

    drivepi(server, "ask", sid, CAPTION, "--max-tokens", "4")
    assert capsys.readouterr().out.strip()

    grid = tmp_path / "grid.npz"
    drivepi(server, "occupancy", sid, "--out", str(grid))
    summary = capsys.readouterr().out
    with np.load(grid, allow_pickle=False) as saved:
        labels, flow = saved["labels"], saved["flow"]
        assert labels.shape == GRID_SHAPE and labels.dtype == np.uint8 and flow.shape == (*GRID_SHAPE, 2)
        assert list(saved["classes"]) == list(CLASSES) and str(saved["scene_id"]) == sid
    occupied = int((labels != FREE_LABEL).sum())
    assert f"{occupied} of {labels.size} voxels occupied" in summary and f"wrote {grid}" in summary

    drivepi(server, "plan", sid, "--seed", "7")  # seeded: the same sample the JSON route draws
    rows = capsys.readouterr().out.strip().splitlines()[-6:]
    want = http.get(f"/v1/scenes/{sid}/trajectory", params={"seed": 7}).json()["waypoints"]
    printed = [[float(v) for v in row.split()] for row in rows]  # t, x, y
    assert [row[0] for row in printed] == [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]
    np.testing.assert_allclose([row[1:] for row in printed], want, atol=0.006)

    picture = tmp_path / "bev.png"
    drivepi(server, "bev", sid, "--out", str(picture), "--z-min", "0", "--z-max", "2")
    png = picture.read_bytes()
    assert png.startswith(b"\x89PNG") and min(image_size(png, "bev.png")) > 100
    assert f"wrote {picture}" in capsys.readouterr().out
    sliced = http.get(f"/v1/scenes/{sid}/bev.png", params={"z_min": 0, "z_max": 2})
    assert sliced.status_code == 200 and sliced.content == png  # the height band reached the server


def test_upload_many_with_a_progress_bar(server, tmp_path, capsys, monkeypatch):
    folder = tmp_path / "world"
    folder.mkdir()
    bodies = {folder / f"scene_{i}.msgpack": encode_scene(lidar_scene(8200 + i, num_points=500)) for i in range(3)}
    single = tmp_path / "single.msgpack"
    bodies[single] = encode_scene(lidar_scene(8300, num_points=500))
    for path, body in bodies.items():
        path.write_bytes(body)
    ids = {path: hashlib.sha256(body).hexdigest() for path, body in bodies.items()}
    broken = tmp_path / "broken.msgpack"
    broken.write_bytes(b"not msgpack")

    def uploaded(out: str) -> dict[Path, str]:
        return {Path(path): sid for sid, path in (line.split("  ") for line in out.strip().splitlines())}

    # A folder, a bad file, a file: the bad one is reported and does not stop the others.
    with pytest.raises(SystemExit) as exit_:
        drivepi(server, "upload", str(folder), str(broken), str(single))
    assert exit_.value.code == 1
    captured = capsys.readouterr()
    assert uploaded(captured.out) == ids
    assert f"error: {broken}: 400 malformed_body" in captured.err and "1 of 5 scenes were not uploaded" in captured.err
    assert "5/5" in captured.err  # tqdm's bar

    monkeypatch.setitem(sys.modules, "tqdm", None)  # a client-only install: a plain counter instead of tqdm
    drivepi(server, "upload", str(folder), str(single))
    captured = capsys.readouterr()
    assert uploaded(captured.out) == ids and "uploaded 4/4" in captured.err


def test_server_errors_name_the_field(server, scene_file, capsys):
    sid = hashlib.sha256(scene_file.read_bytes()).hexdigest()
    drivepi(server, "upload", str(scene_file))
    capsys.readouterr()
    assert "max_new_tokens" in fails(capsys, server, "ask", sid, QUESTION, "--max-tokens", "5000")
    assert "z_min" in fails(capsys, server, "bev", sid, "--out", "unused.png", "--z-min", "3", "--z-max", "1")
    assert "samples" in fails(capsys, server, "plan", sid, "--samples", "0")
    missing = fails(capsys, server, "plan", "0" * 64)
    assert "404 scene_not_found" in missing and "pass the scene file" in missing
    assert "neither a scene file nor a scene id" in fails(capsys, server, "plan", "no-such-scene")
    with pytest.raises(SystemExit):
        main(["plan", sid, "--url", server.url, "--api-key", "wrong"])
    assert "401 unauthorized" in capsys.readouterr().err


def test_environment_supplies_url_and_key(server, scene_file, capsys, monkeypatch):
    monkeypatch.setenv("DRIVEPI_URL", server.url)
    monkeypatch.setenv("DRIVEPI_API_KEY", KEY)
    main(["plan", str(scene_file), "--json"])
    assert len(httpx.Response(200, content=capsys.readouterr().out).json()["waypoints"]) == 6


def test_installed_command_exits_nonzero_without_traceback(server, scene_file):
    unreachable = subprocess.run([str(DRIVEPI), "plan", str(scene_file), "--url", "http://127.0.0.1:9"],
                                 capture_output=True, text=True, timeout=60)
    assert unreachable.returncode == 1 and "cannot reach http://127.0.0.1:9" in unreachable.stderr
    refused = subprocess.run([str(DRIVEPI), "ask", str(scene_file), QUESTION, "--url", server.url],
                             capture_output=True, text=True, timeout=60)  # no key
    assert refused.returncode == 1 and "401" in refused.stderr and "Traceback" not in refused.stderr


def test_client_commands_never_import_the_model_or_service(server, scene_file):
    """A client-only install has no torch: the commands must run on drivepi.clients alone."""
    script = (
        "import argparse, sys\n"
        "from drivepi.clients.cli import add_commands\n"
        "parser = argparse.ArgumentParser(); add_commands(parser.add_subparsers(dest='command'))\n"
        f"args = parser.parse_args(['plan', {str(scene_file)!r}, '--url', {server.url!r}, '--api-key', {KEY!r}])\n"
        "args.func(args)\n"
        "import drivepi.clients.nuscenes\n"
        "leaked = [m for m in sys.modules if m.startswith(('drivepi.model', 'drivepi.service', 'torch'))]\n"
        "assert not leaked, leaked\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert "t (s)" in result.stdout
