"""Static pictures for people without the viewer: the rollout summary PNG, the MP4, the value map.

All PNGs are drawn with Matplotlib's Agg backend at a fixed size (``figsize * dpi`` pixels, no
tight cropping), so pixel positions of what is drawn are known and returned for checking.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import patheffects  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402
from mpl_toolkits.axes_grid1 import make_axes_locatable  # noqa: E402

from vision_mscp.atomic import atomic_output_file  # noqa: E402
from vision_mscp.errors import UserError  # noqa: E402
from vision_mscp.video import VideoInfo, write_mp4  # noqa: E402
from vision_mscp.viz.retrieval import LatentModel, values_of  # noqa: E402
from vision_mscp.viz.rollout import Rollout  # noqa: E402
from vision_mscp.viz.worlds import MazeWorld, VizWorld  # noqa: E402

SLOW = "#e63cc8"  # magenta, (230, 60, 200)
FAST = "#28c8e6"  # cyan, (40, 200, 230)
GOAL = "#3cdc5a"  # green, (60, 220, 90)
AGENT = "#fa961e"  # orange, (250, 150, 30)
_RGB = {"slow": (230, 60, 200), "fast": (40, 200, 230), "goal": (60, 220, 90), "agent": (250, 150, 30)}
SUMMARY_FIGSIZE = (15.0, 9.5)
SUMMARY_DPI = 100


@dataclass
class SummaryFigure:
    """What :func:`summary_figure` drew: the PNG's size and where each slow subgoal is marked on the map.

    Attributes:
        path, width, height: the PNG and its size in pixels.
        steps: the steps shown in the frame strip.
        subgoal_positions: the true positions of the slow SCP's nearest neighbours, one per step.
        subgoal_boxes: for each *distinct* subgoal position (as a tuple), its marker's pixel box
            ``(x0, y0, x1, y1)`` in the PNG (origin top-left).
    """

    path: Path
    width: int
    height: int
    steps: list[int]
    subgoal_positions: np.ndarray
    subgoal_boxes: dict[tuple[float, float], tuple[float, float, float, float]] = field(default_factory=dict)
    map_axes_px: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # (x0, y0, x1, y1), top-left origin
    map_limits: tuple[float, float, float, float] = (0.0, 1.0, 0.0, 1.0)  # xlim + ylim of the map axes
    world: VizWorld | None = None

    def map_pixel(self, positions: np.ndarray) -> np.ndarray:
        """PNG pixel coordinates ``(N, 2)`` (x, y from the top-left) of world positions on the map panel."""
        m = self.world.map_xy(np.asarray(positions, dtype=np.float64).reshape(-1, 2))
        x0, y0, x1, y1 = self.map_axes_px
        left, right, bottom, top = self.map_limits
        px = x0 + (m[:, 0] - left) / (right - left) * (x1 - x0)
        py = y1 - (m[:, 1] - bottom) / (top - bottom) * (y1 - y0)  # y1 is the axes' bottom edge in the PNG
        return np.stack([px, py], axis=1)


def _fmt(d: float) -> str:
    return "?" if not np.isfinite(d) else f"{d:.3g}"


def _strip_steps(n: int, max_columns: int) -> list[int]:
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, min(n, max_columns))})


def _draw_map(ax: plt.Axes, world: VizWorld, rollout: Rollout) -> dict[tuple[float, float], tuple[float, ...]]:
    """The map with the path (orange), slow subgoals (magenta squares, step numbers), start and goal."""
    img, extent, origin = world.map_image()
    ax.imshow(img, extent=extent, origin=origin, interpolation="nearest")
    spot = world.map_marker
    path = world.map_xy(rollout.positions)
    ax.plot(path[:, 0], path[:, 1], "-", color=AGENT, lw=1.5, alpha=0.9, zorder=3, label="path (visited states)")
    subgoals = rollout.subgoal_positions("slow")
    steps_at: dict[tuple[float, float], list[int]] = {}
    for t, p in enumerate(subgoals):
        if np.isfinite(p).all():
            steps_at.setdefault((float(p[0]), float(p[1])), []).append(t)
    squares = {}
    for key, steps in steps_at.items():
        c = world.map_xy(np.asarray(key))[0]
        h = 0.35 * spot
        ax.add_patch(Rectangle((c[0] - h, c[1] - h), 2 * h, 2 * h, facecolor=SLOW, edgecolor="white", lw=0.6, zorder=4))
        label = ",".join(str(s) for s in steps[:3]) + ("+" if len(steps) > 3 else "")
        top = c[1] - h if origin == "upper" else c[1] + h  # the square's upper edge on screen
        ax.text(c[0] - h, top, label, fontsize=7, color="white", va="bottom", ha="left", zorder=6,
                path_effects=[patheffects.withStroke(linewidth=1.6, foreground="black")])
        squares[key] = (c[0] - h, c[1] - h, c[0] + h, c[1] + h)
    s0 = world.map_xy(world.start_position)[0]
    g = world.map_xy(world.goal_position)[0]
    ax.plot(*s0, "o", ms=9, mfc="none", mec=AGENT, mew=2.0, zorder=5, label="start")
    ax.plot(*g, "*", ms=15, mfc=GOAL, mec="black", mew=0.6, zorder=5, label="goal")
    ax.plot([], [], "s", color=SLOW, label="slow SCP subgoal (step)")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.01), ncol=2, fontsize=7, frameon=False)
    return squares


def summary_figure(rollout: Rollout, out_png: str | os.PathLike, max_columns: int = 8, title: str | None = None) -> SummaryFigure:
    """One PNG: frames with both SCPs' nearest-neighbour frames under each, the value curve, r_f and the map."""
    records = rollout.records
    world = rollout.world
    if not records:
        raise UserError("summary figure: the rollout has no steps")
    steps = _strip_steps(len(records), max_columns)
    fig = plt.figure(figsize=SUMMARY_FIGSIZE, dpi=SUMMARY_DPI)
    outer = fig.add_gridspec(2, 1, height_ratios=[1.25, 1.0], hspace=0.24, left=0.05, right=0.97, top=0.91, bottom=0.07)
    columns = max(len(steps), 6)
    first = (columns - len(steps)) // 2  # centre a short strip
    strip = outer[0].subgridspec(3, columns, wspace=0.08, hspace=0.32)
    is_maze = isinstance(world, MazeWorld)
    row_names = ("observation s", "slow SCP: nearest", "fast SCP: nearest")
    for j, t in enumerate(steps):
        r = records[t]
        for row in range(3):
            ax = fig.add_subplot(strip[row, first + j])
            if row == 0:
                ax.imshow(r.frame, interpolation="nearest")
                ax.set_title(f"t={t}  d={_fmt(r.true_distance)}", fontsize=8)
                if is_maze:
                    for which, colour in (("slow", SLOW), ("fast", FAST)):
                        box = world.frame_box(getattr(r, which).position)
                        if box is not None:
                            ax.add_patch(Rectangle((box[0] - 0.5, box[1] - 0.5), box[2], box[3], fill=False,
                                                   edgecolor=colour, lw=1.3))
            else:
                which = "slow" if row == 1 else "fast"
                nb = getattr(r, which).neighbours
                ax.imshow(nb.frames[0], interpolation="nearest")
                ax.set_title(f"{world.position_label(nb.positions[0])} d={_fmt(nb.true_distances[0])}",
                             fontsize=7, color=SLOW if which == "slow" else "#1597b0")
            ax.set_xticks([])
            ax.set_yticks([])
            if j == 0:
                ax.set_ylabel(row_names[row], fontsize=8)
    bottom = outer[1].subgridspec(1, 3, width_ratios=[1.35, 1.0, 1.0], wspace=0.42)
    t_axis = np.arange(len(records))
    ax_v = fig.add_subplot(bottom[0])
    ax_v.ticklabel_format(axis="y", useOffset=False)  # show V itself, not an offset
    ax_v.plot(t_axis, rollout.series("value_goal"), "o-", color=GOAL, ms=3, label="V(s, g)")
    ax_v.plot(t_axis, rollout.series("value_subgoal"), "s-", color=SLOW, ms=3, label="V(s, w) (w's nearest frame)")
    ax_v.set_xlabel("step")
    ax_v.set_ylabel("value")
    ax_v.set_title("values along the rollout", fontsize=10)
    ax_v.grid(alpha=0.3)
    ax_v.xaxis.set_major_locator(MaxNLocator(integer=True))
    dist = rollout.series("true_distance")
    handles, labels = ax_v.get_legend_handles_labels()
    if np.isfinite(dist).any():
        ax_d = ax_v.twinx()
        ax_d.plot(t_axis, dist, "--", color=AGENT, lw=1.5, label="true distance to goal")
        ax_d.set_ylabel("true distance to the goal", color=AGENT)
        h2, l2 = ax_d.get_legend_handles_labels()
        handles, labels = handles + h2, labels + l2
    ax_v.legend(handles, labels, fontsize=7, loc="best")
    ax_r = fig.add_subplot(bottom[1])
    ax_r.plot(t_axis, rollout.series("r_fast"), "o-", color=FAST, ms=3)
    ax_r.set_xlabel("step")
    ax_r.set_ylabel("r_f")
    ax_r.set_title("r_f = -||phi([s', s]) - fast prediction||", fontsize=10)
    ax_r.grid(alpha=0.3)
    ax_r.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax_m = fig.add_subplot(bottom[2])
    squares = _draw_map(ax_m, world, rollout)
    ax_m.set_title("maze: path and slow subgoal cells" if is_maze else "map: path and slow subgoal positions",
                   fontsize=10)
    head = title or f"{rollout.mode} rollout: {world.describe()}"
    fig.suptitle(f"{head}\n{len(records)} states, stopped by: {rollout.stop_reason}; "
                 f"neighbours from the {rollout.neighbour_source}", fontsize=10)
    fig.canvas.draw()
    width, height = (int(round(v)) for v in fig.canvas.get_width_height())
    boxes = {}
    for key, (x0, y0, x1, y1) in squares.items():
        (a, b), (c, d) = ax_m.transData.transform([(x0, y0), (x1, y1)])
        boxes[key] = (min(a, c), height - max(b, d), max(a, c), height - min(b, d))
    bb = ax_m.get_window_extent()
    axes_px = (float(bb.x0), float(height - bb.y1), float(bb.x1), float(height - bb.y0))
    limits = (*ax_m.get_xlim(), *ax_m.get_ylim())
    out = Path(out_png)
    with atomic_output_file(out) as tmp:
        fig.savefig(tmp, dpi=SUMMARY_DPI, format="png")
    plt.close(fig)
    return SummaryFigure(out, width, height, steps, rollout.subgoal_positions("slow"), boxes, axes_px,
                         tuple(float(v) for v in limits), world)


# ---------------------------------------------------------------------------------------------- video


def _upscale(frame: np.ndarray, size: int) -> np.ndarray:
    return cv2.resize(np.ascontiguousarray(frame), (size, size), interpolation=cv2.INTER_NEAREST)


def _label(img: np.ndarray, text: str, y: int, x: int = 6, scale: float = 0.45, colour=(235, 235, 235)) -> None:
    # drawn on the canvas's dark bars, so no outline is needed
    cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


def _box_px(img: np.ndarray, box: tuple[float, ...] | None, s: float, colour: tuple[int, int, int], lw: int = 2) -> None:
    if box is None:
        return
    x0, y0, w, h = box
    cv2.rectangle(img, (int(x0 * s), int(y0 * s)), (int((x0 + w) * s) - 1, int((y0 + h) * s) - 1), colour, lw)


def _map_panel(world: VizWorld, rollout: Rollout, t: int, size: int) -> np.ndarray:
    """Top-down map panel for worlds whose camera moves: walls, path, agent, subgoals, goal."""
    img, (left, right, bottom, top), origin = world.map_image()
    panel = cv2.resize(img if origin == "upper" else img[::-1], (size, size), interpolation=cv2.INTER_NEAREST)

    def px(p: np.ndarray) -> tuple[int, int]:
        m = world.map_xy(p)[0]
        return int((m[0] - left) / (right - left) * size), int((top - m[1]) / (top - bottom) * size)

    pts = np.array([px(p) for p in rollout.positions[: t + 1]], dtype=np.int32)
    cv2.polylines(panel, [pts.reshape(-1, 1, 2)], False, _RGB["agent"], 2, cv2.LINE_AA)
    r = max(3, size // 40)
    cv2.drawMarker(panel, px(world.goal_position), _RGB["goal"], cv2.MARKER_STAR, 4 * r, 2)
    rec = rollout.records[t]
    for which in ("slow", "fast"):
        p = getattr(rec, which).position
        if np.isfinite(p).all():
            cv2.circle(panel, px(p), r, _RGB[which], -1, cv2.LINE_AA)
    cv2.circle(panel, px(rec.position), r + 1, _RGB["agent"], -1, cv2.LINE_AA)
    return panel


def rollout_frames(rollout: Rollout, scale: int = 4) -> list[np.ndarray]:
    """One RGB picture per step: observation with the subgoal overlay, goal, both SCPs' nearest frames (+ map)."""
    world = rollout.world
    h = world.frame_shape[0]
    size = h * scale
    is_maze = isinstance(world, MazeWorld)
    header, footer = 44, 22
    pictures = []
    for t, r in enumerate(rollout.records):
        obs = _upscale(r.frame, size)
        if is_maze:
            _box_px(obs, world.frame_box(world.goal_position), scale, _RGB["goal"])
            _box_px(obs, world.frame_box(r.fast.position), scale, _RGB["fast"])
            _box_px(obs, world.frame_box(r.slow.position), scale, _RGB["slow"], 3)
        panels = [(obs, "observation s"), (_upscale(world.goal_frame, size), "goal g")]
        for which in ("slow", "fast"):
            nb = getattr(r, which).neighbours
            img = _upscale(nb.frames[0], size)
            kind, geom = world.own_frame_marker(nb.positions[0])
            if kind == "box":
                _box_px(img, geom, scale, _RGB[which], 3)
            elif kind == "point":
                cv2.drawMarker(img, (int(geom[0] * scale), int(geom[1] * scale)), _RGB[which], cv2.MARKER_CROSS,
                               size // 6, 2)
            panels.append((img, f"{which} SCP: {world.position_label(nb.positions[0])} d={_fmt(nb.true_distances[0])}"))
        if not is_maze:
            panels.append((_map_panel(world, rollout, t, size), "map: agent, subgoals, goal"))
        canvas = np.full((header + size + footer, len(panels) * (size + 6) + 6, 3), 24, dtype=np.uint8)
        for i, (img, name) in enumerate(panels):
            x = 6 + i * (size + 6)
            canvas[header : header + size, x : x + size] = img
            _label(canvas, name, header + size + 16, x, 0.42)
        _label(canvas, f"step {t}/{len(rollout) - 1}   true distance {_fmt(r.true_distance)}   "
               f"V(s,g) {r.value_goal:.2f}   V(s,w) {r.value_subgoal:.2f}   r_f {r.r_fast:.2f}", 18, 6, 0.5)
        _label(canvas, f"{rollout.mode}; slow SCP magenta, fast SCP cyan, goal green", 38, 6, 0.42, (200, 200, 200))
        pictures.append(canvas)
    return pictures


def rollout_video(rollout: Rollout, out_mp4: str | os.PathLike, scale: int = 4, fps: float = 2.0) -> VideoInfo:
    """The rollout as an H.264 MP4 (:func:`vision_mscp.video.write_mp4`), one picture per step, frames upscaled (nearest)."""
    return write_mp4(out_mp4, rollout_frames(rollout, scale), fps)


# ---------------------------------------------------------------------------------------------- value map

ValueFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


def agent_value_fn(model: LatentModel, batch_size: int = 256) -> ValueFn:
    """``value_fn(frames, goal_frame) -> V(s, g)`` for each frame, from a model's value."""

    def value_fn(frames: np.ndarray, goal_frame: np.ndarray) -> np.ndarray:
        goals = np.broadcast_to(goal_frame, frames.shape)
        return values_of(model, frames, goals, batch_size)

    return value_fn


def compute_value_map(
    cells: np.ndarray, frames: np.ndarray, goal_frame: np.ndarray, value_fn: ValueFn, grid_shape: tuple[int, int]
) -> np.ndarray:
    """V(s, g) of the state of every free cell placed on the grid: ``grid_shape`` float, NaN on walls."""
    cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    values = np.asarray(value_fn(frames, goal_frame), dtype=np.float64).reshape(-1)
    if len(values) != len(cells):
        raise ValueError(f"value_fn returned {len(values)} values for {len(cells)} cells")
    grid = np.full(grid_shape, np.nan)
    grid[cells[:, 0], cells[:, 1]] = values
    return grid


@dataclass
class ValueMap:
    """A value map and how well it orders states by their true distance to the goal."""

    values: np.ndarray  # (R, C), NaN on walls
    true_distance: np.ndarray  # (R, C), NaN on walls
    spearman: float  # Spearman(V, -true distance) over free cells
    spearman_wall_blind: float  # the same for the wall-blind baseline (-Manhattan / -Euclidean)
    path: Path | None = None


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    from scipy.stats import spearmanr

    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 3 or np.ptp(a[ok]) == 0 or np.ptp(b[ok]) == 0:
        return float("nan")
    return float(spearmanr(a[ok], b[ok]).statistic)


def value_map(world: VizWorld, value_fn: ValueFn) -> ValueMap:
    """V(s, g) over every free cell of the world's maze, with the world's goal, and its rank agreement with -distance."""
    cells, frames, walls = world.value_map_cells()
    grid = compute_value_map(cells, frames, world.goal_frame, value_fn, walls.shape)
    pos = world.cell_positions(cells)
    d = world.true_distance(pos)
    dist = np.full(walls.shape, np.nan)
    dist[cells[:, 0], cells[:, 1]] = d
    v = grid[cells[:, 0], cells[:, 1]]
    return ValueMap(grid, dist, _spearman(v, -d), _spearman(-world.wall_blind_distance(pos), -d))


def value_map_figure(world: VizWorld, vmap: ValueMap, out_png: str | os.PathLike, title: str | None = None) -> ValueMap:
    """Heat map of V(s, g) beside the ideal (minus the true distance), goal starred, walls grey."""
    _, extent, origin = world.map_image()
    fig, axes = plt.subplots(1, 2, figsize=(12.0, 5.6), dpi=100)
    g = world.map_xy(world.goal_position)[0]
    baseline = "Manhattan" if isinstance(world, MazeWorld) else "Euclidean"
    panels = (
        (vmap.values, "V(s, g) for the agent on each free cell",
         f"Spearman(V, -d) = {vmap.spearman:.2f}  (wall-blind -{baseline}: {vmap.spearman_wall_blind:.2f})", "value"),
        (-vmap.true_distance, "ideal shape: minus the true distance to g", "what a value that learned the maze looks like",
         "-true distance"),
    )
    for ax, (grid, head, sub, cbar) in zip(axes, panels, strict=True):
        cmap = matplotlib.colormaps["viridis"].with_extremes(bad="#777777")
        im = ax.imshow(np.ma.masked_invalid(grid), cmap=cmap, extent=extent, origin=origin, interpolation="nearest")
        ax.plot(*g, "*", ms=16, mfc="white", mec="black", mew=0.8, label="goal g")
        ax.set_title(f"{head}\n{sub}", fontsize=10)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.legend(loc="lower right", fontsize=8, framealpha=0.8)
        cax = make_axes_locatable(ax).append_axes("right", size="4%", pad=0.08)  # as tall as the map
        fig.colorbar(im, cax=cax, label=cbar)
    fig.suptitle(title or f"value map: {world.describe()}", fontsize=10)
    fig.subplots_adjust(left=0.02, right=0.95, top=0.83, bottom=0.03, wspace=0.12)
    out = Path(out_png)
    with atomic_output_file(out) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
    vmap.path = out
    return vmap
