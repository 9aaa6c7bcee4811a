"""The ``vision-mscp`` command line. Thin: parse arguments, then call into the library.

Each feature module exposes ``register(subparsers)``, which adds its sub-command and sets
``func`` (a callable taking the parsed arguments and returning an exit code). Building the parser imports
no torch (the modules import the library inside their ``cmd_*`` functions): ``--help`` is quick.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from vision_mscp import __version__
from vision_mscp.errors import UserError

# Modules that add sub-commands, in the order they appear in --help.
COMMAND_MODULES: list[str] = [
    "vision_mscp.commands.pretrain",
    "vision_mscp.commands.eval_pretrain",
    "vision_mscp.commands.online",
    "vision_mscp.commands.evaluate",
    "vision_mscp.commands.experiment",
    "vision_mscp.commands.viz",
    "vision_mscp.commands.theory",
    "vision_mscp.commands.config",
]


class OneLineErrorParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line naming the command (exit 2), not usage + error.

    Sub-command parsers inherit the class (``add_subparsers`` uses the parent's type)."""

    def error(self, message: str):  # type: ignore[override]
        print(f"error: {self.prog}: {message}; see {self.prog} --help", file=sys.stderr)
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineErrorParser(
        prog="vision-mscp",
        description=(
            "MSCP (Multiscale State-Centric Planners): pretrain a goal-conditioned value and "
            "latent planners on frame-only data, fine-tune online, evaluate and visualise."
        ),
    )
    parser.add_argument("--version", action="version", version=f"vision-mscp {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def run(parser: argparse.ArgumentParser, argv: list[str] | None = None) -> int:
    """Parse, dispatch to the sub-command's ``func`` and turn a :class:`UserError` into one line.

    Shared by ``vision-mscp`` and ``data-tools``: exit 0 on success, 1 on a user error (printed as
    ``error: ...`` without a traceback), 2 without a sub-command, 130 on Ctrl-C.
    """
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
        print("interrupted: the last checkpoint or the previous output is intact", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `data-tools inspect DIR | head`: the reader left; say nothing more
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


def main(argv: list[str] | None = None) -> int:
    return run(build_parser(), argv)


if __name__ == "__main__":
    raise SystemExit(main())
