"""The regret experiment's figure and tables (the results of :mod:`vision_mscp.theory.experiment`).

:func:`write_outputs` writes ``regret.png`` (:func:`plot_regret`), ``regret_table.md``
(:func:`render_markdown`) and ``results.json``; :func:`summary_lines` is the terminal summary.
Everything here reads the JSON-ready results (and the raw regret curves for the figure); nothing
is recomputed.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from vision_mscp.atomic import atomic_output_file, atomic_write_json, atomic_write_text
from vision_mscp.theory.experiment import FAILURE_PROBLEM

# ---------------------------------------------------------------------------------------------
# Formatting
# ---------------------------------------------------------------------------------------------


def _fmt_n(value: float | None) -> str:
    if value is None:
        return "-"
    if value >= 1000:
        return f"{value:.2g}".replace("e+0", "e").replace("e+", "e")
    return f"{value:.0f}"


def _fmt_c(value: float | None) -> str:
    return "inf (data misses what pi* uses)" if value is None else f"{value:.1f}"


def crossover_text(entry: dict[str, Any], sizes: list[int]) -> str:
    """A readable measured crossover: a number, ``<= N_min`` or ``> N_max``."""
    if entry["status"] == "not_reached":
        return f"> {_fmt_n(sizes[-1])} (never helps)"
    if entry["status"] == "below_grid":
        return f"<= {_fmt_n(sizes[0])}"
    return f"~{_fmt_n(entry['measured'])}"


# ---------------------------------------------------------------------------------------------
# Markdown
# ---------------------------------------------------------------------------------------------


def _title_lines(results: dict[str, Any], command: str | None) -> list[str]:
    """The title and, given the ``command``, the command line with its time."""
    lines = ["# Passive data vs pure online learning (Section 3, Algorithm 4)", ""]
    if command:
        seconds = results.get("command_seconds", results["elapsed_seconds"])
        lines += [f"Command: `{command}` ({seconds:.1f} s inside the command, figure included).", ""]
    return lines


def _regret_table(results: dict[str, Any]) -> list[str]:
    """Cumulative regret (Eq. 3) at ``T`` per ``N`` and problem, the baseline's last, the winners bold."""
    cfg = results["config"]
    probs = results["problems"]
    names = list(probs)
    lines = [
        f"Cumulative regret (Eq. 3) after T = {cfg['online_steps']} online steps, mean ± std over "
        f"{cfg['seeds']} seeds. "
        f"Passive rows: Algorithm 4 with N action-free transitions (offline beta = c d V_max sqrt(zeta), "
        f"c = {cfg['offline_c']:g}); last row: optimistic LSVI with no passive data. gamma = {cfg['gamma']:g}.",
        "",
        "| N | "
        + " | ".join(n + ("" if probs[n]["identifiable"] else " (not identifiable)") for n in names)
        + " |",
        "|---" * (len(names) + 1) + "|",
    ]
    for n in cfg["passive_sizes"]:
        cells = []
        for name in names:
            st = probs[name]["regret_at_T"]["passive"][str(n)]
            best = st["mean"] <= probs[name]["regret_at_T"]["online"]["mean"]
            cell = f"{st['mean']:.0f} ± {st['std']:.0f}"
            cells.append(f"**{cell}**" if best else cell)
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    online_cells = [
        f"{probs[n]['regret_at_T']['online']['mean']:.0f} ± {probs[n]['regret_at_T']['online']['std']:.0f}"
        for n in names
    ]
    lines += ["| online (no passive data) | " + " | ".join(online_cells) + " |", ""]
    lines += ["Bold: the passive learner's mean regret is at most the baseline's.", ""]
    return lines


def _crossover_table(results: dict[str, Any]) -> list[str]:
    """The crossover ``N`` measured at each horizon beside Corollary 3.4's ``C_dagger T / gamma^2``."""
    sizes = results["config"]["passive_sizes"]
    lines = [
        "## Crossover N: measured vs Corollary 3.4",
        "",
        "Predicted: N = C_dagger T / gamma^2, where C_dagger is the coverage coefficient of the proof's event "
        "E-dagger (C_dagger * (1/N) sum phi phi^T >= Sigma_{pi*, s} for all s) for the target goal, computed "
        "from the pooled largest datasets. The corollary holds up to the constant c^2 zeta_1 / zeta_2 it drops, "
        "so only the order of magnitude and the growth with T can be compared.",
        "",
        "| problem | C_dagger | T | predicted N | measured N | measured / predicted |",
        "|---|---|---|---|---|---|",
    ]
    for name, summary in results["problems"].items():
        cross = summary["crossover"]
        for entry in cross["by_horizon"]:
            ratio = entry["measured_over_predicted"]
            lines.append(
                f"| {name} | {_fmt_c(cross['coverage_coefficient'])} | {entry['T']} | {_fmt_n(entry['predicted'])} | "
                f"{crossover_text(entry, sizes)} | {'-' if ratio is None else f'{ratio:.2g}'} |"
            )
    lines.append("")
    return lines


def _offline_error_table(results: dict[str, Any]) -> list[str]:
    """Offline ``sup |V_hat - V*|`` per ``N`` with its log-log slope (Theorem 3.2) and Lemmas F.1-F.2."""
    sizes = results["config"]["passive_sizes"]
    lines = [
        "## Offline estimation error (Theorem 3.2, Lemma F.1)",
        "",
        "sup over (s, g) of |V_hat - V*|, mean over seeds. Slope: log-log slope of the error against N where "
        "it is below V_max / 2 (Theorem 3.2's rate is -1/2). Lemma F.1: the smallest fraction, over N, of seeds "
        "with V_hat <= V* everywhere. Lemma F.2: fraction of seeds at the largest N whose regression error "
        "|T V_hat - T_hat V_hat| stays within Gamma on every reachable pair (Eq. 32).",
        "",
        "| problem | "
        + " | ".join(f"N={n}" for n in sizes)
        + " | slope | Lemma F.1 | Lemma F.2 | VI sweeps |",
        "|---" * (len(sizes) + 5) + "|",
    ]
    for name, summary in results["problems"].items():
        off = summary["offline"]
        slope = off["sup_error_loglog_slope"]
        lines.append(
            f"| {name} | "
            + " | ".join(f"{e:.2f}" for e in off["sup_error_mean"])
            + f" | {'-' if slope is None else f'{slope:.2f}'} | {min(off['lemma_f1_fraction']):.2f} "
            f"| {off['lemma_f2_fraction'][-1]:.2f} | {off['iterations']} |"
        )
    lines.append("")
    return lines


def _failure_section(results: dict[str, Any]) -> list[str]:
    """The non-identifiable failure case (Section 3); no lines when the results have none."""
    failure = results.get("failure_case")
    if not failure:
        return []
    sizes = results["config"]["passive_sizes"]
    problem = results["problems"][FAILURE_PROBLEM]
    vs = failure["value_at_start"]
    oracle = failure["regret_at_T_passive_true_outcome_sets_largest_N"]
    slope = problem["regret_per_step_last_quarter"]
    return [
        "## Failure case: non-identifiable dynamics",
        "",
        f"{problem['description']}.",
        "",
        f"- V_hat overestimates V* by up to {max(failure['max_overestimate_by_N']):.2f} "
        f"(largest N; by N: {', '.join(f'{v:.2f}' for v in failure['max_overestimate_by_N'])}): "
        "more data makes the wrong model more confident.",
        f"- At the start, V* = {vs['v_star']:.2f}; V_hat = {vs['v_hat_assumed_outcome_sets']:.2f} with the "
        f"assumed outcome sets, {vs['v_hat_true_outcome_sets']:.2f} with the true ones (N = {vs['N']}).",
        f"- Regret at T: online {failure['regret_at_T_online']:.0f}; passive best over N "
        f"{failure['regret_at_T_passive_best_N']:.0f}, at the largest N "
        f"{failure['regret_at_T_passive_largest_N']:.0f}; with the true outcome sets {oracle['mean']:.0f}.",
        f"- Regret per step over the last quarter: passive (largest N) {slope['passive'][str(sizes[-1])]:.3f}, "
        f"online {slope['online']:.3f}.",
        f"- Passive data helps at some N: {'yes' if failure['passive_data_helps_at_some_N'] else 'no'}.",
        "",
    ]


def render_markdown(results: dict[str, Any], command: str | None = None) -> str:
    """The markdown report: regret at T, crossover vs Corollary 3.4, offline error, failure case."""
    lines = _title_lines(results, command)
    lines += _regret_table(results)
    lines += _crossover_table(results)
    lines += _offline_error_table(results)
    lines += _failure_section(results)
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Figure
# ---------------------------------------------------------------------------------------------


def _plot_regret_curves(
    ax: Any,
    steps: np.ndarray,
    sizes: list[int],
    passive: np.ndarray,
    online: np.ndarray,
    shown: list[int],
    colours: np.ndarray,
    title: str,
) -> None:
    """Row 1: cumulative regret ``Reg(t)`` (Eq. 3) against ``t``, mean with +-1 std bands, for the
    ``shown`` dataset sizes and the baseline; ``steps`` is ``1..T``."""
    for j in shown:
        mean, std = passive[:, j].mean(axis=0), passive[:, j].std(axis=0)
        ax.plot(steps, mean, color=colours[j], label=f"passive N={sizes[j]}")
        ax.fill_between(steps, mean - std, mean + std, color=colours[j], alpha=0.15, linewidth=0)
    mean, std = online.mean(axis=0), online.std(axis=0)
    ax.plot(steps, mean, color="black", linestyle="--", label="online only")
    ax.fill_between(steps, mean - std, mean + std, color="black", alpha=0.12, linewidth=0)
    ax.set_title(title)
    ax.set_xlabel("online step t")
    ax.set_ylabel("cumulative regret Reg(t) (Eq. 3)")
    ax.legend(fontsize=7, loc="upper left")


def _plot_regret_at_t(ax: Any, summary: dict[str, Any], sizes: list[int], online_steps: int) -> None:
    """Row 2: ``Reg(T)`` against ``N`` beside the baseline, with the measured crossover and
    Corollary 3.4's ``C_dagger T / gamma^2``."""
    at_t = summary["regret_at_T"]
    means = np.array([at_t["passive"][str(n)]["mean"] for n in sizes])
    stds = np.array([at_t["passive"][str(n)]["std"] for n in sizes])
    ax.errorbar(sizes, means, yerr=stds, marker="o", color="tab:blue", capsize=3, label="passive + online")
    o_mean, o_std = at_t["online"]["mean"], at_t["online"]["std"]
    ax.axhline(o_mean, color="black", linestyle="--", label="online only")
    ax.axhspan(o_mean - o_std, o_mean + o_std, color="black", alpha=0.1)
    final = summary["crossover"]["by_horizon"][-1]
    if final["predicted"] is not None:
        ax.axvline(final["predicted"], color="tab:red", linestyle=":", label="Cor. 3.4: C_dagger T / gamma^2")
    if final["measured"] is not None and final["status"] == "interpolated":
        ax.axvline(final["measured"], color="tab:green", linestyle="-.", label="measured crossover")
    ax.set_xscale("log")
    ax.set_xlabel("passive dataset size N")
    ax.set_ylabel(f"Reg(T), T = {online_steps}")
    ax.legend(fontsize=7)


def _plot_offline_error(ax: Any, summary: dict[str, Any], sizes: list[int]) -> None:
    """Row 3: offline ``sup |V_hat - V*|`` and any overestimate against ``N``, with Theorem 3.2's
    slope -1/2 for reference on identifiable problems."""
    off = summary["offline"]
    ax.loglog(sizes, off["sup_error_mean"], marker="o", label="sup |V_hat - V*|")
    over = np.array(off["max_overestimate"])
    if (over > 0).any():
        ax.loglog(
            sizes,
            np.where(over > 0, over, np.nan),
            marker="s",
            color="tab:red",
            label="max (V_hat - V*) > 0: overestimate",
        )
    if summary["identifiable"]:
        ref_n = np.array([sizes[len(sizes) // 2], sizes[-1]], dtype=float)
        ref_e = off["sup_error_mean"][-1] * np.sqrt(ref_n[-1] / ref_n)
        ax.loglog(ref_n, ref_e, color="gray", linestyle=":", label="slope -1/2 (Thm 3.2)")
    ax.set_xlabel("passive dataset size N")
    ax.set_ylabel("offline value error")
    ax.legend(fontsize=7)


def plot_regret(results: dict[str, Any], raw: dict[str, dict[str, np.ndarray]], path: str | Path) -> None:
    """Three rows per problem: regret curves with +-1 std bands; regret at T against N with both
    crossovers; offline error against N. Written atomically as a PNG (Agg, no display)."""
    from matplotlib import cm
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    cfg = results["config"]
    sizes = cfg["passive_sizes"]
    names = list(results["problems"])
    steps = np.arange(1, cfg["online_steps"] + 1)
    shown = sorted(set(np.linspace(0, len(sizes) - 1, min(5, len(sizes))).round().astype(int)))
    colours = cm.viridis(np.linspace(0.0, 0.9, len(sizes)))
    fig = Figure(figsize=(4.2 * len(names), 10.5), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(3, len(names), squeeze=False)
    for col, name in enumerate(names):
        summary = results["problems"][name]
        title = name + ("" if summary["identifiable"] else " (not identifiable)")
        _plot_regret_curves(
            axes[0, col], steps, sizes, raw[name]["passive"], raw[name]["online"], shown, colours, title
        )
        _plot_regret_at_t(axes[1, col], summary, sizes, cfg["online_steps"])
        _plot_offline_error(axes[2, col], summary, sizes)
    with atomic_output_file(path) as tmp:
        fig.savefig(tmp, format="png")


# ---------------------------------------------------------------------------------------------
# Terminal summary and files
# ---------------------------------------------------------------------------------------------


def summary_lines(results: dict[str, Any]) -> list[str]:
    """A few readable lines for the terminal."""
    cfg = results["config"]
    sizes = cfg["passive_sizes"]
    out = [
        f"theory: {len(results['problems'])} problems, {cfg['seeds']} seeds, T={cfg['online_steps']}, "
        f"N in {sizes[0]}..{sizes[-1]} ({results['elapsed_seconds']:.1f} s)"
    ]
    for name, summary in results["problems"].items():
        at_t = summary["regret_at_T"]
        best_n = min(at_t["passive"], key=lambda k: at_t["passive"][k]["mean"])
        final = summary["crossover"]["by_horizon"][-1]
        tag = "" if summary["identifiable"] else " [not identifiable]"
        out.append(
            f"  {name:<14} Reg(T): online {at_t['online']['mean']:.0f}, best passive {at_t['passive'][best_n]['mean']:.0f}"
            f" (N={best_n}); crossover {crossover_text(final, sizes)} vs Cor. 3.4 {_fmt_n(final['predicted'])}{tag}"
        )
    failure = results.get("failure_case")
    if failure:
        out.append(
            f"  failure case: V_hat overestimates V* by up to {max(failure['max_overestimate_by_N']):.2f}; "
            + (
                "passive data never helps"
                if not failure["passive_data_helps_at_some_N"]
                else "passive data helps"
            )
            + f" (true outcome sets would give {failure['regret_at_T_passive_true_outcome_sets_largest_N']['mean']:.0f})"
        )
    return out


def write_outputs(
    results: dict[str, Any],
    raw: dict[str, dict[str, np.ndarray]],
    out_dir: str | Path,
    command: str | None = None,
    started: float | None = None,
) -> dict[str, Path]:
    """Write ``regret.png``, ``regret_table.md`` and ``results.json`` into ``out_dir``, each atomically.

    ``started`` (a ``time.perf_counter()`` reading) lets the tables record the command's time,
    figure included, as ``command_seconds``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {
        "png": out_dir / "regret.png",
        "markdown": out_dir / "regret_table.md",
        "json": out_dir / "results.json",
    }
    plot_regret(results, raw, paths["png"])
    if started is not None:
        results["command_seconds"] = time.perf_counter() - started
    atomic_write_text(paths["markdown"], render_markdown(results, command))
    atomic_write_json(paths["json"], results)
    return paths
