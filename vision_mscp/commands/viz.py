"""``vision-mscp viz``, ``viz-dataset`` and ``value-map``: look at what a run learned, and at a dataset."""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from vision_mscp.commands import DefaultsHelpFormatter, RawDescriptionDefaultsHelpFormatter
from vision_mscp.errors import UserError

if TYPE_CHECKING:  # the library is imported when a command runs: building the parser imports no torch
    from vision_mscp.viz.rollout import ActFn, Transition

#: ``vision_mscp.envs.PROCGEN_MAZE_ID`` and ``ALL_ENV_IDS``, spelled out here: importing ``vision_mscp.envs``
#: imports gymnasium, too slow for ``--help`` (tests/test_cli.py checks that the two agree).
PROCGEN_MAZE_ID = "vision_mscp/ProcgenMaze-v0"
ALL_ENV_IDS = (PROCGEN_MAZE_ID, *(f"vision_mscp/{robot}Maze-{layout}-v0" for robot in ("Point", "Ant")
                                  for layout in ("UMaze", "Medium", "Large")))

#: Policy loaders, tried in order by ``viz``: ``loader(run_dir, agent, device) -> act | None`` where
#: ``act(frame, goal_frame, record) -> action`` (``record.slow.latent`` is the slow SCP's subgoal w).
#: The online phase appends its loader here; with none that answers, ``viz`` shows the SCP chain.
POLICY_LOADERS: list[Callable[[Path, Any, str], ActFn | None]] = []


def _inference_setup(seed: int) -> None:
    import torch

    torch.manual_seed(seed)  # SCP sampling with --temperature > 0 draws from torch's global RNG


def _check_suffix(path: str | None, suffix: str, flag: str) -> None:
    if path is not None and not path.lower().endswith(suffix):
        raise UserError(f"{flag} {path}: expected a {suffix} file name")


def _load_online(run: str | Path, device: str) -> tuple[Any, Any] | None:
    """(OnlineMSCP, config) of an online run, or None for a pretraining run."""
    from vision_mscp.training.online import load_online

    try:
        return load_online(run, device=device)
    except UserError:
        return None


def _online_policy(run: Path, agent: Any, device: str) -> ActFn | None:
    """The low-level policy of an online run, acting greedily on the slow SCP's subgoal as evaluate does (with the
    run's ``online.greedy_revisit_temperature``: sampled where the rollout comes back to a frame)."""
    import torch

    from vision_mscp.training.evaluate import agent_act_fn

    loaded = _load_online(run, device)
    if loaded is None:
        return None
    online, cfg = loaded
    greedy = agent_act_fn(online, 0.0, cfg.online.greedy_revisit_temperature)
    torch.manual_seed(cfg.online.eval_seed)  # the revisits' draws: the same rollout every time

    def act(frame: Any, goal_frame: Any, record: Any) -> Any:
        return greedy(frame[None], goal_frame[None], None)[0]

    return act


POLICY_LOADERS.append(_online_policy)


def _load_agent(run: str, device: str) -> tuple[Any, Any, str]:
    """(agent, config, the torch device it was loaded on) of a run; ``device`` "auto": cuda if present, else cpu."""
    from vision_mscp.runtime import resolve_device
    from vision_mscp.training.pretrain import load_pretrained

    device = str(resolve_device(device))
    if not Path(run).is_dir():
        raise UserError(f"--run {run}: no such run directory; give the --out directory of 'vision-mscp pretrain' or 'online'")
    loaded = _load_online(run, device)
    if loaded is not None:  # an online run: its fine-tuned V and SCPs (its policy comes via POLICY_LOADERS)
        agent, cfg = loaded[0].base, loaded[1]
    else:
        agent, cfg = load_pretrained(run, device=device)
    if len(agent.obs_shape) != 3:
        raise UserError(f"--run {run}: the agent takes state vectors {agent.obs_shape}, not frames; viz needs a pixel run")
    return agent, cfg, device


def _run_dataset(cfg: Any) -> tuple[Any | None, str]:
    from vision_mscp.data import open_dataset

    path = getattr(cfg.data, "path", "")
    if not path:
        return None, "the run names no dataset"
    try:
        return open_dataset(path), f"dataset {path}"
    except UserError as exc:
        return None, f"the run's dataset is not readable here ({exc})"


def _world(args: argparse.Namespace, frame_size: int, cfg: Any = None) -> Any:
    from vision_mscp.training.eval_pretrain import training_levels
    from vision_mscp.viz.worlds import make_world, parse_cell

    distribution = args.distribution
    if distribution is None:  # what the run's dataset was collected with, else Procgen's easy
        distribution = (training_levels(cfg.data.path)[1] if cfg is not None and cfg.data.path else None) or "easy"
    return make_world(
        args.env, args.level, frame_size=frame_size, start=parse_cell(args.start, "--start"),
        goal=parse_cell(args.goal, "--goal"), distribution_mode=distribution, grid=args.grid,
    )


def _transition(run: Path, agent: Any, world: Any, device: str, temperature: float) -> Transition:
    from vision_mscp.viz.rollout import EnvTransition, SCPChainTransition

    for loader in POLICY_LOADERS:
        act = loader(run, agent, device)
        if act is not None:
            return EnvTransition(world, act)
    return SCPChainTransition(world, deterministic=temperature == 0.0)


def cmd_viz(args: argparse.Namespace) -> int:
    from vision_mscp.viz import figures, rerun_log
    from vision_mscp.viz.retrieval import PCA
    from vision_mscp.viz.rollout import reference_cloud, rollout
    from vision_mscp.viz.worlds import dataset_candidates

    if not (args.out or args.serve or args.png or args.mp4):
        raise UserError("viz: nothing to write; give --out FILE.rrd, --serve, --png FILE.png and/or --mp4 FILE.mp4")
    _check_suffix(args.out, ".rrd", "--out")
    _check_suffix(args.png, ".png", "--png")
    _check_suffix(args.mp4, ".mp4", "--mp4")
    if args.num_neighbours < 1 or args.max_steps < 0:
        raise UserError("viz: --num-neighbours must be >= 1 and --max-steps >= 0")
    _inference_setup(args.seed)
    agent, cfg, device = _load_agent(args.run, args.device)
    world = _world(args, int(agent.obs_shape[0]), cfg)
    if tuple(world.frame_shape) != tuple(agent.obs_shape):
        raise UserError(f"--env {args.env}: renders {world.frame_shape} frames, the run was trained on {agent.obs_shape}")
    dataset, dataset_note = _run_dataset(cfg)
    if args.neighbours == "dataset":
        if dataset is None:
            raise UserError(f"--neighbours dataset: {dataset_note}; use --neighbours level")
        source = dataset_candidates(dataset, world, args.max_candidates, args.seed)
    else:
        source = world.candidates
    transition = _transition(Path(args.run), agent, world, device, args.temperature)
    ro = rollout(agent, world, transition, source=source, k=args.num_neighbours, max_steps=args.max_steps,
                 temperature=args.temperature, horizon=cfg.agent.slow_horizon)
    d = ro.series("true_distance")
    report: dict[str, Any] = {"run": str(args.run), "mode": ro.mode, "states": len(ro), "world": world.describe(),
                              "stop_reason": ro.stop_reason, "true_distance_start": float(d[0]),
                              "true_distance_end": float(d[-1]), "wrote": {}}
    _say(args, f"{ro.mode}: {len(ro)} states on {world.describe()}; stopped by {ro.stop_reason}; "
               f"true distance {d[0]:g} -> {d[-1]:g}")
    if args.png:
        info = figures.summary_figure(ro, args.png)
        report["wrote"]["png"] = str(info.path)
        _say(args, f"wrote {info.path} ({info.width}x{info.height})")
    if args.mp4:
        video = figures.rollout_video(ro, args.mp4, scale=args.scale, fps=args.fps)
        report["wrote"]["mp4"] = str(video.path)
        _say(args, f"wrote {video.path} ({video.frames} frames, {video.width}x{video.height})")
    if not (args.out or args.serve):
        _print_report(args, report)
        return 0
    cloud = reference_cloud(agent, world, dataset, args.pca_points, args.seed)
    pca = PCA.fit(cloud.latents)
    header = [f"- run: {args.run} (slow SCP horizon h = {cfg.agent.slow_horizon})",
              f"- PCA reference: {dataset_note if cloud.source == 'dataset' else 'pairs of level states'}"]
    summary = rerun_log.summary_markdown(ro, pca, cloud, header)
    blueprint = rerun_log.rollout_blueprint(args.num_neighbours, world.frame_box(world.goal_position) is None)

    def log(rec: Any) -> None:
        rerun_log.log_rollout(rec, ro, pca, cloud, summary)

    return _write_or_serve(args, log, blueprint, "viz", report)


def _say(args: argparse.Namespace, line: str) -> None:
    """Print a line of the readable report (nothing with --json: the JSON object says it)."""
    if not args.json:
        print(line)


def _print_report(args: argparse.Namespace, report: dict[str, Any]) -> None:
    """With --json, print ``report`` as one JSON object."""
    if args.json:
        print(json.dumps(report, default=float), flush=True)


def _write_or_serve(args: argparse.Namespace, log: Callable[[Any], None], blueprint: Any, stem: str,
                    report: dict[str, Any]) -> int:
    """Write the recording (--out) and/or serve it (--serve); the report is printed before serving blocks."""
    from vision_mscp.viz import rerun_log

    if args.out:
        path = rerun_log.save_recording(args.out, log, blueprint)
        report["wrote"]["rrd"] = str(path)
        _say(args, f"wrote {path} (open it with: rerun {path})")
        _print_report(args, report)
        if args.serve:
            return rerun_log.serve_rrd(path, args.web_port, args.grpc_port)
        return 0
    with tempfile.TemporaryDirectory(prefix="vision-mscp-viz-") as tmp:
        path = rerun_log.save_recording(Path(tmp) / f"{stem}.rrd", log, blueprint)
        _print_report(args, report)
        return rerun_log.serve_rrd(path, args.web_port, args.grpc_port)


def cmd_viz_dataset(args: argparse.Namespace) -> int:
    import numpy as np

    from vision_mscp.data import open_dataset
    from vision_mscp.viz import rerun_log

    if not (args.out or args.serve):
        raise UserError("viz-dataset: nothing to write; give --out FILE.rrd and/or --serve")
    _check_suffix(args.out, ".rrd", "--out")
    ds = open_dataset(args.dir)
    episodes = rerun_log.parse_episodes(args.episodes, ds.num_episodes)
    lengths = ds.episodes.lengths[episodes]
    keep = max(1, int(np.searchsorted(np.cumsum(lengths), args.max_frames, side="right")))
    if keep < len(episodes):
        print(f"note: logging the first {keep} of {len(episodes)} episodes ({int(lengths[:keep].sum())} frames, "
              f"--max-frames {args.max_frames}); choose others with --episodes", file=sys.stderr)
        episodes = episodes[:keep]
    blueprint = rerun_log.dataset_blueprint(rerun_log.dataset_series_names(ds))
    report: dict[str, Any] = {"dataset": str(ds.root), "episodes": len(episodes), "frames": 0, "wrote": {}}

    def log(rec: Any) -> None:
        n = rerun_log.log_dataset(rec, ds, episodes)
        report["frames"] = int(n)
        _say(args, f"logged {n} frames of {len(episodes)} episodes from {ds.root}")

    return _write_or_serve(args, log, blueprint, "dataset", report)


def cmd_value_map(args: argparse.Namespace) -> int:
    from vision_mscp.viz import figures

    _check_suffix(args.png, ".png", "--png")
    _inference_setup(0)
    agent, cfg, _ = _load_agent(args.run, args.device)
    world = _world(args, int(agent.obs_shape[0]), cfg)
    vmap = figures.value_map_figure(world, figures.value_map(world, figures.agent_value_fn(agent)), args.png)
    if args.json:
        print(json.dumps({"run": str(args.run), "world": world.describe(), "spearman": float(vmap.spearman),
                          "spearman_wall_blind": float(vmap.spearman_wall_blind), "png": str(vmap.path)}))
        return 0
    print(f"value map of {world.describe()}: Spearman(V, -true distance) = {vmap.spearman:.3f} "
          f"(wall-blind baseline {vmap.spearman_wall_blind:.3f}); wrote {vmap.path}")
    return 0


def _world_args(p: argparse.ArgumentParser, goal_required: bool = False) -> None:
    p.add_argument("--env", required=True, metavar="ID", choices=ALL_ENV_IDS,
                   help=f"one of our envs: {', '.join(ALL_ENV_IDS)}")
    p.add_argument("--level", type=int, metavar="L",
                   help=f"{PROCGEN_MAZE_ID}: the level seed (required; held-out test levels start at 1000000). "
                        "Not used by the MuJoCo mazes, whose id fixes the layout")
    p.add_argument("--goal", required=goal_required, metavar="CELL",
                   help="goal cell ROW,COL of the world grid" + ("" if goal_required else
                        " (default: the dead end farthest from the start in the maze; task 1's goal in MuJoCo)"))
    p.add_argument("--start", metavar="CELL",
                   help="start cell ROW,COL (default: the level's start; task 1's start in MuJoCo)")
    p.add_argument("--distribution", default=None, choices=("easy", "hard", "small"),
                   help="maze distribution mode (default: the one the run's dataset was collected with, else easy)")
    p.add_argument("--grid", type=int, default=3, metavar="N",
                   help="MuJoCo: candidate states on an N x N lattice in every free cell")
    p.add_argument("--device", default="auto", help="torch device for the networks: auto (cuda if present, else cpu), "
                                                     "cpu, cuda[:N], mps")


def _viewer_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--serve", action="store_true",
                   help="open the recording in rerun's web viewer on this machine (127.0.0.1 only) until Ctrl-C")
    p.add_argument("--web-port", type=int, default=9090, help="web viewer port for --serve")
    p.add_argument("--grpc-port", type=int, default=9876, help="data port for --serve")


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "viz",
        help="roll out a run and log its latent subgoals to rerun (and/or a PNG summary, an MP4)",
        formatter_class=RawDescriptionDefaultsHelpFormatter,
        description=(
            "Make a run's 10-d latent subgoals visible. At every step of a rollout the slow SCP's subgoal w and\n"
            "the fast SCP's prediction are shown by their nearest-neighbour states in latent space (every rendered\n"
            "state of the level, or dataset frames), with each neighbour's true cell/position; the latents move\n"
            "through a 3-D PCA of dataset goal representations coloured by true distance; V(s, g), V(s, w), r_f\n"
            "and the true distance to the goal run along the step timeline.\n\n"
            "A pretrained-only run has no policy yet, so the rollout is the SCP chain: the agent is teleported to\n"
            "the level state nearest to w at every step. It pictures the planner alone; it is not a policy.\n"
            "V(s, w) uses w's nearest-neighbour frame as the goal frame."
        ),
        epilog=(
            "examples:\n"
            "  vision-mscp viz --run runs/maze --env vision_mscp/ProcgenMaze-v0 --level 3 --out viz.rrd\n"
            "  vision-mscp viz --run runs/maze --env vision_mscp/ProcgenMaze-v0 --level 3 --goal 1,13 --serve\n"
            "  vision-mscp viz --run runs/maze --env vision_mscp/ProcgenMaze-v0 --level 3 --png viz.png --mp4 viz.mp4"
        ),
    )
    p.add_argument("--run", required=True, metavar="RUN", help="a pretraining or online run directory (model.pt or checkpoints); an online run's policy acts")
    _world_args(p)
    p.add_argument("--out", metavar="FILE.rrd", help="write the rerun recording here")
    _viewer_args(p)
    p.add_argument("--png", metavar="FILE.png",
                   help="also write a summary figure: frames with both SCPs' neighbours, the value curve, the maze path")
    p.add_argument("--mp4", metavar="FILE.mp4", help="also write the rollout as a video with the subgoal overlay")
    p.add_argument("--fps", type=float, default=2.0, help="video frames (steps) per second")
    p.add_argument("--scale", type=int, default=4, help="video upscaling of the frames, nearest neighbour")
    p.add_argument("--max-steps", type=int, default=30, help="most transitions of the rollout")
    p.add_argument("--neighbours", choices=("level", "dataset"), default="level",
                   help="retrieve neighbours among every rendered state of the level (default) or the run's dataset "
                        "frames (of this level, where the sidecar says)")
    p.add_argument("-k", "--num-neighbours", type=int, default=3, help="neighbours shown per SCP")
    p.add_argument("--max-candidates", type=int, default=2048,
                   help="--neighbours dataset: at most this many dataset frames (a seeded random subset)")
    p.add_argument("--pca-points", type=int, default=1000,
                   help="dataset (state, future goal) pairs whose phi([g ; s]) the PCA is fitted on")
    p.add_argument("--temperature", type=float, default=0.0,
                   help="SCP sampling temperature (default 0: the means, a deterministic chain)")
    p.add_argument("--seed", type=int, default=0, help="seed of sampling and subsets")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object: the rollout's mode, length, stop reason, true distances, files written")
    p.set_defaults(func=cmd_viz)

    d = subparsers.add_parser(
        "viz-dataset",
        help="log a dataset's episodes to rerun: frames on a timeline plus the ground-truth sidecar",
        formatter_class=DefaultsHelpFormatter,
        description=(
            "Log a passive dataset like LeRobot's dataset visualiser: every frame on the 'index' timeline (also "
            "'frame_index' and 'timestamp' within its episode), the ground-truth sidecar (agent_cell, agent_xy, "
            "actions, level_id) as time series where present, the agent's cell boxed on maze frames, and a text "
            "log of episode starts."
        ),
    )
    d.add_argument("dir", metavar="DIR", help="dataset directory")
    d.add_argument("--out", metavar="FILE.rrd", help="write the rerun recording here")
    _viewer_args(d)
    d.add_argument("--episodes", metavar="SPEC", help="episodes to log, e.g. 0-9,12 (default: all)")
    d.add_argument("--max-frames", type=int, default=50_000,
                   help="stop adding episodes past this many frames (~12 KB a 64x64 frame)")
    d.add_argument("--json", action="store_true", help="print one JSON object: dataset, episodes, frames, file written")
    d.set_defaults(func=cmd_viz_dataset)

    v = subparsers.add_parser(
        "value-map",
        help="heat map of V(s, g) over every free cell of a maze, beside minus the true distance",
        formatter_class=DefaultsHelpFormatter,
        description=(
            "Render the agent on every free cell of the maze, evaluate V(s, g) for one goal, and draw it as a heat "
            "map beside the ideal shape (minus the BFS maze distance). The title gives the Spearman rank "
            "correlation of V with -distance and of the wall-blind baseline (-Manhattan in the maze, -Euclidean "
            "in MuJoCo): a value that learned the maze's geometry beats the baseline clearly."
        ),
    )
    v.add_argument("--run", required=True, metavar="RUN", help="a pretraining or online run directory")
    _world_args(v)  # --goal defaults as in viz: the dead end farthest from the start
    v.add_argument("--png", required=True, metavar="FILE.png", help="where to write the figure")
    v.add_argument("--json", action="store_true",
                   help="print one JSON object: the Spearman correlations of V and of the wall-blind baseline")
    v.set_defaults(func=cmd_value_map)
