"""The experiment report's ordering intervals and the pretraining ceilings beside the tables."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vision_mscp.experiments.report import _pretrain_table, _task_table, difference_intervals, run_row


def _rows(rates: dict[str, list[float]], episodes: int = 100) -> list[dict]:
    return [{"method": m, "seed": s, "train_success_rate": p, "train_episodes": episodes}
            for m, ps in rates.items() for s, p in enumerate(ps)]


def test_a_clear_gap_gets_an_interval_above_zero_and_no_gap_one_around_it():
    rows = _rows({"mscp": [0.62, 0.70, 0.66], "hiql": [0.40, 0.45, 0.38], "online_only": [0.40, 0.46, 0.37]})
    found = {(d["a"], d["b"]): d for d in difference_intervals(rows, splits=("train",), draws=4000)}
    gap, none = found[("mscp", "hiql")], found[("hiql", "online_only")]
    assert gap["difference"] == pytest.approx(np.mean([0.22, 0.25, 0.28]))
    assert 0 < gap["lo"] < gap["difference"] < gap["hi"]
    assert none["lo"] < 0 < none["hi"]
    assert gap["seeds"] == 3


def test_more_episodes_and_seeds_narrow_the_interval():
    few = _rows({"mscp": [0.6, 0.5], "hiql": [0.4, 0.45]}, episodes=20)
    many = _rows({"mscp": [0.6, 0.5] * 4, "hiql": [0.4, 0.45] * 4}, episodes=400)
    w = lambda rows: [d["hi"] - d["lo"] for d in difference_intervals(rows, [("mscp", "hiql")], ("train",), 4000)][0]  # noqa: E731
    assert w(many) < 0.5 * w(few)


def test_only_seeds_both_methods_finished_are_compared():
    rows = _rows({"mscp": [0.9, 0.9, 0.9], "hiql": [0.1]})
    (d,) = difference_intervals(rows, [("mscp", "hiql")], ("train",), 1000)
    assert d["seeds"] == 1 and d["difference"] == pytest.approx(0.8)


def test_run_rows_carry_the_sampled_evaluation_and_episode_counts():
    summary = {"finished": True, "env_steps": 10, "grad_steps": 3, "seconds": 1.0,
               "final_eval": {"train": {"success_rate": 0.5, "mean_success_length": 7.0, "num_episodes": 4}},
               "final_eval_sampled": {"train": {"success_rate": 0.25}}}
    row = run_row("mscp", 0, summary)
    assert (row["train_success_rate"], row["train_sampled_success_rate"], row["train_episodes"]) == (0.5, 0.25, 4)


def test_the_fixed_tasks_table_averages_each_tasks_success_over_seeds_greedy_and_sampled():
    def summary(greedy, sampled):
        return {"finished": True, "final_eval": {"tasks": {"success_rate": 0.5,
                                                           "task_success_rates": greedy}},
                "final_eval_sampled": {"tasks": {"success_rate": 0.5, "task_success_rates": sampled}}}
    rows = [run_row("mscp", 0, summary([1.0, 1.0, 0.0, 0.0, 0.9], [1.0, 1.0, 0.2, 0.0, 1.0])),
            run_row("mscp", 1, summary([1.0, 0.5, 0.0, 0.0, 0.7], [1.0, 0.8, 0.4, 0.0, 1.0])),
            run_row("hiql", 0, summary([0.0, 1.0, 1.0, None, 0.1], [0.5, 1.0, 1.0, 0.0, 0.3]))]
    assert rows[0]["task3_sampled"] == 0.2 and "task3_success_rate" not in rows[0]  # not read as a split
    table = _task_table(rows).splitlines()
    assert table[0] == "| method | actions | seeds | task 1 (%) | task 2 (%) | task 3 (%) | task 4 (%) | task 5 (%) |"
    assert table[2].startswith("| HIQL") and "| greedy | 1 | 0 | 100 | 100 | – | 10 |" in table[2]  # paper's order
    assert "| greedy | 2 | 100 | 75 | 0 | 0 | 80 |" in table[4] and "| sampled | 2 | 100 | 90 | 30 | 0 | 100 |" in table[5]
    assert _task_table([run_row("mscp", 0, {"finished": True, "final_eval": {"train": {"success_rate": 0.5}}})]) == ""


def test_the_pretraining_table_shows_the_ceilings_when_eval_pretrain_measured_them(tmp_path):
    d = tmp_path / "pretrain" / "seed_0"
    d.mkdir(parents=True)
    (d / "summary.json").write_text(json.dumps({"finished": True, "steps": 8, "seconds": 60.0}))
    (d / "eval_pretrain.json").write_text(json.dumps({"value_spearman_train": 0.9, "value_spearman_test": 0.8}))
    assert "V-greedy" not in _pretrain_table(tmp_path)
    (d / "eval_pretrain.json").write_text(json.dumps({
        "value_spearman_train": 0.9, "value_spearman_test": 0.8, "value_greedy_success_train": 0.84,
        "value_greedy_success_test": 0.61, "slow_greedy_success_train": 0.5, "slow_greedy_success_test": 0.25,
        "fast_greedy_success_train": 0.1, "fast_greedy_success_test": 0.0,
        "value_step_accuracy_train": 0.97, "value_step_accuracy_test": 0.9}))
    table = _pretrain_table(tmp_path)
    assert "V-greedy train (%)" in table
    assert "| 84 | 61 | 50 | 25 | 10 | 0 | 97 | 90 |" in table


def test_every_method_preset_has_a_label_and_a_place_in_the_tables():
    from vision_mscp.agents.presets import PRESETS
    from vision_mscp.experiments.spec import METHOD_LABELS, METHOD_ORDER

    assert set(METHOD_LABELS) == set(PRESETS)  # a new preset without a label would sort last, unnamed
    assert METHOD_ORDER == tuple(METHOD_LABELS) and METHOD_ORDER[:4] == ("oracle_hiql", "online_only", "hiql", "mscp")


def test_the_pretraining_table_shows_the_mujoco_mazes_scores_and_only_columns_with_figures(tmp_path):
    d = tmp_path / "pretrain" / "seed_0"
    d.mkdir(parents=True)
    (d / "summary.json").write_text(json.dumps({"finished": True, "steps": 20000, "seconds": 600.0}))
    (d / "eval_pretrain.json").write_text(json.dumps({
        "value_spearman_geodesic": 0.967, "value_wall_spearman": 0.474, "value_wall_separation": 0.998,
        "value_greedy_success": 0.76}))
    table = _pretrain_table(tmp_path)
    header = table.splitlines()[0]
    assert "wall-aware Spearman" in header and "wall separation" in header and "V-greedy tasks (%)" in header
    assert "value Spearman train" not in header and "V-greedy train (%)" not in header  # the Procgen maze's
    assert "| 0 | yes | 20000 | 10.0 | 0.967 | 0.474 | 0.998 | 76 |" in table


def test_the_ablation_table_compares_mscp_with_each_ablation_it_has():
    from vision_mscp.experiments.report import ABLATION_PAIRS, differences_table

    rows = _rows({"mscp": [0.85, 0.88, 0.82], "mscp_no_slow": [0.51, 0.62, 0.55], "mscp_no_Al": [0.84, 0.86, 0.83]})
    lines = differences_table(rows, ("train",), ABLATION_PAIRS).splitlines()
    assert len(lines) == 4  # header, rule, and the two ablations present (no mscp_no_scp_tuning row)
    assert lines[2].startswith("| `mscp` − `mscp_no_Al` | train | 3 | +0.7 |") and lines[2].endswith("not separated |")
    assert lines[3].startswith("| `mscp` − `mscp_no_slow` | train | 3 | +29.0 |") and lines[3].endswith("higher |")


def test_the_curve_table_gives_each_methods_mean_and_std_at_its_own_steps():
    from vision_mscp.experiments.report import aggregate_curves, curve_table

    s = np.array([8000, 16000])
    fast = aggregate_curves([(s, np.array([0.2, 0.7])), (s, np.array([0.4, 0.9]))])
    slow = aggregate_curves([(np.array([8000, 16000, 24000]), np.array([0.1, 0.2, 0.5]))])
    lines = curve_table({"mscp": {"train": (*fast, 2)}, "mscp_no_Al": {"train": (*slow, 1)}}).splitlines()
    assert lines[0] == "| method | split | seeds | 8,000 | 16,000 | 24,000 |"
    assert lines[2] == "| MSCP (ours) (`mscp`) | train | 2 | 30.0 ± 14.1 | 80.0 ± 14.1 | – |"
    assert lines[3] == "| w/o Ã^l (`mscp_no_Al`) | train | 1 | 10.0 | 20.0 | 50.0 |"
    assert curve_table({}) == ""
