"""A replay of cached per-transition latents, for online updates on a frozen pretrained trunk.

When V, phi and the SCPs stay frozen online (``online.update: latent``), everything the policy's and
V_f's losses read of a transition (the value's state features, the latent subgoal, A_l, r_f) can be
computed once, when its episode ends (:meth:`vision_mscp.agents.online.OnlineMSCP.episode_latents`).
This buffer keeps those rows and the actions taken, whole episodes at a time, oldest evicted first,
and samples uniform batches of rows. A gradient step then costs two small MLPs, so a CPU run can
replay each transition hundreds of times.

    lr = LatentReplay(capacity=40_000, seed=0)
    lr.add_episode({"features": f, "goal_latent": w, "slow_advantage": a, "fast_reward": r, "actions": acts})
    batch = lr.sample(256)                     # {name: (256, ...) array}
    lr.save(dir); lr = LatentReplay.load(dir)  # exact: the same batches follow
"""

from __future__ import annotations

import json
import os
from collections import deque
from pathlib import Path

import numpy as np

from vision_mscp.atomic import make_temp_dir_beside, replace_dir
from vision_mscp.errors import UserError

META_FILE = "latent_replay.json"
_FORMAT = 1


def future_goal_index(num_transitions: int, goals: int, rng: np.random.Generator) -> np.ndarray | None:
    """Goal frames for an episode's latent rows, (goals, T): for transition t, ``goals`` indices j drawn
    uniformly with t < j <= T (the paper's goal of a replayed transition, from its future). ``goals`` 0 is None,
    one row a transition toward the episode's last frame (``online.latent_goals``)."""
    if goals < 1:
        return None
    t = np.arange(num_transitions)
    return t + 1 + np.floor(rng.random((goals, num_transitions)) * (num_transitions - t)).astype(np.int64)


class LatentReplay:
    """Rows of cached transition latents in a ring of ``capacity`` rows, evicted a whole episode at a time.

    Args:
        capacity: rows (transitions) the ring holds; at least one episode's.
        seed: seed of the sampling generator.

    The fields (names, per-row shapes and dtypes) are fixed by the first episode added.
    """

    def __init__(self, capacity: int, seed: int | None = 0):
        if capacity < 1:
            raise ValueError(f"latent replay capacity must be >= 1 row, got {capacity}")
        self.capacity = int(capacity)
        self.rng = np.random.default_rng(seed)
        self._data: dict[str, np.ndarray] = {}
        self._head = 0
        self._size = 0
        self._lengths: deque[int] = deque()
        self.episodes_added = 0

    @property
    def num_transitions(self) -> int:
        """Rows held (what :meth:`sample` draws from)."""
        return self._size

    @property
    def num_episodes(self) -> int:
        return len(self._lengths)

    def add_episode(self, rows: dict[str, np.ndarray]) -> None:
        """Append one episode's rows (every field the same length), evicting the oldest episodes to fit."""
        lengths = {k: len(v) for k, v in rows.items()}
        n = next(iter(lengths.values()), 0)
        if n == 0 or len(set(lengths.values())) != 1:
            raise ValueError(f"an episode's fields must share one positive length, got {lengths}")
        if n > self.capacity:
            raise UserError(f"latent replay: an episode of {n} transitions does not fit in online.replay_capacity="
                            f"{self.capacity}; raise the capacity")
        if not self._data:
            self._data = {k: np.zeros((self.capacity, *np.shape(v)[1:]), np.asarray(v).dtype) for k, v in rows.items()}
        if set(rows) != set(self._data):
            raise ValueError(f"fields {sorted(rows)} differ from the buffer's {sorted(self._data)}")
        while self._size + n > self.capacity:
            old = self._lengths.popleft()
            self._head = (self._head + old) % self.capacity
            self._size -= old
        where = (self._head + np.arange(self._size, self._size + n)) % self.capacity
        for k, v in rows.items():
            self._data[k][where] = v
        self._size += n
        self._lengths.append(n)
        self.episodes_added += 1

    def sample(self, batch_size: int) -> dict[str, np.ndarray]:
        """``batch_size`` rows drawn uniformly with replacement."""
        if self._size == 0:
            raise RuntimeError("the latent replay holds no transition yet")
        where = (self._head + self.rng.integers(0, self._size, size=batch_size)) % self.capacity
        return {k: v[where] for k, v in self._data.items()}

    def set_field(self, name: str, values: np.ndarray) -> None:
        """Overwrite field ``name`` of every row held, oldest first (``values``: one entry a row)."""
        if name not in self._data or len(values) != self._size:
            raise ValueError(f"set_field: {name!r} with {len(values)} values; the buffer has fields {sorted(self._data)} "
                             f"and {self._size} rows")
        self._data[name][self._held()] = values

    def _held(self) -> np.ndarray:
        """Ring positions of the rows held, oldest first."""
        return (self._head + np.arange(self._size)) % self.capacity

    def rows(self) -> dict[str, np.ndarray]:
        """Every row held, oldest first (a copy)."""
        where = self._held()
        return {k: v[where] for k, v in self._data.items()}

    # ------------------------------------------------------------------ persistence

    def save(self, directory: str | os.PathLike) -> None:
        """Write the buffer into ``directory`` atomically (plain .npy arrays and a JSON file)."""
        directory = Path(directory)
        tmp = make_temp_dir_beside(directory)
        for k, v in self.rows().items():
            np.save(tmp / f"{k}.npy", v, allow_pickle=False)
        meta = {"format": _FORMAT, "capacity": self.capacity, "fields": sorted(self._data),
                "lengths": list(self._lengths), "episodes_added": self.episodes_added,
                "rng_state": self.rng.bit_generator.state}
        (tmp / META_FILE).write_text(json.dumps(meta))
        replace_dir(tmp, directory)

    @classmethod
    def load(cls, directory: str | os.PathLike) -> LatentReplay:
        """The buffer :meth:`save` wrote (UserError when the directory is not a complete one)."""
        directory = Path(directory)
        try:
            meta = json.loads((directory / META_FILE).read_text())
            arrays = {k: np.load(directory / f"{k}.npy", allow_pickle=False) for k in meta["fields"]}
        except (OSError, ValueError, KeyError, json.JSONDecodeError) as exc:
            raise UserError(f"{directory}: not a complete latent replay ({exc}); resume without it") from None
        if meta.get("format") != _FORMAT:
            raise UserError(f"{directory}: unknown latent replay format {meta.get('format')!r}")
        lr = cls(meta["capacity"], seed=None)
        lengths = [int(x) for x in meta["lengths"]]
        if arrays and any(len(v) != sum(lengths) for v in arrays.values()):
            raise UserError(f"{directory}: latent replay arrays disagree with its episode lengths")
        if arrays:
            lr._data = {k: np.zeros((lr.capacity, *v.shape[1:]), v.dtype) for k, v in arrays.items()}
            for k, v in arrays.items():
                lr._data[k][: len(v)] = v
        lr._size = sum(lengths)
        lr._lengths = deque(lengths)
        lr.episodes_added = int(meta["episodes_added"])
        lr.rng.bit_generator.state = meta["rng_state"]
        return lr
