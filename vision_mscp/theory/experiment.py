"""The regret experiment: when does passive data beat pure online learning?

For each problem and each passive dataset size ``N`` (nested datasets, several seeds) it runs the
offline phase (pessimistic value iteration, Eq. 13-17), then the online phase (the advantage
bandit, Eq. 8 and 18-20) for ``T`` steps, and the pure-online baseline (optimistic LSVI) for the
same ``T`` steps with no passive data. It measures the cumulative regret of Eq. 3, finds the
smallest ``N`` at which the passive learner's regret at ``T`` drops below the baseline's, and sets
it beside Corollary 3.4's ``N >= C_dagger T / gamma^2``. The river maze is the failure case of
Section 3: its dynamics cannot be identified from passive data, and the data misleads.

The figure and tables are rendered by :mod:`vision_mscp.theory.report` (its
:func:`~vision_mscp.theory.report.write_outputs` writes ``regret.png``, ``regret_table.md`` and
``results.json``); this module does not import it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from vision_mscp.theory.online import OptimisticLSVI, PassiveAdvantageBandit, run_online
from vision_mscp.theory.passive import (
    PassiveValueResult,
    PessimisticValueIteration,
    corollary_crossover,
    coverage_coefficient,
    paper_beta,
)
from vision_mscp.theory.problems import (
    GoalMDP,
    OptimalSolution,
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


def feature_dim(mdp: GoalMDP) -> int:
    """The dimension ``d = 2 |S|`` of the one-hot state-state feature ``phi(s, s')`` (Eq. 48)."""
    return 2 * mdp.n_states  # dimension of phi(s, s') (Eq. 48)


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


@dataclass(frozen=True)
class OfflinePhase:
    """Algorithm 4's offline phase on one problem, every seed and dataset size at once.

    Attributes:
        counts: pair counts ``(seeds * len(sizes), S, S)``, seed-major (:func:`_passive_counts`).
        betas: the offline ``beta`` of Eq. 31 per dataset, ``(seeds * len(sizes),)``.
        pvi: the pessimistic value iteration that was solved (Eq. 13-17).
        result: its solution; ``result.values`` is ``V_hat``, ``(seeds * len(sizes), S, G)``.
        sup_error: ``sup_{s,g} |V_hat - V*|``, ``(seeds, len(sizes))``.
        overestimate: ``max_{s,g} (V_hat - V*)``, ``(seeds, len(sizes))``.
        lemma_f1: whether ``V_hat <= V*`` everywhere (Eq. 28), ``(seeds, len(sizes))``.
        lemma_f2: whether Lemma F.2's event (Eq. 32) holds, ``(seeds, len(sizes))``.
    """

    counts: np.ndarray
    betas: np.ndarray
    pvi: PessimisticValueIteration
    result: PassiveValueResult
    sup_error: np.ndarray
    overestimate: np.ndarray
    lemma_f1: np.ndarray
    lemma_f2: np.ndarray


def run_offline_phase(
    mdp: GoalMDP, config: ExperimentConfig, problem_index: int, v_star: np.ndarray
) -> OfflinePhase:
    """Sample the passive datasets and solve pessimistic value iteration for every goal on all of them
    (Algorithm 4, lines 1-11), then compare ``V_hat`` with ``V*`` (``v_star``, ``(S, G)``)."""
    sizes = list(config.passive_sizes)
    seeds, n_sizes = config.seeds, len(sizes)
    d = feature_dim(mdp)
    counts = _passive_counts(mdp, config, problem_index)
    betas = np.array(
        [paper_beta(d, n, mdp.gamma, config.xi, config.offline_c, mdp.r_max) for n in sizes] * seeds
    )
    pvi = PessimisticValueIteration(
        counts, mdp.outcome_sets, mdp.rewards, mdp.gamma, betas, config.offline_lambda
    )
    result = pvi.solve()
    v_hat = result.values  # (B, S, G)
    gap = (v_hat - v_star[None]).reshape(seeds, n_sizes, mdp.n_states, mdp.n_states)
    tol = 1e-9 * mdp.v_max
    return OfflinePhase(
        counts=counts,
        betas=betas,
        pvi=pvi,
        result=result,
        sup_error=np.abs(gap).max(axis=(2, 3)),  # (seeds, sizes)
        overestimate=gap.max(axis=(2, 3)),
        lemma_f1=(gap <= tol).all(axis=(2, 3)),  # V_hat <= V* everywhere (Eq. 28)
        lemma_f2=pvi.lemma_f2_event(v_hat).reshape(seeds, n_sizes),  # Eq. 32 on the outcome supports
    )


def _online_radius(mdp: GoalMDP, config: ExperimentConfig) -> tuple[float, float]:
    """Online ``(beta, lambda)``, the same for both learners: ``beta = bonus_scale * V_max`` (Eq. 19)
    and ``lambda = bonus_scale^2``."""
    return config.bonus_scale * mdp.v_max, config.bonus_scale**2


def run_passive_learner(
    mdp: GoalMDP,
    config: ExperimentConfig,
    v_hat_goal: np.ndarray,
    v_star: np.ndarray,
    rng_keys: tuple[list[int], list[int]],
    progress: ProgressFn | None = None,
) -> np.ndarray:
    """Algorithm 4's online phase: the advantage bandit (Eq. 8, 18-20) on top of each ``V_hat``.

    Args:
        v_hat_goal: ``V_hat(., target goal)``, ``(B, S)``: one online run per row.
        v_star: ``V*``, ``(S, G)``.
        rng_keys: seeds of the bandit's generator and of the environment's.

    Returns:
        The cumulative regret of Eq. 3, ``(B, T)``.
    """
    goal = mdp.target_goal
    beta_online, lam_online = _online_radius(mdp, config)
    bandit = PassiveAdvantageBandit(
        v_hat_goal,
        mdp.rewards[:, goal],
        mdp.gamma,
        mdp.n_actions,
        beta_online,
        lam_online,
        np.random.default_rng(rng_keys[0]),
    )
    run = run_online(
        mdp, bandit, config.online_steps, np.random.default_rng(rng_keys[1]), goal, v_star[:, goal], progress
    )
    return run.cumulative_regret


def run_baseline(
    mdp: GoalMDP,
    config: ExperimentConfig,
    v_star: np.ndarray,
    problem_index: int,
    progress: ProgressFn | None = None,
) -> np.ndarray:
    """The pure-online baseline: optimistic LSVI with no passive data, one run per seed.

    Returns:
        The cumulative regret of Eq. 3, ``(seeds, T)``.
    """
    goal = mdp.target_goal
    beta_online, lam_online = _online_radius(mdp, config)
    baseline = OptimisticLSVI(
        mdp, goal, config.seeds, beta_online, lam_online, np.random.default_rng([problem_index, 3])
    )
    run = run_online(
        mdp,
        baseline,
        config.online_steps,
        np.random.default_rng([problem_index, 4]),
        goal,
        v_star[:, goal],
        progress,
    )
    return run.cumulative_regret


def _offline_summary(mdp: GoalMDP, sizes: list[int], offline: OfflinePhase) -> dict[str, Any]:
    """The offline phase per ``N``, averaged or extremised over seeds (Theorem 3.2, Lemmas F.1-F.2)."""
    n_sizes = len(sizes)
    sup_error_mean = offline.sup_error.mean(axis=0)
    return {
        "beta": [float(b) for b in offline.betas[:n_sizes]],
        "iterations": offline.result.iterations,
        "converged": offline.result.converged,
        "lipschitz_constant_max": float(offline.pvi.lipschitz_constant().max()),
        "sup_error_mean": [float(v) for v in sup_error_mean],
        "max_overestimate": [float(v) for v in offline.overestimate.max(axis=0)],
        "lemma_f1_fraction": [float(v) for v in offline.lemma_f1.mean(axis=0)],
        "lemma_f2_fraction": [float(v) for v in offline.lemma_f2.mean(axis=0)],
        "sup_error_loglog_slope": loglog_slope(sizes, list(sup_error_mean), 0.5 * mdp.v_max),
    }


def _late_slope(cumulative: np.ndarray, quarter: int) -> np.ndarray:
    """Regret per step over the last ``quarter`` steps: ``(Reg(T) - Reg(T - quarter)) / quarter``."""
    return (cumulative[..., -1] - cumulative[..., -quarter - 1]) / quarter


def _regret_summary(
    sizes: list[int], steps: int, passive_cum: np.ndarray, online_cum: np.ndarray
) -> dict[str, Any]:
    """Per-``N`` aggregation over seeds of the cumulative regret (Eq. 3): at ``T``, per step over
    the last quarter, and the growth of the second half over the first.

    ``passive_cum`` is ``(seeds, len(sizes), T)``, ``online_cum`` ``(seeds, T)``.
    """
    half, quarter = steps // 2, max(1, steps // 4)
    return {
        "regret_at_T": {
            "T": steps,
            "passive": {str(n): _stats(passive_cum[:, j, -1]) for j, n in enumerate(sizes)},
            "online": _stats(online_cum[:, -1]),
        },
        "regret_per_step_last_quarter": {
            "passive": {
                str(n): float(_late_slope(passive_cum[:, j], quarter).mean()) for j, n in enumerate(sizes)
            },
            "online": float(_late_slope(online_cum, quarter).mean()),
        },
        "second_half_over_first_half": {
            "passive": {str(n): growth_ratio(passive_cum[:, j], half) for j, n in enumerate(sizes)},
            "online": growth_ratio(online_cum, half),
        },
    }


def _crossover_at(
    sizes: list[int],
    t_end: int,
    passive_cum: np.ndarray,
    online_cum: np.ndarray,
    c_dagger: float,
    gamma: float,
) -> dict[str, Any]:
    """The crossover ``N`` measured at horizon ``t_end`` beside Corollary 3.4's ``C_dagger T / gamma^2``."""
    measured = measure_crossover(
        sizes, list(passive_cum[:, :, t_end - 1].mean(axis=0)), float(online_cum[:, t_end - 1].mean())
    )
    predicted = corollary_crossover(c_dagger, t_end, gamma) if math.isfinite(c_dagger) else None
    interpolated = measured["status"] == "interpolated"
    ratio = measured["value"] / predicted if interpolated and predicted else None
    return {
        "T": t_end,
        "predicted": predicted,
        "measured": measured["value"],
        "status": measured["status"],
        "measured_over_predicted": ratio,
    }


def _crossover_summary(
    mdp: GoalMDP,
    config: ExperimentConfig,
    counts: np.ndarray,
    optimal: OptimalSolution,
    passive_cum: np.ndarray,
    online_cum: np.ndarray,
) -> dict[str, Any]:
    """Coverage coefficient and Corollary 3.4 (pooled largest datasets, the target goal), at each
    fraction of ``T`` in ``config.crossover_fractions``."""
    seeds, n_sizes, steps = config.seeds, len(config.passive_sizes), config.online_steps
    pooled = counts.reshape(seeds, n_sizes, mdp.n_states, mdp.n_states)[:, -1].sum(axis=0)
    pi_star = optimal_policy_distribution(optimal, mdp.target_goal)
    c_dagger = coverage_coefficient(pooled, mdp.transitions, pi_star, mdp.gamma)
    by_horizon = [
        _crossover_at(
            list(config.passive_sizes),
            max(1, int(round(fraction * steps))),
            passive_cum,
            online_cum,
            c_dagger,
            mdp.gamma,
        )
        for fraction in config.crossover_fractions
    ]
    # None where the data misses a direction the optimal policy uses (C_dagger infinite)
    return {
        "coverage_coefficient": c_dagger if math.isfinite(c_dagger) else None,
        "by_horizon": by_horizon,
    }


def _curves_summary(
    sizes: list[int], steps: int, passive_cum: np.ndarray, online_cum: np.ndarray
) -> dict[str, Any]:
    """Mean and std regret curves per ``N`` and for the baseline, thinned to ``CURVE_POINTS`` points."""
    return {
        "t": _curve_steps(steps),
        "passive": {str(n): _curve(passive_cum[:, j]) for j, n in enumerate(sizes)},
        "online": _curve(online_cum),
    }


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

    # Offline phase, every goal, all datasets at once (Algorithm 4, lines 1-11).
    offline = run_offline_phase(mdp, config, problem_index, v_star)
    if progress:
        progress(OFFLINE_PROGRESS_UNITS)

    # Online phase: the advantage bandit on top of each V_hat, and the pure-online baseline.
    passive_keys = ([problem_index, 1], [problem_index, 2])
    passive_cum = run_passive_learner(
        mdp, config, offline.result.values[:, :, goal], v_star, passive_keys, progress
    ).reshape(seeds, n_sizes, steps)
    online_cum = run_baseline(mdp, config, v_star, problem_index, progress)

    summary: dict[str, Any] = {
        "description": mdp.description,
        "identifiable": is_identifiable(mdp.transitions, mdp.outcome_sets),
        "n_states": mdp.n_states,
        "n_actions": mdp.n_actions,
        "feature_dim_state_state": feature_dim(mdp),
        "gamma": mdp.gamma,
        "v_max": mdp.v_max,
        "optimal_value_at_start": float(v_star[mdp.start_state, goal]),
        "passive_sizes": sizes,
        "offline": _offline_summary(mdp, sizes, offline),
        **_regret_summary(sizes, steps, passive_cum, online_cum),
        "crossover": _crossover_summary(mdp, config, offline.counts, optimal, passive_cum, online_cum),
        "curves": _curves_summary(sizes, steps, passive_cum, online_cum),
    }
    if name == FAILURE_PROBLEM:
        summary["failure_case"] = _failure_details(
            mdp, config, offline.counts, v_star, summary, problem_index
        )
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
    beta = paper_beta(feature_dim(mdp), sizes[-1], mdp.gamma, config.xi, config.offline_c, mdp.r_max)
    goal, start = mdp.target_goal, mdp.start_state
    true_sets = outcome_set_from_transitions(mdp.transitions)
    values = {}
    for label, sets in (("assumed_outcome_sets", mdp.outcome_sets), ("true_outcome_sets", true_sets)):
        solved = PessimisticValueIteration(
            largest, sets, mdp.rewards, mdp.gamma, beta, config.offline_lambda
        ).solve()
        values[label] = solved.values[:, :, goal]
    # The same online learner, but on the V_hat an oracle that knows the outcome sets would compute.
    oracle_keys = ([problem_index, 5], [problem_index, 6])
    oracle_cum = run_passive_learner(mdp, config, values["true_outcome_sets"], v_star, oracle_keys)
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
        "regret_at_T_passive_true_outcome_sets_largest_N": _stats(oracle_cum[:, -1]),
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
