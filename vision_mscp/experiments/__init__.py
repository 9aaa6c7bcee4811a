"""Experiments: every method and seed of a paper table, run as parallel, resumable subprocesses.

``vision-mscp experiment configs/experiments/NAME.yaml --seeds 3 --out DIR [--jobs N] [--dry-run] [--report-only]``

An experiment YAML names a passive dataset (collected once, or an existing one), a pretraining
config, an online config and the methods (see ``configs/experiments/table2_cpu.yaml``). Relative
paths in it resolve against the YAML file's own folder. The runner turns it into jobs::

    data                     data-tools collect ... --format dataset --out DIR/data
    pretrain/seed_S          vision-mscp pretrain (Algorithm 3, shared by the methods of seed S)
    online/METHOD/seed_S     vision-mscp online --set online.method=METHOD (Algorithm 2)

Each job is a subprocess (``sys.executable -m ...``): the library never imports ``data_tools``,
and ``--jobs`` of them run side by side with ``OMP_NUM_THREADS = cores // jobs`` each. Seed 0's
chain is scheduled first, so one seed finishes early. Methods that start from the pretrained
agent depend on their seed's pretraining; ``online_only`` does not (it gets the pretraining YAML
merged under the online one, so it learns with the same network, observations and agent keys).

``DIR`` holds ``experiment.yaml`` (a copy of the experiment), ``configs/`` (the copies of the
configs every job uses), ``data/``, ``pretrain/seed_S/``, ``online/METHOD/seed_S/``,
``logs/<job>.log`` (stdout and stderr of each job), ``jobs.json`` (state, times, exit code of every
job) and the report: ``results.md`` (tables shaped like the paper's Tables 2, 3 and 8),
``results.csv`` (one row per method and seed) and ``curves.png`` (success vs env steps, mean and
shaded std over seeds).

``DIR/manifest.json`` records the output folders the runner started jobs in: the only folders it
ever deletes. A ``DIR`` that is neither new, nor empty, nor an experiment (its manifest, or the
``experiment.yaml`` and ``jobs.json``) is refused before anything is written.

Resume: running the same command again skips finished jobs, continues a job that left a checkpoint
(``--resume``) and restarts one that left only a partial folder of its own; a partial folder the
runner did not write is refused, and left as it is. A changed experiment (beyond more seeds or more
methods) or a changed config file is refused. Ctrl-C or SIGTERM stops the children,
which finish their step, write a checkpoint there and stay resumable, losing nothing (exit 130 / 143).

The package: :mod:`~vision_mscp.experiments.spec` (the experiment file, the constants and file names,
the jobs), :mod:`~vision_mscp.experiments.runner` (the folder, its manifest and lock, the scheduler of
the subprocesses) and :mod:`~vision_mscp.experiments.report` (aggregation, tables, CSV, curves). The
runner and the report never import each other, both import the spec; :func:`run_experiment` below
composes them: the runner's ``run_experiment`` with :func:`~vision_mscp.experiments.report.write_report`
as its report writer. The command line is :mod:`vision_mscp.commands.experiment`.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

from vision_mscp.experiments.report import (
    MethodResult,
    Stat,
    aggregate_curves,
    aggregate_results,
    collect_curves,
    collect_rows,
    difference_intervals,
    format_stat,
    markdown_tables,
    plot_curves,
    results_csv,
    run_row,
    write_report,
)
from vision_mscp.experiments.runner import (
    JobRunner,
    ReportWriter,
    SubprocessRunner,
    check_experiment_dir,
    job_environment,
    job_status,
    log_path,
    prepare_experiment_dir,
    prepare_manifest,
    read_manifest,
    run_jobs,
    runner_wrote,
)
from vision_mscp.experiments.runner import run_experiment as _run_experiment
from vision_mscp.experiments.spec import (
    METHOD_LABELS,
    METHOD_ORDER,
    Experiment,
    Job,
    first_difference,
    load_experiment,
    parse_seeds,
    plan_jobs,
)

__all__ = [
    "METHOD_LABELS", "METHOD_ORDER", "Experiment", "Job", "JobRunner", "MethodResult", "ReportWriter", "Stat",
    "SubprocessRunner", "aggregate_curves", "aggregate_results", "check_experiment_dir", "collect_curves",
    "collect_rows", "difference_intervals", "first_difference", "format_stat", "job_environment", "job_status",
    "load_experiment", "log_path", "markdown_tables", "parse_seeds", "plan_jobs", "plot_curves",
    "prepare_experiment_dir", "prepare_manifest", "read_manifest", "results_csv", "run_experiment", "run_jobs",
    "run_row", "runner_wrote", "write_report",
]


def run_experiment(
    exp: Experiment,
    out: str | os.PathLike,
    seeds: Sequence[int],
    jobs: int | None = None,
    runner: JobRunner | None = None,
    cores: int | None = None,
    progress: bool = True,
) -> int:
    """Run (or resume) every job of ``exp`` for ``seeds`` and write the report; 0 when all finished.

    :func:`vision_mscp.experiments.runner.run_experiment` with :func:`write_report` as its report writer.
    A failed job is named on stderr with its log, one line each, and the result is 1.
    """
    return _run_experiment(exp, out, seeds, jobs=jobs, runner=runner, cores=cores, progress=progress,
                           write_report=write_report)
