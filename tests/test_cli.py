"""The command lines themselves: a parser built without torch, every --help with its defaults, ``config show``,
and the run loop's progress lines when stderr is no terminal."""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from data_tools import cli as data_tools_cli
from vision_mscp import cli as vision_cli
from vision_mscp.commands import config as config_command
from vision_mscp.commands import viz as viz_command
from vision_mscp.config import RunConfig, load_config
from vision_mscp.errors import UserError
from vision_mscp.training.loop import LoopSchedule, run_loop

ROOT = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- a light parser


@pytest.mark.parametrize("module", ["vision_mscp.cli", "data_tools.cli"])
def test_building_the_parser_imports_no_torch(module):
    code = f"import sys; from {module} import build_parser; build_parser(); print('torch' in sys.modules)"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "False"


def test_the_constants_spelled_out_for_the_parser_agree_with_the_library():
    from data_tools import collect
    from vision_mscp import envs

    assert viz_command.ALL_ENV_IDS == envs.ALL_ENV_IDS and viz_command.PROCGEN_MAZE_ID == envs.PROCGEN_MAZE_ID
    assert data_tools_cli.COLLECT_POLICIES == collect.POLICIES and data_tools_cli.COLLECT_FORMATS == collect.FORMATS
    from vision_mscp.training import online, pretrain

    assert config_command.RUN_CONFIG_FILE == pretrain.CONFIG_FILE == online.CONFIG_FILE


# ----------------------------------------------------------------------------- every --help shows its defaults


def _commands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    """(argv prefix, parser) of every sub-command, nested ones (config show) included."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield (*path, name), sub
                yield from _commands(sub, (*path, name))


def _squeeze(text: str) -> str:
    return "".join(text.split())  # help is wrapped anywhere (even after a hyphen): compare without whitespace


def _defaulted(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    return [a for a in parser._actions if a.option_strings and a.nargs != 0 and a.help is not argparse.SUPPRESS
            and a.default is not None and a.default is not argparse.SUPPRESS]


ALL_COMMANDS = ([("vision-mscp", argv) for argv, _ in _commands(vision_cli.build_parser())]
                + [("data-tools", argv) for argv, _ in _commands(data_tools_cli.build_parser())])


def test_the_commands_are_all_there():
    names = {" ".join(argv) for prog, argv in ALL_COMMANDS}
    assert {"pretrain", "eval-pretrain", "online", "evaluate", "experiment", "viz", "viz-dataset", "value-map",
            "theory", "config", "config show", "ingest", "check", "inspect", "export", "preview", "collect"} <= names


@pytest.mark.parametrize("prog, argv", ALL_COMMANDS, ids=[f"{p} {' '.join(a)}" for p, a in ALL_COMMANDS])
def test_every_help_works_and_shows_each_default_once(prog, argv, capsys):
    build, main = ((vision_cli.build_parser, vision_cli.main) if prog == "vision-mscp"
                   else (data_tools_cli.build_parser, data_tools_cli.main))
    with pytest.raises(SystemExit) as stop:
        main([*argv, "--help"])
    assert stop.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith(f"usage: {prog} {' '.join(argv)}")
    parser = dict(_commands(build()))[tuple(argv)]
    formatter = parser._get_formatter()
    for action in parser._actions:
        if action.help in (None, argparse.SUPPRESS):
            continue
        expanded = formatter._expand_help(action)
        assert expanded.lower().count("default") <= 1, f"{action.option_strings}: {expanded!r} says it twice"
        assert _squeeze(expanded) in _squeeze(text)
    for action in _defaulted(parser):
        assert "default" in formatter._expand_help(action).lower(), f"{prog} {argv}: {action.option_strings}"
    if _defaulted(parser):
        assert "default" in text


def test_a_default_is_shown_in_the_projects_words():
    """The formatter appends "(default X)" where the help does not already speak of the default."""
    text = " ".join(_help(["evaluate"]).split())
    assert "--device DEVICE torch device: auto (cuda if present, else cpu), cpu, cuda[:N], mps (default auto)" in text
    assert "--episodes EPISODES episodes per split (default: online.eval_episodes)" in text
    text = " ".join(_help(["viz"]).split())
    assert "--max-steps MAX_STEPS most transitions of the rollout (default 30)" in text
    assert "At every step of a rollout the slow SCP's subgoal w and\n" in _help(["viz"])  # raw description kept


def _help(argv: list[str]) -> str:
    buf = io.StringIO()
    parser = dict(_commands(vision_cli.build_parser()))[tuple(argv)]
    parser.print_help(buf)
    return buf.getvalue()


# ----------------------------------------------------------------------------- config show


def _show(capsys, *argv: str) -> tuple[int, str, str]:
    code = vision_cli.main(["config", "show", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def _sections_of(text: str) -> dict[str, list[str]]:
    """The listing's setting lines by section name."""
    sections: dict[str, list[str]] = {}
    current = None
    for line in text.splitlines():
        if re.match(r"^[a-z]+:  ", line):
            current = line.split(":")[0]
            sections[current] = []
        elif current and line.startswith("  "):
            sections[current].append(line)
    return sections


def test_config_show_lists_every_setting_with_its_value_and_doc(capsys):
    code, out, _ = _show(capsys)
    assert code == 0
    listed = _sections_of(out)
    defaults = RunConfig()
    assert list(listed) == [f.name for f in dataclasses.fields(RunConfig)]
    for section in dataclasses.fields(RunConfig):
        docs = config_command.attribute_docs(type(getattr(defaults, section.name)))
        lines = listed[section.name]
        fields = dataclasses.fields(getattr(defaults, section.name))
        assert len(lines) == len(fields)
        for f, line in zip(fields, lines, strict=True):
            assert docs[f.name].strip(), f"{section.name}.{f.name} has no doc"
            value = config_command.format_value(config_command._plain(getattr(getattr(defaults, section.name), f.name)))
            m = re.match(rf"^    {re.escape(f.name)} +{re.escape(value)} +(\S.*)$", line)
            assert m, line
            assert m.group(1) == config_command.first_sentence(docs[f.name])
    assert "0 differ from the defaults" in out.splitlines()[0]


def test_config_show_json_has_every_field_with_a_doc(capsys):
    code, out, _ = _show(capsys, "--json")
    assert code == 0
    data = json.loads(out)
    assert data["source"] is None and data["changed"] == [] and data["overrides"] == []
    defaults = RunConfig()
    for section in dataclasses.fields(RunConfig):
        sec = data["sections"][section.name]
        assert sec["doc"].strip()
        assert list(sec["settings"]) == [f.name for f in dataclasses.fields(getattr(defaults, section.name))]
        for name, s in sec["settings"].items():
            assert s["doc"].strip() and s["changed"] is False and s["value"] == s["default"]
            assert s["value"] == config_command._plain(getattr(getattr(defaults, section.name), name))


def test_config_show_marks_a_yaml_value_and_a_set_override(tmp_path, capsys):
    path = tmp_path / "c.yaml"
    path.write_text("agent:\n  lr: 0.001\nnetwork:\n  value_hidden_dims: [64, 64]\n")
    code, out, _ = _show(capsys, str(path), "--set", "train.steps=7", "--set", "online.method=hiql")
    assert code == 0
    lines = _sections_of(out)
    marked = {(sec, line.split()[1]) for sec, ls in lines.items() for line in ls if line.startswith("  * ")}
    assert marked == {("agent", "lr"), ("network", "value_hidden_dims"), ("train", "steps"), ("online", "method")}
    text = "\n".join(ls for sec in lines.values() for ls in sec)
    assert re.search(r"^  \* lr +0\.001 \(default 0\.0003\) +Adam learning rate", text, re.M)
    assert re.search(r"^  \* value_hidden_dims +\[64, 64\] \(default \[512, 512, 512\]\)", text, re.M)
    assert re.search(r"^  \* steps +7 \(default 500000\) +Number of pretraining", text, re.M)
    assert re.search(r"^    discount +0\.99 +gamma", text, re.M)  # untouched: not marked
    assert out.splitlines()[0].startswith(f"{path} --set train.steps=7 --set online.method=hiql: ")
    assert "4 differ from the defaults" in out.splitlines()[0]
    code, out, _ = _show(capsys, str(path), "--set", "train.steps=7", "--json")
    data = json.loads(out)
    assert data["source"] == str(path) and data["overrides"] == ["train.steps=7"]
    assert data["changed"] == ["network.value_hidden_dims", "agent.lr", "train.steps"]
    assert data["sections"]["agent"]["settings"]["lr"] == {**data["sections"]["agent"]["settings"]["lr"],
                                                          "value": 0.001, "default": 3e-4, "changed": True}
    assert data["sections"]["network"]["settings"]["value_hidden_dims"]["value"] == [64, 64]
    cfg = load_config(path, ["train.steps=7"])
    assert data["sections"]["train"]["settings"]["steps"]["value"] == cfg.train.steps


def test_config_show_reads_a_run_folders_config(tmp_path, capsys):
    from vision_mscp.config import save_config

    save_config(load_config(None, ["train.seed=3"]), tmp_path / "config.yaml")
    code, out, _ = _show(capsys, str(tmp_path), "--json")
    assert code == 0 and json.loads(out)["changed"] == ["train.seed"]
    code, _, err = _show(capsys, str(tmp_path / "nothing"))
    assert code == 1 and "config file not found" in err


@pytest.mark.parametrize("case", ["yaml", "set"])
def test_config_show_an_unknown_key_is_the_loaders_one_line_error(tmp_path, capsys, case):
    path = tmp_path / "bad.yaml"
    path.write_text("agent:\n  lrr: 0.1\n" if case == "yaml" else "agent:\n  lr: 0.1\n")
    overrides = [] if case == "yaml" else ["agent.lrr=0.1"]
    with pytest.raises(UserError) as expected:
        load_config(path, overrides)
    code, out, err = _show(capsys, str(path), *[x for o in overrides for x in ("--set", o)])
    assert code == 1 and out == ""
    assert err == f"error: {expected.value}\n" and err.count("\n") == 1 and "lrr" in err


def test_config_without_an_action_prints_its_help(capsys):
    assert vision_cli.main(["config"]) == 2
    assert "show" in capsys.readouterr().out


def test_first_sentence():
    assert config_command.first_sentence("Dataset directory. Empty means\n  unset.") == "Dataset directory."
    assert config_command.first_sentence("Not in the paper: Eq. 5's target (see x. Y) goes. Then") == (
        "Not in the paper: Eq. 5's target (see x. Y) goes.")
    assert config_command.first_sentence('A "b. C" d') == 'A "b. C" d'


# ----------------------------------------------------------------------------- progress off a terminal


class FakePhase:
    """A Phase that does nothing but count; its log and evaluation texts name the unit."""

    def __init__(self) -> None:
        self.units = 0

    def step(self) -> None:
        self.units += 1

    def log(self, seconds: float) -> str:
        return f"loss={self.units}"

    def evaluate(self) -> str:
        return f"success={self.units}"

    def checkpoint(self, elapsed: float) -> None:
        pass

    def stop_signal(self, stop, last_unit: bool) -> int:
        return 0

    def out_of_time(self, elapsed: float) -> bool:
        return False


LINE = re.compile(r"^fake: (\d+)/(\d+) step \((\d+)%\), [0-9.e+]+ step/s, \d+:\d\d elapsed(, \d+:\d\d left)?(; .*)?$")


def _loop(progress: bool, every: float, unit_size: int = 1, done: int = 0):
    phase = FakePhase()
    result = run_loop(phase, LoopSchedule(log_every=2 * unit_size, checkpoint_every=100, eval_every=3 * unit_size,
                                          unit_size=unit_size),
                      what="fake", desc="fake", done=done, end=5, total=5, progress=progress, progress_every=every)
    return phase, result


def test_progress_lines_on_stderr_when_it_is_no_terminal(capsys):
    phase, result = _loop(progress=True, every=0.0)
    out, err = capsys.readouterr()
    assert out == "" and result.done == 5 and phase.units == 5
    lines = err.splitlines()
    assert len(lines) == 5 and all(LINE.match(line) for line in lines), lines
    assert [LINE.match(line).group(1, 2, 3) for line in lines] == [
        ("1", "5", "20"), ("2", "5", "40"), ("3", "5", "60"), ("4", "5", "80"), ("5", "5", "100")]
    # the postfix the bar would show: the last log row's text, or the last evaluation's
    assert [LINE.match(line).group(5) for line in lines] == [None, "; loss=2", "; success=3", "; loss=4", "; loss=5"]


def test_progress_lines_count_the_phases_units_from_where_it_resumed(capsys):
    _loop(progress=True, every=0.0, unit_size=8, done=2)
    lines = capsys.readouterr().err.splitlines()
    assert [LINE.match(line).group(1, 2) for line in lines] == [("24", "40"), ("32", "40"), ("40", "40")]


def test_progress_lines_wait_for_their_period(capsys):
    _loop(progress=True, every=3600.0)
    assert capsys.readouterr().err == ""


def test_no_progress_lines_when_quiet(capsys):
    _loop(progress=False, every=0.0)
    assert capsys.readouterr() == ("", "")


class FakeTerminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_no_progress_lines_on_a_terminal_where_the_bar_shows(monkeypatch):
    term = FakeTerminal()
    monkeypatch.setattr(sys, "stderr", term)
    _loop(progress=True, every=0.0)
    text = term.getvalue()
    assert "fake:" in text and "5/5" in text  # tqdm's bar
    assert not any(LINE.match(line) for line in re.split(r"[\r\n]", text))


def test_the_online_help_lists_every_method_preset():
    from vision_mscp.agents.presets import PRESETS

    text = " ".join(_help(["online"]).split())
    assert f"Methods (online.method): {', '.join(PRESETS)}." in text
