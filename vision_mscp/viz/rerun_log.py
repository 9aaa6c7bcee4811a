"""Rerun recordings of a rollout (with a blueprint laid out for a person) and of a dataset.

Entity paths of a rollout recording (timeline ``step``):

* ``frames/observation`` the current frame s; in the maze its children mark the slow/fast SCPs'
  nearest-neighbour cells (``slow_subgoal``, ``fast_subgoal``), the goal cell (``goal``) and the
  path so far (``path``); ``frames/goal`` the goal frame (static);
* ``slow/neighbour_{i}``, ``fast/neighbour_{i}`` (i < k): each SCP's i-th nearest-neighbour frame,
  with a ``marker`` child at the neighbour's true position (tile box in the maze, the agent at the
  tracking camera's centre in MuJoCo) labelled with that position and its true distance to the goal;
* ``pca/dataset`` (static): phi([g ; s]) of reference pairs, coloured by the true distance between s
  and g (viridis reversed: yellow = near); ``pca/goal_latent`` phi([g ; s_t]) and
  ``pca/{slow,fast}/prediction`` (the current latents, large), with ``.../path`` line strips so far;
* ``map/...`` (MuJoCo only, where the camera moves): walls, goal, agent, path and subgoal positions
  in world x, y (y drawn upwards);
* ``series/value/v_s_g``, ``series/value/v_s_w``, ``series/r_f``, ``series/true_distance``;
* ``info/summary`` (static markdown): what was run and how to read it.

Dataset recordings (timelines ``index``, ``frame_index``, ``timestamp``): ``frame`` (+ ``frame/agent_cell``
box in the maze), ``sidecar/<name>`` scalars, ``episode_index``, ``episodes`` text log, ``info/summary``.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from vision_mscp.atomic import atomic_output_file
from vision_mscp.errors import UserError
from vision_mscp.viz.retrieval import PCA
from vision_mscp.viz.rollout import LatentCloud, Rollout
from vision_mscp.viz.worlds import MazeWorld

APPLICATION_ID = "vision_mscp"
STEP_TIMELINE = "step"
SLOW_RGB = (230, 60, 200)
FAST_RGB = (40, 200, 230)
GOAL_RGB = (60, 220, 90)
AGENT_RGB = (250, 150, 30)
UNKNOWN_RGB = (150, 150, 150)
WALL_RGB = (190, 150, 90)


def distance_colours(values: np.ndarray, vmax: float | None = None, cmap: str = "viridis_r") -> np.ndarray:
    """``(N, 3)`` uint8 colours of distances (near = yellow with viridis_r); NaN -> grey."""
    from matplotlib import colormaps

    v = np.asarray(values, dtype=np.float64).reshape(-1)
    finite = np.isfinite(v)
    out = np.tile(np.asarray(UNKNOWN_RGB, dtype=np.uint8), (len(v), 1))
    if finite.any():
        hi = float(np.nanmax(v)) if vmax is None else float(vmax)
        t = np.clip(v[finite] / hi, 0.0, 1.0) if hi > 0 else np.zeros(int(finite.sum()))
        out[finite] = (colormaps[cmap](t)[:, :3] * 255).round().astype(np.uint8)
    return out


def new_recording(application_id: str = APPLICATION_ID) -> rr.RecordingStream:
    """A fresh recording stream (its own id, not the process-global one)."""
    return rr.RecordingStream(application_id, recording_id=uuid.uuid4())


# ---------------------------------------------------------------------------------------------- rollout


def rollout_blueprint(k: int, has_map: bool) -> rrb.Blueprint:
    """Frames on top, the SCPs' neighbours beside the latent PCA in the middle, time series below."""
    top: list[Any] = [
        rrb.Spatial2DView(origin="frames/observation", name="observation s (subgoal cells marked)"),
        rrb.Spatial2DView(origin="frames/goal", name="goal g"),
    ]
    if has_map:
        top.append(rrb.Spatial2DView(origin="map", name="map: true positions"))
    top.append(rrb.TextDocumentView(origin="info/summary", name="how to read this"))
    rows = []
    for which, title in (("slow", "slow SCP"), ("fast", "fast SCP")):
        rows.append(rrb.Horizontal(*[
            rrb.Spatial2DView(origin=f"{which}/neighbour_{i}", name=f"{title}: neighbour {i + 1}") for i in range(k)
        ]))
    middle = rrb.Horizontal(
        rrb.Vertical(*rows),
        rrb.Spatial3DView(origin="pca", name="latent PCA (dataset phi([g ; s]) by true distance)"),
        column_shares=[3, 2],
    )
    bottom = rrb.Horizontal(
        rrb.TimeSeriesView(origin="series/value", name="V(s, g) and V(s, w)"),
        rrb.TimeSeriesView(origin="series/r_f", name="r_f (fast-SCP reward)"),
        rrb.TimeSeriesView(origin="series/true_distance", name="true distance to the goal"),
    )
    return rrb.Blueprint(
        rrb.Vertical(rrb.Horizontal(*top), middle, bottom, row_shares=[3, 4, 2]),
        rrb.TimePanel(timeline=STEP_TIMELINE),
    )


def summary_markdown(rollout: Rollout, pca: PCA, cloud: LatentCloud, header: Sequence[str] = ()) -> str:
    """The ``info/summary`` text: what was run, how it ended, and how to read the views."""
    world = rollout.world
    ev = ", ".join(f"{100 * r:.0f}%" for r in pca.explained_variance_ratio)
    mode = (
        "**SCP chain** (a pretrained-only run has no policy): at every step the slow SCP proposes w for (s, g) "
        "and the agent is *teleported* to the level state x whose phi([x ; s]) is nearest to w. "
        "This pictures the planner alone; it is not a policy, and a chain may cross walls."
        if rollout.mode == "scp-chain"
        else f"**{rollout.mode}**: the env is stepped by the policy."
    )
    lines = [
        "# vision-mscp viz",
        *header,
        f"- world: {world.describe()}",
        f"- rollout: {mode}",
        f"- {len(rollout)} states, stopped by: {rollout.stop_reason}",
        f"- neighbours: the {rollout.k} candidate states nearest in latent space, from the "
        f"{'rendered states of the level' if rollout.neighbour_source == 'level' else 'dataset'}; "
        "markers show each neighbour's true position and true distance d to the goal",
        "- V(s, w) uses the frame of w's nearest neighbour as the goal (V takes a goal frame)",
        "- r_f = -||phi([s_{t+1} ; s_t]) - fast prediction||, known once s_{t+1} is (none on the last step)",
        f"- PCA of {len(cloud.latents)} phi([g ; s]) from the {cloud.source} (explained variance {ev}); "
        f"colour: {cloud.colour_label}, yellow near, purple far",
        "- colours: slow SCP magenta, fast SCP cyan, goal green, agent orange",
    ]
    return "\n".join(lines) + "\n"


def _box(
    rec: rr.RecordingStream, path: str, box: tuple[float, ...], colour: tuple[int, int, int], label: str,
    static: bool = False,
) -> None:
    x0, y0, w, h = box
    rec.log(path, rr.Boxes2D(mins=[[x0, y0]], sizes=[[w, h]], colors=[colour], labels=[label], radii=0.4),
            static=static)


def _map2d(world: Any, xy: np.ndarray) -> np.ndarray:
    """Map coordinates -> rerun 2-D (its y axis points down; flip maps drawn with y up)."""
    p = world.map_xy(np.asarray(xy, dtype=np.float64).reshape(-1, 2))
    _, _, origin = world.map_image()
    return p * np.array([1.0, -1.0]) if origin == "lower" else p


def _log_map_static(rec: rr.RecordingStream, world: Any) -> None:
    maze = world.maze
    unit = world.map_tile
    walls = np.argwhere(maze.grid == 1)
    centres = np.stack([world.cell_positions(walls[i : i + 1])[0] for i in range(len(walls))])
    mins = _map2d(world, centres) - unit / 2
    rec.log("map/walls", rr.Boxes2D(mins=mins, sizes=np.full((len(walls), 2), unit), colors=[WALL_RGB],
                                     radii=0.02), static=True)
    rec.log("map/goal", rr.Points2D(_map2d(world, world.goal_position), colors=[GOAL_RGB], radii=unit * 0.12,
                                     labels=["goal"]), static=True)


def log_rollout(
    rec: rr.RecordingStream,
    rollout: Rollout,
    pca: PCA,
    cloud: LatentCloud,
    summary: str | None = None,
) -> None:
    """Log a rollout's frames, neighbours, PCA view, map and time series on the ``step`` timeline."""
    world = rollout.world
    is_maze = isinstance(world, MazeWorld)
    rec.log("info/summary", rr.TextDocument(summary or "", media_type=rr.MediaType.MARKDOWN), static=True)
    rec.log("frames/goal", rr.Image(world.goal_frame), static=True)
    if is_maze:
        _box(rec, "frames/observation/goal", world.frame_box(world.goal_position), GOAL_RGB, "goal", static=True)
    else:
        _log_map_static(rec, world)
    rec.log("pca/dataset", rr.Points3D(pca.transform(cloud.latents), colors=distance_colours(cloud.colour),
                                       radii=0.025), static=True)
    for path, name, colour in (
        ("series/value/v_s_g", "V(s, g)", GOAL_RGB),
        ("series/value/v_s_w", "V(s, w) (w as its nearest-neighbour frame)", SLOW_RGB),
        ("series/r_f", "r_f", FAST_RGB),
        ("series/true_distance", "true distance to the goal", AGENT_RGB),
    ):
        rec.log(path, rr.SeriesLines(names=[name], colors=[colour], widths=[2.0]), static=True)

    paths: dict[str, list[np.ndarray]] = {"goal_latent": [], "slow": [], "fast": []}
    visited: list[np.ndarray] = []
    for r in rollout.records:
        rec.set_time(STEP_TIMELINE, sequence=r.step)
        rec.log("frames/observation", rr.Image(r.frame))
        visited.append(r.position)
        if is_maze:
            for which, colour in (("slow", SLOW_RGB), ("fast", FAST_RGB)):
                box = world.frame_box(getattr(r, which).position)
                if box is not None:
                    _box(rec, f"frames/observation/{which}_subgoal", box, colour, f"{which} SCP")
            centres = [world.frame_centre(p) for p in visited]
            centres = [c for c in centres if c is not None]
            if centres:
                rec.log("frames/observation/path", rr.LineStrips2D([centres], colors=[AGENT_RGB], radii=0.5))
        else:
            rec.log("map/agent", rr.Points2D(_map2d(world, r.position), colors=[AGENT_RGB],
                                              radii=world.map_tile * 0.1, labels=["agent"]))
            rec.log("map/path", rr.LineStrips2D([_map2d(world, np.stack(visited))], colors=[AGENT_RGB],
                                                 radii=world.map_tile * 0.03))
            for which, colour in (("slow", SLOW_RGB), ("fast", FAST_RGB)):
                p = getattr(r, which).position
                if np.isfinite(p).all():
                    rec.log(f"map/{which}_subgoal", rr.Points2D(_map2d(world, p), colors=[colour],
                                                                 radii=world.map_tile * 0.08, labels=[f"{which} SCP"]))
        for which, colour in (("slow", SLOW_RGB), ("fast", FAST_RGB)):
            nb = getattr(r, which).neighbours
            for i in range(len(nb.indices)):
                path = f"{which}/neighbour_{i}"
                rec.log(path, rr.Image(nb.frames[i]))
                d = nb.true_distances[i]
                label = (
                    f"{world.position_label(nb.positions[i])} d={'?' if not np.isfinite(d) else f'{d:g}'} "
                    f"|dz|={nb.latent_distances[i]:.2f}"
                )
                kind, geom = world.own_frame_marker(nb.positions[i])
                if kind == "box":
                    _box(rec, f"{path}/marker", geom, colour, label)
                elif kind == "point":
                    rec.log(f"{path}/marker", rr.Points2D([geom[:2]], colors=[colour], radii=2.5, labels=[label]))
        for key, latent, colour, label in (
            ("goal_latent", r.goal_latent, GOAL_RGB, "phi([g ; s])"),
            ("slow", r.slow.latent, SLOW_RGB, "slow SCP w"),
            ("fast", r.fast.latent, FAST_RGB, "fast SCP"),
        ):
            p = pca.transform(latent[None])
            paths[key].append(p[0])
            base = "pca/goal_latent" if key == "goal_latent" else f"pca/{key}/prediction"
            strip = "pca/goal_latent_path" if key == "goal_latent" else f"pca/{key}/path"
            rec.log(base, rr.Points3D(p, colors=[colour], radii=0.09, labels=[label]))
            rec.log(strip, rr.LineStrips3D([np.stack(paths[key])], colors=[colour], radii=0.012))
        rec.log("series/value/v_s_g", rr.Scalars(r.value_goal))
        rec.log("series/value/v_s_w", rr.Scalars(r.value_subgoal))
        if np.isfinite(r.r_fast):
            rec.log("series/r_f", rr.Scalars(r.r_fast))
        if np.isfinite(r.true_distance):
            rec.log("series/true_distance", rr.Scalars(r.true_distance))


# ---------------------------------------------------------------------------------------------- files and viewer


def save_recording(
    path: str | os.PathLike,
    log: Callable[[rr.RecordingStream], None],
    blueprint: rrb.Blueprint | None = None,
    application_id: str = APPLICATION_ID,
) -> Path:
    """Write what ``log(rec)`` logs (and the blueprint) to an .rrd file, atomically."""
    path = Path(path)
    with atomic_output_file(path) as tmp:
        rec = new_recording(application_id)
        rec.save(tmp)
        if blueprint is not None:
            rec.send_blueprint(blueprint)
        log(rec)
        rec.flush()
        rec.disconnect()
    return path


def rerun_cli_path() -> str:
    """The ``rerun`` executable of the installed rerun-sdk (``RERUN_CLI_PATH`` overrides it, as rerun's own)."""
    if os.environ.get("RERUN_CLI_PATH"):
        return os.environ["RERUN_CLI_PATH"]
    import rerun_cli

    path = Path(rerun_cli.__file__).parent / ("rerun.exe" if sys.platform.startswith("win") else "rerun")
    if not path.exists():
        raise UserError(f"{path}: rerun's command-line viewer is missing; reinstall rerun-sdk")
    return str(path)


def viewer_command(path: str | os.PathLike, web_port: int, grpc_port: int) -> list[str]:
    """The bundled rerun CLI serving ``path`` in its web viewer, bound to 127.0.0.1 only."""
    return [
        rerun_cli_path(), "--serve-web", "--bind", "127.0.0.1",
        "--web-viewer-port", str(int(web_port)), "--port", str(int(grpc_port)), str(path),
    ]


def viewer_url(web_port: int, grpc_port: int) -> str:
    """Where a browser on this machine opens the served recording."""
    return f"http://127.0.0.1:{int(web_port)}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{int(grpc_port)}%2Fproxy"


def serve_rrd(
    path: str | os.PathLike,
    web_port: int = 9090,
    grpc_port: int = 9876,
    popen: Callable[..., Any] = subprocess.Popen,
    announce: Callable[[str], None] = print,
) -> int:
    """Serve an .rrd in rerun's web viewer on localhost until the viewer exits or Ctrl-C; returns 0."""
    proc = popen(viewer_command(path, web_port, grpc_port))
    announce(f"rerun web viewer (localhost only): {viewer_url(web_port, grpc_port)}  (Ctrl-C to stop)")
    try:
        code = proc.wait()
    except KeyboardInterrupt:
        code = 0
    finally:
        if proc.poll() is None:
            proc.terminate()
            with contextlib.suppress(Exception):
                proc.wait(timeout=5)
    return 0 if code in (0, None, -15) else int(code)


# ---------------------------------------------------------------------------------------------- datasets


def parse_episodes(spec: str | None, num_episodes: int) -> list[int]:
    """``"0-3,7"`` -> ``[0, 1, 2, 3, 7]``; None -> every episode."""
    if spec is None or spec.strip() in ("", "all"):
        return list(range(num_episodes))
    out: list[int] = []
    for part in spec.split(","):
        part = part.strip()
        try:
            if "-" in part:
                a, b = (int(v) for v in part.split("-", 1))
                out.extend(range(a, b + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise UserError(f"--episodes {spec!r}: expected numbers and ranges like 0-3,7") from None
    bad = [e for e in out if not 0 <= e < num_episodes]
    if bad:
        raise UserError(f"--episodes {spec!r}: episode {bad[0]} out of range (the dataset has {num_episodes})")
    return sorted(set(out))


def _maze_tile_edges(dataset: Any) -> np.ndarray | None:
    """Pixel edges of the maze tiles, when the dataset's frames are of our maze (agent_cell sidecar)."""
    if "agent_cell" not in dataset.sidecar_names:
        return None
    from vision_mscp.envs.maze_core import WORLD_DIM, get_renderer

    collect = (dataset.info.get("extra") or {}).get("collect") or {}
    world_dim = WORLD_DIM.get(str(collect.get("distribution", "easy")), WORLD_DIM["easy"])
    h, w = dataset.frame_shape[:2]
    if h != w or h < world_dim:
        return None
    return np.asarray(get_renderer(int(h), world_dim).tile_edges)


def dataset_blueprint(series: Sequence[str]) -> rrb.Blueprint:
    """The frame beside its ground truth, episodes and summary."""
    right = [rrb.TimeSeriesView(origin=f"sidecar/{name}", name=name) for name in series]
    right.append(rrb.TimeSeriesView(origin="episode_index", name="episode"))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Spatial2DView(origin="frame", name="frame"), rrb.TextLogView(origin="episodes", name="episodes"),
                         row_shares=[3, 1]),
            rrb.Vertical(*right, rrb.TextDocumentView(origin="info/summary", name="dataset")),
            column_shares=[1, 1],
        ),
        rrb.TimePanel(timeline="index"),
    )


def dataset_series_names(dataset: Any) -> list[str]:
    """Sidecars shown as time series: numeric, at most 16 numbers a frame."""
    names = []
    for name in dataset.sidecar_names:
        arr = dataset.sidecar(name)
        if np.issubdtype(arr.dtype, np.number) and int(np.prod(arr.shape[1:], dtype=np.int64)) <= 16:
            names.append(name)
    return names


def _series_labels(name: str, width: int) -> list[str]:
    known = {("agent_cell", 2): ["row", "col"], ("agent_xy", 2): ["x", "y"]}
    if (name, width) in known:
        return [f"{name}.{k}" for k in known[(name, width)]]
    return [name] if width == 1 else [f"{name}[{j}]" for j in range(width)]


def log_dataset(rec: rr.RecordingStream, dataset: Any, episodes: Sequence[int] | None = None) -> int:
    """Log a dataset's episodes like LeRobot's visualiser: frames on a timeline plus the sidecar; returns frames logged."""
    starts, stops = dataset.episodes.starts, dataset.episodes.stops
    episodes = list(range(len(starts))) if episodes is None else list(episodes)
    fps = float(dataset.fps or 15.0)
    series = {name: np.asarray(dataset.sidecar(name)) for name in dataset_series_names(dataset)}
    edges = _maze_tile_edges(dataset)
    cells = np.asarray(dataset.sidecar("agent_cell"), dtype=np.int64) if edges is not None else None
    source_of = {}  # episode -> where its frames came from (meta/info.json "sources")
    for src in dataset.info.get("sources") or []:
        first, last = (src.get("episodes") or [0, 0])[:2]
        for e in range(int(first), int(last)):
            source_of.setdefault(e, src.get("path"))
    info = dataset.info
    rec.log("info/summary", rr.TextDocument(
        f"# {dataset.root}\n- {dataset.num_frames} frames of {dataset.frame_shape}, {dataset.num_episodes} episodes, "
        f"{fps:g} fps\n- sidecar (ground truth, never used in training): {', '.join(dataset.sidecar_names) or 'none'}\n"
        f"- logged episodes: {len(episodes)}\n- provenance: {info.get('extra') or info.get('writer') or {}}\n",
        media_type=rr.MediaType.MARKDOWN), static=True)
    for name, arr in series.items():
        rec.log(f"sidecar/{name}", rr.SeriesLines(names=_series_labels(name, int(np.prod(arr.shape[1:], dtype=np.int64)))),
                static=True)
    n = 0
    for e in episodes:
        a, b = int(starts[e]), int(stops[e])
        source = source_of.get(e)
        for i in range(a, b):
            rec.set_time("index", sequence=i)
            rec.set_time("frame_index", sequence=i - a)
            rec.set_time("timestamp", duration=(i - a) / fps)
            if i == a:
                rec.log("episodes", rr.TextLog(f"episode {e}: frames [{a}, {b}), {b - a} frames"
                                               + (f", from {source}" if source else "")))
            rec.log("frame", rr.Image(np.asarray(dataset.frames[i])))
            if cells is not None and edges is not None:
                r, c = int(cells[i, 0]), int(cells[i, 1])
                if 0 <= r < len(edges) - 1 and 0 <= c < len(edges) - 1:
                    rec.log("frame/agent_cell", rr.Boxes2D(
                        mins=[[edges[c], edges[r]]], sizes=[[edges[c + 1] - edges[c], edges[r + 1] - edges[r]]],
                        colors=[AGENT_RGB], labels=[f"agent_cell ({r}, {c})"], radii=0.4))
            for name, arr in series.items():
                rec.log(f"sidecar/{name}", rr.Scalars(np.asarray(arr[i], dtype=np.float64).reshape(-1)))
            rec.log("episode_index", rr.Scalars(float(e)))
            n += 1
    return n
