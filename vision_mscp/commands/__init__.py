"""The vision-mscp sub-commands: each module's register(subparsers) adds one and sets its func; library modules import no argparse.

The library (``vision_mscp.training``, ``viz``, ``theory``, ...) takes configs and paths and returns
results; a command module only parses arguments, calls it and prints. ``vision_mscp.cli`` assembles them.
"""

from __future__ import annotations

import contextlib
import errno
from collections.abc import Iterator

from vision_mscp.errors import UserError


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
