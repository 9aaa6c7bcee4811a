"""Compare methods from ``vision-mscp evaluate --json --out FILE`` results: a table over seeds and the ordering.

Each FILE is one evaluation of one online run. The method is the file's ``method``; the seed is the run's
``train.seed`` (its ``config.yaml``). Files with the same method and evaluation mode (temperature,
revisit temperature) are the seeds of one row. Prints, per evaluation mode, a markdown table of success
(mean ± sample std over seeds, then each seed's train / test) and the paper's ordering (mscp − hiql,
hiql − online_only, mscp − online_only) with 95% intervals from the experiment report's two-level
bootstrap over seeds and episodes (vision_mscp/experiments/report.py: difference_intervals).

    python scripts/compare_evals.py runs/*/eval_revisit1.json
    python scripts/compare_evals.py runs/*/eval_*.json --json      # the rows and intervals as one JSON object
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import yaml

from vision_mscp.experiments.report import (
    difference_intervals,
    differences_table,
    format_stat,
    mean_std,
    method_sort_key,
)


def read_eval(path: Path) -> dict[str, Any]:
    """One results row (method, seed, mode, per-split success and episodes) from an evaluate JSON file."""
    try:
        d = json.loads(path.read_text())
        run = Path(d["run"])
        seed = int(yaml.safe_load((run / "config.yaml").read_text())["train"]["seed"])
        temperature = float(d.get("temperature") or 0.0)
        revisit = 0.0 if temperature > 0 else float(d.get("revisit_temperature") or 0.0)  # sampling ignores it
        row: dict[str, Any] = {"method": d["method"], "seed": seed, "file": str(path), "mode": (temperature, revisit)}
        for split, r in d["splits"].items():
            row[f"{split}_success_rate"] = r["success_rate"]
            row[f"{split}_episodes"] = r["num_episodes"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise SystemExit(f"error: {path}: not a readable `vision-mscp evaluate --json` result whose run folder "
                         f"has its config.yaml ({type(e).__name__}: {e}); pass the files that evaluate wrote") from None
    return row


def mode_name(mode: tuple[float, float]) -> str:
    temperature, revisit = mode
    if temperature > 0:
        return f"sampled at temperature {temperature:g}"
    return "greedy, the mode at every step" if not revisit else f"greedy, revisits sampled at {revisit:g}"


def mode_report(rows: list[dict[str, Any]]) -> str:
    """The markdown table and ordering of one evaluation mode's rows."""
    by_method: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        by_method[r["method"]].append(r)
    lines = ["| method | seeds | train (%) | test (%) | per seed, train / test |", "|---|---|---|---|---|"]
    for method in sorted(by_method, key=method_sort_key):
        rs = sorted(by_method[method], key=lambda r: r["seed"])
        per_seed = ", ".join(f"{r['seed']}: {100 * r['train_success_rate']:.0f} / {100 * r['test_success_rate']:.0f}"
                             for r in rs)
        lines.append(f"| `{method}` | {len(rs)} | {format_stat(mean_std([r['train_success_rate'] for r in rs]))} | "
                     f"{format_stat(mean_std([r['test_success_rate'] for r in rs]))} | {per_seed} |")
    differences = differences_table(rows)
    return "\n".join([*lines, "", differences] if differences else lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="+", type=Path, metavar="FILE", help="evaluate JSON results")
    ap.add_argument("--json", action="store_true", help="print the rows and the intervals as one JSON object")
    args = ap.parse_args(argv)
    rows = [read_eval(p) for p in args.files]
    seen: dict[tuple, str] = {}
    for r in rows:
        key = (r["method"], r["seed"], r["mode"])
        if key in seen:
            raise SystemExit(f"error: {r['file']}: {r['method']} seed {r['seed']} in this mode is also in "
                             f"{seen[key]}; pass one evaluation of each run and mode")
        seen[key] = r["file"]
    modes = sorted({r["mode"] for r in rows})
    if args.json:
        out = [{"mode": mode_name(m), "rows": [r for r in rows if r["mode"] == m],
                "differences": difference_intervals([r for r in rows if r["mode"] == m])} for m in modes]
        print(json.dumps(out, indent=1))
        return 0
    for m in modes:
        print(f"### {mode_name(m)}\n\n{mode_report([r for r in rows if r['mode'] == m])}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
