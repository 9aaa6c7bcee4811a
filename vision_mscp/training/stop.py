"""Graceful stop: SIGINT / SIGTERM end a training loop at a step boundary, after a checkpoint.

Without it, a killed run resumes from its last scheduled checkpoint and redoes the steps since.
With it, the loop polls :attr:`StopRequest.signal` after every step; the first signal makes the
loop write a checkpoint where it is and return, so ``--resume`` loses nothing. A second signal
aborts at once (KeyboardInterrupt), for a loop stuck in a long step.

    with StopRequest() as stop:
        while step < end:
            ...one step...
            if stop.signal is not None:
                checkpoint(step)
                break
"""

from __future__ import annotations

import signal
import sys
import threading
from types import FrameType, TracebackType

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def exit_code(signum: int) -> int:
    """The shell's exit status of a process ended by ``signum``: 128 + signum (130, 143)."""
    return 128 + int(signum)


def stopped_exit_status(summary: dict, where: str, resume: str, announce: bool = True) -> int:
    """A command's exit status for its run's ``summary``: 0 unless the run was stopped by a signal.

    A stopped run (``summary["stopped_by"]``, e.g. "SIGTERM") gets 128 + the signal, and when
    ``announce`` a line on stderr saying where its checkpoint is (``where``) and how to go on (``resume``).
    """
    name = summary.get("stopped_by")
    if name is None:
        return 0
    if announce:
        print(f"{name}: checkpoint written at {where}; continue with {resume}", file=sys.stderr)
    return exit_code(signal.Signals[name])


class StopRequest:
    """Catch SIGINT and SIGTERM while the block runs; :attr:`signal` is the first one caught.

    Handlers are installed only in the main thread (Python allows no other); elsewhere the
    object is inert and :attr:`signal` stays None. The previous handlers come back on exit.
    """

    def __init__(self, what: str = "training") -> None:
        self.what = what
        self.signal: int | None = None
        self._previous: dict[int, object] = {}

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.signal is not None:  # the second signal: stop now
            raise KeyboardInterrupt
        self.signal = signum
        print(f"\n{signal.Signals(signum).name}: {self.what} stops after this step and writes a checkpoint "
              "(send it again to abort without one)", file=sys.stderr, flush=True)

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            for s in STOP_SIGNALS:
                self._previous[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)  # type: ignore[arg-type]
        self._previous.clear()

    @property
    def name(self) -> str | None:
        """``"SIGTERM"`` / ``"SIGINT"`` once caught, else None."""
        return None if self.signal is None else signal.Signals(self.signal).name
