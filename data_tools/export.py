"""``data-tools export``: leave our format for others (an OGBench-compatible .npz; LeRobot v3.0: data_tools/lerobot/writer.py).

The keys and dtypes follow what ``ogbench.utils.load_dataset`` (ogbench 1.2.2) reads; see
docs/interchange.md. In short:

* ``observations``: the frames, uint8 (N, H, W, 3), as OGBench's visual datasets;
* ``terminals``: float32 (N,), 1.0 on each episode's last frame (OGBench's trajectory ends);
* ``actions``: the dataset's ``actions`` sidecar (or ``action``, a LeRobot ingest's) (float32 (N, A) for
  continuous actions, int32 (N,) for discrete ones), or, where the dataset has none, a **placeholder** of zeros float32 (N, 1)
  together with ``actions_placeholder`` = True (a 0-d bool): never a real action, and
  ``data-tools ingest`` drops it again;
* ``qpos`` / ``qvel`` (float32) where the dataset knows them: ``qpos``/``qvel`` sidecars (an ingested
  OGBench file), or the ``state`` sidecar that ``data-tools collect`` writes for our MuJoCo mazes,
  which is exactly ``[qpos, qvel]`` and is split at the robot's ``nq``; ``button_states`` where a
  sidecar of that name exists (OGBench's ``add_info`` keys).
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

import numpy as np

from vision_mscp.atomic import atomic_output_file
from vision_mscp.data.dataset import PassiveDataset, open_dataset
from vision_mscp.errors import UserError

#: the 0-d bool key that marks ``actions`` as a placeholder (zeros, not actions that were taken)
PLACEHOLDER_KEY = "actions_placeholder"
#: width of the placeholder actions: float32 zeros (N, PLACEHOLDER_ACTION_DIM)
PLACEHOLDER_ACTION_DIM = 1
#: (nq, nv) of our MuJoCo robots (vision_mscp/envs/mujoco_maze.py: point D = 4, ant D = 29); the
#: ``state`` sidecar of ``data-tools collect`` is ``[qpos, qvel]`` of the env, so it splits at nq.
#: tests/test_ogbench_npz.py checks these against the compiled models.
MUJOCO_QPOS_QVEL = {"point": (2, 2), "ant": (15, 14)}
#: keys ``ogbench.utils.load_dataset(add_info=True)`` reads besides qpos/qvel, exported where a sidecar has them
_INFO_SIDECARS = ("button_states",)


def _robot(env_id: str | None) -> str | None:
    """``"point"`` / ``"ant"`` for our MuJoCo maze ids, else None."""
    if not isinstance(env_id, str) or not env_id.startswith("vision_mscp/"):
        return None
    name = env_id.split("/", 1)[1]
    return "point" if name.startswith("PointMaze-") else "ant" if name.startswith("AntMaze-") else None


def _collected_env(ds: PassiveDataset) -> str | None:
    """The environment id that ``data-tools collect`` recorded for the dataset (None: unknown)."""
    collect = (ds.info.get("extra") or {}).get("collect")
    return collect.get("env") if isinstance(collect, dict) else None


def ogbench_arrays(ds: PassiveDataset, with_sidecar: bool = False) -> tuple[dict[str, np.ndarray], list[str]]:
    """The arrays of the OGBench .npz of ``ds`` (see the module doc), and notes on where each came from.

    With ``with_sidecar`` every other sidecar array is added under its own name.
    """
    n = ds.num_frames
    notes: list[str] = []
    terminals = np.zeros(n, dtype=np.float32)
    terminals[ds.episodes.stops - 1] = 1.0
    arrays: dict[str, np.ndarray] = {"observations": np.asarray(ds.frames), "terminals": terminals}
    names = set(ds.sidecar_names)
    used: set[str] = set()
    action_key = "actions" if "actions" in names else "action" if "action" in names else None  # action: LeRobot's
    if action_key is not None:
        actions = np.asarray(ds.sidecar(action_key))
        if actions.dtype.kind == "f":
            arrays["actions"] = actions.astype(np.float32, copy=False)
        elif actions.dtype.kind in "biu":
            arrays["actions"] = actions.astype(np.int32, copy=False)  # discrete (OGBench's powderworld: int32)
        else:
            raise UserError(f"{ds.root}: sidecar {action_key!r} is {actions.dtype}, not numbers; it cannot be exported")
        used.add(action_key)
        notes.append(f"actions: from the dataset's sidecar{'' if action_key == 'actions' else ' ' + repr(action_key)}, "
                     f"{arrays['actions'].dtype} {list(arrays['actions'].shape)}")
    else:
        arrays["actions"] = np.zeros((n, PLACEHOLDER_ACTION_DIM), dtype=np.float32)
        arrays[PLACEHOLDER_KEY] = np.asarray(True)
        notes.append(f"actions: a placeholder (zeros, float32 [{n}, {PLACEHOLDER_ACTION_DIM}], '{PLACEHOLDER_KEY}' "
                     "= True): the dataset has no actions sidecar; these are not actions that were taken")
    if {"qpos", "qvel"} <= names:
        for k in ("qpos", "qvel"):
            arrays[k] = np.asarray(ds.sidecar(k)).astype(np.float32, copy=False)
            used.add(k)
        notes.append("qpos, qvel: from the dataset's sidecars")
    elif "state" in names:
        robot = _robot(_collected_env(ds))
        state = ds.sidecar("state")
        split = MUJOCO_QPOS_QVEL.get(robot) if robot else None
        if split and state.ndim == 2 and state.shape[1] == sum(split):
            arrays["qpos"] = np.asarray(state[:, : split[0]], dtype=np.float32)
            arrays["qvel"] = np.asarray(state[:, split[0] :], dtype=np.float32)
            notes.append(f"qpos, qvel: the 'state' sidecar of {_collected_env(ds)} split at nq = {split[0]}")
        else:
            notes.append("no qpos/qvel: the 'state' sidecar is not known to be [qpos, qvel] of one of our MuJoCo "
                         "mazes" + ("" if with_sidecar else " (--with-sidecar exports it as 'state')"))
    for k in _INFO_SIDECARS:
        if k in names:
            arrays[k] = np.asarray(ds.sidecar(k))
            used.add(k)
    if with_sidecar:
        for name in ds.sidecar_names:
            if name in used:
                continue
            if name in arrays:
                raise UserError(f"{ds.root}: sidecar {name!r} clashes with an export key; rename it")
            arrays[name] = np.asarray(ds.sidecar(name))
    return arrays, notes


def export_npz(path: str | os.PathLike, out: str | os.PathLike, compress: bool = False,
               with_sidecar: bool = False, notes: list[str] | None = None) -> Path:
    """Write the OGBench-compatible .npz of the dataset at ``path`` to ``out``, atomically.

    Keys: ``observations`` uint8 (N,H,W,3), ``terminals`` float32 (N,) (1.0 on each episode's last
    frame), ``actions`` (the sidecar's, or a placeholder flagged by ``actions_placeholder``), and
    ``qpos``/``qvel`` where known (module doc). With ``with_sidecar`` the other ground-truth arrays
    are added under their own names. Lines saying where each key came from are appended to ``notes``.
    """
    ds = open_dataset(path)
    out = Path(out)
    if out.suffix != ".npz":
        raise UserError(f"{out}: the output of --format npz must end in .npz")
    arrays, what = ogbench_arrays(ds, with_sidecar)
    if out.exists() and not out.is_file():
        raise UserError(f"{out}: is a folder, not a file; choose another --out (nothing was touched)")
    try:
        with atomic_output_file(out) as tmp:
            # np.savez appends .npz to names without it; our temporary name already ends in .npz
            (np.savez_compressed if compress else np.savez)(tmp, **arrays)
    except OSError as exc:
        if exc.errno != errno.ENOSPC:
            raise
        raise UserError(f"{out}: no space left on the device; free some space and export again "
                        "(nothing was written)") from None
    if notes is not None:
        notes.extend(what)
    return out
