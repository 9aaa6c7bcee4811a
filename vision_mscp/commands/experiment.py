"""``vision-mscp experiment``: every method and seed of an experiment YAML (:mod:`vision_mscp.experiments`)."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

from vision_mscp.errors import UserError
from vision_mscp.experiments import (
    check_experiment_dir,
    job_status,
    load_experiment,
    parse_seeds,
    plan_jobs,
    read_manifest,
    run_experiment,
    runner_wrote,
    write_report,
)
from vision_mscp.experiments.runner import _legacy_experiment, _Terminated
from vision_mscp.experiments.spec import MANIFEST_FILE, _load_records


def cmd_experiment(args) -> int:
    """Run, resume, dry-run or only report the experiment of ``args``; the exit code."""
    exp = load_experiment(args.experiment)
    out = Path(args.out).resolve()
    if args.report_only:
        if not out.is_dir() or (read_manifest(out) is None and not _legacy_experiment(out)):
            raise UserError(f"{out}: not a vision-mscp experiment folder (no {MANIFEST_FILE}); --report-only rewrites "
                            "the report of a folder an experiment ran in (nothing was written)")
        seeds = parse_seeds(args.seeds) if args.seeds else _load_records(out).get("seeds", [])
        expected = plan_jobs(exp, out, seeds) if seeds else []
        for p in write_report(exp, out, expected):
            print(p)
        return 0
    if not args.seeds:
        raise UserError("--seeds is required to run an experiment (a count such as 3, or a list such as 0,2)")
    seeds = parse_seeds(args.seeds)
    if args.dry_run:
        check_experiment_dir(out)
        for j in plan_jobs(exp, out, seeds):
            status = job_status(j)
            how = {"finished": "finished, skip", "resumable": "resume", "partial": "restart (partial folder)",
                   "absent": "new"}[status]
            if status == "partial" and not runner_wrote(out, j):
                how = "refused: a folder this experiment did not write"
            deps = f" after {', '.join(j.deps)}" if j.deps else ""
            print(f"{j.name} [{how}]{deps}\n    {shlex.join(j.command)}{' --resume' if status == 'resumable' else ''}")
        return 0
    if args.jobs is not None and args.jobs < 1:
        raise UserError(f"--jobs {args.jobs}: give at least 1")
    try:
        return run_experiment(exp, out, seeds, jobs=args.jobs, progress=not args.quiet)
    except KeyboardInterrupt:
        print("interrupted: finished jobs are kept; run the same command to resume", file=sys.stderr)
        return 130
    except _Terminated:
        print("terminated: finished jobs are kept; run the same command to resume", file=sys.stderr)
        return 143


def register(subparsers) -> None:
    """Add ``experiment`` to the sub-commands."""
    p = subparsers.add_parser(
        "experiment",
        help="run every method and seed of an experiment (parallel, resumable) and tabulate mean ± std",
        description=(
            "Run an experiment YAML (configs/experiments/): collect the dataset once, pretrain once a seed "
            "(Algorithm 3, shared by its methods), run every method online, as many jobs at once as --jobs. "
            "Rerun the same command to resume. Writes DIR/results.md (paper Tables 2, 3, 8 shaped), "
            "results.csv and curves.png."
        ),
    )
    p.add_argument("experiment", metavar="EXPERIMENT_YAML", help="e.g. configs/experiments/table2_cpu.yaml")
    p.add_argument("--out", required=True, metavar="DIR", help="experiment directory (created; reused to resume)")
    p.add_argument("--seeds", metavar="S", help="a count (3 = seeds 0,1,2) or a list such as 0,2")
    p.add_argument("--jobs", type=int, metavar="N",
                   help="subprocesses at once (default: the number of cores); each gets cores // N threads")
    p.add_argument("--dry-run", action="store_true", help="print the jobs and their commands; run nothing")
    p.add_argument("--report-only", action="store_true", help="only rewrite the report from the finished runs")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_experiment)
