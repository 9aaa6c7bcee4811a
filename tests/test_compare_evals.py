"""scripts/compare_evals.py: evaluate results grouped by method and mode, seeds from the runs' configs."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("compare_evals", ROOT / "scripts" / "compare_evals.py")
compare_evals = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(compare_evals)


def write_eval(tmp: Path, method: str, seed: int, train: int, test: int, temperature: float = 0.0,
               revisit: float = 0.0) -> Path:
    run = tmp / f"{method}_{seed}"
    run.mkdir(exist_ok=True)
    (run / "config.yaml").write_text(f"train: {{seed: {seed}}}\n")
    path = run / f"eval_{temperature}_{revisit}.json"
    path.write_text(json.dumps({
        "run": str(run), "method": method, "temperature": temperature, "revisit_temperature": revisit,
        "splits": {"train": {"success_rate": train / 100, "num_episodes": 100},
                   "test": {"success_rate": test / 100, "num_episodes": 100}}}))
    return path


def test_rows_group_seeds_by_method_and_mode_and_give_the_ordering(tmp_path, capsys):
    files = [write_eval(tmp_path, "mscp", 0, 60, 40), write_eval(tmp_path, "mscp", 1, 40, 20),
             write_eval(tmp_path, "hiql", 0, 30, 10), write_eval(tmp_path, "hiql", 1, 10, 10),
             write_eval(tmp_path, "mscp", 0, 70, 50, temperature=1.0, revisit=1.0)]
    assert compare_evals.main([str(f) for f in files]) == 0
    out = capsys.readouterr().out
    greedy, sampled = out.split("### sampled at temperature 1")
    assert "### greedy, the mode at every step" in greedy
    assert "| `mscp` | 2 | 50.0 ± 14.1 | 30.0 ± 14.1 | 0: 60 / 40, 1: 40 / 20 |" in greedy
    assert "| `hiql` | 2 | 20.0 ± 14.1 | 10.0 ± 0.0 | 0: 30 / 10, 1: 10 / 10 |" in greedy
    assert "| `mscp` − `hiql` | train | 2 | +30.0 |" in greedy
    assert "| `mscp` | 1 | 70.0 | 50.0 | 0: 70 / 50 |" in sampled and "hiql" not in sampled

    compare_evals.main([str(f) for f in files[:4]] + ["--json"])
    (mode,) = json.loads(capsys.readouterr().out)
    (train,) = [d for d in mode["differences"] if d["split"] == "train" and d["b"] == "hiql"]
    assert train["difference"] == pytest.approx(0.30) and train["lo"] < 0.30 < train["hi"]


def test_a_run_twice_in_one_mode_and_an_unreadable_file_are_one_line_errors(tmp_path):
    a = write_eval(tmp_path, "mscp", 0, 60, 40)
    b = tmp_path / "copy.json"
    b.write_text(a.read_text())
    with pytest.raises(SystemExit, match=r"mscp seed 0 in this mode is also in .*eval_0.0_0.0.json"):
        compare_evals.main([str(a), str(b)])
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    with pytest.raises(SystemExit, match=r"^error: .*bad.json: not a readable `vision-mscp evaluate --json` result"):
        compare_evals.main([str(bad)])
