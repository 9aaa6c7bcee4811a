"""The online phase of Algorithm 4 (lines 12-21), the pure-online baseline, and the regret of Eq. 3.

Both learners use the same one-hot linear-MDP features ``psi(s, a) = e_(s,a)`` (Definition 2.1)
and the same exploration bonus ``beta / sqrt(psi^T Sigma^-1 psi) = beta / sqrt(n(s, a) + lambda)``;
with one-hot features the ridge regressions reduce to shrunk per-pair averages, which is how they
are computed (a test checks them against the generic ridge formula). Each learner runs ``B``
independent copies at once (leading axis), for seeds and passive-data sizes.

The exploration radius ``beta_t`` of Eq. 19 is held at a constant ``beta`` (OFUL's radius grows
like ``sqrt(log t)``, which changes nothing visible at these horizons); ``lambda`` defaults to
``(beta / V_max)^2`` so that a never-tried action is worth exactly ``V_max`` of optimism.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vision_mscp.theory.problems import GoalMDP, evaluate_policies, sample_next_states, solve_optimal


class PassiveAdvantageBandit:
    """Algorithm 4, lines 12-21: a linear contextual bandit on the advantage of a passive value.

    Each step it acts greedily (Eq. 20) on the optimistic advantage (Eq. 19), whose linear part is
    a ridge regression (Eq. 18) of the one-step advantage ``A_hat = r(s_t, g) + gamma V_hat(s_t+1, g)
    - V_hat(s_t, g)`` (Eq. 8) computed from the offline ``V_hat``. The regret analysis of
    Theorem 3.3 treats exactly this as a misspecified linear bandit (Abbasi-Yadkori, Pal and
    Szepesvari, 2011, "Improved algorithms for linear stochastic bandits", NeurIPS: OFUL).

    Args:
        passive_values: ``V_hat(., g)`` for the target goal, shape ``(B, S)``.
        rewards: ``r(., g)``, shape ``(S,)``.
        gamma: discount.
        n_actions: number of real actions.
        beta: exploration radius of Eq. 19.
        lam: ridge parameter of Eq. 18.
        rng: draws the random tie-break that makes pi_1 random (Algorithm 4, line 13).
    """

    def __init__(
        self,
        passive_values: np.ndarray,
        rewards: np.ndarray,
        gamma: float,
        n_actions: int,
        beta: float,
        lam: float,
        rng: np.random.Generator,
    ) -> None:
        self.passive_values = np.asarray(passive_values, dtype=np.float64)
        self.rewards = np.asarray(rewards, dtype=np.float64)
        self.gamma = float(gamma)
        self.beta = float(beta)
        self.lam = float(lam)
        batch, n_states = self.passive_values.shape
        self.visits = np.zeros((batch, n_states, n_actions))
        self.advantage_sums = np.zeros((batch, n_states, n_actions))
        self.tiebreak = rng.random((batch, n_states, n_actions)) * 1e-9
        self._rows = np.arange(batch)

    def advantage(self, states: np.ndarray, next_states: np.ndarray) -> np.ndarray:
        """``A_hat(s_t, a_t, g) = r(s_t, g) + gamma V_hat(s_t+1, g) - V_hat(s_t, g)`` (Eq. 8)."""
        v = self.passive_values
        return self.rewards[states] + self.gamma * v[self._rows, next_states] - v[self._rows, states]  # Eq. 8

    def optimistic_advantage(self) -> np.ndarray:
        """``A_tilde(s, a) = psi^T w_hat + beta ||psi||_{Sigma^-1}``, ``(B, S, A)`` (Eq. 18-19)."""
        denom = self.visits + self.lam  # Sigma_t = lambda I + sum psi psi^T is diagonal for one-hot psi
        w_hat = self.advantage_sums / denom  # Eq. 18
        return w_hat + self.beta / np.sqrt(denom)  # Eq. 19

    def policy(self) -> np.ndarray:
        """``pi_t+1(s) = argmax_a A_tilde(s, a)``, shape ``(B, S)`` (Eq. 20)."""
        return (self.optimistic_advantage() + self.tiebreak).argmax(axis=-1)  # Eq. 20

    def update(self, states: np.ndarray, actions: np.ndarray, next_states: np.ndarray) -> None:
        """Add the transition ``(s_t, a_t, s_t+1)`` of each run to its regression."""
        self.visits[self._rows, states, actions] += 1.0
        self.advantage_sums[self._rows, states, actions] += self.advantage(states, next_states)


class OptimisticLSVI:
    """Pure-online baseline: LSVI-UCB on the same one-hot features, no passive data.

    LSVI-UCB (Jin, Yang, Wang and Jordan, 2020, "Provably efficient reinforcement learning with
    linear function approximation", COLT) fits ``Q`` by ridge regression of
    ``r(s, g) + gamma max_a' Q(s', a')`` on ``psi(s, a)``, adds the bonus
    ``beta ||psi(s, a)||_{Sigma^-1}`` and clips at the largest value. The paper's setting is
    discounted, so this version iterates that regression to its fixed point (warm-started, after
    every step) rather than over a finite horizon; with one-hot ``psi`` it is optimistic value
    iteration on the empirical model, in the family of UCB-VI.

    Args:
        mdp: supplies ``S``, ``A``, ``gamma`` and ``V_max`` (not the dynamics).
        goal: the target goal; the learner observes ``r(s, goal)``.
        batch: number of independent runs.
        beta: exploration radius.
        lam: ridge parameter.
        rng: random tie-break.
        tol: relative tolerance of the warm-started fixed-point iteration.
        max_sweeps: cap on sweeps per step.
    """

    def __init__(
        self,
        mdp: GoalMDP,
        goal: int,
        batch: int,
        beta: float,
        lam: float,
        rng: np.random.Generator,
        tol: float = 1e-4,
        max_sweeps: int = 60,
    ) -> None:
        n_states, n_actions = mdp.n_states, mdp.n_actions
        self.rewards = mdp.rewards[:, goal].astype(np.float64)
        self.gamma = mdp.gamma
        self.v_max = mdp.v_max
        self.beta = float(beta)
        self.lam = float(lam)
        self.tol = tol
        self.max_sweeps = max_sweeps
        self.visits = np.zeros((batch, n_states, n_actions))
        self.next_counts = np.zeros((batch, n_states * n_actions, n_states))
        self.q_values = np.full((batch, n_states, n_actions), self.v_max)
        self.tiebreak = rng.random((batch, n_states, n_actions)) * 1e-9
        self._rows = np.arange(batch)

    def _regression_step(self, values: np.ndarray) -> np.ndarray:
        batch, n_states, n_actions = self.visits.shape
        denom = self.visits + self.lam
        backed_up = (self.next_counts @ values[..., None]).reshape(batch, n_states, n_actions)
        w_hat = (self.visits * self.rewards[None, :, None] + self.gamma * backed_up) / denom  # ridge fit
        return np.minimum(w_hat + self.beta / np.sqrt(denom), self.v_max)  # bonus, then clip

    def policy(self) -> np.ndarray:
        """Greedy actions of the optimistic ``Q``, shape ``(B, S)``."""
        return (self.q_values + self.tiebreak).argmax(axis=-1)

    def update(self, states: np.ndarray, actions: np.ndarray, next_states: np.ndarray) -> None:
        """Record the transition, then re-solve the optimistic fixed point from the old one."""
        n_actions = self.visits.shape[-1]
        self.visits[self._rows, states, actions] += 1.0
        self.next_counts[self._rows, states * n_actions + actions, next_states] += 1.0
        q = self.q_values
        for _ in range(self.max_sweeps):
            new = self._regression_step(q.max(axis=-1))
            change = float(np.abs(new - q).max())
            q = new
            if change <= self.tol * self.v_max:
                break
        self.q_values = q


@dataclass
class OnlineRun:
    """Per-step suboptimality ``V*(s_t, g) - V^{pi_t}(s_t, g)`` of ``B`` runs, shape ``(B, T)``."""

    suboptimality: np.ndarray

    @property
    def cumulative_regret(self) -> np.ndarray:
        """``Reg(t) = sum_{t' <= t} SubOpt(pi_t', s_t', g)`` (Eq. 3), shape ``(B, T)``."""
        return np.cumsum(self.suboptimality, axis=1)  # Eq. 3


def run_online(
    mdp: GoalMDP,
    learner: PassiveAdvantageBandit | OptimisticLSVI,
    online_steps: int,
    rng: np.random.Generator,
    goal: int | None = None,
    optimal_values: np.ndarray | None = None,
    progress=None,
) -> OnlineRun:
    """Run ``learner`` for ``online_steps`` steps on the true dynamics and record Eq. 3's terms.

    Each run starts at ``mdp.start_state`` and is reset there every ``mdp.horizon`` steps.
    ``V^{pi_t}`` is computed exactly from the true model (re-solved only for runs whose greedy
    policy changed). ``progress`` (optional) is called with the number of steps done.
    """
    goal = mdp.target_goal if goal is None else goal
    v_star = solve_optimal(mdp).values[:, goal] if optimal_values is None else optimal_values
    reward = mdp.rewards[:, goal]
    batch = learner.visits.shape[0]
    rows = np.arange(batch)
    state = np.full(batch, mdp.start_state)
    subopt = np.empty((batch, online_steps))
    policy = learner.policy()
    v_pi = evaluate_policies(mdp.transitions, policy, reward, mdp.gamma)
    for t in range(online_steps):
        subopt[:, t] = v_star[state] - v_pi[rows, state]  # SubOpt(pi_t, s_t, g), the summand of Eq. 3
        action = policy[rows, state]  # a_t ~ pi_t(. | s_t)
        nxt = sample_next_states(mdp.transitions, state, action, rng)
        learner.update(state, action, nxt)
        new_policy = learner.policy()  # pi_t+1
        changed = (new_policy != policy).any(axis=1)
        if changed.any():
            v_pi[changed] = evaluate_policies(mdp.transitions, new_policy[changed], reward, mdp.gamma)
        policy = new_policy
        state = nxt
        if (t + 1) % mdp.horizon == 0:
            state = np.full(batch, mdp.start_state)
        if progress is not None and (t + 1) % 100 == 0:
            progress(100)
    if progress is not None and online_steps % 100:
        progress(online_steps % 100)
    return OnlineRun(suboptimality=subopt)
