"""The ``data-tools`` command line: ingest, check, inspect, export, preview (and collect)."""

from __future__ import annotations

import argparse
import json
import math

from vision_mscp import __version__
from vision_mscp.cli import OneLineErrorParser, run
from vision_mscp.commands import DefaultsHelpFormatter, RawDescriptionDefaultsHelpFormatter
from vision_mscp.errors import UserError

# Building the parser imports neither torch nor OpenCV: the commands import data_tools' modules when they run.
#: ``data_tools.collect.POLICIES`` and ``FORMATS`` (importing collect loads OpenCV and the envs; tests/test_cli.py
#: checks that these agree)
COLLECT_POLICIES = ("random", "noisy-oracle", "navigate")
COLLECT_FORMATS = ("dataset", "mp4", "png")

EPILOG = """\
examples:
  data-tools ingest recordings/ --out data/maze            # videos and image folders, recursively
  data-tools ingest run.mp4 --out data/maze --append       # add a recording to a dataset
  data-tools inspect data/maze --json
  data-tools check data/maze                               # sizes and sha256 of every file
  data-tools export data/maze --format npz --out maze.npz  # ogbench.load_dataset reads it
  data-tools ingest lerobot/ --out data/lr --camera observation.images.top  # a LeRobot v3.0/v2.1 root
  data-tools export data/maze --format lerobot --out maze_lerobot/ # LeRobot v3.0
  data-tools preview data/maze --out sheet.png
"""


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _positive_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


MAX_SIZE = 4096
#: ``data_tools.lerobot.DEFAULT_TASK`` (not imported: building the parser loads nothing heavy)
DEFAULT_TASK = "reach the goal"


def _frame_size(text: str) -> int:
    value = _positive_int(text)
    if value > MAX_SIZE:
        raise argparse.ArgumentTypeError(f"at most {MAX_SIZE} pixels, got {value}")
    return value


def cmd_ingest(args: argparse.Namespace) -> int:
    from data_tools.ingest import ingest
    from data_tools.sources import DecodeOptions

    if args.stride != 1 and args.fps is not None:
        raise UserError("--stride and --fps both subsample in time; give one of them")
    options = DecodeOptions(size=args.size, fit=args.fit, stride=args.stride, fps=args.fps,
                            source_fps=args.source_fps, max_episode_len=args.max_episode_len, camera=args.camera)
    summary = ingest(args.sources, args.out, options, workers=args.workers, overwrite=args.overwrite,
                     append=args.append, skip_bad=args.skip_bad, progress=not args.quiet)
    if args.json:
        print(json.dumps(summary.as_dict(), indent=2))
    else:
        print("\n".join(summary.lines()))
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    from data_tools.inspect import check

    problems = check(args.dir)
    if args.json:
        print(json.dumps({"dir": str(args.dir), "ok": not problems, "problems": [str(p) for p in problems]}))
        return 1 if problems else 0
    if problems:
        print(f"{args.dir}: CORRUPT, {len(problems)} problem(s):")
        for p in problems:
            print(f"  {p}")
        return 1
    print(f"{args.dir}: OK (every file present, sizes and sha256 match)")
    return 0


def cmd_inspect(args: argparse.Namespace) -> int:
    from data_tools.inspect import describe, format_description

    d = describe(args.dir)
    print(json.dumps(d, indent=2) if args.json else format_description(d))
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    notes: list[str] = []
    if args.format == "lerobot":
        from data_tools.lerobot import export_lerobot

        if args.compress:
            raise UserError("--compress applies to --format npz (LeRobot's parquet files are compressed already)")
        out = export_lerobot(args.dir, args.out, fps=args.fps, video_scale=args.video_scale, task=args.task,
                             with_sidecar=args.with_sidecar, notes=notes)
    else:
        from data_tools.export import export_npz

        for flag, value, default in (("--fps", args.fps, None), ("--video-scale", args.video_scale, 1),
                                     ("--task", args.task, DEFAULT_TASK)):
            if value != default:
                raise UserError(f"{flag} applies to --format lerobot")
        out = export_npz(args.dir, args.out, compress=args.compress, with_sidecar=args.with_sidecar, notes=notes)
    print("\n".join([f"wrote {out}", *(f"note: {n}" for n in notes)]))
    return 0


def cmd_preview(args: argparse.Namespace) -> int:
    from data_tools.preview import write_preview

    out = write_preview(args.dir, args.out, episodes=args.episodes, per_row=args.per_row, max_frames=args.max_frames)
    print(f"wrote {out}")
    return 0


INGEST_DESCRIPTION = (
    "Decode recordings into a passive dataset: frames only, one episode per video file or "
    "image folder (OGBench .npz files split on 'terminals'; a LeRobot v3.0 or v2.1 dataset, given by "
    "its root folder, keeps its episodes, frames from one camera). Folders are searched "
    "recursively; images of one folder are taken in natural order (frame_2 before frame_10). "
    "Frames are turned upright (a video's rotation metadata), centre-cropped (or padded) to a "
    "square and resized with area interpolation; videos are decoded with FFmpeg (PyAV). "
    "Actions or other ground truth in .npz files (LeRobot: numeric columns) go to the sidecar, never into the passive "
    "frames. The dataset is written atomically: a failure leaves nothing behind and never "
    "touches an existing dataset."
)

EXPORT_DESCRIPTION = (
    "Export to an .npz that ogbench.load_dataset reads: observations uint8 "
    "(N,H,W,3), terminals float32 (N,) set to 1.0 on each episode's last frame, "
    "actions from the dataset's actions sidecar, and qpos/qvel where a sidecar holds "
    "them (a MuJoCo collect's 'state' is split into them). A dataset without an "
    "actions sidecar gets a PLACEHOLDER: actions = zeros float32 (N,1) and "
    "actions_placeholder = True; never real actions (ingest drops them again). "
    "--format lerobot writes a LeRobot v3.0 dataset folder: the frames as an H.264 "
    "(yuv420p) video feature observation.image, action and observation.state from the "
    "actions and state sidecars, meta/info.json, stats.json, tasks.parquet and the "
    "episodes. See docs/interchange.md."
)


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineErrorParser(
        prog="data-tools",
        description="Turn frame-only recordings into passive datasets for vision-mscp, and look at them.",
        epilog=EPILOG,
        formatter_class=RawDescriptionDefaultsHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"data-tools (vision-mscp) {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    _add_ingest(sub)
    _add_check(sub)
    _add_inspect(sub)
    _add_export(sub)
    _add_preview(sub)
    register_collect(sub)
    return parser


def _add_ingest(sub) -> None:
    """Add ``data-tools ingest``."""
    p = sub.add_parser("ingest", help="recordings (videos, image folders, .npy/.npz) -> a passive dataset",
                       description=INGEST_DESCRIPTION, formatter_class=DefaultsHelpFormatter)
    p.add_argument("sources", nargs="+", metavar="SRC",
                   help="video files, image folders, .npy/.npz files, LeRobot dataset roots, or folders of them")
    p.add_argument("--out", required=True, metavar="DIR", help="dataset directory to create")
    p.add_argument("--size", type=_frame_size, default=64, metavar="S",
                   help=f"output frames are SxS (at most {MAX_SIZE})")
    p.add_argument("--fit", choices=["crop", "pad"], default="crop",
                   help="non-square frames: centre-crop or pad with black")
    p.add_argument("--stride", type=_positive_int, default=1, metavar="K", help="keep every K-th frame")
    p.add_argument("--fps", type=_positive_float, default=None, metavar="F", help="subsample in time to F frames per second")
    p.add_argument("--source-fps", type=_positive_float, default=None, metavar="F",
                   help="frame rate of image folders and arrays (videos carry their own)")
    p.add_argument("--max-episode-len", type=_positive_int, default=None, metavar="L",
                   help="split episodes longer than L frames")
    p.add_argument("--camera", default=None, metavar="KEY",
                   help="LeRobot datasets: the video feature to take frames from, e.g. observation.images.top "
                        "(default: the first video feature of meta/info.json)")
    p.add_argument("--workers", type=_positive_int, default=1, metavar="N",
                   help="decode N files at once, in threads; the cores are shared out between "
                        "them, and a worker with cores to spare gives FFmpeg's decoder several threads, so one "
                        "worker already keeps 2 cores busy")
    p.add_argument("--append", action="store_true", help="add the recordings to the existing dataset DIR (atomically)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset DIR")
    p.add_argument("--skip-bad", action="store_true",
                   help="skip unreadable recordings and list them, instead of aborting on the first")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_ingest)


def _add_check(sub) -> None:
    """Add ``data-tools check``."""
    p = sub.add_parser("check", help="verify a dataset's files, sizes and sha256 checksums",
                       description="Verify every file of a dataset (presence, size, sha256). Exit 1 on any problem.",
                       formatter_class=DefaultsHelpFormatter)
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--json", action="store_true", help="print one JSON object: dir, ok, problems (a list of lines)")
    p.set_defaults(func=cmd_check)


def _add_inspect(sub) -> None:
    """Add ``data-tools inspect``."""
    p = sub.add_parser("inspect", help="counts, frame size, episode lengths and provenance",
                       description="Describe a dataset: counts, frame size, episode-length distribution, provenance.",
                       formatter_class=DefaultsHelpFormatter)
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--json", action="store_true", help="machine-readable output (keys frames, episodes, height, width, ...)")
    p.set_defaults(func=cmd_inspect)


def _add_export(sub) -> None:
    """Add ``data-tools export``."""
    p = sub.add_parser("export", help="write the dataset in another format (OGBench-style .npz, LeRobot v3.0)",
                       description=EXPORT_DESCRIPTION, formatter_class=DefaultsHelpFormatter)
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--format", choices=["npz", "lerobot"], default="npz", help="output format")
    p.add_argument("--out", required=True, metavar="F|DIR", help="output file (.npz) or LeRobot dataset folder")
    p.add_argument("--compress", action="store_true", help="zip-compress the arrays (smaller, slower)")
    p.add_argument("--with-sidecar", action="store_true", help="also export the other ground-truth sidecar arrays under their own names")
    p.add_argument("--video-scale", type=_positive_int, default=1, metavar="K",
                   help="lerobot: upscale frames K times (nearest) in the video; 2 or more keeps colours through "
                        "yuv420p's halved chroma (about 28 dB at 1, 46 dB at 2 on maze frames)")
    p.add_argument("--fps", type=_positive_float, default=None, metavar="F",
                   help="lerobot: frame rate to record (default: the dataset's)")
    p.add_argument("--task", default=DEFAULT_TASK, metavar="TEXT", help="lerobot: the one task of meta/tasks.parquet")
    p.set_defaults(func=cmd_export)


def _add_preview(sub) -> None:
    """Add ``data-tools preview``."""
    p = sub.add_parser("preview", help="a contact sheet (.png) or a video (.mp4) of the dataset",
                       description="Write a contact sheet (.png: one row per episode) or a video (.mp4).",
                       formatter_class=DefaultsHelpFormatter)
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--out", required=True, metavar="F.png|F.mp4")
    p.add_argument("--episodes", type=_positive_int, default=8, metavar="E", help="episodes shown (spread evenly)")
    p.add_argument("--per-row", type=_positive_int, default=10, metavar="K", help="frames per episode in the sheet")
    p.add_argument("--max-frames", type=_positive_int, default=2000, metavar="T", help="frames in the video at most")
    p.set_defaults(func=cmd_preview)


def main(argv: list[str] | None = None) -> int:
    return run(build_parser(), argv)



def cmd_collect(args: argparse.Namespace) -> int:
    from data_tools import collect

    cfg = collect.CollectConfig(env=args.env, levels=args.levels, episodes=args.episodes, max_steps=args.max_steps,
                        policy=args.policy, epsilon=args.epsilon, action_noise=args.action_noise, split=args.split,
                        start_level=args.start_level, seed=args.seed, frame_size=args.size, fps=args.fps,
                        video_scale=args.video_scale, distribution=args.distribution)
    summary = collect.collect(cfg, args.out, fmt=args.format, workers=args.workers, overwrite=args.overwrite,
                      progress=not args.quiet)
    if args.json:
        print(json.dumps({**summary, "env": cfg.env, "policy": cfg.policy, "out": str(args.out), "format": args.format},
                         default=str))
        return 0
    fps = summary["frames"] / max(summary["seconds"], 1e-9)
    print(f"collected {summary['episodes']} episode(s), {summary['frames']} frames of {cfg.env} "
          f"({cfg.policy}) in {summary['seconds']:.1f} s ({fps:,.0f} frames/s) -> {args.out} [{args.format}]")
    if args.format != "dataset":
        print(f"next: data-tools ingest {args.out} --out DATASET   (keeps episodes and ground truth)")
    return 0


def register_collect(subparsers) -> None:
    """Add ``data-tools collect``."""
    p = subparsers.add_parser(
        "collect", help="record frame-only episodes from our environments (ground truth kept apart)",
        description=(
            "Roll out a policy in one of our environments and write what a camera would have "
            "recorded: frames only. Ground truth (agent cells or positions, actions, level ids) goes "
            "to a separate sidecar. Maze levels are visited round-robin: episode i uses level i mod N."
        ),
        formatter_class=DefaultsHelpFormatter,
    )
    p.add_argument("--env", required=True, help="environment id, e.g. vision_mscp/ProcgenMaze-v0")
    p.add_argument("--levels", type=int, default=10, metavar="N", help="number of maze levels")
    p.add_argument("--episodes", type=int, default=20, metavar="E", help="episodes in total")
    p.add_argument("--max-steps", type=int, default=None, metavar="T",
                   help="steps per episode at most (default 1000 for --policy navigate, 200 otherwise)")
    p.add_argument("--policy", choices=COLLECT_POLICIES, default="noisy-oracle",
                   help="random actions, a noisy shortest-path / waypoint oracle to one goal, or navigate (MuJoCo "
                        "mazes): the waypoint oracle walking from one random goal to the next for all T steps")
    p.add_argument("--epsilon", type=float, default=0.25, help="maze: probability of a random action")
    p.add_argument("--action-noise", type=float, default=0.3, help="MuJoCo: Gaussian action noise std")
    p.add_argument("--distribution", choices=["easy", "hard", "small"], default="easy",
                   help="maze sizes: Procgen's easy (3..15 cells) or hard (3..25), or small (5..9, for CPU runs)")
    p.add_argument("--split", choices=["train", "test"], default="train", help="maze levels: training or held-out")
    p.add_argument("--start-level", type=int, default=0, help="first training level seed")
    p.add_argument("--seed", type=int, default=0, help="seed of the policy's randomness")
    p.add_argument("--size", type=int, default=64, help="frame size in pixels")
    p.add_argument("--fps", type=float, default=15.0, help="frame rate written into videos")
    p.add_argument("--video-scale", type=int, default=4,
                   help="mp4: upscale frames K times (nearest) so the codec keeps detail")
    p.add_argument("--format", choices=COLLECT_FORMATS, default="mp4", help="mp4 or png recordings, or a dataset")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--workers", type=int, default=1, metavar="N", help="collect N episodes in parallel")
    p.add_argument("--overwrite", action="store_true", help="replace an existing DIR")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_collect)


if __name__ == "__main__":
    raise SystemExit(main())
