"""The offline phase of Algorithm 4 (lines 1-11): pessimistic value iteration on action-free data.

State-state features. For a linear MDP with one-hot features, Lemma F.4 (Eq. 48) writes the
state-state value as linear in ``phi(s, s') = [varphi(s); psi(s', pi*(s'))]``. With one-hot
features ``psi(s', pi*(s'))`` picks one coordinate per ``s'``, so up to relabelling
``phi(s, s') = (e_s ; e_s') / sqrt(2)`` (dimension ``d = 2S``, scaled so ``||phi|| = 1`` as
Definition 2.1 asks). The target ``r(s, g) + gamma V(s', g)`` of Eq. 14 is exactly linear in it.

Everything the offline phase needs from the data is the pair-count matrix ``C[s, s']``:
``Lambda = lambda I + sum_tau phi_tau phi_tau^T`` and the right-hand side of the ridge regression
are both sums over pairs. All computations are batched over datasets (leading axis ``B``) and over
goals (trailing axis ``G``).

A note on the regression noise. Here the target is a deterministic function of the feature, so
term (ii) of Lemma F.2 (Eq. 35) is zero and ``|T V - T_hat V|`` is the ridge bias of term (i)
(Eq. 34) alone; ``beta >= V_max sqrt(d lambda)`` already makes Eq. 32 hold surely.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from math import log, sqrt

import numpy as np

SQRT2 = sqrt(2.0)


# ---------------------------------------------------------------------------------------------
# Features, Gram matrix, uncertainty quantifier
# ---------------------------------------------------------------------------------------------


def gram_matrix(counts: np.ndarray, lam: float) -> np.ndarray:
    """``Lambda_D = lambda I + sum_tau phi(s_tau, s_tau+1) phi(s_tau, s_tau+1)^T`` from pair counts.

    Args:
        counts: ``(..., S, S)`` pair counts ``C[s, s']``.
    Returns:
        ``(..., 2S, 2S)``; with ``phi = (e_s; e_s')/sqrt(2)`` the sum is
        ``1/2 [[diag(out-degree), C], [C^T, diag(in-degree)]]``.
    """
    counts = np.asarray(counts, dtype=np.float64)
    n = counts.shape[-1]
    gram = np.zeros((*counts.shape[:-2], 2 * n, 2 * n))
    idx = np.arange(n)
    gram[..., idx, idx] = counts.sum(axis=-1) / 2.0
    gram[..., n + idx, n + idx] = counts.sum(axis=-2) / 2.0
    gram[..., :n, n:] = counts / 2.0
    gram[..., n:, :n] = np.swapaxes(counts, -1, -2) / 2.0
    gram += lam * np.eye(2 * n)
    return gram


def uncertainty_quantifier(gram_inv: np.ndarray, beta: np.ndarray | float) -> np.ndarray:
    """``Gamma(s, s') = beta * sqrt(phi(s, s')^T Lambda^-1 phi(s, s'))`` for every pair (Eq. 13).

    Args:
        gram_inv: ``(B, 2S, 2S)``.
        beta: scalar or ``(B,)``.
    Returns:
        ``(B, S, S)``.
    """
    n = gram_inv.shape[-1] // 2
    diag = np.diagonal(gram_inv, axis1=-2, axis2=-1)
    quad = (diag[:, :n, None] + diag[:, None, n:] + 2.0 * gram_inv[:, :n, n:]) / 2.0
    beta = np.asarray(beta, dtype=np.float64).reshape(-1, 1, 1)
    return beta * np.sqrt(np.maximum(quad, 0.0))  # Eq. 13


def critical_zeta(n_features: int, n_transitions: int, gamma: float, xi: float) -> float:
    """``zeta = log(2 d N / ((1 - gamma) xi))`` (Eq. 31)."""
    return log(2.0 * n_features * max(n_transitions, 1) / ((1.0 - gamma) * xi))


def paper_beta(
    n_features: int, n_transitions: int, gamma: float, xi: float = 0.1, c: float = 1.0, r_max: float = 1.0
) -> float:
    """Lemma F.2's scale ``beta = c d V_max sqrt(zeta)`` (Eq. 31), ``V_max = r_max / (1 - gamma)``.

    The paper leaves ``c`` as an absolute constant; its proof needs ``c`` with
    ``36 + 8 log(64 c^2) <= c^2 / 4`` (about 21.8 or more). ``c = 1`` is the
    smallest value the lemma's statement ("c >= 1") allows.
    """
    v_max = r_max / (1.0 - gamma)
    return c * n_features * v_max * sqrt(critical_zeta(n_features, n_transitions, gamma, xi))


# ---------------------------------------------------------------------------------------------
# Pessimistic value iteration (Eq. 14-17)
# ---------------------------------------------------------------------------------------------


@dataclass
class PassiveValueResult:
    """Output of :meth:`PessimisticValueIteration.solve`.

    Attributes:
        values: ``V_hat(s, g)``, shape ``(B, S, G)``.
        iterations: sweeps run.
        converged: whether the largest change fell below the tolerance.
        residuals: largest change ``max |V_k+1 - V_k|`` after each sweep.
    """

    values: np.ndarray
    iterations: int
    converged: bool
    residuals: list[float] = field(default_factory=list)


class PessimisticValueIteration:
    """Algorithm 4, lines 2-11, for a batch of passive datasets and every goal at once.

    Args:
        counts: ``(B, S, S)`` pair counts of ``B`` passive datasets.
        outcome_sets: ``(S, Z, S)`` the known outcome sets ``P_z(s' | s)`` (Definition 3.1).
        rewards: ``(S, G)`` ``r(s, g)`` for the goals to solve.
        gamma: discount.
        beta: scale of the uncertainty quantifier, scalar or ``(B,)`` (Eq. 13).
        lam: ridge parameter ``lambda`` (Eq. 14; Lemma F.2 takes ``lambda = 1``).
        clip: keep ``V_hat`` in ``[0, V_max]``, the class the proof works in (Eq. 36).
    """

    def __init__(
        self,
        counts: np.ndarray,
        outcome_sets: np.ndarray,
        rewards: np.ndarray,
        gamma: float,
        beta: np.ndarray | float,
        lam: float = 1.0,
        clip: bool = True,
    ) -> None:
        counts = np.asarray(counts, dtype=np.float64)
        if counts.ndim == 2:
            counts = counts[None]
        self.counts = counts
        self.n_states = counts.shape[-1]
        self.outcome_sets = np.asarray(outcome_sets, dtype=np.float64)
        self.rewards = np.asarray(rewards, dtype=np.float64)
        self.gamma = float(gamma)
        self.lam = float(lam)
        self.clip = clip
        self.v_max = float(self.rewards.max()) / (1.0 - self.gamma)
        n = self.n_states
        self.gram_inv = np.linalg.inv(gram_matrix(counts, lam))  # Lambda_D^-1, (B, 2S, 2S)
        # Right-hand side of Eq. 14, sum_tau phi_tau R_tau with R_tau = r(s_tau, g) + gamma V(s_tau+1, g),
        # is affine in V: reward part (B, 2S, G) plus gamma times value_design @ V.
        reward_rhs = (
            np.concatenate(
                [
                    counts.sum(axis=-1)[..., None] * self.rewards[None],
                    np.einsum("bst,sg->btg", counts, self.rewards),
                ],
                axis=1,
            )
            / SQRT2
        )
        value_design = (
            np.concatenate([counts, np.eye(n)[None] * counts.sum(axis=-2)[:, None, :]], axis=1) / SQRT2
        )
        self.reward_coef = self.gram_inv @ reward_rhs  # (B, 2S, G)
        self.value_coef = self.gram_inv @ value_design  # (B, 2S, S)
        self.beta = np.broadcast_to(np.asarray(beta, dtype=np.float64), (counts.shape[0],)).copy()
        self.uncertainty = uncertainty_quantifier(self.gram_inv, self.beta)  # Gamma(s, s'), Eq. 13
        self.expected_uncertainty = np.einsum("szt,bst->bsz", self.outcome_sets, self.uncertainty)
        self._flat_outcomes = self.outcome_sets.reshape(-1, n)  # (S*Z, S)

    @property
    def batch(self) -> int:
        return self.counts.shape[0]

    def ridge_weights(self, values: np.ndarray) -> np.ndarray:
        """``nu_hat = Lambda^-1 sum_tau phi_tau (r_tau + gamma V(s_tau+1))``, shape ``(B, 2S, G)`` (Eq. 14)."""
        return self.reward_coef + self.gamma * (self.value_coef @ values)  # Eq. 14

    def state_state_operator(self, values: np.ndarray) -> np.ndarray:
        """``(T_hat V)(s, s', g) = phi(s, s')^T nu_hat``, shape ``(B, S, S, G)`` (Eq. 15). For checks."""
        nu = self.ridge_weights(values)
        n = self.n_states
        return (nu[:, :n, None, :] + nu[:, None, n:, :]) / SQRT2  # Eq. 15

    def q_values(self, values: np.ndarray) -> np.ndarray:
        """``Q_hat(s, z, g) = E_{s'~P_z(.|s)}[(T_hat V)(s, s') - Gamma(s, s')]``, ``(B, S, Z, G)`` (Eq. 16)."""
        nu = self.ridge_weights(values)
        n = self.n_states
        first, second = nu[:, :n, :], nu[:, n:, :]
        expected_second = (self._flat_outcomes @ second).reshape(self.batch, n, -1, second.shape[-1])
        # sum_s' P_z(s'|s) = 1, so the s-part of phi passes through the expectation unchanged
        expected_operator = (first[:, :, None, :] + expected_second) / SQRT2
        return expected_operator - self.expected_uncertainty[..., None]  # Eq. 16

    def bellman_step(self, values: np.ndarray) -> np.ndarray:
        """``V_hat(., g) <- max_z Q_hat(., z, g)`` (Eq. 17), clipped to ``[0, V_max]``."""
        new = self.q_values(values).max(axis=2)  # Eq. 17
        return np.clip(new, 0.0, self.v_max) if self.clip else new

    def solve(self, tol: float = 1e-8, max_iter: int = 5000) -> PassiveValueResult:
        """Iterate Eq. 14-17 from ``V_hat = 0`` (Algorithm 4, line 3) until the largest change is
        below ``tol * V_max``."""
        values = np.zeros((self.batch, self.n_states, self.rewards.shape[1]))
        residuals: list[float] = []
        converged = False
        for _ in range(max_iter):
            new = self.bellman_step(values)
            residuals.append(float(np.abs(new - values).max()))
            values = new
            if residuals[-1] <= tol * self.v_max:
                converged = True
                break
        return PassiveValueResult(
            values=values, iterations=len(residuals), converged=converged, residuals=residuals
        )

    def lipschitz_constant(self) -> np.ndarray:
        """A sup-norm Lipschitz constant of the operator ``V -> max_z E_z(T_hat V - Gamma)``, per dataset.

        ``Q_hat(s, z)`` is affine in ``V`` with gradient ``gamma/sqrt(2) (M_1[s] + sum_s' P_z(s'|s) M_2[s'])``
        where ``M = Lambda^-1 * (design of V)``; the max over z and the clip are 1-Lipschitz, so the
        operator is ``L``-Lipschitz with ``L = max_{s,z} ||gradient||_1``. ``L < 1`` means a contraction
        (Appendix F.1: "for a sufficiently large lambda ... is a contraction").
        """
        n = self.n_states
        first, second = self.value_coef[:, :n, :], self.value_coef[:, n:, :]  # (B, S, S)
        expected_second = (self._flat_outcomes @ second).reshape(self.batch, n, -1, n)  # (B, S, Z, S)
        grad = self.gamma / SQRT2 * (first[:, :, None, :] + expected_second)
        return np.abs(grad).sum(axis=-1).max(axis=(1, 2))

    def lemma_f2_event(self, values: np.ndarray, atol: float = 1e-10) -> np.ndarray:
        """Whether ``|(T V)(s,s') - (T_hat V)(s,s')| <= Gamma(s,s')`` on every pair in the outcome
        supports, per dataset (Eq. 32). ``(T V)(s, s', g) = r(s, g) + gamma V(s', g)`` (Eq. 2)."""
        exact = self.rewards[None, :, None, :] + self.gamma * values[:, None, :, :]  # Eq. 2
        error = np.abs(exact - self.state_state_operator(values))  # (B, S, S, G)
        support = self.outcome_sets.max(axis=1) > 0  # (S, S) pairs any outcome can produce
        ok = error <= self.uncertainty[..., None] + atol
        return ok[:, support, :].all(axis=(1, 2))


# ---------------------------------------------------------------------------------------------
# Coverage (Definition 2.2 as the proof uses it)
# ---------------------------------------------------------------------------------------------


def coverage_coefficient(
    counts: np.ndarray, transitions: np.ndarray, pi_star: np.ndarray, gamma: float, rel_tol: float = 1e-10
) -> float:
    """``C_dagger``: the least ``C`` with ``C * (1/N) sum_tau phi_tau phi_tau^T >= Sigma_{pi*, s}`` for all s.

    This is the event E-dagger in the proof of Theorem 3.2 (Appendix F.1), where
    ``Sigma_{pi*, s} = E_{d^pi*}[phi(s_t, s_t+1) phi(s_t, s_t+1)^T | s_0 = s]`` under the normalised
    discounted occupancy of the optimal policy; a larger value means worse coverage, which is the
    reading under which Corollary 3.4's ``N >= C_dagger T / gamma^2`` follows. Returns ``inf`` when
    the optimal policy uses feature directions the data never covers.

    Args:
        counts: ``(S, S)`` pair counts of the passive data.
        transitions: ``(S, A, S)`` true dynamics.
        pi_star: ``(S, A)`` optimal policy for the goal in question.
    """
    counts = np.asarray(counts, dtype=np.float64)
    n_states = counts.shape[0]
    data_cov = gram_matrix(counts / counts.sum(), 0.0)  # (1/N) sum phi phi^T
    p_pi = np.einsum("sa,sat->st", pi_star, transitions)
    occupancy = (1.0 - gamma) * np.linalg.inv(np.eye(n_states) - gamma * p_pi)  # rows: start states
    pair_occ = occupancy[:, :, None] * p_pi[None, :, :]  # (S0, S, S)
    policy_cov = gram_matrix(pair_occ, 0.0)  # (S0, 2S, 2S)
    eigval, eigvec = np.linalg.eigh(data_cov)
    keep = eigval > rel_tol * eigval.max()
    basis = eigvec[:, keep]
    outside = np.eye(2 * n_states) - basis @ basis.T
    leak = np.abs(outside @ policy_cov @ outside).max()
    if leak > 1e-8 * np.abs(policy_cov).max():
        return float("inf")
    whiten = basis / np.sqrt(eigval[keep])
    ratio = np.linalg.eigvalsh(whiten.T @ policy_cov @ whiten)
    return float(ratio.max())


def corollary_crossover(coverage: float, online_steps: int, gamma: float) -> float:
    """Corollary 3.4's threshold ``N = C_dagger T / gamma^2`` (its constant ``c^2 zeta_1 / zeta_2`` dropped)."""
    return coverage * online_steps / gamma**2
