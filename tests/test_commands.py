"""The ``drivepi`` command's failures, as a user meets them: one ``error:`` line, never a traceback, and an
exit status that says it failed (2 for a bad flag, 1 otherwise); and what a client-only install says when
asked to serve."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest
from support import free_port

from drivepi.service.cli import main

# Run in a fresh interpreter where the serve extra's modules cannot be imported: a client-only install.
CLIENT_ONLY = textwrap.dedent("""
    import importlib.abc, sys
    SERVE = {"torch", "transformers", "tokenizers", "safetensors", "diffusers", "PIL", "fastapi", "uvicorn",
             "prometheus_client", "pydantic_settings", "tqdm", "starlette", "fastapi_offline", "matplotlib"}

    class ClientOnly(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path, target=None):
            if name.split(".")[0] in SERVE:
                raise ModuleNotFoundError(f"No module named {name!r}", name=name)

    sys.meta_path.insert(0, ClientOnly())
    from drivepi.service.cli import main
    sys.exit(main(sys.argv[1:]))
""")


def exit_status(capsys, *argv: str) -> tuple[int, str]:
    """``drivepi ARGV`` in process: (exit status, stderr)."""
    try:
        status = main(list(argv))
    except SystemExit as exc:  # argparse, the serve checks, and commands that fail with a message
        if isinstance(exc.code, str):
            print(exc.code, file=sys.stderr)
            status = 1
        else:
            status = exc.code or 0
    return status, capsys.readouterr().err


def one_error_line(err: str, *words: str) -> None:
    lines = [line for line in err.splitlines() if "error:" in line]
    assert len(lines) == 1 and "Traceback" not in err, err
    for word in words:
        assert word in lines[0], (word, err)


def test_version(capsys):
    with pytest.raises(SystemExit) as done:
        main(["--version"])
    assert done.value.code == 0 and capsys.readouterr().out.startswith("drivepi ")


@pytest.mark.parametrize(("argv", "words"), [
    (("--port", "abc"), ("--port", "DRIVEPI_PORT", "valid integer")),
    (("--device", "tpu"), ("--device", "'cpu'")),
    (("--max-batch-size", "0"), ("--max-batch-size", "greater than or equal to 1")),
    (("--model", "/nonexistent/checkpoint"), ("--model", "/nonexistent/checkpoint", "does not exist")),
])
def test_serve_refuses_bad_settings_before_starting(capsys, argv, words):
    status, err = exit_status(capsys, "serve", *argv)
    assert status == 2
    one_error_line(err, *words)


def test_serve_exits_when_its_model_does_not_load(tmp_path):
    """A checkpoint that passes the start-up check but fails to load ends the server (1), not a 503 forever."""
    (tmp_path / "config.json").write_text("{}")  # a checkpoint in name only: no weights
    result = subprocess.run([sys.executable, "-m", "drivepi.service", "--model", str(tmp_path), "--port",
                             str(free_port()), "--device", "cpu", "--no-warmup", "--log-level", "warning"],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 1, result.stderr[-2000:]
    assert "model failed to load" in result.stderr


def test_model_commands_name_a_bad_checkpoint(capsys, tmp_path):
    for command in (("demo",), ("eval", "--scenes", "1")):
        status, err = exit_status(capsys, *command, "--model", str(tmp_path))
        assert status == 1, command
        one_error_line(err, "--model", "not a DrivePI checkpoint")


def test_world_into_a_folder_it_cannot_write_fails(capsys, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    status, err = exit_status(capsys, "world", "--n", "1", "--out", str(blocker / "worlds"), "--quiet")
    assert status != 0 and str(blocker) in err and "Traceback" not in err


def test_a_client_only_install_says_which_extra_to_install(tmp_path):
    for command in (["serve"], ["demo"], ["world", "--n", "1", "--out", str(tmp_path / "w")]):
        result = subprocess.run([sys.executable, "-c", CLIENT_ONLY, *command], capture_output=True, text=True,
                                timeout=120)
        assert result.returncode == 1, (command, result.stderr[-2000:])
        one_error_line(result.stderr, f"drivepi {command[0]}", "'serve' extra", "pip install '.[serve]'")
    # The client commands themselves need none of it.
    url = f"http://127.0.0.1:{free_port()}"
    result = subprocess.run([sys.executable, "-c", CLIENT_ONLY, "plan", "0" * 64, "--url", url],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 1
    one_error_line(result.stderr, "cannot reach", url)
