"""Logs a person can read: a CSV of every logged metric, TensorBoard, and one-line summaries."""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path
from typing import Any


class RunLogger:
    """Append metrics to ``RUN/<name>.csv`` and TensorBoard (``RUN/tb``).

    On resume from step S, rows after S are dropped first, so the CSV equals that of an
    uninterrupted run. Columns are fixed by the first row written; new keys later are an error
    worth knowing about early, so they are added as extra columns by rewriting the header.
    """

    def __init__(self, run_dir: str | os.PathLike, name: str = "metrics", tensorboard: bool = True,
                 resume_step: int | None = None):
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.csv_path = self.run_dir / f"{name}.csv"
        self._rows: list[dict[str, Any]] = []
        if self.csv_path.exists():
            with open(self.csv_path, newline="") as f:
                self._rows = list(csv.DictReader(f))
            if resume_step is not None:
                self._rows = [r for r in self._rows if int(float(r["step"])) <= resume_step]
            else:
                self._rows = []
        self._fields: list[str] = list(self._rows[0].keys()) if self._rows else []
        self._rewrite()
        self._tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self._tb = SummaryWriter(str(self.run_dir / "tb"), purge_step=resume_step)
            except ImportError:  # tensorboard is a dependency, but never fail a run over logging
                self._tb = None

    def _rewrite(self) -> None:
        tmp = self.csv_path.with_suffix(".csv.tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self._fields or ["step"])
            w.writeheader()
            w.writerows(self._rows)
        os.replace(tmp, self.csv_path)

    def log(self, step: int, metrics: dict[str, float]) -> None:
        row = {"step": int(step), **{k: _num(v) for k, v in metrics.items()}}
        new = [k for k in row if k not in self._fields]
        self._rows.append(row)
        if new:
            self._fields += new
            self._rewrite()
        else:
            with open(self.csv_path, "a", newline="") as f:
                csv.DictWriter(f, fieldnames=self._fields).writerow(row)
        if self._tb is not None:
            for k, v in row.items():
                if k != "step" and isinstance(v, float | int) and math.isfinite(v):
                    self._tb.add_scalar(k, v, int(step))

    def close(self) -> None:
        if self._tb is not None:
            self._tb.flush()
            self._tb.close()


def _num(v: Any) -> Any:
    try:
        return float(v)
    except (TypeError, ValueError):
        return v


def format_metrics(metrics: dict[str, float], keys: list[str] | None = None) -> str:
    """``value_loss=0.123 scp_slow_loss=4.56`` for a progress bar or a log line."""
    keys = keys or list(metrics)
    return " ".join(f"{k}={metrics[k]:.4g}" for k in keys if k in metrics)
