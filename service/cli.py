"""The ``drivepi`` command: one entry point for the model, service and client subcommands.

Heavy imports happen inside each subcommand, so ``drivepi --help`` is instant, and the client commands
work from a client-only install. Failures print one ``error:`` line, never a traceback: exit status 2
for a bad flag or argument, 1 for anything else (a missing extra, an unwritable folder, a model that
does not load), 130 on Ctrl-C.

Example::

    drivepi serve --port 9000 --device cpu
    drivepi --version
"""

from __future__ import annotations

import argparse
import importlib.metadata
import re
import sys
from pathlib import Path
from typing import NoReturn

# Import names of the optional dependencies whose distribution name differs from them.
_DISTRIBUTIONS = {"PIL": "pillow", "pydantic_settings": "pydantic-settings", "prometheus_client": "prometheus-client",
                  "fastapi_offline": "fastapi-offline"}
_SERVER_COMMANDS = ("serve", "demo", "world", "init", "train", "eval")


def version() -> str:
    try:
        return importlib.metadata.version("drivepi")
    except importlib.metadata.PackageNotFoundError:  # run from a source tree that was never installed
        return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="drivepi", description="DrivePI Serve: driving questions, occupancy, plans")
    parser.add_argument("--version", action="version", version=f"drivepi {version()}")
    subparsers = parser.add_subparsers(dest="command", required=True)
    from drivepi.model.cli import add_commands as add_model_commands

    add_model_commands(subparsers)
    from drivepi.clients.cli import add_commands as add_client_commands

    add_client_commands(subparsers)
    serve = subparsers.add_parser("serve", add_help=False, help="start the HTTP server (see `drivepi serve --help`)")
    serve.set_defaults(func=run_serve)
    return parser


def fail(message: str, status: int = 1, prog: str = "drivepi") -> NoReturn:
    print(f"{prog}: error: {message}", file=sys.stderr)
    sys.exit(status)


def extra_providing(module: str) -> str | None:
    """The extra of this package that installs ``module`` (an import name), or None if none does."""
    wanted = _DISTRIBUTIONS.get(module, module).lower().replace("_", "-")
    try:
        requirements = importlib.metadata.requires("drivepi") or []
    except importlib.metadata.PackageNotFoundError:
        return None
    for requirement in requirements:
        name = re.match(r"[A-Za-z0-9._-]+", requirement)
        extra = re.search(r"""extra\s*==\s*["']([^"']+)["']""", requirement)
        if name and extra and name.group(0).lower().replace("_", "-") == wanted:
            return extra.group(1)
    return None


def settings_from_cli(argv: list[str]):
    """The server's settings from flags and DRIVEPI_* variables; a bad one is one line and exit 2."""
    from pydantic import ValidationError
    from pydantic_settings import SettingsError

    from .settings import Settings

    try:
        return Settings.from_cli(argv)
    except ValidationError as exc:
        problems = []
        for error in exc.errors():
            name = str(error["loc"][0]) if error["loc"] else ""
            flag = f"--{name.replace('_', '-')} (or DRIVEPI_{name.upper()})" if name else "settings"
            problems.append(f"{flag}: {error['msg']} (got {error.get('input')!r})")
        fail("; ".join(problems), 2, "drivepi serve")
    except SettingsError as exc:
        fail(str(exc), 2, "drivepi serve")


def check_serve_settings(settings) -> None:
    """What can be told before the server starts: a model directory that is not a checkpoint, a device
    that is not there. (A load that fails later still ends the process with status 1.)"""
    if settings.model is not None and not (Path(settings.model) / "config.json").is_file():
        what = "does not exist" if not Path(settings.model).exists() else "is not a DrivePI checkpoint (no config.json)"
        fail(f"--model: {settings.model} {what}", 2, "drivepi serve")
    from .runtime import resolve_device

    try:
        resolve_device(settings)
    except RuntimeError as exc:
        fail(f"--{exc}", 2, "drivepi serve")


def serve_main(argv: list[str]) -> int:
    """``drivepi serve`` / ``python -m drivepi.service``: settings, checks, then the server until SIGTERM;
    returns the exit status."""
    settings = settings_from_cli(argv)
    check_serve_settings(settings)
    from .server import serve

    return serve(settings)


def run_serve(args: argparse.Namespace) -> int:
    return serve_main(args.rest)


def main(argv: list[str] | None = None) -> int:
    """The ``drivepi`` command; returns the exit status (the console script exits with it)."""
    args, rest = build_parser().parse_known_args(argv)
    if args.command != "serve" and rest:
        build_parser().error(f"unrecognized arguments: {' '.join(rest)}")
    args.rest = rest
    try:
        status = args.func(args)
    except KeyboardInterrupt:
        sys.exit(130)
    except ModuleNotFoundError as exc:
        missing = (exc.name or "").split(".")[0]
        extra = extra_providing(missing) if args.command in _SERVER_COMMANDS else None
        if extra is None:
            raise
        fail(f"`drivepi {args.command}` needs the {extra!r} extra, which is not installed (no module {missing!r}); "
             f"from a clone of the repository: pip install '.[{extra}]'")
    return status or 0
