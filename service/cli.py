"""The ``drivepi`` command: one entry point for the model, service and client subcommands.

Heavy imports happen inside each subcommand, so ``drivepi --help`` is instant.
"""

from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="drivepi", description="DrivePI Serve: driving questions, occupancy, plans")
    subparsers = parser.add_subparsers(dest="command", required=True)
    from drivepi.model.cli import add_commands as add_model_commands

    add_model_commands(subparsers)
    from drivepi.clients.cli import add_commands as add_client_commands

    add_client_commands(subparsers)
    serve = subparsers.add_parser("serve", add_help=False, help="start the HTTP server (see `drivepi serve --help`)")
    serve.set_defaults(func=run_serve)
    return parser


def run_serve(args: argparse.Namespace) -> None:
    from .server import serve
    from .settings import Settings

    serve(Settings.from_cli(args.rest))


def main(argv: list[str] | None = None) -> None:
    args, rest = build_parser().parse_known_args(argv)
    if args.command != "serve" and rest:
        build_parser().error(f"unrecognized arguments: {' '.join(rest)}")
    args.rest = rest
    try:
        args.func(args)
    except KeyboardInterrupt:
        sys.exit(130)
