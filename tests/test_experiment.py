"""The experiment runner: aggregation and tables on fabricated results, the scheduler with a fake job runner
(dependency order, parallel slots, resume, failures), the experiment YAML's validation, one tiny real run."""

from __future__ import annotations

import csv
import io
import json
import math
import re
import threading
from pathlib import Path

import numpy as np
import pytest
import yaml

from vision_mscp.cli import build_parser
from vision_mscp.errors import UserError
from vision_mscp.experiments import (
    Job,
    Stat,
    aggregate_curves,
    aggregate_results,
    first_difference,
    format_stat,
    load_experiment,
    markdown_tables,
    parse_seeds,
    plan_jobs,
    prepare_experiment_dir,
    prepare_manifest,
    results_csv,
    run_experiment,
    write_report,
)

ROOT = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def write_experiment(tmp: Path, name: str = "exp.yaml", **changes) -> Path:
    doc = {
        "name": "tiny",
        "dataset": {"collect": ["--env", "vision_mscp/ProcgenMaze-v0", "--levels", "2"]},
        "pretrain": {"config": str(ROOT / "configs/tiny_cpu.yaml"), "set": []},
        "online": {"config": str(ROOT / "configs/online_procgen_maze_cpu.yaml"), "set": []},
        "methods": ["mscp", "online_only"],
    }
    doc.update(changes)
    path = tmp / name
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def row(method, seed, train, test, train_len=None, test_len=None, **extra):
    return {"method": method, "seed": seed, "train_success_rate": train, "test_success_rate": test,
            "train_mean_success_length": train_len, "test_mean_success_length": test_len, **extra}


# Fabricated per-seed results: mscp 3 seeds, hiql seeds 0 and 2 (seed 1 missing), online_only one seed.
ROWS = [
    row("hiql", 2, 0.5, 0.2, 30.0, None, env_steps=100, seconds=120.0),
    row("mscp", 1, 0.7, 0.6, 20.0, 22.0, env_steps=100, seconds=60.0),
    row("online_only", 0, 0.1, 0.0, 50.0, None, env_steps=100, seconds=30.0),
    row("mscp", 0, 0.6, 0.5, 10.0, 24.0, env_steps=100, seconds=60.0),
    row("hiql", 0, 0.3, 0.4, None, None, env_steps=100, seconds=180.0),
    row("mscp", 2, 0.8, 0.4, 30.0, 20.0, env_steps=100, seconds=120.0),
]


# ----------------------------------------------------------------------------- aggregation


def test_aggregate_mean_and_sample_std_by_hand():
    agg = aggregate_results(ROWS)
    assert list(agg) == ["online_only", "hiql", "mscp"]  # the paper's order, not the rows'
    m = agg["mscp"]
    assert m.seeds == (0, 1, 2) and m.n == 3
    assert m.get("train_success_rate").mean == pytest.approx(0.7)
    assert m.get("train_success_rate").std == pytest.approx(0.1)  # sample std (ddof=1) of 0.6, 0.7, 0.8
    assert m.get("test_success_rate").mean == pytest.approx(0.5)
    assert m.get("train_mean_success_length").std == pytest.approx(10.0)  # 10, 20, 30
    h = agg["hiql"]
    assert h.seeds == (0, 2)  # seed 1 missing: the mean is over the two there
    assert h.get("train_success_rate").mean == pytest.approx(0.4)
    assert h.get("train_success_rate").std == pytest.approx(math.sqrt(0.02))  # (0.3, 0.5), ddof=1
    assert h.get("train_mean_success_length") == Stat(30.0, h.get("train_mean_success_length").std, 1)  # None skipped
    assert h.get("test_mean_success_length").n == 0
    assert h.get("seconds").mean == pytest.approx(150.0)
    one = agg["online_only"]
    assert one.n == 1 and one.get("train_success_rate").mean == pytest.approx(0.1)
    assert math.isnan(one.get("train_success_rate").std)
    with pytest.raises(ValueError, match="seed appears twice"):
        aggregate_results([*ROWS, row("mscp", 1, 0.1, 0.1)])


def test_format_stat_percent_one_decimal():
    assert format_stat(Stat(0.777, 0.021, 3)) == "77.7 ± 2.1"
    assert format_stat(Stat(0.5, float("nan"), 1)) == "50.0"  # one seed: no std
    assert format_stat(Stat(float("nan"), float("nan"), 0)) == "–"
    assert format_stat(Stat(23.45, 1.25, 2), 1.0) == "23.4 ± 1.2"


def test_markdown_tables_are_shaped_like_the_paper():
    md = markdown_tables(aggregate_results(ROWS), "maze")
    lines = md.splitlines()
    head = next(ln for ln in lines if ln.startswith("| Task"))
    assert head == "| Task | Online only (no pretraining) | HIQL (passive) | MSCP (ours) |"
    assert "| maze-TRAIN | 10.0 | 40.0 ± 14.1 | 70.0 ± 10.0 |" in lines
    assert "| maze-TEST | 0.0 | 30.0 ± 14.1 | 50.0 ± 10.0 |" in lines
    assert "| seeds (n) | 1 | 2 | 3 |" in lines
    assert "ddof=1" in md and "n=1, no std" in md
    assert "Table 2" in md and "Table 3" not in md and "Table 8" not in md
    # the per-method summary: lengths in steps, minutes
    assert any(ln.startswith("| MSCP (ours) (`mscp`) | 3 | 70.0 ± 10.0 | 50.0 ± 10.0 | 20.0 ± 10.0 | 22.0 ± 2.0 | 100 |")
               for ln in lines)

    more = [*ROWS, row("mscp_no_slow", 0, 0.2, 0.1), row("mscp_no_slow", 1, 0.4, 0.3),
            row("mscp_no_scp_tuning", 0, 0.5, 0.5)]
    md = markdown_tables(aggregate_results(more), "maze")
    t3 = md.split("## Table 3")[1].split("## Table 8")[0]
    assert "| Task | MSCP (ours) | w/o fast SCP (HIQL) | w/o slow SCP |" in t3
    assert "| maze-TRAIN | 70.0 ± 10.0 | 40.0 ± 14.1 | 30.0 ± 14.1 |" in t3
    t8 = md.split("## Table 8")[1].split("## All methods")[0]
    assert "| Task | w/ SCP fine-tuning | w/o SCP fine-tuning |" in t8
    assert "| maze-TEST | 50.0 ± 10.0 | 50.0 |" in t8
    # a state maze reports one split, "tasks"
    md = markdown_tables(aggregate_results([{"method": "mscp", "seed": 0, "tasks_success_rate": 0.25}]), "pm")
    assert "| pm-TASKS | 25.0 |" in md and "TRAIN" not in md


def test_sampled_success_is_a_column_of_the_summary_not_a_split_of_the_tables():
    rows = [row("mscp", s, 0.4 + 0.1 * s, 0.2, train_sampled_success_rate=0.6, test_sampled_success_rate=0.5)
            for s in (0, 1)] + [row("hiql", 0, 0.3, 0.1, train_sampled_success_rate=0.55)]
    md = markdown_tables(aggregate_results(rows), "maze")
    lines = md.splitlines()
    t2 = md.split("## Table 2")[1].split("## All methods")[0]
    assert [ln.split(" |")[0] for ln in t2.splitlines() if ln.startswith("| maze-")] == ["| maze-TRAIN", "| maze-TEST"]
    head = next(ln for ln in lines if ln.startswith("| Method"))
    assert head.count("sampled") == 2 and "train sampled (%)" in head and "test sampled (%)" in head
    assert "train_sampled" not in md
    mscp = next(ln for ln in lines if ln.startswith("| MSCP (ours) (`mscp`)"))
    assert mscp.startswith("| MSCP (ours) (`mscp`) | 2 | 45.0 ± 7.1 | 20.0 ± 0.0 | 60.0 ± 0.0 | 50.0 ± 0.0 |"), mscp


def test_results_csv_one_row_per_method_and_seed():
    out = list(csv.DictReader(io.StringIO(results_csv(ROWS))))
    assert [(r["method"], r["seed"]) for r in out] == [
        ("online_only", "0"), ("hiql", "0"), ("hiql", "2"), ("mscp", "0"), ("mscp", "1"), ("mscp", "2")]
    assert list(out[0])[:6] == ["method", "seed", "train_success_rate", "test_success_rate",
                                "train_mean_success_length", "test_mean_success_length"]
    assert float(out[3]["train_success_rate"]) == 0.6 and out[1]["train_mean_success_length"] == ""
    assert out[5]["seconds"] == "120.0" and out[5]["env_steps"] == "100"


def test_aggregate_curves_on_common_steps():
    steps, mean, std = aggregate_curves([(np.array([10, 20, 30]), np.array([0.2, 0.4, 0.9])),
                                         (np.array([10, 20]), np.array([0.4, 0.8]))])
    assert steps.tolist() == [10, 20]  # seed 2 stopped at 20
    np.testing.assert_allclose(mean, [0.3, 0.6])
    np.testing.assert_allclose(std, [math.sqrt(0.02), math.sqrt(0.08)])
    steps, mean, std = aggregate_curves([(np.array([5, 10]), np.array([0.1, 0.3]))])
    np.testing.assert_allclose(mean, [0.1, 0.3]) and np.testing.assert_allclose(std, [0.0, 0.0])
    assert len(aggregate_curves([])[0]) == 0


def fake_online_run(run: Path, train: float, test: float, curve=((8, 0.1, 0.0), (16, 0.3, 0.2)), finished=True):
    run.mkdir(parents=True, exist_ok=True)
    summary = {"finished": finished, "env_steps": 16, "grad_steps": 4, "seconds": 90.0}
    if finished:
        summary["final_eval"] = {
            "train": {"success_rate": train, "num_successes": 1, "num_episodes": 2, "mean_success_length": 12.0},
            "test": {"success_rate": test, "num_successes": 0, "num_episodes": 2, "mean_success_length": None}}
    (run / "summary.json").write_text(json.dumps(summary))
    lines = ["step,train_success_rate,train_mean_success_length,test_success_rate,grad_steps"]
    lines += [f"{s},{a},nan,{b},1" for s, a, b in curve]
    (run / "eval.csv").write_text("\n".join(lines) + "\n")


def test_report_from_fabricated_run_dirs(tmp_path):
    exp = load_experiment(write_experiment(tmp_path, methods=["mscp", "hiql", "online_only"]))
    out = tmp_path / "out"
    fake_online_run(out / "online/mscp/seed_0", 0.5, 0.25)
    fake_online_run(out / "online/mscp/seed_1", 0.7, 0.35)
    fake_online_run(out / "online/hiql/seed_0", 0.4, 0.1)
    fake_online_run(out / "online/hiql/seed_1", 0.0, 0.0, finished=False)  # still running: left out
    fake_online_run(out / "online/mscp_no_Al/seed_0", 0.9, 0.9)  # not a method of this experiment
    (out / "pretrain/seed_0").mkdir(parents=True)
    (out / "pretrain/seed_0/summary.json").write_text(json.dumps({"finished": True, "steps": 4, "seconds": 60}))
    (out / "pretrain/seed_0/eval_pretrain.json").write_text(json.dumps({"value_spearman_train": 0.812,
                                                                       "value_spearman_test": 0.654}))
    paths = write_report(exp, out, plan_jobs(exp, out, [0, 1]))
    md = (out / "results.md").read_text()
    assert "| tiny-TRAIN | HIQL" not in md
    assert "| tiny-TRAIN | 40.0 | 60.0 ± 14.1 |" in md and "| seeds (n) | 1 | 2 |" in md
    assert "Table 3" not in md and "w/o Ã^l" not in md
    assert "| 0 | yes | 4 | 1.0 | 0.812 | 0.654 |\n" in md  # no geodesic column: no seed has one
    assert "`online/hiql/seed_1`" in md and "`online/online_only/seed_0`" in md  # not finished
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert [(r["method"], r["seed"], r["test_success_rate"]) for r in rows] == [
        ("hiql", "0", "0.1"), ("mscp", "0", "0.25"), ("mscp", "1", "0.35")]
    assert rows[0]["test_mean_success_length"] == ""
    assert (out / "curves.png").read_bytes()[:8] == PNG_MAGIC
    assert paths == [out / "results.md", out / "results.csv", out / "curves.png"]


# ----------------------------------------------------------------------------- the scheduler


class FakeRunner:
    """A job runner that writes what the real job would leave behind (no training), thread-safe."""

    def __init__(self, fail=(), no_output=(), barrier=None):
        self.calls: list[tuple[str, list[str]]] = []
        self.events: list[tuple[str, str]] = []
        self.envs: list[dict[str, str]] = []
        self.fail, self.no_output, self.barrier = set(fail), set(no_output), barrier
        self.existed: dict[str, bool] = {}
        self.lock = threading.Lock()

    def __call__(self, job: Job, argv: list[str], log: Path, env: dict[str, str]) -> int:
        with self.lock:
            self.calls.append((job.name, argv))
            self.events.append(("start", job.name))
            self.envs.append(env)
            self.existed[job.name] = job.out.exists()
        if self.barrier is not None and job.name in ("pretrain/seed_0", "online/online_only/seed_0"):
            self.barrier.wait()  # both must be running at once, or this times out
        log.parent.mkdir(parents=True, exist_ok=True)
        rc = 0
        if job.name in self.fail:
            log.write_text("Traceback ...\nerror: boom in the fake job\n")
            rc = 1
        elif job.name not in self.no_output:
            job.out.mkdir(parents=True, exist_ok=True)
            if job.kind == "data":
                (job.out / "meta").mkdir()
                (job.out / "meta/info.json").write_text("{}")
            elif job.kind == "eval_pretrain":
                (job.out / "eval_pretrain.json").write_text(json.dumps({"value_spearman_test": 0.5}))
            elif job.kind == "pretrain":
                (job.out / "model.pt").write_bytes(b"")
                (job.out / "summary.json").write_text(json.dumps({"finished": True, "steps": 4, "seconds": 1.0}))
            else:
                score = 0.1 * (job.seed + 1) + (0.5 if job.method == "mscp" else 0.0)
                fake_online_run(job.out, score, score / 2)
        with self.lock:
            self.events.append(("end", job.name))
        return rc

    def names(self) -> list[str]:
        return [n for n, _ in self.calls]


def test_jobs_plan_dependencies_and_commands(tmp_path):
    exp = load_experiment(write_experiment(tmp_path, methods=["online_only", "hiql", "oracle_hiql"]))
    jobs = plan_jobs(exp, tmp_path / "out", [0, 1], python="PY")
    by = {j.name: j for j in jobs}
    assert [j.name for j in jobs] == [
        "data", "pretrain/seed_0", "eval_pretrain/seed_0", "online/online_only/seed_0", "online/hiql/seed_0",
        "online/oracle_hiql/seed_0", "pretrain/seed_1", "eval_pretrain/seed_1", "online/online_only/seed_1",
        "online/hiql/seed_1", "online/oracle_hiql/seed_1"]
    ev = list(by["eval_pretrain/seed_1"].command)
    assert by["eval_pretrain/seed_1"].deps == ("pretrain/seed_1",) and ev[:4] == ["PY", "-m", "vision_mscp", "eval-pretrain"]
    assert ev[ev.index("--run") + 1] == str((tmp_path / "out/pretrain/seed_1").resolve()) and "--env" in ev
    assert by["pretrain/seed_1"].deps == ("data",) and by["online/hiql/seed_1"].deps == ("pretrain/seed_1",)
    assert by["online/online_only/seed_1"].deps == ("data",)  # no pretraining needed
    hiql = list(by["online/hiql/seed_1"].command)
    assert hiql[:4] == ["PY", "-m", "vision_mscp", "online"]
    assert hiql[hiql.index("--pretrained") + 1] == str((tmp_path / "out/pretrain/seed_1").resolve())
    assert hiql[-4:] == ["--set", "online.method=hiql", "--set", "train.seed=1"]
    oo = list(by["online/online_only/seed_1"].command)
    assert "--pretrained" not in oo and oo[oo.index("--config") + 1].endswith("configs/online_only.yaml")
    data = list(by["data"].command)
    assert data[:4] == ["PY", "-m", "data_tools", "collect"]
    assert data[-4:] == ["--format", "dataset", "--out", str((tmp_path / "out/data").resolve())]
    pre = list(by["pretrain/seed_0"].command)
    assert pre[pre.index("--dataset") + 1] == data[-1] and pre[-2:] == ["--set", "train.seed=0"]


def test_one_slot_runs_in_order_seed_zero_first(tmp_path, capsys):
    exp = load_experiment(write_experiment(tmp_path))
    fake = FakeRunner()
    assert run_experiment(exp, tmp_path / "out", [0, 1], jobs=1, runner=fake, cores=4, progress=False) == 0
    assert fake.names() == ["data", "pretrain/seed_0", "eval_pretrain/seed_0", "online/mscp/seed_0",
                            "online/online_only/seed_0", "pretrain/seed_1", "eval_pretrain/seed_1",
                            "online/mscp/seed_1", "online/online_only/seed_1"]
    assert {e["OMP_NUM_THREADS"] for e in fake.envs} == {"4"} and fake.envs[0]["MKL_NUM_THREADS"] == "4"
    records = json.loads((tmp_path / "out/jobs.json").read_text())
    assert {r["state"] for r in records["jobs"].values()} == {"finished"} and records["seeds"] == [0, 1]
    assert records["jobs"]["online/mscp/seed_1"]["exit_code"] == 0
    assert records["jobs"]["online/mscp/seed_1"]["log"] == "logs/online/mscp/seed_1.log"
    out = capsys.readouterr().out
    assert "done    online/mscp/seed_0" in out and "success train 60.0%, test 30.0%" in out
    md = (tmp_path / "out/results.md").read_text()
    assert "| tiny-TRAIN | 15.0 ± 7.1 | 65.0 ± 7.1 |" in md  # online_only 0.1/0.2, mscp 0.6/0.7
    assert (tmp_path / "out/experiment.yaml").read_text() == exp.source.read_text()
    assert (tmp_path / "out/configs/online_only.yaml").exists()


def test_two_slots_run_in_parallel_and_respect_dependencies(tmp_path):
    exp = load_experiment(write_experiment(tmp_path, methods=["mscp", "hiql", "online_only"]))
    fake = FakeRunner(barrier=threading.Barrier(2, timeout=20))
    assert run_experiment(exp, tmp_path / "out", [0, 1], jobs=2, runner=fake, cores=2, progress=False) == 0
    assert {e["OMP_NUM_THREADS"] for e in fake.envs} == {"1"}
    jobs = {j.name: j for j in plan_jobs(exp, tmp_path / "out", [0, 1])}
    assert sorted(fake.names()) == sorted(jobs)
    pos = {ev: i for i, ev in enumerate(fake.events)}
    running, most = 0, 0
    for kind, _ in fake.events:
        running += 1 if kind == "start" else -1
        most = max(most, running)
    assert most == 2
    for name, job in jobs.items():
        for dep in job.deps:
            assert pos[("end", dep)] < pos[("start", name)], (dep, name)


def test_resume_skips_finished_resumes_checkpoints_and_restarts_partial_runs(tmp_path, capsys):
    path = write_experiment(tmp_path)
    out = tmp_path / "out"
    assert run_experiment(load_experiment(path), out, [0], runner=FakeRunner(), cores=2, progress=False) == 0
    again = FakeRunner()
    assert run_experiment(load_experiment(path), out, [0], runner=again, cores=2, progress=False) == 0
    assert again.calls == []  # everything finished
    assert "5 of 5 jobs already finished" in capsys.readouterr().out

    (out / "online/mscp/seed_0/summary.json").unlink()  # interrupted after a checkpoint
    (out / "online/mscp/seed_0/checkpoints").mkdir()
    (out / "online/mscp/seed_0/checkpoints/step_00000008.pt").write_bytes(b"")
    (out / "online/online_only/seed_0/summary.json").unlink()  # interrupted before any checkpoint
    third = FakeRunner()
    assert run_experiment(load_experiment(path), out, [0, 1], runner=third, cores=2, progress=False) == 0
    argv = dict(third.calls)
    assert argv["online/mscp/seed_0"][-1] == "--resume"
    assert "--resume" not in argv["online/online_only/seed_0"]
    assert third.existed["online/online_only/seed_0"] is False  # the partial folder was removed first
    assert "data" not in argv and "pretrain/seed_0" not in argv and "pretrain/seed_1" in argv  # a new seed
    assert "eval_pretrain/seed_0" not in argv  # its JSON exists: finished, and its folder (the pretraining) kept
    assert (out / "pretrain/seed_0/model.pt").exists()
    records = json.loads((out / "jobs.json").read_text())
    assert records["jobs"]["online/mscp/seed_0"]["attempts"] == 2 and records["seeds"] == [0, 1]
    assert len(records["sessions"]) == 3


def test_each_run_of_the_command_records_its_machine_and_the_report_names_them(tmp_path, monkeypatch):
    import vision_mscp.experiments.runner as runner_module

    path, out = write_experiment(tmp_path), tmp_path / "out"
    for machine, seeds in (("CPU A, 2 cores", [0]), ("CPU B, 2 cores", [0, 1]), ("CPU A, 2 cores", [0, 1])):
        monkeypatch.setattr(runner_module, "machine_summary", lambda m=machine: m)
        assert run_experiment(load_experiment(path), out, seeds, runner=FakeRunner(), cores=2, progress=False) == 0
    records = json.loads((out / "jobs.json").read_text())
    assert [s["machine"] for s in records["sessions"]] == ["CPU A, 2 cores", "CPU B, 2 cores", "CPU A, 2 cores"]
    write_report(load_experiment(path), out)
    assert "Machines: CPU A, 2 cores; CPU B, 2 cores." in (out / "results.md").read_text()  # each once, in order


def test_failed_dependency_skips_dependents_and_exits_non_zero(tmp_path, capsys):
    exp = load_experiment(write_experiment(tmp_path))
    fake = FakeRunner(fail={"pretrain/seed_0"}, no_output={"online/online_only/seed_1"})
    assert run_experiment(exp, tmp_path / "out", [0, 1], jobs=1, runner=fake, cores=2, progress=False) == 1
    assert fake.names() == ["data", "pretrain/seed_0", "online/online_only/seed_0", "pretrain/seed_1",
                            "eval_pretrain/seed_1", "online/mscp/seed_1",
                            "online/online_only/seed_1"]  # independent jobs went on
    states = {k: v["state"] for k, v in json.loads((tmp_path / "out/jobs.json").read_text())["jobs"].items()}
    assert states["pretrain/seed_0"] == "failed" and states["online/mscp/seed_0"] == "skipped"
    assert states["online/online_only/seed_1"] == "failed"  # exit 0 without a finished output
    assert states["online/mscp/seed_1"] == states["online/online_only/seed_0"] == "finished"
    err = capsys.readouterr().err.splitlines()
    log = tmp_path.resolve() / "out/logs/pretrain/seed_0.log"
    assert f"failed: pretrain/seed_0; log {log}: error: boom in the fake job" in err
    assert any(ln.startswith("failed: online/online_only/seed_1; log ") for ln in err)
    assert "skipped (a dependency failed): eval_pretrain/seed_0, online/mscp/seed_0" in err


# ----------------------------------------------------------------------------- the experiment file


@pytest.mark.parametrize("changes, message", [
    ({"seeds": 3}, "unknown key 'seeds'"),
    ({"pretrain": {"confg": "x.yaml"}}, "unknown key 'pretrain.confg'"),
    ({"methods": ["mscp", "mscp_fast"]}, "unknown method 'mscp_fast'"),
    ({"methods": []}, "methods is empty"),
    ({"online": {"config": "nope.yaml"}}, "online.config 'nope.yaml': no such file"),
    ({"online": {"config": str(ROOT / "configs/online_procgen_maze_cpu.yaml"), "set": ["train.seed=3"]}},
     "train.seed cannot be set here"),
    ({"dataset": {"collect": ["--env", "E", "--out", "x"]}}, "must not give --out"),
    ({"dataset": {"collect": ["--env", "E"], "path": "d"}}, "exactly one of collect"),
    ({"method_set": {"hiql": ["online.env_steps=8"]}}, "unknown key 'method_set.hiql'"),
])
def test_experiment_yaml_errors_name_the_key(tmp_path, changes, message):
    with pytest.raises(UserError, match=message):
        load_experiment(write_experiment(tmp_path, **changes))


def test_parse_seeds():
    assert parse_seeds("3") == [0, 1, 2] and parse_seeds("0,2") == [0, 2] and parse_seeds("4,") == [4]
    for bad in ("0", "x", "1,1", "-1,"):
        with pytest.raises(UserError, match=rf"^--seeds {re.escape(bad)}: give a "):
            parse_seeds(bad)


def test_a_changed_experiment_is_refused_on_resume(tmp_path):
    (tmp_path / "pre.yaml").write_text((ROOT / "configs/tiny_cpu.yaml").read_text())
    out = tmp_path / "out"
    prepare_experiment_dir(load_experiment(write_experiment(tmp_path, pretrain={"config": "pre.yaml"})), out)
    changed = write_experiment(tmp_path, pretrain={"config": "pre.yaml", "set": ["train.steps=5"]})
    with pytest.raises(UserError, match=r"pretrain\.set differs from the experiment"):
        prepare_experiment_dir(load_experiment(changed), out)
    fewer = write_experiment(tmp_path, pretrain={"config": "pre.yaml"}, methods=["mscp"])
    with pytest.raises(UserError, match="methods may be added, not removed"):
        prepare_experiment_dir(load_experiment(fewer), out)
    more = write_experiment(tmp_path, pretrain={"config": "pre.yaml"}, methods=["mscp", "online_only", "hiql"],
                            method_set={"hiql": ["online.env_steps=8"]})
    prepare_experiment_dir(load_experiment(more), out)  # methods may grow
    text = (tmp_path / "pre.yaml").read_text().replace("steps: 300 ", "steps: 301 ")
    (tmp_path / "pre.yaml").write_text(text)
    with pytest.raises(UserError, match=r"pre\.yaml: train\.steps differs from the copy .* 300 -> 301"):
        prepare_experiment_dir(load_experiment(more), out)


def test_first_difference():
    assert first_difference({"a": {"b": 1, "c": [1]}}, {"a": {"b": 1, "c": [2]}}) == "a.c"
    assert first_difference({"a": 1}, {"a": 1, "b": 2}) == "b"
    assert first_difference({"a": [1, {"x": 1}]}, {"a": [1, {"x": 1}]}) is None


def test_cli_dry_run_and_report_only(tmp_path, capsys):
    path = write_experiment(tmp_path)
    parser = build_parser()
    args = parser.parse_args(["experiment", str(path), "--seeds", "1", "--out", str(tmp_path / "out"), "--dry-run"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "online/mscp/seed_0 [new] after pretrain/seed_0" in out and "--set online.method=mscp" in out
    assert not (tmp_path / "out").exists()  # a dry run writes nothing
    fake_online_run(tmp_path / "out/online/mscp/seed_0", 0.5, 0.25)
    args = parser.parse_args(["experiment", str(path), "--out", str(tmp_path / "out"), "--report-only"])
    with pytest.raises(UserError, match="not a vision-mscp experiment folder"):  # a folder the runner never ran in
        args.func(args)
    assert not (tmp_path / "out/results.md").exists()
    prepare_manifest(tmp_path / "out", [])
    assert args.func(args) == 0
    assert "| tiny-TRAIN | 50.0 |" in (tmp_path / "out/results.md").read_text()
    args = parser.parse_args(["experiment", str(path), "--out", str(tmp_path / "out")])
    with pytest.raises(UserError, match="--seeds is required"):
        args.func(args)


# ----------------------------------------------------------------------------- one real tiny experiment

TINY_PRETRAIN = [
    "network.pixel_encoder=impala_small", "network.encoder_proj_dim=16", "network.value_hidden_dims=[16]",
    "network.scp_hidden_dims=[16]", "network.goal_rep_mlp_dims=[16]", "network.policy_hidden_dims=[16]",
    "train.batch_size=8", "train.device=cpu", "train.log_every=2", "train.checkpoint_every=4", "train.steps=4",
]
TINY_ONLINE = [
    "online.num_envs=2", "online.num_levels=2", "online.distribution_mode=small", "online.max_episode_steps=6",
    "online.env_steps=24", "online.warmup_steps=2", "online.batch_size=6", "online.replay_capacity=100",
    "online.eval_every=12", "online.eval_episodes=2", "online.log_every=8", "online.checkpoint_every=1000",
    "train.cpu_bf16=false",
]


def test_tiny_real_experiment_end_to_end(tmp_path, capsys):
    """Real subprocesses: collect, one pretraining shared by mscp, online_only beside it; then a no-op resume."""
    path = write_experiment(
        tmp_path,
        dataset={"collect": ["--env", "vision_mscp/ProcgenMaze-v0", "--distribution", "small", "--levels", "2",
                             "--episodes", "4", "--max-steps", "30", "--size", "16"]},
        pretrain={"config": str(ROOT / "configs/tiny_cpu.yaml"), "set": TINY_PRETRAIN},
        online={"config": str(ROOT / "configs/online_procgen_maze_cpu.yaml"), "set": TINY_ONLINE})
    out = tmp_path / "out"
    rc = run_experiment(load_experiment(path), out, [0], jobs=2, cores=2, progress=False)
    assert rc == 0, capsys.readouterr()
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert [(r["method"], r["seed"], r["env_steps"]) for r in rows] == [("online_only", "0", "24"),
                                                                        ("mscp", "0", "24")]
    for r in rows:  # each row is its run's own final evaluation: successes / episodes on each split
        final = json.loads((out / "online" / r["method"] / "seed_0" / "summary.json").read_text())["final_eval"]
        for split in ("train", "test"):
            assert final[split]["num_episodes"] == 2
            assert float(r[f"{split}_success_rate"]) == final[split]["num_successes"] / 2
    info = json.loads((out / "online/mscp/seed_0/online_run.json").read_text())
    assert Path(info["pretrained"]) == (out / "pretrain/seed_0").resolve()
    assert json.loads((out / "online/online_only/seed_0/online_run.json").read_text())["pretrained"] is None
    oo = yaml.safe_load((out / "online/online_only/seed_0/config.yaml").read_text())
    assert oo["network"]["encoder_proj_dim"] == 16  # the pretraining's network, without --pretrained
    assert "| tiny-TRAIN |" in (out / "results.md").read_text()
    assert (out / "curves.png").read_bytes()[:8] == PNG_MAGIC
    assert (out / "logs/pretrain/seed_0.log").read_text().count("=== exit 0") == 1
    capsys.readouterr()
    assert run_experiment(load_experiment(path), out, [0], jobs=2, cores=2, progress=False) == 0
    assert "5 of 5 jobs already finished" in capsys.readouterr().out


def test_an_existing_dataset_path_replaces_the_data_job(tmp_path):
    (tmp_path / "ds/meta").mkdir(parents=True)
    exp = load_experiment(write_experiment(tmp_path, dataset={"path": "ds"}))  # relative to the YAML's folder
    jobs = plan_jobs(exp, tmp_path / "out", [0])
    assert [j.name for j in jobs] == ["pretrain/seed_0", "eval_pretrain/seed_0", "online/mscp/seed_0",
                                      "online/online_only/seed_0"]
    assert jobs[0].deps == () and jobs[3].deps == ()
    pre = list(jobs[0].command)
    assert pre[pre.index("--dataset") + 1] == str((tmp_path / "ds").resolve())
    with pytest.raises(UserError, match="is not a dataset"):
        run_experiment(exp, tmp_path / "out", [0], runner=FakeRunner(), progress=False)
    (tmp_path / "ds/meta/info.json").write_text("{}")
    fake = FakeRunner()
    assert run_experiment(exp, tmp_path / "out", [0], runner=fake, cores=2, progress=False) == 0
    assert "data" not in fake.names() and len(fake.calls) == 4


# ----------------------------------------------------------------------------- deleting only what the runner wrote


def _file_digests(root: Path) -> dict[str, str]:
    import hashlib

    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_a_folder_that_is_not_an_experiment_is_refused_untouched(tmp_path, capsys):
    exp = load_experiment(write_experiment(tmp_path))
    out = tmp_path / "mine"
    (out / "data").mkdir(parents=True)
    (out / "data" / "thesis.txt").write_text("four years")
    (out / "pretrain" / "seed_0").mkdir(parents=True)
    (out / "pretrain" / "seed_0" / "notes.md").write_text("notes")
    before = sorted(p.relative_to(out) for p in out.rglob("*")), _file_digests(out)
    fake = FakeRunner()
    with pytest.raises(UserError, match=r"mine: not empty and not a vision-mscp experiment folder"):
        run_experiment(exp, out, [0], runner=fake, cores=2, progress=False)
    parser = build_parser()
    args = parser.parse_args(["experiment", str(exp.source), "--seeds", "1", "--out", str(out), "--dry-run"])
    with pytest.raises(UserError, match="not a vision-mscp experiment folder"):
        args.func(args)
    assert fake.calls == [] and (sorted(p.relative_to(out) for p in out.rglob("*")), _file_digests(out)) == before
    (tmp_path / "file").write_text("x")
    with pytest.raises(UserError, match="file: is a file, not an experiment folder"):
        run_experiment(exp, tmp_path / "file", [0], runner=fake, cores=2, progress=False)
    (tmp_path / "empty").mkdir()
    assert run_experiment(exp, tmp_path / "empty", [0], runner=FakeRunner(), cores=2, progress=False) == 0


def test_a_partial_folder_the_runner_did_not_write_is_refused_and_kept(tmp_path):
    path = write_experiment(tmp_path)
    out = tmp_path / "out"
    assert run_experiment(load_experiment(path), out, [0], runner=FakeRunner(no_output={"online/mscp/seed_0"}),
                          cores=2, progress=False) == 1
    wrote = json.loads((out / "manifest.json").read_text())["wrote"]
    assert wrote == ["data", "online/mscp/seed_0", "online/online_only/seed_0", "pretrain/seed_0"]
    (out / "online/mscp/seed_0").mkdir(parents=True)  # the runner started it: a partial folder of its own
    (out / "online/mscp/seed_0/config.yaml").write_text("x")
    (out / "pretrain/seed_1").mkdir(parents=True)  # a seed not yet started: somebody else's folder
    (out / "pretrain/seed_1/notes.md").write_text("mine")
    before = _file_digests(out / "pretrain/seed_1")
    fake = FakeRunner()
    with pytest.raises(UserError, match=r"pretrain/seed_1: exists, but this experiment did not write it"):
        run_experiment(load_experiment(path), out, [0, 1], runner=fake, cores=2, progress=False)
    assert fake.calls == [] and _file_digests(out / "pretrain/seed_1") == before
    assert (out / "online/mscp/seed_0/config.yaml").exists()
    assert run_experiment(load_experiment(path), out, [0], runner=fake, cores=2, progress=False) == 0
    assert fake.names() == ["online/mscp/seed_0"] and fake.existed["online/mscp/seed_0"] is False


def test_an_experiment_of_a_runner_without_a_manifest_is_resumed(tmp_path):
    path = write_experiment(tmp_path)
    out = tmp_path / "out"
    assert run_experiment(load_experiment(path), out, [0], runner=FakeRunner(no_output={"online/mscp/seed_0"}),
                          cores=2, progress=False) == 1
    (out / "manifest.json").unlink()
    (out / "online/mscp/seed_0").mkdir(parents=True)  # jobs.json says the runner started it
    fake = FakeRunner()
    assert run_experiment(load_experiment(path), out, [0], runner=fake, cores=2, progress=False) == 0
    assert fake.names() == ["online/mscp/seed_0"] and fake.existed["online/mscp/seed_0"] is False
    assert "online/mscp/seed_0" in json.loads((out / "manifest.json").read_text())["wrote"]


def test_the_pretraining_is_scored_in_the_env_the_online_set_names():
    from vision_mscp.experiments import load_experiment, plan_jobs

    for name, env_id in (("pointmaze_state", "vision_mscp/PointMaze-Medium-v0"),
                         ("pointmaze_state_large", "vision_mscp/PointMaze-Large-v0")):
        exp = load_experiment(ROOT / f"configs/experiments/{name}.yaml")
        (job,) = [j for j in plan_jobs(exp, Path("/nonexistent"), [0]) if j.kind == "eval_pretrain"]
        assert job.command[job.command.index("--env") + 1] == env_id
