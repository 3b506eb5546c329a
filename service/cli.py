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
    return parser


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except KeyboardInterrupt:
        sys.exit(130)
