"""``vision-mscp experiment``: every method and seed of an experiment YAML (:mod:`vision_mscp.experiments`)."""

from __future__ import annotations

import contextlib
import json
import shlex
import sys
from pathlib import Path

from vision_mscp.commands import DefaultsHelpFormatter
from vision_mscp.errors import UserError

#: what --dry-run says it would do with a job, by the job's status
_ACTIONS = {"finished": "finished, skip", "resumable": "resume", "partial": "restart (partial folder)", "absent": "new"}


def cmd_experiment(args) -> int:
    """Run, resume, dry-run or only report the experiment of ``args``; the exit code."""
    from vision_mscp.experiments import load_experiment, parse_seeds, plan_jobs, write_report
    from vision_mscp.experiments.runner import is_experiment_folder
    from vision_mscp.experiments.spec import MANIFEST_FILE, _load_records

    exp = load_experiment(args.experiment)
    out = Path(args.out).resolve()
    if args.report_only:
        if not is_experiment_folder(out):
            raise UserError(f"{out}: not a vision-mscp experiment folder (no {MANIFEST_FILE}); --report-only rewrites "
                            "the report of a folder an experiment ran in (nothing was written)")
        seeds = parse_seeds(args.seeds) if args.seeds else _load_records(out).get("seeds", [])
        expected = plan_jobs(exp, out, seeds) if seeds else []
        paths = write_report(exp, out, expected)
        if args.json:
            print(json.dumps({"experiment": exp.name, "out": str(out), "seeds": list(seeds),
                              "wrote": [str(p) for p in paths]}))
        for p in [] if args.json else paths:
            print(p)
        return 0
    if not args.seeds:
        raise UserError("--seeds is required to run an experiment (a count such as 3, or a list such as 0,2)")
    seeds = parse_seeds(args.seeds)
    if args.dry_run:
        return _dry_run(args, exp, out, seeds)
    return _run(args, exp, out, seeds)


def _dry_run(args, exp, out: Path, seeds: list[int]) -> int:
    """Print the jobs of the experiment, what would happen to each and its command; run nothing."""
    from vision_mscp.experiments import check_experiment_dir, job_status, plan_jobs, runner_wrote

    check_experiment_dir(out)
    jobs = []
    for j in plan_jobs(exp, out, seeds):
        status = job_status(j)
        how = _ACTIONS[status]
        if status == "partial" and not runner_wrote(out, j):
            how = "refused: a folder this experiment did not write"
        command = shlex.join(j.command) + (" --resume" if status == "resumable" else "")
        jobs.append({"name": j.name, "kind": j.kind, "method": j.method, "seed": j.seed, "status": status,
                     "action": how, "deps": list(j.deps), "out": str(j.out), "command": command})
        if not args.json:
            deps = f" after {', '.join(j.deps)}" if j.deps else ""
            print(f"{j.name} [{how}]{deps}\n    {command}")
    if args.json:
        print(json.dumps({"experiment": exp.name, "out": str(out), "seeds": list(seeds), "jobs": jobs}))
    return 0


def _run(args, exp, out: Path, seeds: list[int]) -> int:
    """Run (or resume) the experiment; with --json, one JSON object on stdout at the end (the rest on stderr)."""
    from vision_mscp.experiments import job_status, plan_jobs, run_experiment
    from vision_mscp.experiments.runner import _Terminated
    from vision_mscp.experiments.spec import REPORT_MD

    if args.jobs is not None and args.jobs < 1:
        raise UserError(f"--jobs {args.jobs}: give at least 1")
    quiet_stdout = contextlib.redirect_stdout(sys.stderr) if args.json else contextlib.nullcontext()
    try:
        with quiet_stdout:
            code = run_experiment(exp, out, seeds, jobs=args.jobs, progress=not args.quiet)
    except KeyboardInterrupt:
        print("interrupted: finished jobs are kept; run the same command to resume", file=sys.stderr)
        return 130
    except _Terminated:
        print("terminated: finished jobs are kept; run the same command to resume", file=sys.stderr)
        return 143
    if args.json:
        jobs = {j.name: job_status(j) for j in plan_jobs(exp, out, seeds)}
        print(json.dumps({"experiment": exp.name, "out": str(out), "seeds": list(seeds), "exit": code,
                          "finished": all(s == "finished" for s in jobs.values()), "jobs": jobs,
                          "report": str(out / REPORT_MD)}))
    return code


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
        formatter_class=DefaultsHelpFormatter,
    )
    p.add_argument("experiment", metavar="EXPERIMENT_YAML", help="e.g. configs/experiments/table2_cpu.yaml")
    p.add_argument("--out", required=True, metavar="DIR", help="experiment directory (created; reused to resume)")
    p.add_argument("--seeds", metavar="S", help="a count (3 = seeds 0,1,2) or a list such as 0,2")
    p.add_argument("--jobs", type=int, metavar="N",
                   help="subprocesses at once (default: the number of cores); each gets cores // N threads "
                        "(OMP_NUM_THREADS; a config's train.threads, 1 in the CPU maze recipe, sets torch's own)")
    p.add_argument("--dry-run", action="store_true", help="print the jobs and their commands; run nothing")
    p.add_argument("--report-only", action="store_true", help="only rewrite the report from the finished runs")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object: the jobs (--dry-run), the files written (--report-only), or each "
                        "job's status after the run (the runner's own lines then go to stderr)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_experiment)
