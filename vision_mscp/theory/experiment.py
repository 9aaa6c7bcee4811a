"""The regret experiment: when does passive data beat pure online learning?

For each problem and each passive dataset size ``N`` (nested datasets, several seeds) it runs the
offline phase (pessimistic value iteration, Eq. 13-17), then the online phase (the advantage
bandit, Eq. 8 and 18-20) for ``T`` steps, and the pure-online baseline (optimistic LSVI) for the
same ``T`` steps with no passive data. It measures the cumulative regret of Eq. 3, finds the
smallest ``N`` at which the passive learner's regret at ``T`` drops below the baseline's, and sets
it beside Corollary 3.4's ``N >= C_dagger T / gamma^2``. The river maze is the failure case of
Section 3: its dynamics cannot be identified from passive data, and the data misleads.

Outputs (:func:`write_outputs`): ``regret.png``, ``regret_table.md`` and ``results.json``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vision_mscp.atomic import atomic_output_file, atomic_write_json, atomic_write_text
from vision_mscp.theory.online import OptimisticLSVI, PassiveAdvantageBandit, run_online
from vision_mscp.theory.passive import (
    PessimisticValueIteration,
    corollary_crossover,
    coverage_coefficient,
    paper_beta,
)
from vision_mscp.theory.problems import (
    GoalMDP,
    build_problem,
    is_identifiable,
    optimal_policy_distribution,
    outcome_set_from_transitions,
    sample_passive_transitions,
    solve_optimal,
    transition_counts,
)

ProgressFn = Callable[[int], None]

DEFAULT_PROBLEMS: tuple[str, ...] = ("maze", "slippery_maze", "lqg", "river_maze")
FAILURE_PROBLEM = "river_maze"
CURVE_POINTS = 120  # points kept per regret curve in results.json
OFFLINE_PROGRESS_UNITS = 500  # progress-bar weight of one offline phase, in online steps


@dataclass(frozen=True)
class ExperimentConfig:
    """Settings of :func:`run_experiment`.

    Attributes:
        seeds: independent repetitions (passive dataset and online run) per ``N``.
        online_steps: ``T``, online steps per run.
        passive_sizes: the passive dataset sizes ``N`` (nested: each is a prefix of the largest).
        problems: problem names (see :func:`vision_mscp.theory.problems.build_problem`).
        gamma: discount of every problem.
        offline_c: the constant ``c`` in ``beta = c d V_max sqrt(zeta)`` (Eq. 31). The proof needs
            ``c`` of about 23, for which ``V_hat`` stays 0 at every affordable ``N``; a smaller
            ``c`` keeps the shape of Lemma F.2's ``beta`` and makes the effect visible.
        offline_lambda: ridge ``lambda`` of Eq. 14 (Lemma F.2: 1).
        xi: confidence level inside ``zeta`` (Eq. 31).
        bonus_scale: online exploration radius ``beta = bonus_scale * V_max`` (Eq. 19), the same
            for the passive learner and the baseline; ``lambda = bonus_scale^2`` for both.
        behavior_episode_length: episode length of the random behaviour policy that made the data.
        crossover_fractions: fractions of ``T`` at which the crossover is also measured.
    """

    seeds: int = 5
    online_steps: int = 3000
    passive_sizes: tuple[int, ...] = (30, 100, 300, 1000, 3000, 10000, 30000, 100000)
    problems: tuple[str, ...] = DEFAULT_PROBLEMS
    gamma: float = 0.9
    offline_c: float = 0.001
    offline_lambda: float = 1.0
    xi: float = 0.1
    bonus_scale: float = 0.1
    behavior_episode_length: int = 20
    crossover_fractions: tuple[float, ...] = (0.25, 0.5, 1.0)


def quick_config(seeds: int = 2) -> ExperimentConfig:
    """A smoke-test sized configuration (a few seconds)."""
    return ExperimentConfig(seeds=seeds, online_steps=600, passive_sizes=(100, 1000, 10000, 100000))


# ---------------------------------------------------------------------------------------------
# Measurements
# ---------------------------------------------------------------------------------------------


def measure_crossover(sizes: list[int], passive_regret: list[float], online_regret: float) -> dict[str, Any]:
    """The smallest ``N`` from which on the passive learner's mean regret is at most the baseline's.

    Linear interpolation of the regret difference in ``log N`` between the last grid point where
    passive data did not help and the first from which it always does.

    Returns:
        ``{"status": "interpolated" | "below_grid" | "not_reached", "value": float | None}``;
        ``below_grid``: it helps already at the smallest ``N`` (``value`` = that N);
        ``not_reached``: it does not help at the largest ``N`` (``value`` None).
    """
    diff = np.asarray(passive_regret, dtype=np.float64) - online_regret
    helps = diff <= 0
    if not helps[-1]:
        return {"status": "not_reached", "value": None}
    first = len(helps) - 1
    while first > 0 and helps[first - 1]:
        first -= 1
    if first == 0:
        return {"status": "below_grid", "value": float(sizes[0])}
    lo, hi = math.log(sizes[first - 1]), math.log(sizes[first])
    d_lo, d_hi = diff[first - 1], diff[first]
    frac = d_lo / (d_lo - d_hi) if d_lo != d_hi else 1.0
    return {"status": "interpolated", "value": float(math.exp(lo + frac * (hi - lo)))}


def loglog_slope(sizes: list[int], errors: list[float], ceiling: float) -> float | None:
    """Least-squares slope of ``log(error)`` on ``log N`` over points with ``0 < error < ceiling``."""
    pts = [(math.log(n), math.log(e)) for n, e in zip(sizes, errors, strict=True) if 0 < e < ceiling]
    if len(pts) < 2:
        return None
    x, y = np.array(pts).T
    return float(np.polyfit(x, y, 1)[0])


def growth_ratio(cumulative: np.ndarray, half: int) -> float | None:
    """``(Reg(T) - Reg(T/2)) / Reg(T/2)`` pooled over runs: 1 for linear regret, below 1 for sublinear.

    None when ``Reg(T/2) = 0``.
    """
    first = float(cumulative[:, half - 1].sum())
    return None if first <= 0 else float(cumulative[:, -1].sum()) / first - 1.0


def _stats(values: np.ndarray) -> dict[str, Any]:
    return {"mean": float(values.mean()), "std": float(values.std()), "per_seed": [float(v) for v in values]}


def _curve(cumulative: np.ndarray) -> dict[str, list[float]]:
    idx = np.unique(np.linspace(0, cumulative.shape[1] - 1, CURVE_POINTS).round().astype(int))
    return {
        "mean": [round(float(v), 2) for v in cumulative[:, idx].mean(axis=0)],
        "std": [round(float(v), 2) for v in cumulative[:, idx].std(axis=0)],
    }


def _curve_steps(online_steps: int) -> list[int]:
    idx = np.unique(np.linspace(0, online_steps - 1, CURVE_POINTS).round().astype(int))
    return [int(i) + 1 for i in idx]


# ---------------------------------------------------------------------------------------------
# One problem
# ---------------------------------------------------------------------------------------------


def _passive_counts(mdp: GoalMDP, config: ExperimentConfig, problem_index: int) -> np.ndarray:
    """Pair counts ``(seeds * len(sizes), S, S)``, seed-major, nested datasets within a seed."""
    sizes = config.passive_sizes
    out = np.empty((config.seeds * len(sizes), mdp.n_states, mdp.n_states))
    for seed in range(config.seeds):
        rng = np.random.default_rng([seed, problem_index, 0])
        froms, tos = sample_passive_transitions(mdp, max(sizes), rng, config.behavior_episode_length)
        for j, n in enumerate(sizes):
            out[seed * len(sizes) + j] = transition_counts(froms[:n], tos[:n], mdp.n_states)
    return out


def run_problem(
    name: str, config: ExperimentConfig, problem_index: int = 0, progress: ProgressFn | None = None
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Offline phase, online phase and baseline on one problem.

    Returns:
        ``(summary, curves)``: the JSON-ready summary and the full cumulative-regret arrays
        (``"passive"``: ``(seeds, len(sizes), T)``, ``"online"``: ``(seeds, T)``) for plotting.
    """
    mdp = build_problem(name, gamma=config.gamma)
    sizes = list(config.passive_sizes)
    seeds, n_sizes, steps = config.seeds, len(sizes), config.online_steps
    goal = mdp.target_goal
    optimal = solve_optimal(mdp)
    v_star = optimal.values
    d = 2 * mdp.n_states  # dimension of phi(s, s') (Eq. 48)

    # Offline phase, every goal, all datasets at once (Algorithm 4, lines 1-11).
    counts = _passive_counts(mdp, config, problem_index)
    betas = np.array(
        [paper_beta(d, n, mdp.gamma, config.xi, config.offline_c, mdp.r_max) for n in sizes] * seeds
    )
    pvi = PessimisticValueIteration(
        counts, mdp.outcome_sets, mdp.rewards, mdp.gamma, betas, config.offline_lambda
    )
    offline = pvi.solve()
    v_hat = offline.values  # (B, S, G)
    gap = (v_hat - v_star[None]).reshape(seeds, n_sizes, mdp.n_states, mdp.n_states)
    tol = 1e-9 * mdp.v_max
    sup_error = np.abs(gap).max(axis=(2, 3))  # (seeds, sizes)
    overestimate = gap.max(axis=(2, 3))
    lemma_f1 = (gap <= tol).all(axis=(2, 3))  # V_hat <= V* everywhere (Eq. 28)
    lemma_f2 = pvi.lemma_f2_event(v_hat).reshape(seeds, n_sizes)  # Eq. 32 on the outcome supports
    if progress:
        progress(OFFLINE_PROGRESS_UNITS)

    # Online phase: the advantage bandit on top of each V_hat, and the pure-online baseline.
    beta_online = config.bonus_scale * mdp.v_max
    lam_online = config.bonus_scale**2
    bandit = PassiveAdvantageBandit(
        v_hat[:, :, goal],
        mdp.rewards[:, goal],
        mdp.gamma,
        mdp.n_actions,
        beta_online,
        lam_online,
        np.random.default_rng([problem_index, 1]),
    )
    passive_run = run_online(
        mdp, bandit, steps, np.random.default_rng([problem_index, 2]), goal, v_star[:, goal], progress
    )
    baseline = OptimisticLSVI(
        mdp, goal, seeds, beta_online, lam_online, np.random.default_rng([problem_index, 3])
    )
    online_run = run_online(
        mdp, baseline, steps, np.random.default_rng([problem_index, 4]), goal, v_star[:, goal], progress
    )
    passive_cum = passive_run.cumulative_regret.reshape(seeds, n_sizes, steps)
    online_cum = online_run.cumulative_regret

    # Coverage coefficient and Corollary 3.4 (pooled largest datasets, the target goal).
    pooled = counts.reshape(seeds, n_sizes, mdp.n_states, mdp.n_states)[:, -1].sum(axis=0)
    pi_star = optimal_policy_distribution(optimal, goal)
    c_dagger = coverage_coefficient(pooled, mdp.transitions, pi_star, mdp.gamma)
    by_horizon = []
    for fraction in config.crossover_fractions:
        t_end = max(1, int(round(fraction * steps)))
        measured = measure_crossover(
            sizes, list(passive_cum[:, :, t_end - 1].mean(axis=0)), float(online_cum[:, t_end - 1].mean())
        )
        predicted = corollary_crossover(c_dagger, t_end, mdp.gamma) if math.isfinite(c_dagger) else None
        interpolated = measured["status"] == "interpolated"
        ratio = measured["value"] / predicted if interpolated and predicted else None
        by_horizon.append(
            {
                "T": t_end,
                "predicted": predicted,
                "measured": measured["value"],
                "status": measured["status"],
                "measured_over_predicted": ratio,
            }
        )

    half, quarter = steps // 2, max(1, steps // 4)

    def late_slope(cum: np.ndarray) -> np.ndarray:
        return (cum[..., -1] - cum[..., -quarter - 1]) / quarter

    summary: dict[str, Any] = {
        "description": mdp.description,
        "identifiable": is_identifiable(mdp.transitions, mdp.outcome_sets),
        "n_states": mdp.n_states,
        "n_actions": mdp.n_actions,
        "feature_dim_state_state": d,
        "gamma": mdp.gamma,
        "v_max": mdp.v_max,
        "optimal_value_at_start": float(v_star[mdp.start_state, goal]),
        "passive_sizes": sizes,
        "offline": {
            "beta": [float(b) for b in betas[:n_sizes]],
            "iterations": offline.iterations,
            "converged": offline.converged,
            "lipschitz_constant_max": float(pvi.lipschitz_constant().max()),
            "sup_error_mean": [float(v) for v in sup_error.mean(axis=0)],
            "max_overestimate": [float(v) for v in overestimate.max(axis=0)],
            "lemma_f1_fraction": [float(v) for v in lemma_f1.mean(axis=0)],
            "lemma_f2_fraction": [float(v) for v in lemma_f2.mean(axis=0)],
            "sup_error_loglog_slope": loglog_slope(sizes, list(sup_error.mean(axis=0)), 0.5 * mdp.v_max),
        },
        "regret_at_T": {
            "T": steps,
            "passive": {str(n): _stats(passive_cum[:, j, -1]) for j, n in enumerate(sizes)},
            "online": _stats(online_cum[:, -1]),
        },
        "regret_per_step_last_quarter": {
            "passive": {str(n): float(late_slope(passive_cum[:, j]).mean()) for j, n in enumerate(sizes)},
            "online": float(late_slope(online_cum).mean()),
        },
        "second_half_over_first_half": {
            "passive": {str(n): growth_ratio(passive_cum[:, j], half) for j, n in enumerate(sizes)},
            "online": growth_ratio(online_cum, half),
        },
        # None where the data misses a direction the optimal policy uses (C_dagger infinite)
        "crossover": {
            "coverage_coefficient": c_dagger if math.isfinite(c_dagger) else None,
            "by_horizon": by_horizon,
        },
        "curves": {
            "t": _curve_steps(steps),
            "passive": {str(n): _curve(passive_cum[:, j]) for j, n in enumerate(sizes)},
            "online": _curve(online_cum),
        },
    }
    if name == FAILURE_PROBLEM:
        summary["failure_case"] = _failure_details(mdp, config, counts, v_star, summary, problem_index)
    return summary, {"passive": passive_cum, "online": online_cum}


def _failure_details(
    mdp: GoalMDP,
    config: ExperimentConfig,
    counts: np.ndarray,
    v_star: np.ndarray,
    summary: dict[str, Any],
    problem_index: int,
) -> dict[str, Any]:
    """What goes wrong in the non-identifiable problem, and what knowing the outcome sets would fix."""
    sizes = list(config.passive_sizes)
    seeds, n_sizes = config.seeds, len(sizes)
    largest = counts.reshape(seeds, n_sizes, mdp.n_states, mdp.n_states)[:, -1]
    d = 2 * mdp.n_states
    beta = paper_beta(d, sizes[-1], mdp.gamma, config.xi, config.offline_c, mdp.r_max)
    goal, start = mdp.target_goal, mdp.start_state
    true_sets = outcome_set_from_transitions(mdp.transitions)
    values = {}
    for label, sets in (("assumed_outcome_sets", mdp.outcome_sets), ("true_outcome_sets", true_sets)):
        solved = PessimisticValueIteration(
            largest, sets, mdp.rewards, mdp.gamma, beta, config.offline_lambda
        ).solve()
        values[label] = solved.values[:, :, goal]
    # The same online learner, but on the V_hat an oracle that knows the outcome sets would compute.
    beta_online = config.bonus_scale * mdp.v_max
    oracle = PassiveAdvantageBandit(
        values["true_outcome_sets"],
        mdp.rewards[:, goal],
        mdp.gamma,
        mdp.n_actions,
        beta_online,
        config.bonus_scale**2,
        np.random.default_rng([problem_index, 5]),
    )
    oracle_run = run_online(
        mdp, oracle, config.online_steps, np.random.default_rng([problem_index, 6]), goal, v_star[:, goal]
    )
    passive_at_t = summary["regret_at_T"]["passive"]
    online_at_t = summary["regret_at_T"]["online"]["mean"]
    return {
        "why": "river cells ignore the action, yet passive data there looks like random-action walking on land",
        "identifiable_from_passive_data": False,
        "max_overestimate_by_N": summary["offline"]["max_overestimate"],
        "value_at_start": {
            "v_star": float(v_star[start, goal]),
            "v_hat_assumed_outcome_sets": float(values["assumed_outcome_sets"][:, start].mean()),
            "v_hat_true_outcome_sets": float(values["true_outcome_sets"][:, start].mean()),
            "N": sizes[-1],
        },
        "regret_at_T_online": online_at_t,
        "regret_at_T_passive_largest_N": passive_at_t[str(sizes[-1])]["mean"],
        "regret_at_T_passive_best_N": min(v["mean"] for v in passive_at_t.values()),
        "regret_at_T_passive_true_outcome_sets_largest_N": _stats(oracle_run.cumulative_regret[:, -1]),
        "passive_data_helps_at_some_N": any(v["mean"] <= online_at_t for v in passive_at_t.values()),
    }


# ---------------------------------------------------------------------------------------------
# The whole experiment
# ---------------------------------------------------------------------------------------------


def progress_total(config: ExperimentConfig) -> int:
    """Units the progress callback of :func:`run_experiment` will receive in total."""
    return len(config.problems) * (OFFLINE_PROGRESS_UNITS + 2 * config.online_steps)


def run_experiment(
    config: ExperimentConfig, progress: ProgressFn | None = None
) -> tuple[dict[str, Any], dict[str, dict[str, np.ndarray]]]:
    """Run every problem of ``config``; returns the JSON-ready results and the raw curves."""
    started = time.perf_counter()
    problems: dict[str, Any] = {}
    raw: dict[str, dict[str, np.ndarray]] = {}
    for index, name in enumerate(config.problems):
        problems[name], raw[name] = run_problem(name, config, index, progress)
    results: dict[str, Any] = {
        "paper": "Section 3 (Theorems 3.2, 3.3, Corollary 3.4) of the MSCP paper, Algorithm 4",
        "config": asdict(config),
        "problems": problems,
    }
    if FAILURE_PROBLEM in problems:
        results["failure_case"] = problems[FAILURE_PROBLEM].pop("failure_case")
    results["elapsed_seconds"] = time.perf_counter() - started
    return results, raw


# ---------------------------------------------------------------------------------------------
# Reporting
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


def render_markdown(results: dict[str, Any], command: str | None = None) -> str:
    """The markdown report: regret at T, crossover vs Corollary 3.4, offline error, failure case."""
    cfg = results["config"]
    probs = results["problems"]
    names = list(probs)
    sizes = cfg["passive_sizes"]
    steps = cfg["online_steps"]
    lines = ["# Passive data vs pure online learning (Section 3, Algorithm 4)", ""]
    if command:
        seconds = results.get("command_seconds", results["elapsed_seconds"])
        lines += [f"Command: `{command}` ({seconds:.1f} s inside the command, figure included).", ""]
    lines += [
        f"Cumulative regret (Eq. 3) after T = {steps} online steps, mean ± std over {cfg['seeds']} seeds. "
        f"Passive rows: Algorithm 4 with N action-free transitions (offline beta = c d V_max sqrt(zeta), "
        f"c = {cfg['offline_c']:g}); last row: optimistic LSVI with no passive data. gamma = {cfg['gamma']:g}.",
        "",
        "| N | "
        + " | ".join(n + ("" if probs[n]["identifiable"] else " (not identifiable)") for n in names)
        + " |",
        "|---" * (len(names) + 1) + "|",
    ]
    for n in sizes:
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

    lines += [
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
    for name in names:
        cross = probs[name]["crossover"]
        for entry in cross["by_horizon"]:
            ratio = entry["measured_over_predicted"]
            lines.append(
                f"| {name} | {_fmt_c(cross['coverage_coefficient'])} | {entry['T']} | {_fmt_n(entry['predicted'])} | "
                f"{crossover_text(entry, sizes)} | {'-' if ratio is None else f'{ratio:.2g}'} |"
            )
    lines.append("")

    lines += [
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
    for name in names:
        off = probs[name]["offline"]
        slope = off["sup_error_loglog_slope"]
        lines.append(
            f"| {name} | "
            + " | ".join(f"{e:.2f}" for e in off["sup_error_mean"])
            + f" | {'-' if slope is None else f'{slope:.2f}'} | {min(off['lemma_f1_fraction']):.2f} "
            f"| {off['lemma_f2_fraction'][-1]:.2f} | {off['iterations']} |"
        )
    lines.append("")

    failure = results.get("failure_case")
    if failure:
        name = FAILURE_PROBLEM
        vs = failure["value_at_start"]
        oracle = failure["regret_at_T_passive_true_outcome_sets_largest_N"]
        slope = probs[name]["regret_per_step_last_quarter"]
        lines += [
            "## Failure case: non-identifiable dynamics",
            "",
            f"{probs[name]['description']}.",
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
    return "\n".join(lines)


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
        passive, online = raw[name]["passive"], raw[name]["online"]
        title = name + ("" if summary["identifiable"] else " (not identifiable)")

        ax = axes[0, col]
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

        ax = axes[1, col]
        at_t = summary["regret_at_T"]
        means = np.array([at_t["passive"][str(n)]["mean"] for n in sizes])
        stds = np.array([at_t["passive"][str(n)]["std"] for n in sizes])
        ax.errorbar(
            sizes, means, yerr=stds, marker="o", color="tab:blue", capsize=3, label="passive + online"
        )
        o_mean, o_std = at_t["online"]["mean"], at_t["online"]["std"]
        ax.axhline(o_mean, color="black", linestyle="--", label="online only")
        ax.axhspan(o_mean - o_std, o_mean + o_std, color="black", alpha=0.1)
        final = summary["crossover"]["by_horizon"][-1]
        if final["predicted"] is not None:
            ax.axvline(
                final["predicted"], color="tab:red", linestyle=":", label="Cor. 3.4: C_dagger T / gamma^2"
            )
        if final["measured"] is not None and final["status"] == "interpolated":
            ax.axvline(final["measured"], color="tab:green", linestyle="-.", label="measured crossover")
        ax.set_xscale("log")
        ax.set_xlabel("passive dataset size N")
        ax.set_ylabel(f"Reg(T), T = {cfg['online_steps']}")
        ax.legend(fontsize=7)

        ax = axes[2, col]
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
    with atomic_output_file(path) as tmp:
        fig.savefig(tmp, format="png")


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
