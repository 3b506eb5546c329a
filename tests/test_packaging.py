"""Packaging: the built wheel holds every package and the default model files, and the client needs no torch."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# The import namespace `drivepi` mapped onto the top-level folders (DESIGN §7).
FOLDERS = {"model": "drivepi/model", "service": "drivepi/service", "clients": "drivepi/clients"}
_NOT_SOURCE = shutil.ignore_patterns(".venv", ".git", "build", "dist", "*.egg-info", ".*_cache", "__pycache__", "runs", "out")


def run_python(code: str, cwd: Path, pythonpath: Path | None = None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """A wheel built from a copy of the source tree (so the build leaves nothing in the checkout)."""
    tmp = tmp_path_factory.mktemp("wheel")
    source = tmp / "source"
    shutil.copytree(ROOT, source, ignore=_NOT_SOURCE)
    result = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp / "dist"), str(source)],
        capture_output=True, text=True, timeout=600,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    (built,) = (tmp / "dist").glob("drivepi-*.whl")
    return built


@pytest.fixture(scope="module")
def unpacked(wheel, tmp_path_factory) -> Path:
    target = tmp_path_factory.mktemp("unpacked")
    with zipfile.ZipFile(wheel) as archive:
        archive.extractall(target)
    return target


def test_wheel_contents(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for required in (
        "drivepi/model/__init__.py", "drivepi/clients/wire.py", "drivepi/service/cli.py",
        "drivepi/model/default/tokenizer.json", "drivepi/model/default/config.json",
    ):
        assert required in names, required
    # Every package of the source tree is in the wheel (a sub-package left out of pyproject is lost).
    for folder, package in FOLDERS.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            relative = init.relative_to(ROOT / folder).as_posix()
            assert f"{package}/{relative}" in names, f"{folder}/{relative} is not packaged"
    assert not any(name.startswith(("tests/", "bench/", "drivepi/tests/")) for name in names)
    assert "drivepi/__init__.py" not in names  # `drivepi` is a namespace package
    assert not any(name.endswith((".pt", ".pth", ".bin", ".pkl")) for name in names)


def test_wheel_metadata(wheel):
    with zipfile.ZipFile(wheel) as archive:
        info = next(n for n in archive.namelist() if n.endswith(".dist-info/METADATA"))
        metadata = archive.read(info).decode()
        entry_points = archive.read(info.replace("METADATA", "entry_points.txt")).decode()
    requires = [line.split(":", 1)[1].strip() for line in metadata.splitlines() if line.startswith("Requires-Dist:")]
    base = {r.split(";")[0].split(">")[0].split("=")[0].split("<")[0].strip() for r in requires if ";" not in r}
    assert base == {"numpy", "msgpack", "httpx", "pydantic"}
    torch = [r for r in requires if r.startswith("torch")]
    assert torch and all('extra == "serve"' in r for r in torch)
    assert "drivepi = drivepi.service.cli:main" in entry_points


def test_client_imports_from_the_wheel_without_torch(unpacked, tmp_path):
    code = (
        "import sys, drivepi.clients.wire as wire\n"
        f"assert wire.__file__.startswith({str(unpacked)!r}), wire.__file__\n"
        "assert 'torch' not in sys.modules and 'transformers' not in sys.modules, 'the client pulled torch'\n"
        "wire.decode_occupancy(wire.encode_occupancy(wire.Occupancy(labels=__import__('numpy').full((200, 200, 16), 16, 'uint8'))))\n"
    )
    result = run_python(code, cwd=tmp_path, pythonpath=unpacked)
    assert result.returncode == 0, result.stderr


def test_default_model_loads_from_the_wheel(unpacked, tmp_path):
    code = (
        "from drivepi.model import load_default\n"
        "import drivepi.model.checkpoint as checkpoint\n"
        f"assert checkpoint.__file__.startswith({str(unpacked)!r}), checkpoint.__file__\n"
        "model = load_default()\n"
        "assert model.config.preset == 'tiny' and model.tokenizer is not None\n"
    )
    result = run_python(code, cwd=tmp_path, pythonpath=unpacked)
    assert result.returncode == 0, result.stderr[-3000:]


def test_editable_install_imports_from_elsewhere(tmp_path):
    code = (
        "import drivepi.clients.wire, drivepi.model, drivepi.model.checkpoint, drivepi.service.cli\n"
        "print(drivepi.model.__file__)\n"
    )
    result = run_python(code, cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    assert Path(result.stdout.strip()).resolve() == (ROOT / "model" / "__init__.py").resolve()


def test_command_line_entry_point(tmp_path):
    script = Path(sys.executable).with_name("drivepi")
    if not script.exists():
        pytest.skip("the drivepi script is not installed next to this interpreter")
    result = subprocess.run([str(script), "--help"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "init" in result.stdout and "demo" in result.stdout
