"""The recordings' state graph: identical frames are one state, recorded steps are its edges.

Not in the paper (docs/algorithm.md, "The frame graph"). In a deterministic rendered world (our maze, most
games) the frame of a state is the same every time the state is visited, so two episodes that pass
through one cell share a frame byte for byte. Hashing every frame joins the episodes at those frames into
one directed graph, whose shortest paths are paths the recordings prove:

* ``distance(i, g)``: the fewest recorded steps from frame i's state to frame g's, across episodes. Under
  deterministic dynamics V(s, g) >= -(1 - gamma^d) / (1 - gamma), a tighter bound than one episode's
  offset (:class:`~vision_mscp.data.sampler.GoalSampler`'s ``value_bounds``), and defined for pairs of
  different episodes;
* ``same_component_frames``: random value goals drawn from the frames joined to the state's, so far pairs
  of one scene are trained as often as the scene has them, not only when one episode happens to hold both.

Only frames are read: no actions, no level ids. Where no frame repeats (camera noise, continuous states)
every episode is its own component and the graph's distance is the episode's offset, so the bound adds
nothing there. A component of more than ``max_component_states`` states, or one past the tables' memory
budget, is left out (its pairs fall back to the episode bound).
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, shortest_path

from vision_mscp.data.dataset import EpisodeIndex

UNKNOWN = -1
"""``distance`` where no recorded path joins the two states (or the component's table was left out)."""


def frame_key(frame: np.ndarray) -> bytes:
    """A 16-byte hash of a frame's bytes: equal frames, equal keys (what "the same state" means here)."""
    return hashlib.blake2b(np.ascontiguousarray(frame).tobytes(), digest_size=16).digest()


def frame_state_ids(frames, tolerance: float = 0.0, chunk: int = 4096,
                    max_states: int = 10_000) -> tuple[np.ndarray, int]:
    """(state id per frame, number of states). Frames with identical bytes share an id. With ``tolerance``
    > 0, so do uint8 frames whose 4x4-average-pooled pixels differ by at most ``tolerance`` (0-255) each: lossy
    video decodes one state to slightly different bytes every time. If more than ``max_states`` states remain
    after merging (or more than 10x as many distinct byte strings), the frames are not alike enough for the
    merge to pay off, and only identical bytes are merged."""
    ids: dict[bytes, int] = {}
    exact = np.empty(len(frames), np.int64)
    for lo in range(0, len(frames), chunk):  # chunked reads: a memmap pages in one block at a time
        block = np.ascontiguousarray(frames[lo:lo + chunk])
        for j in range(len(block)):
            exact[lo + j] = ids.setdefault(frame_key(block[j]), len(ids))
    image = len(ids) > 0 and np.asarray(frames[:1]).dtype == np.uint8 and np.ndim(frames[:1]) == 4
    if tolerance <= 0 or not image or len(ids) > 10 * max_states:
        return exact, len(ids)
    first = np.full(len(ids), -1, np.int64)
    first[exact[::-1]] = np.arange(len(exact))[::-1]  # the first frame of each distinct byte string
    merged = merge_within_tolerance(pooled_frames(frames, first), tolerance, max_states)
    if merged is None:
        return exact, len(ids)
    return merged[exact], int(merged.max(initial=-1)) + 1


def pooled_frames(frames, idx: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """(n, D) float32: frames ``idx``, 4x4-average-pooled (frames whose sides are not multiples of 4: as they are)."""
    out = []
    for lo in range(0, len(idx), chunk):
        f = np.asarray(frames[idx[lo:lo + chunk]], np.float32)
        n, h, w, c = f.shape
        if h % 4 == 0 and w % 4 == 0:
            f = f.reshape(n, h // 4, 4, w // 4, 4, c).mean(axis=(2, 4))
        out.append(f.reshape(n, -1))
    return np.concatenate(out)


def merge_within_tolerance(x: np.ndarray, tolerance: float, max_states: int, chunk: int = 512) -> np.ndarray | None:
    """Leader clustering of the rows of ``x``: a row joins the state of its nearest leader (Euclidean, by one
    matrix product a chunk) when that leader is within ``tolerance`` in every coordinate, else it leads a new
    state. None once more than ``max_states`` leaders exist."""
    state = np.empty(len(x), np.int64)
    leaders = np.zeros((max_states, x.shape[1]), np.float32)
    leader_sq = np.zeros(max_states, np.float32)
    n = 0
    for lo in range(0, len(x), chunk):
        rows = x[lo:lo + chunk]
        if n:  # the nearest leader: argmin |l|^2 - 2 l.x (|x|^2 is the same for every leader)
            near = np.argmin(leader_sq[:n][None, :] - 2.0 * rows @ leaders[:n].T, axis=1)
            joined = np.abs(leaders[near] - rows).max(axis=1) <= tolerance
        else:
            near, joined = np.zeros(len(rows), np.int64), np.zeros(len(rows), bool)
        state[lo:lo + len(rows)] = near
        for j in np.flatnonzero(~joined):  # the rest, one by one against the leaders so far (this chunk's too)
            row = rows[j]
            if n:
                k = int(np.argmin(leader_sq[:n] - 2.0 * leaders[:n] @ row))
                if np.abs(leaders[k] - row).max() <= tolerance:
                    state[lo + j] = k
                    continue
            if n == max_states:
                return None
            leaders[n], leader_sq[n] = row, row @ row
            state[lo + j] = n
            n += 1
    return state


@dataclass
class FrameGraph:
    """Shortest recorded paths between the states of a frame sequence (see the module docstring)."""

    state_of: np.ndarray
    """(N,) the state id of each frame."""
    component_of: np.ndarray
    """(S,) the weakly connected component of each state."""
    local_of: np.ndarray
    """(S,) a state's row in its component's distance table."""
    table_offset: np.ndarray
    """(C,) where a component's (n, n) table starts in ``tables``; -1 where it was left out."""
    component_states: np.ndarray
    """(C,) the number of states in each component."""
    tables: np.ndarray
    """The components' distance tables, flattened, int32, ``UNKNOWN`` where no directed path exists."""
    frames_by_component: np.ndarray
    """Frame indices sorted by their state's component."""
    component_first_frame: np.ndarray
    """(C,) where a component's frames start in ``frames_by_component``."""
    component_frames: np.ndarray
    """(C,) the number of frames of each component."""
    seconds: float = 0.0

    @classmethod
    def build(cls, frames, episodes: EpisodeIndex, tolerance: float = 0.0,
              max_component_states: int = 4096, max_table_entries: int = 1 << 26) -> FrameGraph:
        """Hash ``frames`` (merging frames within ``tolerance``, see :func:`frame_state_ids`), join consecutive
        frames of each episode, and tabulate each component's distances. Components over
        ``max_component_states`` states, and those past ``max_table_entries`` table entries in all (256 MB of
        int32), are left out: their pairs keep the episode bound."""
        t0 = time.perf_counter()
        n = len(frames)
        state_of, num_states = frame_state_ids(frames, tolerance)
        _, last_of = episodes.per_frame(n)
        src = np.flatnonzero(np.arange(n) < last_of)  # t -> t + 1 inside an episode
        edges = coo_matrix((np.ones(len(src), np.int8), (state_of[src], state_of[src + 1])),
                           shape=(num_states, num_states)).tocsr()
        edges.data[:] = 1  # repeated steps between the same two states sum; a step has length 1
        num_components, component_of = connected_components(edges, directed=True, connection="weak")
        order = np.argsort(component_of, kind="stable")  # states grouped by component
        counts = np.bincount(component_of, minlength=num_components)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        local_of = np.empty(num_states, np.int64)
        local_of[order] = np.arange(num_states) - np.repeat(starts, counts)
        table_offset = np.full(num_components, -1, np.int64)
        tables, used = [], 0
        for c in range(num_components):
            k = int(counts[c])
            if k > max_component_states or used + k * k > max_table_entries:
                continue
            members = order[starts[c]:starts[c] + k]
            dist = shortest_path(edges[members][:, members], unweighted=True, directed=True)
            table = np.where(np.isfinite(dist), dist, UNKNOWN).astype(np.int32)
            table_offset[c] = used
            tables.append(table.ravel())
            used += k * k
        frame_component = component_of[state_of]
        frames_by_component = np.argsort(frame_component, kind="stable")
        component_frames = np.bincount(frame_component, minlength=num_components)
        return cls(
            state_of=state_of, component_of=component_of, local_of=local_of, table_offset=table_offset,
            component_states=counts, tables=np.concatenate(tables) if tables else np.zeros(0, np.int32),
            frames_by_component=frames_by_component,
            component_first_frame=np.concatenate([[0], np.cumsum(component_frames)[:-1]]),
            component_frames=component_frames, seconds=time.perf_counter() - t0,
        )

    def distance(self, i: np.ndarray, g: np.ndarray) -> np.ndarray:
        """The fewest recorded steps from frame ``i``'s state to frame ``g``'s, or ``UNKNOWN``."""
        si, sg = self.state_of[i], self.state_of[g]
        ci = self.component_of[si]
        offset = self.table_offset[ci]
        known = (ci == self.component_of[sg]) & (offset >= 0)
        n = self.component_states[ci]
        flat = np.where(known, offset + self.local_of[si] * n + self.local_of[sg], 0)
        return np.where(known, self.tables[flat] if len(self.tables) else UNKNOWN, UNKNOWN)

    def same_component_frames(self, rng: np.random.Generator, i: np.ndarray) -> np.ndarray:
        """For each frame in ``i``, a uniformly random frame of its state's component."""
        c = self.component_of[self.state_of[i]]
        pick = (rng.random(len(c)) * self.component_frames[c]).astype(np.int64)
        return self.frames_by_component[self.component_first_frame[c] + pick]

    def summary(self) -> dict:
        """Counts for logs: frames, distinct states, components, the largest one, tables left out."""
        return {"frames": int(len(self.state_of)), "states": int(len(self.component_of)),
                "components": int(len(self.component_states)),
                "largest_component_states": int(self.component_states.max(initial=0)),
                "components_left_out": int((self.table_offset < 0).sum()), "seconds": round(self.seconds, 2)}
