"""The vision-mscp sub-commands: each module's register(subparsers) adds one and sets its func; library modules import no argparse.

The library (``vision_mscp.training``, ``viz``, ``theory``, ...) takes configs and paths and returns
results; a command module only parses arguments, calls it and prints. ``vision_mscp.cli`` assembles them.

A command module imports only the standard library, :mod:`vision_mscp.errors` and constants at module
level; its ``cmd_*`` functions import the library (torch, numpy, ...) when they run, so that building the
parser (``vision-mscp --help``) takes a fraction of a second.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
from collections.abc import Iterator

from vision_mscp.errors import UserError


class DefaultsHelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Each option's help ends with ``(default X)``, unless its text already speaks of its default, the
    default is None (nothing set) or the option is a flag (``--json``, ``-q``: off unless given)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.help is argparse.SUPPRESS or "default" in text.lower():
            return text
        if action.default is None or action.default is argparse.SUPPRESS or action.nargs == 0:
            return text
        if not action.option_strings and action.nargs not in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            return text  # a required positional: its default is never used
        return text + " (default %(default)s)"


class RawDescriptionDefaultsHelpFormatter(argparse.RawDescriptionHelpFormatter, DefaultsHelpFormatter):
    """:class:`DefaultsHelpFormatter` that prints the description and epilog as written (line breaks kept)."""


@contextlib.contextmanager
def out_of_space_guard(out: str, command: str) -> Iterator[None]:
    """Turn a full disk during ``command`` into one line that says how to continue (the last checkpoint is intact)."""
    try:
        yield
    except OSError as exc:
        if exc.errno != errno.ENOSPC:
            raise
        raise UserError(f"{exc.filename or out}: no space left on the device; free some space and continue with "
                        f"vision-mscp {command} --out {out} --resume (the last checkpoint is intact)") from None
