"""``vision-mscp pretrain``: Algorithm 3 on a passive dataset (the library side is :mod:`vision_mscp.training.pretrain`)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from vision_mscp.commands import DefaultsHelpFormatter, out_of_space_guard


def _summary_line(summary: dict[str, Any]) -> str:
    from vision_mscp.training.logger import format_metrics
    from vision_mscp.training.pretrain import BAR_KEYS

    m = summary.get("last_metrics", {})
    state = "finished" if summary["finished"] else "stopped"
    return f"pretraining {state} at step {summary['steps']} after {summary['seconds']:.1f} s; " + format_metrics(m, BAR_KEYS)


def cmd_pretrain(args) -> int:
    from vision_mscp.config import load_config
    from vision_mscp.training.pretrain import CONFIG_FILE, pretrain
    from vision_mscp.training.stop import stopped_exit_status

    overrides = list(args.set or [])
    if args.dataset:
        overrides.append(f"data.path={args.dataset}")
    if args.resume and args.config is None:
        saved = Path(args.out) / CONFIG_FILE
        cfg = load_config(saved if saved.exists() else None, overrides)
    else:
        cfg = load_config(args.config, overrides)
    with out_of_space_guard(args.out, "pretrain"):
        summary = pretrain(cfg, args.out, resume=args.resume, progress=not args.quiet, verify=not args.no_verify)
    main_rank = int(os.environ.get("RANK", "0")) == 0
    where, resume = f"step {summary['steps']}", f"vision-mscp pretrain --out {args.out} --resume"
    if args.json:
        if main_rank:
            print(json.dumps(summary, default=float))
        return 0 if summary.get("already_finished") else stopped_exit_status(summary, where, resume, announce=main_rank)
    if summary.get("already_finished"):
        if main_rank:
            print(f"{args.out}: pretraining already finished at step {summary['steps']}; nothing to do (to train "
                  f"further, resume with --set train.steps=N, N > {summary['steps']})")
        return 0
    if main_rank:
        print(_summary_line(summary))
        print(json.dumps({k: v for k, v in summary.items() if k != "last_metrics"}))
    return stopped_exit_status(summary, where, resume, announce=main_rank)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "pretrain",
        help="pretrain V, the fast and the slow SCP on a passive dataset (Algorithm 3)",
        formatter_class=DefaultsHelpFormatter,
        description=(
            "Pretrain MSCP on frames only: the GCAF-IQL value V(s, g) over a 10-d goal representation "
            "(Eq. 5), and the fast (k = 1) and slow (k = h) state-centric planners by AWR (Eq. 6). "
            "Writes config.yaml, metrics.csv, TensorBoard logs, checkpoints and model.pt under --out. "
            "Multi-GPU/CPU: torchrun --nproc_per_node K -m vision_mscp pretrain ..."
        ),
    )
    p.add_argument("--config", help="YAML config (see configs/); keys not given keep their defaults")
    p.add_argument("--dataset", help="passive dataset directory (sets data.path)")
    p.add_argument("--out", required=True, metavar="RUN", help="run directory")
    p.add_argument("--resume", action="store_true", help="continue the run in RUN from its last checkpoint")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config key, e.g. train.steps=1000")
    p.add_argument("--no-verify", action="store_true",
                   help="skip the sha256 check of the dataset's files (sizes, shapes and episodes are still checked)")
    p.add_argument("--json", action="store_true",
                   help="print only the summary as one JSON object (with the last logged metrics)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar (nor progress lines off a terminal)")
    p.set_defaults(func=cmd_pretrain)
