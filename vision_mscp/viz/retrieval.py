"""Latent nearest-neighbour retrieval and a NumPy PCA, for looking at 10-d latents.

The SCPs predict a latent subgoal w in the space of the goal representation phi([x ; s]) (the
slow SCP predicts phi([s_{t+h} ; s_t]), the fast one phi([s_{t+1} ; s_t])). A prediction made at
state s is made visible by the candidate states x whose phi([x ; s]) lies nearest to it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch


class LatentModel(Protocol):
    """What the visualisations need from an agent (:class:`~vision_mscp.agents.mscp.MSCPAgent` has it).

    Frames are uint8 ``(B, H, W, 3)``; each method returns ``(B,)`` or ``(B, d)`` numbers (tensor or array).
    """

    def value(self, s: Any, g: Any) -> Any: ...

    def goal_rep(self, g: Any, s: Any) -> Any: ...

    def plan(self, s: Any, g: Any, which: str = "slow", temperature: float = 0.0) -> Any: ...


def to_numpy(x: Any) -> np.ndarray:
    """A tensor or array as a float64 NumPy array (on the CPU)."""
    if isinstance(x, torch.Tensor):
        x = x.detach().float().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _batched(fn: Callable[[int, int], np.ndarray], n: int, batch_size: int) -> np.ndarray:
    parts = [fn(i, min(n, i + batch_size)) for i in range(0, n, batch_size)]
    return np.concatenate(parts) if parts else np.zeros((0,))


def latents_of_targets(model: LatentModel, targets: np.ndarray, state: np.ndarray, batch_size: int = 256) -> np.ndarray:
    """phi([x_k ; s]) for every target frame ``x_k`` seen from one state ``s``: ``(K, d)``."""
    targets = np.asarray(targets)
    state = np.asarray(state)

    def part(a: int, b: int) -> np.ndarray:
        s = np.broadcast_to(state, (b - a, *state.shape))
        return to_numpy(model.goal_rep(np.ascontiguousarray(targets[a:b]), np.ascontiguousarray(s)))

    return _batched(part, len(targets), batch_size)


def pair_latents(model: LatentModel, targets: Any, states: Any, batch_size: int = 256) -> np.ndarray:
    """phi([targets_i ; states_i]) for paired frames (arrays or memmaps, gathered batch by batch): ``(N, d)``."""

    def part(a: int, b: int) -> np.ndarray:
        return to_numpy(model.goal_rep(np.asarray(targets[a:b]), np.asarray(states[a:b])))

    return _batched(part, len(targets), batch_size)


def values_of(model: LatentModel, states: np.ndarray, goals: np.ndarray, batch_size: int = 256) -> np.ndarray:
    """V(s_i, g_i) for paired frames: ``(N,)``."""

    def part(a: int, b: int) -> np.ndarray:
        return to_numpy(model.value(np.ascontiguousarray(states[a:b]), np.ascontiguousarray(goals[a:b]))).reshape(-1)

    return _batched(part, len(states), batch_size)


def nearest_neighbours(queries: np.ndarray, keys: np.ndarray, k: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` keys nearest (Euclidean) to each query, nearest first: ``(indices (B, k), distances (B, k))``.

    ``k`` is capped at the number of keys. Ties go to the lower key index.
    """
    q = np.asarray(queries, dtype=np.float64)
    single = q.ndim == 1
    q = q.reshape(1, -1) if single else q
    keys = np.asarray(keys, dtype=np.float64)
    if keys.ndim != 2 or keys.shape[0] == 0 or keys.shape[1] != q.shape[1]:
        raise ValueError(f"nearest_neighbours: keys of shape {keys.shape} for queries of width {q.shape[1]}")
    k = max(1, min(int(k), keys.shape[0]))
    d2 = (q * q).sum(1)[:, None] - 2.0 * q @ keys.T + (keys * keys).sum(1)[None, :]
    d2 = np.maximum(d2, 0.0)
    idx = np.argsort(d2, axis=1, kind="stable")[:, :k]
    dist = np.sqrt(np.take_along_axis(d2, idx, axis=1))
    return idx, dist


@dataclass
class PCA:
    """A principal-component projection fitted by SVD of the centred data.

    Attributes:
        mean: ``(d,)``; components: ``(n, d)`` orthonormal rows, by decreasing variance;
        explained_variance_ratio: ``(n,)`` share of the total variance each component explains.
    """

    mean: np.ndarray
    components: np.ndarray
    explained_variance_ratio: np.ndarray

    @classmethod
    def fit(cls, x: np.ndarray, n_components: int = 3) -> PCA:
        """Fit on ``(N, d)`` rows. Fewer rows or dimensions than ``n_components`` pad with zero components."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[0] == 0:
            raise ValueError(f"PCA.fit: expected (N, d) data with N >= 1, got {x.shape}")
        mean = x.mean(axis=0)
        _, sing, vt = np.linalg.svd(x - mean, full_matrices=False)
        # a deterministic sign: the largest-magnitude loading of each component is positive
        signs = np.sign(vt[np.arange(len(vt)), np.abs(vt).argmax(axis=1)])
        vt = vt * np.where(signs == 0, 1.0, signs)[:, None]
        var = sing**2
        total = var.sum()
        ratio = var / total if total > 0 else np.zeros_like(var)
        n = int(n_components)
        comps = np.zeros((n, x.shape[1]))
        ratios = np.zeros(n)
        m = min(n, vt.shape[0])
        comps[:m], ratios[:m] = vt[:m], ratio[:m]
        return cls(mean, comps, ratios)

    def transform(self, x: np.ndarray) -> np.ndarray:
        """Project ``(N, d)`` (or ``(d,)``) onto the components: ``(N, n)`` (or ``(n,)``)."""
        x = np.asarray(x, dtype=np.float64)
        return (x - self.mean) @ self.components.T
