"""Typed config: strict YAML loading, --set overrides, save/load round trip, device resolution."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch
import yaml

import vision_mscp.runtime as runtime_module
from vision_mscp.config import RunConfig, config_to_dict, load_config, parse_override, save_config
from vision_mscp.errors import UserError
from vision_mscp.runtime import (
    cpu_has_native_bf16,
    cpu_model,
    machine_summary,
    resolve_device,
    seed_everything,
    set_cpu_threads,
)

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "c.yaml"
    p.write_text(text)
    return p


def test_defaults_are_the_paper_scale_procgen_settings():
    cfg = load_config(None)
    assert cfg.agent.slow_horizon == 3 and cfg.agent.expectile == 0.7 and cfg.agent.beta == 1.0
    assert cfg.agent.discount == 0.99 and cfg.network.latent_dim == 10 and cfg.agent.lr == 3e-4
    assert cfg.network.pixel_encoder == "impala" and cfg.network.value_num_heads == 2


def test_every_field_is_documented():
    import ast
    import inspect

    import vision_mscp.config as config_module

    tree = ast.parse(inspect.getsource(config_module))
    classes = {n.name: n for n in tree.body if isinstance(n, ast.ClassDef)}
    sections = [RunConfig] + [type(getattr(RunConfig(), f.name)) for f in dataclasses.fields(RunConfig)]
    for cls in sections:
        body = classes[cls.__name__].body
        for f in dataclasses.fields(cls):
            i = next(i for i, n in enumerate(body) if isinstance(n, ast.AnnAssign) and n.target.id == f.name)
            doc = body[i + 1] if i + 1 < len(body) else None
            assert isinstance(doc, ast.Expr) and isinstance(doc.value, ast.Constant) and doc.value.value.strip(), (
                f"{cls.__name__}.{f.name} has no docstring"
            )


@pytest.mark.parametrize("name", ["procgen_maze_500.yaml", "procgen_maze_1000.yaml"])
def test_paper_scale_configs_hold_table_6(name):
    paper = load_config(CONFIGS / name)
    assert paper.agent.slow_horizon == 3 and paper.agent.expectile == 0.7 and paper.agent.fast_coef == 3.0
    assert paper.train.batch_size == 256 and paper.train.steps == 500_000 and paper.agent.lr == 3e-4
    assert paper.network.pixel_encoder == "impala" and paper.network.latent_dim == 10


def test_every_shipped_config_loads():
    for path in sorted(CONFIGS.glob("*.yaml")):
        load_config(path).validate()
    state = load_config(CONFIGS / "pointmaze_state.yaml")
    assert state.data.observations == "state" and state.agent.slow_horizon == 25


def test_every_shipped_experiment_loads_with_its_overrides():
    from vision_mscp.experiments import load_experiment

    names = {}
    for path in sorted((CONFIGS / "experiments").glob("*.yaml")):
        exp = load_experiment(path)
        load_config(exp.pretrain_config, list(exp.pretrain_set)).validate()
        online = load_config(exp.online_config, list(exp.online_set))
        online.validate()
        names[exp.name] = online.online.env_id
    assert names["pointmaze_state"] == "vision_mscp/PointMaze-Medium-v0"
    assert names["pointmaze_state_large"] == "vision_mscp/PointMaze-Large-v0"


def test_shipped_configs_load_and_have_expected_values():
    tiny = load_config(CONFIGS / "tiny_cpu.yaml")
    assert tiny.network.pixel_encoder == "impala_small" and tiny.train.batch_size <= 32
    assert tiny.train.device == "cpu" and tiny.train.steps < 10_000


def test_unknown_top_level_key_is_named(tmp_path):
    p = write(tmp_path, "agnet:\n  lr: 0.1\n")
    with pytest.raises(UserError, match=r"unknown key 'agnet'") as e:
        load_config(p)
    assert str(p) in str(e.value)


def test_unknown_nested_key_is_named_with_its_dotted_path(tmp_path):
    p = write(tmp_path, "network:\n  latent_dim: 8\n  encodr: impala\n")
    with pytest.raises(UserError, match=r"unknown key 'network\.encodr'"):
        load_config(p)


def test_yaml_values_are_type_checked_and_converted(tmp_path):
    p = write(tmp_path, "agent:\n  lr: 3e-4\n  slow_horizon: 5\ntrain:\n  steps: 1e3\n  amp: false\n"
                        "network:\n  value_hidden_dims: [64, 32]\n")
    cfg = load_config(p)
    assert cfg.agent.lr == pytest.approx(3e-4) and isinstance(cfg.agent.lr, float)  # PyYAML reads 3e-4 as str
    assert cfg.train.steps == 1000 and isinstance(cfg.train.steps, int)
    assert cfg.network.value_hidden_dims == (64, 32) and cfg.train.amp is False
    bad = write(tmp_path, "agent:\n  discount: fast\n")
    with pytest.raises(UserError, match=r"agent\.discount must be a number"):
        load_config(bad)
    with pytest.raises(UserError, match=r"train\.amp must be true or false"):
        load_config(write(tmp_path, "train:\n  amp: 1\n"))
    with pytest.raises(UserError, match=r"network\.pixel_encoder must be one of"):
        load_config(write(tmp_path, "network:\n  pixel_encoder: resnet\n"))
    with pytest.raises(UserError, match=r"agent must be a mapping"):
        load_config(write(tmp_path, "agent: 3\n"))


def test_invalid_settings_are_rejected_with_the_key():
    with pytest.raises(UserError, match=r"agent\.expectile must be in \(0, 1\)"):
        load_config(None, ["agent.expectile=1.5"])
    with pytest.raises(UserError, match=r"data\.p_current \+ data\.p_future \+ data\.p_random must be 1"):
        load_config(None, ["data.p_random=0.5"])


def test_set_overrides_convert_to_the_field_type():
    cfg = load_config(None, [
        "agent.lr=1e-3", "train.steps=2_000", "train.amp=false", "network.value_hidden_dims=64,64",
        "network.scp_hidden_dims=[32]", "data.path=123", "network.mlp_encoder_dims=", "train.device=cpu",
    ])
    assert cfg.agent.lr == 1e-3 and cfg.train.steps == 2000 and cfg.train.amp is False
    assert cfg.network.value_hidden_dims == (64, 64) and cfg.network.scp_hidden_dims == (32,)
    assert cfg.data.path == "123"  # strings stay strings
    assert cfg.network.mlp_encoder_dims == () and cfg.train.device == "cpu"
    assert parse_override("agent.beta=2") == ("agent.beta", 2.0)


def test_set_overrides_apply_on_top_of_the_file(tmp_path):
    p = write(tmp_path, "agent:\n  lr: 0.01\n  beta: 3.0\n")
    cfg = load_config(p, ["agent.lr=0.5"])
    assert cfg.agent.lr == 0.5 and cfg.agent.beta == 3.0


@pytest.mark.parametrize(
    ("item", "pattern"),
    [
        ("agent.lrr=1", r"unknown key 'agent\.lrr'"),
        ("agnet.lr=1", r"unknown key 'agnet'"),
        ("agent=1", r"'agent' is a section"),
        ("agent.lr", r"expected key=value"),
        ("train.steps=many", r"train\.steps must be an integer"),
        ("train.steps=2.5", r"train\.steps must be an integer"),
        ("network.value_hidden_dims=64,x", r"value_hidden_dims\[1\] must be an integer"),
    ],
)
def test_bad_overrides_are_errors_naming_the_key(item, pattern):
    with pytest.raises(UserError, match=pattern):
        load_config(None, [item])


def test_save_load_round_trip(tmp_path):
    cfg = load_config(None, ["agent.lr=1e-5", "network.value_hidden_dims=8,8", "data.path=/x/y", "train.amp=false"])
    out = tmp_path / "run" / "config.yaml"
    save_config(cfg, out)
    assert out.exists() and not list(out.parent.glob(".tmp-*"))
    again = load_config(out)
    assert again == cfg
    assert yaml.safe_load(out.read_text()) == config_to_dict(cfg)


def test_missing_and_malformed_files_are_user_errors(tmp_path):
    with pytest.raises(UserError, match="not found"):
        load_config(tmp_path / "nope.yaml")
    with pytest.raises(UserError, match="invalid YAML"):
        load_config(write(tmp_path, "agent: [\n"))
    assert load_config(write(tmp_path, "")) == RunConfig()


def test_resolve_device(monkeypatch):
    assert resolve_device("cpu") == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu")
    with pytest.raises(UserError, match="no CUDA device"):
        resolve_device("cuda")
    with pytest.raises(UserError, match="unknown device"):
        resolve_device("tpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == torch.device("cuda")


def test_train_threads_sets_torchs_threads_and_0_leaves_them():
    before = torch.get_num_threads()
    try:
        set_cpu_threads(0)
        assert torch.get_num_threads() == before
        set_cpu_threads(1)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
    with pytest.raises(UserError, match=r"train\.threads must be >= 0"):
        load_config(None, ["train.threads=-1"])
    assert load_config(CONFIGS / "procgen_maze_cpu.yaml").train.threads == 1  # the CPU recipe's one thread


def test_seed_everything_makes_torch_draws_repeat():
    seed_everything(3)
    a = torch.rand(3)
    seed_everything(3)
    torch.testing.assert_close(torch.rand(3), a)


def test_frame_symmetries_are_refused_on_state_observations():
    with pytest.raises(UserError, match=r"data\.augment=d4 turns frames: it needs data\.observations=frames"):
        load_config(None, ["data.augment=d4", "data.observations=state"])


@pytest.mark.parametrize(("flags", "native"), [("fpu sse avx2", False), ("fpu avx512f avx512_bf16", True),
                                                ("fpu amx_bf16 amx_tile", True)])
def test_the_machine_summary_reads_the_cpu_model_and_its_bf16_from_cpuinfo(monkeypatch, flags, native):
    info = f"processor\t: 0\nmodel name\t: AMD EPYC 9999 Test\nflags\t\t: {flags}\n\nprocessor\t: 1\n"
    monkeypatch.setattr(runtime_module, "read_cpuinfo", lambda: info)
    assert cpu_model() == "AMD EPYC 9999 Test"
    assert cpu_has_native_bf16() is native
    summary = machine_summary()
    assert summary.startswith("AMD EPYC 9999 Test, ")
    assert ("no native bf16" in summary) is not native and f"torch {torch.__version__}" in summary
