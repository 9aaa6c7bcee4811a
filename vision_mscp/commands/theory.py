"""``vision-mscp theory``: run the Section 3 regret experiment and write its figure and tables."""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

from vision_mscp.commands import RawDescriptionDefaultsHelpFormatter
from vision_mscp.errors import UserError

DESCRIPTION = """\
Watch Section 3 of the paper happen on small problems, in seconds, on a CPU.

A pessimistic goal-conditioned value is learned from N action-free transitions (Algorithm 4,
offline phase: ridge regression of the state-state operator, uncertainty penalty, max over the
known outcome sets), then an online bandit learns from its advantages (Eq. 8, 18-20). Its
cumulative regret (Eq. 3) over T steps is compared with a pure-online optimistic learner
(LSVI-UCB) on the same one-hot features, for several N and seeds, on: a deterministic grid maze,
a slippery maze, a discretised LQG system (all identifiable, Definition 3.1) and a river maze
whose dynamics cannot be identified from passive data (the failure case).

Writes into DIR: regret.png (regret curves with bands, regret at T against N, offline error),
regret_table.md (regret at T, crossover N measured vs Corollary 3.4's C_dagger T / gamma^2,
estimation error, failure case) and results.json (all numbers).
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``theory`` sub-command."""
    parser = subparsers.add_parser(
        "theory",
        help="regret experiment for the paper's theory (passive data vs pure online learning)",
        description=DESCRIPTION,
        formatter_class=RawDescriptionDefaultsHelpFormatter,
    )
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing)")
    parser.add_argument(
        "--seeds",
        type=int,
        default=None,
        metavar="S",
        help="independent repetitions per dataset size (default 5; 2 with --quick)",
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="smoke-test size: T=600 online steps and N in {1e2, 1e3, 1e4, 1e5} (a few seconds)",
    )
    parser.add_argument(
        "--json",
        action="store_true",
        help="print results.json to stdout instead of the readable summary",
    )
    parser.set_defaults(func=run_theory_command)


def run_theory_command(args: argparse.Namespace) -> int:
    """Run the experiment, write the outputs, print a summary (or the JSON)."""
    started = time.perf_counter()
    from tqdm import tqdm

    from vision_mscp.theory.experiment import ExperimentConfig, progress_total, quick_config, run_experiment
    from vision_mscp.theory.report import summary_lines, write_outputs

    out_dir = Path(args.out)
    if out_dir.exists() and not out_dir.is_dir():
        raise UserError(f"{out_dir}: exists and is not a folder; pass --out a folder path")
    if args.seeds is not None and not 1 <= args.seeds <= 100:
        raise UserError(f"--seeds {args.seeds}: must be between 1 and 100; try --seeds 5")
    config = quick_config() if args.quick else ExperimentConfig()
    if args.seeds is not None:
        config = replace(config, seeds=args.seeds)
    command = "vision-mscp theory --out " + str(args.out)
    if args.seeds is not None:
        command += f" --seeds {args.seeds}"
    if args.quick:
        command += " --quick"

    with tqdm(
        total=progress_total(config), desc="theory", unit="step", file=sys.stderr, disable=None, leave=False
    ) as bar:
        results, raw = run_experiment(config, progress=bar.update)
    try:
        paths = write_outputs(results, raw, out_dir, command, started)
    except OSError as exc:
        raise UserError(
            f"{out_dir}: cannot write the outputs ({exc.strerror}); choose a writable --out"
        ) from exc
    if args.json:
        json.dump(results, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        for line in summary_lines(results):
            print(line)
        print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0
