"""Tests for vision_mscp.theory: Section 3 of the paper (Algorithm 4, Theorems 3.2/3.3, Lemma F.1)."""

from __future__ import annotations

import json
from collections import deque
from math import log

import numpy as np
import pytest
from PIL import Image

from vision_mscp.cli import main
from vision_mscp.theory.experiment import loglog_slope, measure_crossover
from vision_mscp.theory.online import OptimisticLSVI, PassiveAdvantageBandit, run_online
from vision_mscp.theory.passive import (
    PessimisticValueIteration,
    coverage_coefficient,
    gram_matrix,
    paper_beta,
)
from vision_mscp.theory.problems import (
    GRID_MOVES,
    MAZE_LAYOUT,
    evaluate_policies,
    grid_maze,
    is_identifiable,
    lqg_problem,
    optimal_policy_distribution,
    river_maze,
    sample_passive_transitions,
    slippery_maze,
    solve_optimal,
    transition_counts,
)
from vision_mscp.theory.report import render_markdown

CORRIDOR = ("#####", "#S.G#", "#####")  # three cells in a row
TINY_RIVER = ("#####", "#S~G#", "#####")  # the middle cell ignores the action


def pair_features(states: np.ndarray, next_states: np.ndarray, n_states: int) -> np.ndarray:
    """Explicit ``phi(s, s') = (e_s ; e_s') / sqrt(2)`` rows, shape ``(n, 2S)`` (Eq. 48)."""
    out = np.zeros((len(states), 2 * n_states))
    rows = np.arange(len(states))
    out[rows, states] = 1.0 / np.sqrt(2.0)
    out[rows, n_states + next_states] += 1.0 / np.sqrt(2.0)
    return out


def proof_constant() -> float:
    """The smallest ``c >= 1`` with ``36 + 8 log(64 c^2) <= c^2 / 4`` (the condition after Eq. 44)."""
    lo, hi = 1.0, 100.0
    for _ in range(100):
        mid = (lo + hi) / 2.0
        if 36.0 + 8.0 * log(64.0 * mid * mid) <= mid * mid / 4.0:
            hi = mid
        else:
            lo = mid
    return hi


def _counts_for_sizes(mdp, sizes, seed, episode_length=20):
    froms, tos = sample_passive_transitions(mdp, max(sizes), np.random.default_rng(seed), episode_length)
    return np.stack([transition_counts(froms[:n], tos[:n], mdp.n_states) for n in sizes])


def _bfs_distances(layout, source):
    cells = {(i, j) for i, row in enumerate(layout) for j, ch in enumerate(row) if ch != "#"}
    dist = {source: 0}
    queue = deque([source])
    while queue:
        i, j = queue.popleft()
        for di, dj in GRID_MOVES[1:]:
            nxt = (i + di, j + dj)
            if nxt in cells and nxt not in dist:
                dist[nxt] = dist[(i, j)] + 1
                queue.append(nxt)
    return dist


# ----------------------------------------------------------------------------------------------
# Problems
# ----------------------------------------------------------------------------------------------


def test_problems_are_stochastic_matrices_and_identifiability_is_as_designed():
    for mdp, identifiable in (
        (grid_maze(), True),
        (slippery_maze(), True),
        (lqg_problem(), True),
        (river_maze(), False),
    ):
        assert np.allclose(mdp.transitions.sum(axis=-1), 1.0)
        assert np.allclose(mdp.outcome_sets.sum(axis=-1), 1.0)
        assert (mdp.rewards >= 0).all() and mdp.rewards.max() <= 1.0
        assert is_identifiable(mdp.transitions, mdp.outcome_sets) is identifiable, mdp.name


def test_optimal_values_of_deterministic_maze_are_discounted_shortest_paths():
    mdp = grid_maze(gamma=0.9)
    values = solve_optimal(mdp).values
    cells = [(i, j) for i, row in enumerate(MAZE_LAYOUT) for j, ch in enumerate(row) if ch != "#"]
    goal_cell = cells[mdp.target_goal]
    dist = _bfs_distances(MAZE_LAYOUT, goal_cell)
    expected = np.array([0.9 ** dist[c] / (1 - 0.9) for c in cells])  # reach g, then stay: r = 1 per step
    np.testing.assert_allclose(values[:, mdp.target_goal], expected, rtol=1e-9)


def test_lqg_next_state_is_gaussian_around_a_x_plus_b_u():
    mdp = lqg_problem(n_points=41, half_width=10.0, a=0.9, b=1.0, controls=(-1.0, 0.0, 1.0), noise_std=1.0)
    grid = np.linspace(-10, 10, 41)
    interior = np.abs(grid) <= 4
    mean = mdp.transitions @ grid  # (S, A)
    expected = 0.9 * grid[:, None] + np.array([-1.0, 0.0, 1.0])[None, :]
    np.testing.assert_allclose(mean[interior], expected[interior], atol=0.02)
    var = mdp.transitions @ grid**2 - mean**2
    np.testing.assert_allclose(var[interior], 1.0 + 0.5**2 / 12, atol=0.02)  # sigma^2 + rounding


# ----------------------------------------------------------------------------------------------
# Offline phase
# ----------------------------------------------------------------------------------------------


def test_ridge_regression_and_uncertainty_match_the_explicit_formulas():
    mdp = slippery_maze()
    rng = np.random.default_rng(3)
    froms, tos = sample_passive_transitions(mdp, 400, rng)
    counts = transition_counts(froms, tos, mdp.n_states)
    lam, beta = 0.7, 1.3
    pvi = PessimisticValueIteration(counts, mdp.outcome_sets, mdp.rewards, mdp.gamma, beta, lam)
    values = rng.random((1, mdp.n_states, mdp.n_states))
    phi = pair_features(froms, tos, mdp.n_states)
    gram = lam * np.eye(2 * mdp.n_states) + phi.T @ phi
    np.testing.assert_allclose(gram_matrix(counts, lam), gram, atol=1e-12)
    targets = mdp.rewards[froms] + mdp.gamma * values[0][tos]  # R_tau of Eq. 14, one column per goal
    nu = np.linalg.solve(gram, phi.T @ targets)
    np.testing.assert_allclose(pvi.ridge_weights(values)[0], nu, atol=1e-10)
    s_all, t_all = np.divmod(np.arange(mdp.n_states**2), mdp.n_states)
    phi_all = pair_features(s_all, t_all, mdp.n_states)
    operator = (phi_all @ nu).reshape(mdp.n_states, mdp.n_states, -1)  # Eq. 15
    np.testing.assert_allclose(pvi.state_state_operator(values)[0], operator, atol=1e-10)
    bonus = beta * np.sqrt(np.einsum("ij,jk,ik->i", phi_all, np.linalg.inv(gram), phi_all))  # Eq. 13
    np.testing.assert_allclose(pvi.uncertainty[0], bonus.reshape(mdp.n_states, mdp.n_states), atol=1e-12)
    q = np.einsum("szt,stg->szg", mdp.outcome_sets, operator - pvi.uncertainty[0][..., None])  # Eq. 16
    np.testing.assert_allclose(pvi.q_values(values)[0], q, atol=1e-10)


def test_value_iteration_converges_to_a_fixed_point():
    mdp = grid_maze()
    counts = _counts_for_sizes(mdp, [500, 5000], seed=0)
    pvi = PessimisticValueIteration(counts, mdp.outcome_sets, mdp.rewards, mdp.gamma, beta=1.0)
    result = pvi.solve(tol=1e-10)
    assert result.converged
    assert result.residuals[-1] <= 1e-10 * mdp.v_max < result.residuals[0]
    np.testing.assert_allclose(pvi.bellman_step(result.values), result.values, atol=1e-8)
    assert result.values.min() >= 0 and result.values.max() <= mdp.v_max
    assert result.values.max() > 0.5  # not the trivial all-zero answer


def test_pessimistic_operator_is_a_contraction_for_large_lambda():
    mdp = slippery_maze()
    counts = _counts_for_sizes(mdp, [2000], seed=1)
    rng = np.random.default_rng(0)
    moduli = {}
    for lam in (1.0, 100.0, 10_000.0):
        goals = mdp.rewards[:, :3]
        pvi = PessimisticValueIteration(counts, mdp.outcome_sets, goals, mdp.gamma, 0.5, lam, clip=False)
        moduli[lam] = float(pvi.lipschitz_constant()[0])
        for _ in range(5):  # the computed constant really bounds the operator's sup-norm Lipschitz ratio
            v1 = rng.normal(size=(1, mdp.n_states, 3)) * 5
            v2 = rng.normal(size=(1, mdp.n_states, 3)) * 5
            gap = np.abs(pvi.bellman_step(v1) - pvi.bellman_step(v2)).max()
            assert gap <= moduli[lam] * np.abs(v1 - v2).max() + 1e-9
    assert moduli[10_000.0] < 0.5 < 1.0
    assert moduli[10_000.0] < moduli[100.0] < moduli[1.0]
    pvi = PessimisticValueIteration(counts, mdp.outcome_sets, mdp.rewards, mdp.gamma, 0.5, 10_000.0)
    assert pvi.solve(tol=1e-12).converged


def test_lemma_f1_pessimism_holds_with_the_papers_beta_and_fails_without_identifiability():
    """Lemma F.1: V_hat <= V* with the paper's beta (Eq. 31, c = 1) under identifiable dynamics.
    The same code on a non-identifiable twin (same passive-data law) overestimates."""
    n = 200_000
    results = {}
    for label, mdp in (
        ("identifiable", grid_maze(CORRIDOR, gamma=0.5)),
        ("not identifiable", river_maze(gamma=0.5, layout=TINY_RIVER)),
    ):
        v_star = solve_optimal(mdp).values
        counts = np.stack([_counts_for_sizes(mdp, [n], seed, episode_length=200)[0] for seed in range(20)])
        beta = paper_beta(2 * mdp.n_states, n, mdp.gamma, xi=0.1, c=1.0)
        pvi = PessimisticValueIteration(counts, mdp.outcome_sets, mdp.rewards, mdp.gamma, beta)
        v_hat = pvi.solve().values
        results[label] = (v_hat, v_star, pvi.lemma_f2_event(v_hat))
    v_hat, v_star, f2 = results["identifiable"]
    pessimistic = (v_hat <= v_star[None] + 1e-9).all(axis=(1, 2))
    assert pessimistic.mean() >= 0.95  # "in nearly all seeds"
    assert f2.mean() >= 0.95  # the event of Lemma F.2 that Lemma F.1 rests on
    goal_values = v_hat[:, np.arange(3), np.arange(3)]
    assert (goal_values > 0.25 * v_star[0, 0]).all()  # the bound is not met by V_hat = 0
    v_hat, v_star, f2 = results["not identifiable"]
    overestimates = (v_hat - v_star[None]).max(axis=(1, 2))
    assert (overestimates > 0.1).mean() >= 0.95
    assert f2.mean() >= 0.95  # the regression is as accurate: the wrong outcome sets alone mislead


def test_estimation_error_falls_with_n_at_about_theorem_3_2_rate():
    mdp = slippery_maze()
    sizes = [1000, 10_000, 100_000]
    v_star = solve_optimal(mdp).values
    errors = []
    counts = np.concatenate([_counts_for_sizes(mdp, sizes, seed) for seed in range(3)])
    betas = [paper_beta(2 * mdp.n_states, n, mdp.gamma, c=0.001) for n in sizes] * 3
    v_hat = PessimisticValueIteration(
        counts, mdp.outcome_sets, mdp.rewards, mdp.gamma, np.array(betas)
    ).solve()
    sup = np.abs(v_hat.values - v_star[None]).max(axis=(1, 2)).reshape(3, len(sizes)).mean(axis=0)
    errors = list(sup)
    assert errors[0] > errors[1] > errors[2]
    slope = loglog_slope(sizes, errors, ceiling=mdp.v_max)
    assert slope is not None and -1.0 < slope < -0.25  # Theorem 3.2: N^(-1/2), checked loosely


def test_coverage_coefficient_is_at_least_one_and_infinite_without_coverage():
    mdp = grid_maze()
    pi_star = optimal_policy_distribution(solve_optimal(mdp), mdp.target_goal)
    counts = _counts_for_sizes(mdp, [50_000], seed=0)[0]
    c = coverage_coefficient(counts, mdp.transitions, pi_star, mdp.gamma)
    assert 1.0 <= c < 1e3  # both covariances have unit trace, so C >= 1
    assert coverage_coefficient(7 * counts, mdp.transitions, pi_star, mdp.gamma) == pytest.approx(c)
    blind = counts.copy()
    blind[mdp.target_goal, :] = 0  # the data never leaves the goal ...
    blind[:, mdp.target_goal] = 0  # ... nor enters it
    assert coverage_coefficient(blind, mdp.transitions, pi_star, mdp.gamma) == float("inf")


def test_proof_constant_is_the_smallest_satisfying_eq_44():
    c = proof_constant()
    ok = lambda x: 36 + 8 * np.log(64 * x * x) <= x * x / 4  # noqa: E731
    assert ok(c) and not ok(0.99 * c)


# ----------------------------------------------------------------------------------------------
# Online phase and baseline
# ----------------------------------------------------------------------------------------------


def test_online_advantage_regression_matches_ridge_with_one_hot_features():
    mdp = slippery_maze()
    rng = np.random.default_rng(5)
    v_hat = rng.random((2, mdp.n_states)) * 3
    g = mdp.target_goal
    bandit = PassiveAdvantageBandit(v_hat, mdp.rewards[:, g], mdp.gamma, mdp.n_actions, 0.8, 0.3, rng)
    s_hist, a_hist, n_hist = [], [], []
    for _ in range(300):
        s = rng.integers(0, mdp.n_states, 2)
        a = rng.integers(0, mdp.n_actions, 2)
        nxt = rng.integers(0, mdp.n_states, 2)
        bandit.update(s, a, nxt)
        s_hist.append(s), a_hist.append(a), n_hist.append(nxt)
    s_hist, a_hist, n_hist = map(np.array, (s_hist, a_hist, n_hist))
    d = mdp.n_states * mdp.n_actions
    for b in range(2):
        adv = (
            mdp.rewards[s_hist[:, b], g] + mdp.gamma * v_hat[b, n_hist[:, b]] - v_hat[b, s_hist[:, b]]
        )  # Eq. 8
        psi = np.eye(d)[s_hist[:, b] * mdp.n_actions + a_hist[:, b]]
        sigma = 0.3 * np.eye(d) + psi.T @ psi
        w = np.linalg.solve(sigma, psi.T @ adv)  # Eq. 18
        bonus = 0.8 * np.sqrt(np.diag(np.linalg.inv(sigma)))  # Eq. 19 at every (s, a)
        np.testing.assert_allclose(bandit.optimistic_advantage()[b].reshape(-1), w + bonus, atol=1e-10)


def test_bandit_acts_optimally_on_the_true_values_and_baseline_learns_the_maze():
    mdp = grid_maze()
    solution = solve_optimal(mdp)
    g = mdp.target_goal
    v_star = solution.values[:, g]
    # with V_hat = V*, Eq. 8 is the true advantage: a small radius suffices in a deterministic maze
    bandit = PassiveAdvantageBandit(
        v_star[None], mdp.rewards[:, g], mdp.gamma, mdp.n_actions, 0.1, 1e-4, np.random.default_rng(0)
    )
    run_online(mdp, bandit, 600, np.random.default_rng(1))
    v_pi = evaluate_policies(mdp.transitions, bandit.policy(), mdp.rewards[:, g], mdp.gamma)[0]
    assert v_pi[mdp.start_state] == pytest.approx(v_star[mdp.start_state])
    baseline = OptimisticLSVI(mdp, g, 2, 0.1, 1e-4, np.random.default_rng(2))  # untried pairs: V_max
    run = run_online(mdp, baseline, 1000, np.random.default_rng(3))
    v_pi = evaluate_policies(mdp.transitions, baseline.policy(), mdp.rewards[:, g], mdp.gamma)
    np.testing.assert_allclose(v_pi[:, mdp.start_state], v_star[mdp.start_state])
    assert (run.suboptimality >= -1e-9).all()


def test_regret_is_sublinear_and_falls_with_n():
    mdp = grid_maze()
    g = mdp.target_goal
    sizes = [300, 100_000]
    seeds, steps = 3, 1500
    counts = np.concatenate([_counts_for_sizes(mdp, sizes, seed) for seed in range(seeds)])
    betas = np.array([paper_beta(2 * mdp.n_states, n, mdp.gamma, c=0.001) for n in sizes] * seeds)
    v_hat = PessimisticValueIteration(counts, mdp.outcome_sets, mdp.rewards, mdp.gamma, betas).solve().values
    bandit = PassiveAdvantageBandit(
        v_hat[:, :, g], mdp.rewards[:, g], mdp.gamma, mdp.n_actions, 1.0, 0.01, np.random.default_rng(0)
    )
    regret = run_online(mdp, bandit, steps, np.random.default_rng(1)).cumulative_regret
    regret = regret.reshape(seeds, len(sizes), steps)
    half = steps // 2
    big = regret[:, 1]
    assert ((big[:, -1] - big[:, half - 1]) < 0.5 * big[:, half - 1]).all()  # sublinear: 2nd half adds little
    assert (regret[:, 1, -1] < 0.5 * regret[:, 0, -1]).all()  # more passive data, less regret
    baseline = OptimisticLSVI(mdp, g, seeds, 1.0, 0.01, np.random.default_rng(2))
    online = run_online(mdp, baseline, steps, np.random.default_rng(3)).cumulative_regret
    assert ((online[:, -1] - online[:, half - 1]) < 0.5 * online[:, half - 1]).all()


# ----------------------------------------------------------------------------------------------
# Experiment helpers and the command
# ----------------------------------------------------------------------------------------------


def test_measure_crossover_interpolates_in_log_n_and_reports_edges():
    sizes = [10, 100, 1000]
    mid = measure_crossover(sizes, [5.0, 3.0, 1.0], online_regret=2.0)
    assert mid["status"] == "interpolated" and mid["value"] == pytest.approx(np.sqrt(100 * 1000))
    # helping at N=10 then not at N=100 does not count: the crossover is where it helps from then on
    assert measure_crossover(sizes, [1.0, 3.0, 1.0], 2.0)["value"] == pytest.approx(np.sqrt(100 * 1000))
    assert measure_crossover(sizes, [1.0, 1.0, 1.0], 2.0) == {"status": "below_grid", "value": 10.0}
    assert measure_crossover(sizes, [5.0, 4.0, 3.0], 2.0) == {"status": "not_reached", "value": None}


def test_theory_command_quick_writes_outputs(tmp_path, capsys):
    out = tmp_path / "theory"
    assert main(["theory", "--out", str(out), "--quick", "--seeds", "1", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    saved = json.loads((out / "results.json").read_text())
    # the table is the rendering of the saved results, under the command that made them
    table = (out / "regret_table.md").read_text()
    assert table == render_markdown(saved, f"vision-mscp theory --out {out} --seeds 1 --quick")
    first = saved["problems"]["maze"]["regret_at_T"]["passive"][str(saved["config"]["passive_sizes"][0])]
    assert f"{first['mean']:.0f} ± {first['std']:.0f}" in table
    # the figure: 3 rows x 4 problems of 4.2 x 10.5 inches at 100 dpi, with curves drawn on it
    img = np.asarray(Image.open(out / "regret.png").convert("RGB"))
    assert img.shape == (1050, 4 * 420, 3) and img.std() > 20
    assert saved["config"] == printed["config"] and saved["config"]["seeds"] == 1
    assert set(saved["problems"]) == {"maze", "slippery_maze", "lqg", "river_maze"}
    assert saved["failure_case"]["identifiable_from_passive_data"] is False
    for summary in saved["problems"].values():
        assert {"passive", "online"} <= set(summary["regret_at_T"])
        assert summary["crossover"]["by_horizon"][-1]["predicted"] > 0
    assert (out / "regret.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "Corollary 3.4" in (out / "regret_table.md").read_text()


def test_theory_command_rejects_a_file_as_out(tmp_path, capsys):
    target = tmp_path / "a_file"
    target.write_text("x")
    assert main(["theory", "--out", str(target), "--quick"]) == 1
    assert "not a folder" in capsys.readouterr().err
