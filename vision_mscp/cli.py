"""The ``vision-mscp`` command line. Thin: parse arguments, then call into the library.

Each feature module exposes ``register(subparsers)``, which adds its sub-command and sets
``func`` (a callable taking the parsed arguments and returning an exit code).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from vision_mscp import __version__
from vision_mscp.errors import UserError

# Modules that add sub-commands, in the order they appear in --help. A module that fails to
# import (a missing optional feature) is skipped with a note instead of breaking every command.
COMMAND_MODULES: list[str] = [
    "vision_mscp.training.pretrain",
    "vision_mscp.training.eval_pretrain",
    "vision_mscp.theory.cli",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vision-mscp",
        description=(
            "MSCP (Multiscale State-Centric Planners): pretrain a goal-conditioned value and "
            "latent planners on frame-only data, fine-tune online, evaluate and visualise."
        ),
    )
    parser.add_argument("--version", action="version", version=f"vision-mscp {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name and exc.name.startswith("vision_mscp"):
                continue  # feature not built yet
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
