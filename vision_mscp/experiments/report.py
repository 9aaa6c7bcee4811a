"""The report of an experiment: aggregation over seeds, the paper-shaped tables, the CSV, the curves.

Pure functions on results rows (:func:`aggregate_results`, :func:`markdown_tables`, :func:`results_csv`,
:func:`aggregate_curves`, :func:`curve_table`, :func:`difference_intervals`), the readers of the run folders
(:func:`collect_rows`, :func:`collect_curves`) and :func:`write_report`, which writes ``results.md``,
``results.csv`` and ``curves.png``. Never imports the runner.
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vision_mscp.atomic import atomic_output_file, atomic_write_text
from vision_mscp.experiments.spec import (
    ABLATIONS,
    EVAL_CURVE_FILE,
    JOBS_FILE,
    METHOD_LABELS,
    METHOD_ORDER,
    PRETRAIN_EVAL_FILE,
    REPORT_CSV,
    REPORT_MD,
    REPORT_PNG,
    SPLIT_ORDER,
    SUMMARY_FILE,
    TABLE2_METHODS,
    TABLE3_COLUMNS,
    TABLE8_COLUMNS,
    Experiment,
    Job,
    _load_records,
    _now,
    _read_json,
)

# ----------------------------------------------------------------------------- results: pure functions


@dataclass(frozen=True)
class Stat:
    """Mean and sample standard deviation (ddof=1; NaN for one value) of one metric over seeds."""

    mean: float
    std: float
    n: int


@dataclass(frozen=True)
class MethodResult:
    """One method's finished seeds and a :class:`Stat` per metric (``train_success_rate``, ``seconds``, ...)."""

    seeds: tuple[int, ...]
    stats: dict[str, Stat]

    @property
    def n(self) -> int:
        return len(self.seeds)

    def get(self, metric: str) -> Stat | None:
        return self.stats.get(metric)


def mean_std(values: Sequence[float | None]) -> Stat:
    """:class:`Stat` of the finite values among ``values`` (None and NaN are left out; n=0 gives NaN)."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=np.float64)
    if len(v) == 0:
        return Stat(float("nan"), float("nan"), 0)
    return Stat(float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else float("nan"), len(v))


def method_sort_key(method: str) -> tuple[int, str]:
    """Sort key of a method: its place in :data:`METHOD_ORDER`, unknown methods after, by name."""
    return (METHOD_ORDER.index(method) if method in METHOD_ORDER else len(METHOD_ORDER), method)


def _sort_splits(splits: Iterable[str]) -> list[str]:
    return sorted(set(splits), key=lambda s: (SPLIT_ORDER.index(s) if s in SPLIT_ORDER else len(SPLIT_ORDER), s))


def _greedy_splits(keys: Iterable[str]) -> Iterable[str]:
    """``train`` of ``train_success_rate``; a sampled evaluation's ``train_sampled_success_rate`` is no split."""
    return (k[: -len("_success_rate")] for k in keys
            if k.endswith("_success_rate") and not k.endswith("_sampled_success_rate"))


def result_splits(rows: Iterable[dict[str, Any]]) -> list[str]:
    """The evaluation splits in the rows (``train``, ``test``, ``tasks``, ...), in the paper's order."""
    return _sort_splits(_greedy_splits(k for r in rows for k in r))


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def aggregate_results(rows: Iterable[dict[str, Any]]) -> dict[str, MethodResult]:
    """method -> :class:`MethodResult` over the method's rows, methods in :data:`METHOD_ORDER`.

    A row is one finished run: ``method``, ``seed`` and numbers such as ``train_success_rate`` (a fraction),
    ``train_mean_success_length``, ``env_steps``, ``seconds``. A None value (e.g. the mean success length
    of a run without a success) is left out of that metric, so its ``n`` can be below the method's; a seed
    given twice for one method is a ValueError.
    """
    by_method: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        by_method.setdefault(r["method"], []).append(r)
    out: dict[str, MethodResult] = {}
    for method in sorted(by_method, key=method_sort_key):
        group = sorted(by_method[method], key=lambda r: r["seed"])
        seeds = tuple(int(r["seed"]) for r in group)
        if len(set(seeds)) != len(seeds):
            raise ValueError(f"{method}: a seed appears twice in {list(seeds)}")
        metrics = [k for k in dict.fromkeys(k for r in group for k in r) if k not in ("method", "seed")]
        stats = {k: mean_std([float(r[k]) if _is_number(r.get(k)) else None for r in group]) for k in metrics
                 if all(r.get(k) is None or _is_number(r.get(k)) for r in group)}
        out[method] = MethodResult(seeds, stats)
    return out


def format_stat(stat: Stat | None, scale: float = 100.0, decimals: int = 1) -> str:
    """``77.7 ± 2.1`` (values times ``scale``); one value has no std: ``77.7``; none: ``–``."""
    if stat is None or stat.n == 0:
        return "–"
    if stat.n == 1 or not math.isfinite(stat.std):
        return f"{scale * stat.mean:.{decimals}f}"
    return f"{scale * stat.mean:.{decimals}f} ± {scale * stat.std:.{decimals}f}"


def _table(header: list[str], body: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in body]
    return "\n".join(lines)


def paper_table(agg: dict[str, MethodResult], columns: Sequence[tuple[str, str]], name: str,
                splits: Sequence[str]) -> str:
    """Rows ``NAME-TRAIN``, ``NAME-TEST`` (one a split) and ``seeds (n)``; one column a present method, as the paper."""
    cols = [(m, label) for m, label in columns if m in agg]
    body = [[f"{name}-{split.upper()}"] + [format_stat(agg[m].get(f"{split}_success_rate")) for m, _ in cols]
            for split in splits]
    body.append(["seeds (n)"] + [str(agg[m].n) for m, _ in cols])
    return _table(["Task"] + [label for _, label in cols], body)


def markdown_tables(agg: dict[str, MethodResult], name: str, splits: Sequence[str] | None = None) -> str:
    """The paper-shaped tables (success in percent, mean ± std over seeds) and a per-method summary.

    Table 2: oracle_hiql, online_only, hiql, mscp (those present). Table 3 (only with mscp_no_Al or
    mscp_no_slow present): mscp, hiql ("w/o fast SCP", as the paper), mscp_no_Al, mscp_no_slow. Table 8
    (only with mscp_no_scp_tuning present): mscp vs mscp_no_scp_tuning.
    """
    if splits is None:
        splits = _sort_splits(_greedy_splits(k for r in agg.values() for k in r.stats))
    caption = ("Success rate (%) of the final evaluation, mean ± sample standard deviation (ddof=1) over seeds; "
               "n = number of finished seeds")
    if any(r.n == 1 for r in agg.values()):
        caption += "; n=1, no std"
    parts: list[str] = []
    t2 = [(m, METHOD_LABELS[m]) for m in TABLE2_METHODS]
    if any(m in agg for m, _ in t2):
        parts += ["## Table 2: success on the training and held-out levels", "", caption + ".", "",
                  paper_table(agg, t2, name, splits), ""]
    if any(m in agg for m in ABLATIONS):
        parts += ["## Table 3: ablations of multiscale planning", "", caption + ".", "",
                  paper_table(agg, TABLE3_COLUMNS, name, splits), ""]
    if "mscp_no_scp_tuning" in agg:
        parts += ["## Table 8: tuning the SCPs online", "", caption + ".", "",
                  paper_table(agg, TABLE8_COLUMNS, name, splits), ""]
    sampled = [sp for sp in splits if any(r.get(f"{sp}_sampled_success_rate") for r in agg.values())]
    header = (["Method", "n"] + [f"{s} success (%)" for s in splits] + [f"{s} sampled (%)" for s in sampled]
              + [f"{s} mean success length" for s in splits] + ["env steps", "minutes"])
    body = []
    for m, r in agg.items():
        minutes, steps = r.get("seconds"), r.get("env_steps")  # env steps: the mean (a config quantity)
        body.append([f"{METHOD_LABELS.get(m, m)} (`{m}`)", str(r.n)]
                    + [format_stat(r.get(f"{sp}_success_rate")) for sp in splits]
                    + [format_stat(r.get(f"{sp}_sampled_success_rate")) for sp in sampled]
                    + [format_stat(r.get(f"{sp}_mean_success_length"), 1.0) for sp in splits]
                    + [format_stat(steps and Stat(steps.mean, float("nan"), steps.n), 1.0, decimals=0),
                       format_stat(minutes and Stat(minutes.mean / 60, minutes.std / 60, minutes.n), 1.0)])
    parts += ["## All methods", "", caption + "; \"sampled\": the same evaluation with actions sampled at the "
              "exploration temperature instead of greedy; mean success length in steps, over the successful episodes.",
              "", _table(header, body), ""]
    return "\n".join(parts)


CSV_FIELDS_HEAD = ("method", "seed")


def results_csv(rows: Iterable[dict[str, Any]]) -> str:
    """One CSV row per method and seed (methods in :data:`METHOD_ORDER`, then seeds); success as fractions."""
    rows = sorted(rows, key=lambda r: (method_sort_key(r["method"]), r["seed"]))
    splits = result_splits(rows)
    fields = [*CSV_FIELDS_HEAD, *(f"{s}_success_rate" for s in splits),
              *(f"{s}_mean_success_length" for s in splits)]
    fields += [k for k in dict.fromkeys(k for r in rows for k in r) if k not in fields]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in fields})
    return buf.getvalue()


def aggregate_curves(curves: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(steps, mean, std) over seeds at the env steps every seed evaluated at (std ddof=1; 0 for one seed)."""
    if not curves:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    per_seed = []
    for steps, values in curves:
        d = {int(s): float(v) for s, v in zip(steps, values, strict=True) if math.isfinite(float(v))}
        per_seed.append(d)  # a later row at the same step wins (as a resumed eval.csv)
    common = sorted(set.intersection(*(set(d) for d in per_seed)))
    if not common:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    mat = np.array([[d[s] for s in common] for d in per_seed])
    std = mat.std(axis=0, ddof=1) if len(per_seed) > 1 else np.zeros(len(common))
    return np.asarray(common), mat.mean(axis=0), std


def plot_curves(curves: dict[str, dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, int]]], path: Path,
                title: str = "") -> None:
    """One panel a split: each method's mean success (%) vs env steps with a shaded ± std band (PNG)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    splits = _sort_splits(s for c in curves.values() for s in c) or ["train"]
    fig = Figure(figsize=(5.5 * len(splits), 4.0), dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(splits), squeeze=False)[0]
    colours = {m: f"C{i}" for i, m in enumerate(METHOD_ORDER)}
    for ax, split in zip(axes, splits, strict=True):
        for method, by_split in sorted(curves.items(), key=lambda kv: method_sort_key(kv[0])):
            if split not in by_split or len(by_split[split][0]) == 0:
                continue
            steps, mean, std, n = by_split[split]
            c = colours.get(method, "k")
            ax.plot(steps, 100 * mean, color=c, label=f"{METHOD_LABELS.get(method, method)} (n={n})", marker=".")
            if n > 1:
                ax.fill_between(steps, 100 * (mean - std), 100 * (mean + std), color=c, alpha=0.2, linewidth=0)
        ax.set_title(f"{split} success" + (f" ({title})" if title else ""))
        ax.set_xlabel("env steps")
        ax.set_ylabel("success rate (%)")
        ax.set_ylim(-2, 102)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    with atomic_output_file(path) as tmp:
        fig.savefig(tmp, format="png")


# ----------------------------------------------------------------------------- results: from the run folders


def run_row(method: str, seed: int, summary: dict[str, Any]) -> dict[str, Any] | None:
    """The results row of a finished online run's ``summary.json`` (None when it is not finished)."""
    if not summary.get("finished") or not isinstance(summary.get("final_eval"), dict):
        return None
    row: dict[str, Any] = {"method": method, "seed": seed}
    for split, r in summary["final_eval"].items():
        row[f"{split}_success_rate"] = r.get("success_rate")
        row[f"{split}_mean_success_length"] = r.get("mean_success_length")
        row[f"{split}_episodes"] = r.get("num_episodes")
    for split, r in (summary.get("final_eval_sampled") or {}).items():  # the policy as it explores
        row[f"{split}_sampled_success_rate"] = r.get("success_rate")
    for kind, ev in (("greedy", summary["final_eval"]), ("sampled", summary.get("final_eval_sampled") or {})):
        for k, rate in enumerate((ev.get("tasks") or {}).get("task_success_rates") or (), start=1):
            row[f"task{k}_{kind}"] = rate  # the MuJoCo mazes' fixed tasks, one by one
    for k in ("env_steps", "grad_steps", "seconds"):
        row[k] = summary.get(k)
    return row


def _seed_dirs(folder: Path) -> list[tuple[int, Path]]:
    found = []
    for p in folder.glob("seed_*") if folder.is_dir() else []:
        with contextlib.suppress(ValueError):
            found.append((int(p.name[len("seed_"):]), p))
    return sorted(found)


def collect_rows(out: Path, methods: Sequence[str]) -> list[dict[str, Any]]:
    """Rows of every finished ``online/METHOD/seed_S`` run under ``out`` (methods as given, seeds on disk)."""
    rows = []
    for m in methods:
        for seed, d in _seed_dirs(Path(out) / "online" / m):
            row = run_row(m, seed, _read_json(d / SUMMARY_FILE) or {})
            if row is not None:
                rows.append(row)
    return rows


def read_eval_curve(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """split -> (env steps, success rate) from an online run's ``eval.csv``."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError:
        return {}
    out = {}
    cols = [c for c in (rows[0].keys() if rows else []) if c.endswith("_success_rate")]
    for c in cols:
        pairs = [(float(r["step"]), float(r[c])) for r in rows if r.get(c) not in (None, "") and r.get("step")]
        if pairs:
            s, v = zip(*pairs, strict=True)
            out[c[: -len("_success_rate")]] = (np.asarray(s), np.asarray(v))
    return out


def collect_curves(out: Path, rows: Sequence[dict[str, Any]]) -> dict[str, dict[str, tuple]]:
    """method -> split -> (steps, mean, std, n) over the finished runs in ``rows``."""
    per: dict[str, dict[str, list]] = {}
    for r in rows:
        curve = read_eval_curve(Path(out) / "online" / r["method"] / f"seed_{r['seed']}" / EVAL_CURVE_FILE)
        for split, c in curve.items():
            per.setdefault(r["method"], {}).setdefault(split, []).append(c)
    return {m: {s: (*aggregate_curves(cs), len(cs)) for s, cs in by.items()} for m, by in per.items()}


#: eval-pretrain's ceilings shown beside the tables: (key prefix, column label); ``_train``/``_test`` appended.
CEILING_COLUMNS = (("value_greedy_success", "V-greedy"), ("slow_greedy_success", "slow-SCP-greedy"),
                   ("fast_greedy_success", "fast-SCP-greedy"), ("value_step_accuracy", "V step accuracy"))


def _pretrain_table(out: Path) -> str:
    """One row a seed: the pretraining run, its value Spearman and the ceilings of eval-pretrain (in %).

    Columns no seed has a figure for are left out: the Procgen maze's have train and test splits, the
    MuJoCo mazes' the geodesic scores and one ceiling on the fixed tasks."""
    scores = ("value_spearman_train", "value_spearman_test", "value_spearman_geodesic", "value_wall_spearman",
              "value_wall_separation")
    percents = [(f"{k}_{split}", f"{label} {split} (%)") for k, label in CEILING_COLUMNS for split in ("train", "test")]
    percents.append(("value_greedy_success", "V-greedy tasks (%)"))
    header = ["seed", "finished", "steps", "minutes", "value Spearman train", "value Spearman test",
              "value Spearman geodesic", "wall-aware Spearman", "wall separation", *(label for _, label in percents)]
    body = []
    for seed, d in _seed_dirs(Path(out) / "pretrain"):
        s = _read_json(d / SUMMARY_FILE) or {}
        ev = _read_json(d / PRETRAIN_EVAL_FILE) or {}
        body.append([str(seed), "yes" if s.get("finished") else "no", str(s.get("steps", "–")),
                     f"{s['seconds'] / 60:.1f}" if isinstance(s.get("seconds"), (int, float)) else "–",
                     *[f"{ev[k]:.3f}" if isinstance(ev.get(k), (int, float)) else "–" for k in scores],
                     *[f"{100 * ev[k]:.0f}" if isinstance(ev.get(k), (int, float)) else "–" for k, _ in percents]])
    if not body:
        return ""
    keep = [c for c in range(len(header)) if c < 4 or any(row[c] != "–" for row in body)]
    return _table([header[c] for c in keep], [[row[c] for c in keep] for row in body])


def _task_table(rows: Sequence[dict[str, Any]]) -> str:
    """The MuJoCo mazes' fixed tasks one by one: per method, each task's success (%) averaged over its seeds,
    greedy then sampled; empty when no row has them (the Procgen maze)."""
    tasks = sorted({int(k[4:].split("_")[0]) for r in rows for k in r if k.startswith("task") and k[4:5].isdigit()})
    if not tasks:
        return ""
    body = []
    for m in sorted({r["method"] for r in rows}, key=method_sort_key):
        mine = [r for r in rows if r["method"] == m]
        for kind in ("greedy", "sampled"):
            cells = []
            for k in tasks:
                vals = [r[f"task{k}_{kind}"] for r in mine if _is_number(r.get(f"task{k}_{kind}"))]
                cells.append(f"{100 * float(np.mean(vals)):.0f}" if vals else "–")
            if any(c != "–" for c in cells):
                body.append([f"{METHOD_LABELS.get(m, m)} (`{m}`)", kind, str(len(mine)), *cells])
    return _table(["method", "actions", "seeds", *(f"task {k} (%)" for k in tasks)], body) if body else ""


#: Method pairs whose success difference the report gives with a 95% interval (the paper's ordering).
ORDERING_PAIRS = (("mscp", "hiql"), ("hiql", "online_only"), ("mscp", "online_only"))
#: MSCP against each of its ablations (Tables 3 and 8): what the left-out part is worth.
ABLATION_PAIRS = (("mscp", "mscp_no_Al"), ("mscp", "mscp_no_slow"), ("mscp", "mscp_no_scp_tuning"))


def difference_intervals(rows: Sequence[dict[str, Any]], pairs: Sequence[tuple[str, str]] = ORDERING_PAIRS,
                         splits: Sequence[str] = ("train", "test"), draws: int = 20_000,
                         seed: int = 0) -> list[dict[str, Any]]:
    """The mean success difference of each method pair over their common seeds, with a 95% bootstrap interval.

    Two-level bootstrap over seeds and episodes: a draw resamples the common seeds with replacement, then
    each method's episodes of each drawn seed (a binomial draw of its episodes at its observed rate), and
    takes the difference of the two means. ``lo``/``hi``: the 2.5% and 97.5% quantiles of the draws.
    """
    by = {(r["method"], int(r["seed"])): r for r in rows}
    rng = np.random.default_rng(seed)
    out = []
    for a, b in pairs:
        seeds = sorted({s for m, s in by if m == a} & {s for m, s in by if m == b})
        for split in splits:
            key = f"{split}_success_rate"
            ok = [s for s in seeds if _is_number(by[(a, s)].get(key)) and _is_number(by[(b, s)].get(key))]
            if not ok:
                continue
            p = np.array([[by[(m, s)][key] for s in ok] for m in (a, b)], dtype=np.float64)
            n = np.array([[int(by[(m, s)].get(f"{split}_episodes") or 50) for s in ok] for m in (a, b)])
            pick = rng.integers(0, len(ok), size=(draws, len(ok)))
            sampled = rng.binomial(n[:, pick], p[:, pick]) / n[:, pick]  # (2, draws, seeds)
            diff = sampled[0].mean(axis=1) - sampled[1].mean(axis=1)
            out.append({"a": a, "b": b, "split": split, "seeds": len(ok), "difference": float((p[0] - p[1]).mean()),
                        "lo": float(np.quantile(diff, 0.025)), "hi": float(np.quantile(diff, 0.975))})
    return out


def differences_table(rows: Sequence[dict[str, Any]], splits: Sequence[str] = ("train", "test"),
                      pairs: Sequence[tuple[str, str]] = ORDERING_PAIRS) -> str:
    """The markdown table of :func:`difference_intervals` (empty when no pair shares a seed)."""
    found = difference_intervals(rows, pairs=pairs, splits=splits)
    if not found:
        return ""
    body = []
    for d in found:
        verdict = "higher" if d["lo"] > 0 else "lower" if d["hi"] < 0 else "not separated"
        body.append([f"`{d['a']}` − `{d['b']}`", d["split"], str(d["seeds"]), f"{100 * d['difference']:+.1f}",
                     f"[{100 * d['lo']:+.1f}, {100 * d['hi']:+.1f}]", verdict])
    return _table(["difference", "split", "seeds", "points", "95% interval", "first method"], body)


def curve_table(curves: dict[str, dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, int]]]) -> str:
    """The learning curves as numbers: mean ± std success (%) over seeds at each env step every seed evaluated at.

    One row a method and split, one column an env step (those of any method, "–" where a method has none), so
    how fast each method learns reads off beside ``curves.png``. Empty when no curve has a point.
    """
    splits = _sort_splits(s for c in curves.values() for s in c)
    steps = sorted({int(x) for c in curves.values() for (st, *_rest) in c.values() for x in st})
    if not steps:
        return ""
    body = []
    for method, by_split in sorted(curves.items(), key=lambda kv: method_sort_key(kv[0])):
        for split in splits:
            if split not in by_split or len(by_split[split][0]) == 0:
                continue
            st, mean, std, n = by_split[split]
            at = {int(x): (m, d) for x, m, d in zip(st, mean, std, strict=True)}
            cells = [(f"{100 * at[x][0]:.1f} ± {100 * at[x][1]:.1f}" if n > 1 else f"{100 * at[x][0]:.1f}")
                     if x in at else "–" for x in steps]
            body.append([f"{METHOD_LABELS.get(method, method)} (`{method}`)", split, str(n)] + cells)
    return _table(["method", "split", "seeds"] + [f"{x:,}" for x in steps], body)


def _timing_text(out: Path) -> str:
    rec = _load_records(out)
    jobs = rec["jobs"]
    job_s = sum(float(j.get("total_seconds", 0.0)) for j in jobs.values())
    wall_s = sum(float(s.get("seconds", 0.0)) for s in rec["sessions"])
    if not jobs:
        return ""
    states: dict[str, int] = {}
    for j in jobs.values():
        states[j.get("state", "?")] = states.get(j.get("state", "?"), 0) + 1
    counts = ", ".join(f"{v} {k}" for k, v in sorted(states.items()))
    machines = list(dict.fromkeys(s["machine"] for s in rec["sessions"] if s.get("machine")))
    on = f" Machine{'s' if len(machines) > 1 else ''}: {'; '.join(machines)}." if machines else ""
    return (f"Jobs: {counts}. Runner wall time {wall_s / 3600:.2f} h over {len(rec['sessions'])} run(s) of the command "
            f"(jobs parallel: {', '.join(str(s.get('jobs')) for s in rec['sessions'])}); "
            f"sum of job times {job_s / 3600:.2f} h (see {JOBS_FILE}).{on}")


def write_report(exp: Experiment, out: Path, expected: Sequence[Job] = ()) -> list[Path]:
    """Write ``results.md``, ``results.csv`` and ``curves.png`` from the finished runs under ``out``."""
    out = Path(out)
    rows = collect_rows(out, exp.methods)
    splits = result_splits(rows)
    agg = aggregate_results(rows)
    done = {(r["method"], r["seed"]) for r in rows}
    missing = [j for j in expected if j.kind == "online" and (j.method, j.seed) not in done]
    md = [f"# Experiment `{exp.name}`", "",
          f"Written by `vision-mscp experiment {exp.source.name}` on {_now()} from `{out}`. "
          f"Methods: {', '.join(f'`{m}`' for m in exp.methods)}.", ""]
    timing = _timing_text(out)
    if timing:
        md += [timing, ""]
    md.append(markdown_tables(agg, exp.name, splits) if rows else "No online run has finished yet.\n")

    def section(title: str, intro: str, table: str) -> None:  # a titled table, left out when it has no rows
        if table:
            md.extend([f"## {title}", "", intro, "", table, ""])

    section("The paper's ordering",
            "Success differences in percentage points, mean over the seeds both methods finished, with a 95% "
            "interval from a bootstrap over seeds and evaluation episodes. \"higher\": the interval lies above 0.",
            differences_table(rows, splits))
    section("The ablations against MSCP",
            "What each left-out part is worth: MSCP's success minus the ablation's, in percentage points, with the "
            "same 95% interval. \"higher\": MSCP is ahead beyond the noise.",
            differences_table(rows, splits, ABLATION_PAIRS))
    section("The fixed tasks one by one",
            "Success on each of the layout's five fixed tasks (10 episodes a task and seed at the default 50 "
            "episodes), averaged over the seeds: which tasks a method reaches and which it never does.",
            _task_table(rows))
    section("Pretraining runs (Algorithm 3, shared by the methods of a seed) and their ceilings",
            f"Value Spearman and ceilings from `{PRETRAIN_EVAL_FILE}` (`vision-mscp eval-pretrain`). The ceilings "
            "are success rates of agents that know the maze's one-step dynamics and walk up V, toward the slow "
            "SCP's decoded subgoal, or along the fast SCP's prediction, under the evaluation protocol: what the "
            "pretrained parts allow before any policy is learned. On the MuJoCo mazes the Spearman scores are "
            "against the cell geodesic distance (wall-aware: within bins of equal Euclidean distance), the wall "
            "separation ranks pairs with a clear straight line against pairs a wall makes longer, within the same "
            "bins (0 wall-blind, 1 exact), and V-greedy walks cell by cell to the neighbour of highest V on the "
            "fixed tasks.",
            _pretrain_table(out))
    if missing:
        rec = _load_records(out)["jobs"]
        md += ["## Not finished", ""]
        md += [f"- `{j.name}`: {rec.get(j.name, {}).get('state', 'pending')}" for j in missing]
        md.append("")
    curves = collect_curves(out, rows)
    section("Learning curves",
            "Success (%) of the learning-curve evaluations during the online phase (`eval.csv`), mean ± sample std "
            "over seeds at each env step every seed of the method evaluated at; `curves.png` draws them.",
            curve_table(curves))
    md += ["Learning curves: `curves.png` (mean over seeds, shaded ± sample std). Per-seed numbers: `results.csv`.", ""]
    atomic_write_text(out / REPORT_MD, "\n".join(md))
    atomic_write_text(out / REPORT_CSV, results_csv(rows))
    plot_curves(curves, out / REPORT_PNG, title=exp.name)
    return [out / REPORT_MD, out / REPORT_CSV, out / REPORT_PNG]
