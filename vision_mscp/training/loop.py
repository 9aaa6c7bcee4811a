"""The run loop pretraining and the online phase share: progress bar, stop signals, and the log, evaluation and
checkpoint schedule. Each phase supplies only what one unit of its work does (a :class:`Phase`).

    result = run_loop(phase, LoopSchedule(log_every=..., checkpoint_every=...), what="pretraining",
                      desc="pretrain", done=start, end=end, total=steps)

One unit is a pretraining step (Algorithm 3's loop body) or an online round (num_envs env steps, then the
updates the update ratio asks for: Algorithm 2's loop body). After each unit, in this order:

1. **log** when the log period is crossed, and at the last unit of this call;
2. **evaluate** when the evaluation period is crossed (not at the last unit: the phase evaluates its final
   agent itself);
3. **checkpoint** when the checkpoint period is crossed, or when a stop signal (SIGINT, SIGTERM) arrived,
   so a stop loses nothing; then leave the loop on that stop;
4. **time budget**: leave the loop when the phase says its time is up (online.max_seconds).

Periods count the phase's own units of work (``unit_size`` of them a unit: pretraining steps, env steps), so
a period that is not a multiple of ``unit_size`` still fires once each time it is crossed.

Progress: a tqdm bar on a terminal; where stderr is not one (nohup, a batch scheduler, a log file) the bar is
off, and a plain line goes to stderr every ``progress_every`` seconds instead (:class:`PlainProgress`).
``progress=False`` prints neither.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from typing import Protocol

from tqdm import tqdm

from vision_mscp.training.stop import StopRequest


class Phase(Protocol):
    """One phase's part of the loop; the skeleton decides when each is called."""

    def step(self) -> None:
        """Do one unit of work: a pretraining step, or an online round of env steps and updates."""

    def log(self, seconds: float) -> str:
        """Write a log row of the figures since the last one (``seconds`` ago); return the progress-bar text."""

    def evaluate(self) -> str:
        """Evaluate the current agent for the learning curve; return the progress-bar text."""

    def checkpoint(self, elapsed: float) -> None:
        """Write a checkpoint; ``elapsed``: the run's seconds so far, over every call."""

    def stop_signal(self, stop: StopRequest, last_unit: bool) -> int:
        """The stop signal to act on after this unit, 0 for none (every rank of a data-parallel job agrees)."""

    def out_of_time(self, elapsed: float) -> bool:
        """True when the run's time budget is spent; ``elapsed``: the run's seconds so far, over every call."""


@dataclass(frozen=True)
class LoopSchedule:
    """When the skeleton logs, evaluates and checkpoints; periods in the phase's counted work (0: never)."""

    log_every: int
    """A log row each time this many steps (pretraining) or env steps (online) are crossed."""
    checkpoint_every: int
    """A checkpoint each time this many are crossed (and always on a stop signal)."""
    eval_every: int = 0
    """A learning-curve evaluation each time this many are crossed (0: none)."""
    unit_size: int = 1
    """Counted work in one unit: 1 for a pretraining step, num_envs env steps for an online round."""


@dataclass
class LoopResult:
    """Where a call of :func:`run_loop` left off."""

    done: int
    """Units done in the run so far (over every call)."""
    elapsed: float
    """The run's seconds so far, over every call."""
    stop_signal: int = 0
    """The signal that ended the loop early, 0 for none."""
    out_of_time: bool = False
    """True when the time budget ended the loop."""


class PlainProgress:
    """One plain progress line on stderr at most every ``every`` seconds, for a stream that is no terminal:
    ``pretrain: 1200/5000 step (24%), 3.1 step/s, 6:27 elapsed, 20:25 left; value_loss=0.41 ...``
    (the description, units done / total, the rate of this call, and the postfix text the bar would show)."""

    def __init__(self, desc: str, total: int, initial: int, every: float, start: float) -> None:
        self.desc, self.total, self.initial, self.every = desc, total, initial, every
        self.start = self.last = start

    def maybe_print(self, n: int, postfix: str, now: float) -> None:
        """Print the line for ``n`` units done when ``every`` seconds have passed since the last one."""
        if now - self.last < self.every:
            return
        self.last = now
        elapsed = now - self.start
        rate = (n - self.initial) / elapsed if elapsed > 0 else 0.0
        pct = f" ({100 * n / self.total:.0f}%)" if self.total else ""
        left = f", {tqdm.format_interval((self.total - n) / rate)} left" if rate > 0 and self.total >= n else ""
        line = (f"{self.desc}: {n}/{self.total} step{pct}, {rate:.3g} step/s, "
                f"{tqdm.format_interval(elapsed)} elapsed{left}")
        print(line + (f"; {postfix}" if postfix else ""), file=sys.stderr, flush=True)


def _isatty(stream: object) -> bool:
    try:
        return bool(stream.isatty())  # type: ignore[attr-defined]
    except (AttributeError, ValueError):  # no such method, or a closed stream
        return False


def crossed(count: int, delta: int, every: int) -> bool:
    """True when going from ``count - delta`` to ``count`` crossed a multiple of ``every`` (never for every <= 0)."""
    return every > 0 and count // every > (count - delta) // every


def run_loop(
    phase: Phase,
    schedule: LoopSchedule,
    *,
    what: str,
    desc: str,
    done: int,
    end: int,
    total: int,
    elapsed_before: float = 0.0,
    progress: bool = True,
    progress_every: float = 60.0,
) -> LoopResult:
    """Run ``phase`` from unit ``done`` to unit ``end`` (<= ``total``, the run's last) on ``schedule``.

    ``what`` names the run in the stop message ("pretraining"), ``desc`` labels the progress bar.
    ``elapsed_before``: the seconds of earlier calls (a resumed run's). ``progress``: a bar on a terminal, else
    a plain line on stderr every ``progress_every`` seconds; False: neither.
    """
    size = schedule.unit_size
    bar = tqdm(total=total * size, initial=done * size, desc=desc, unit="step", dynamic_ncols=True,
               disable=None if progress else True)
    t0 = time.perf_counter()
    last_log = t0
    # tqdm's disable=None turned the bar off as stderr is no terminal (nohup, a batch job): plain lines instead
    off_terminal = progress and bar.disable and not _isatty(sys.stderr)
    plain = PlainProgress(desc, total * size, done * size, progress_every, t0) if off_terminal else None
    postfix = ""
    result = LoopResult(done=done, elapsed=elapsed_before)
    with StopRequest(what) as stop:  # SIGINT/SIGTERM: checkpoint, then leave the loop
        try:
            while result.done < end:
                phase.step()
                result.done += 1
                bar.update(size)
                count, last_unit = result.done * size, result.done >= total
                if crossed(count, size, schedule.log_every) or result.done == end:  # 1. log
                    now = time.perf_counter()
                    postfix = phase.log(now - last_log)
                    bar.set_postfix_str(postfix)
                    last_log = now
                if crossed(count, size, schedule.eval_every) and not last_unit:  # 2. evaluate
                    postfix = phase.evaluate()
                    bar.set_postfix_str(postfix)
                if plain is not None:
                    plain.maybe_print(count, postfix, time.perf_counter())
                signum = phase.stop_signal(stop, last_unit)
                stopping = bool(signum) and not last_unit
                if (crossed(count, size, schedule.checkpoint_every) or stopping) and not last_unit:  # 3. checkpoint
                    phase.checkpoint(elapsed_before + time.perf_counter() - t0)  # a stop loses nothing
                if stopping:
                    result.stop_signal = signum
                    break
                if not last_unit and phase.out_of_time(elapsed_before + time.perf_counter() - t0):  # 4. budget
                    result.out_of_time = True
                    break
        finally:
            bar.close()
    result.elapsed = elapsed_before + time.perf_counter() - t0
    return result
