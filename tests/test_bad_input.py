"""Bad input, as a careless or hostile user gives it: broken files made here, each case run through the
command line. Every case must exit non-zero with one line that names the file at fault, and leave every
file that existed before it byte-identical (sha256 before and after), with nothing new beside them."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from synthetic import index_frames, smooth_frames, write_image_folder, write_video

from data_tools.cli import main as data_tools_main
from data_tools.collect import CollectConfig, collect
from vision_mscp.cli import main as vision_mscp_main
from vision_mscp.config import load_config
from vision_mscp.data import write_dataset
from vision_mscp.training.pretrain import pretrain

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "network.pixel_encoder=impala_small", "network.encoder_proj_dim=16", "network.value_hidden_dims=[16]",
    "network.scp_hidden_dims=[16]", "network.goal_rep_mlp_dims=[16]", "network.policy_hidden_dims=[16]",
    "train.batch_size=8", "train.device=cpu", "train.log_every=2", "train.checkpoint_every=2",
]

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def digests(root: Path) -> dict[str, str]:
    """sha256 of every file under ``root`` (links by their target), keyed by relative path."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        if p.is_symlink():
            out[rel] = "link -> " + os.readlink(p)
        elif p.is_file():
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
        elif p.is_dir():
            out[rel] = "folder"
    return out


def _edit_info(ds: Path, edit) -> None:
    path = ds / "meta/info.json"
    info = json.loads(path.read_text())
    edit(info)
    path.write_text(json.dumps(info))


class Payload:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return exec, (f"open({str(self.marker)!r}, 'w').write('ran')",)


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    """A workspace of good and broken recordings, datasets and runs; built once, never changed by a case."""
    w = tmp_path_factory.mktemp("corpus")
    rng = np.random.default_rng(0)
    rec = w / "rec"
    rec.mkdir()
    write_video(rec / "good.mp4", smooth_frames(8), fps=10)
    (w / "corrupt.mp4").write_bytes(rng.integers(0, 255, 4000, dtype=np.uint8).tobytes())
    (w / "empty.mp4").write_bytes(b"")
    full = write_video(w / "full.avi", smooth_frames(40), fourcc="MJPG")
    (w / "truncated.avi").write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    imgs = write_image_folder(w / "imgs", smooth_frames(3, 16, 16))
    (imgs / "notes.txt").write_text("not a frame")
    badpng = write_image_folder(w / "badpng", smooth_frames(3, 16, 16))
    (badpng / "frame_1.png").write_bytes(b"\x89PNG garbage")
    (w / "nothing").mkdir()
    np.save(w / "zero.npy", np.zeros((0, 8, 8, 3), np.uint8))
    unit = np.full((4, 8, 8, 3), 0.5, np.float32)
    nan = unit.copy()
    nan[2, 1, 1, 1] = np.nan
    np.save(w / "nan.npy", nan)
    inf = unit.copy()
    inf[1, 0, 0, 0] = np.inf
    np.save(w / "inf.npy", inf)
    neg = np.full((3, 8, 8, 3), 9, np.int16)
    neg[2, 0, 0, 2] = -1
    np.save(w / "neg.npy", neg)
    np.savez(w / "dash.npz", observations=index_frames(4), **{"agent-xy": np.zeros((4, 2), np.float32)})
    np.save(w / "a.npy", index_frames(6))
    links = w / "links"
    links.mkdir()
    write_video(links / "ok.mp4", smooth_frames(6), fps=10)
    (links / "dangling.mp4").symlink_to(w / "nowhere.mp4")
    (links / "loop.mp4").symlink_to(links / "loop.mp4")
    (w / "report.pdf").write_bytes(b"%PDF precious")
    (w / "mydocs").mkdir()
    (w / "mydocs" / "thesis.txt").write_text("four years")

    # datasets: a sound one, and broken copies of it
    ds = w / "ds"
    write_dataset(ds, [index_frames(5), index_frames(4, start=5)],
                  sidecars=[{"agent_xy": np.zeros((5, 2), np.float32)}, {"agent_xy": np.ones((4, 2), np.float32)}])
    flipped = Path(shutil.copytree(ds, w / "ds_flipped"))
    raw = bytearray((flipped / "frames.npy").read_bytes())
    raw[-2] ^= 0x04
    (flipped / "frames.npy").write_bytes(bytes(raw))
    nofiles = Path(shutil.copytree(ds, w / "ds_nofiles"))
    _edit_info(nofiles, lambda i: i.update(files={}))
    evil = Path(shutil.copytree(ds, w / "ds_evil_sidecar"))
    np.save(w / "secret.npy", np.arange(9))
    _edit_info(evil, lambda i: i["sidecar"].update({str(w / "secret"): {"shape": [], "dtype": "<i8"}}))
    onech = Path(shutil.copytree(ds, w / "ds_1channel"))
    _edit_info(onech, lambda i: i.update(channels=1))
    one_frame = w / "ds_one_frame"
    write_dataset(one_frame, [index_frames(1), index_frames(1, start=1)])
    (w / "out_dir.npz").mkdir()

    # a pretraining run and broken model files
    maze = w / "maze"
    collect(CollectConfig(env="vision_mscp/ProcgenMaze-v0", levels=2, episodes=2, max_steps=20, frame_size=16,
                          distribution="small"), maze, fmt="dataset", progress=False)
    pre = w / "pre"
    pretrain(load_config(ROOT / "configs/tiny_cpu.yaml", [*TINY, f"data.path={maze}", "train.steps=2"]), pre,
             progress=False)
    for name, content in (("random", rng.integers(0, 255, 3000, dtype=np.uint8).tobytes()),
                          ("text", b"not a model\n" * 40), ("truncated", (pre / "model.pt").read_bytes()[:900])):
        bad = Path(shutil.copytree(pre, w / f"pre_{name}"))
        (bad / "model.pt").write_bytes(content)
    payload = Path(shutil.copytree(pre, w / "pre_payload"))
    blob = torch.load(pre / "model.pt", weights_only=True)
    blob["agent"] = {"w": Payload(w.parent / "PAYLOAD_RAN")}
    torch.save(blob, payload / "model.pt")
    (w / "mine").mkdir()
    (w / "mine" / "data").mkdir()
    (w / "mine" / "data" / "notes.md").write_text("mine")
    exp = w / "exp.yaml"
    exp.write_text(json.dumps({"dataset": {"path": str(ds)}, "pretrain": {"config": str(ROOT / "configs/tiny_cpu.yaml")},
                               "online": {"config": str(ROOT / "configs/online_procgen_maze_cpu.yaml")},
                               "methods": ["mscp"]}))
    return w


def _cases(w: Path) -> list[tuple[str, str, list[str], str]]:
    """(id, command line, argv, the file the one line must name)."""
    size8 = ["--size", "8"]
    ingest = [
        ("corrupt video", ["ingest", w / "corrupt.mp4", "--out", w / "new"], w / "corrupt.mp4"),
        ("empty video", ["ingest", w / "empty.mp4", "--out", w / "new"], w / "empty.mp4"),
        ("truncated video", ["ingest", w / "truncated.avi", "--out", w / "new"], w / "truncated.avi"),
        ("text file in an image folder", ["ingest", w / "imgs", "--out", w / "new"], w / "imgs" / "notes.txt"),
        ("unreadable png", ["ingest", w / "badpng", "--out", w / "new"], w / "badpng" / "frame_1.png"),
        ("empty folder", ["ingest", w / "nothing", "--out", w / "new"], w / "nothing"),
        ("zero-frame array", ["ingest", w / "zero.npy", "--out", w / "new", *size8], w / "zero.npy"),
        ("NaN pixel", ["ingest", w / "nan.npy", "--out", w / "new", *size8], w / "nan.npy"),
        ("Inf pixel", ["ingest", w / "inf.npy", "--out", w / "new", *size8], w / "inf.npy"),
        ("negative pixel", ["ingest", w / "neg.npy", "--out", w / "new", *size8], w / "neg.npy"),
        ("npz key with a dash", ["ingest", w / "dash.npz", "--out", w / "new", *size8], w / "dash.npz"),
        ("dangling link in a folder", ["ingest", w / "links", "--out", w / "new"], w / "links" / "dangling.mp4"),
        ("output is a plain file", ["ingest", w / "a.npy", "--out", w / "report.pdf", "--overwrite", *size8],
         w / "report.pdf"),
        ("overwrite a folder that is no dataset", ["ingest", w / "a.npy", "--out", w / "mydocs", "--overwrite",
                                                   *size8], w / "mydocs"),
        ("overwrite the source folder", ["ingest", w / "rec", "--out", w / "rec", "--overwrite"], w / "rec"),
        ("output inside a source", ["ingest", w / "rec", "--out", w / "rec" / "ds"], w / "rec" / "ds"),
        ("append the dataset to itself", ["ingest", w / "ds" / "frames.npy", "--out", w / "ds", "--append", *size8],
         w / "ds" / "frames.npy"),
        ("existing dataset without --overwrite", ["ingest", w / "a.npy", "--out", w / "ds", *size8], w / "ds"),
        ("inspect: a flipped byte", ["inspect", w / "ds_flipped"], w / "ds_flipped" / "frames.npy"),
        ("export: a flipped byte", ["export", w / "ds_flipped", "--out", w / "x.npz"], w / "ds_flipped" / "frames.npy"),
        ("check: no files listed", ["check", w / "ds_nofiles"], w / "ds_nofiles"),
        ("inspect: no files listed", ["inspect", w / "ds_nofiles"], w / "ds_nofiles" / "meta/info.json"),
        ("export: an absolute sidecar name", ["export", w / "ds_evil_sidecar", "--out", w / "x.npz",
                                              "--with-sidecar"], w / "ds_evil_sidecar" / "meta/info.json"),
        ("inspect: channels disagree", ["inspect", w / "ds_1channel"], w / "ds_1channel" / "frames.npy"),
        ("export onto a folder", ["export", w / "ds", "--out", w / "out_dir.npz"], w / "out_dir.npz"),
    ]
    cfg = ["--config", str(ROOT / "configs/tiny_cpu.yaml"), "-q", "--set", "train.steps=1", "--set", "train.device=cpu"]
    vision = [
        ("pretrain --out a file", ["pretrain", *cfg, "--dataset", w / "maze", "--out", w / "report.pdf"],
         w / "report.pdf"),
        ("pretrain on one-frame episodes", ["pretrain", *cfg, "--dataset", w / "ds_one_frame", "--out", w / "run"],
         w / "ds_one_frame"),
        ("pretrain with a NaN learning rate", ["pretrain", *cfg, "--dataset", w / "maze", "--out", w / "run", "--set",
                                               "agent.lr=nan"], "agent.lr=nan"),
        ("pretrain on a corrupt dataset", ["pretrain", *cfg, "--dataset", w / "ds_flipped", "--out", w / "run"],
         w / "ds_flipped" / "frames.npy"),
        ("eval-pretrain: random bytes", ["eval-pretrain", "--run", w / "pre_random"], w / "pre_random" / "model.pt"),
        ("eval-pretrain: text", ["eval-pretrain", "--run", w / "pre_text"], w / "pre_text" / "model.pt"),
        ("eval-pretrain: truncated", ["eval-pretrain", "--run", w / "pre_truncated"], w / "pre_truncated" / "model.pt"),
        ("eval-pretrain: a pickle payload", ["eval-pretrain", "--run", w / "pre_payload"],
         w / "pre_payload" / "model.pt"),
        ("online --pretrained a payload", ["online", "--config", str(ROOT / "configs/online_procgen_maze_cpu.yaml"),
                                           "--pretrained", w / "pre_payload", "--out", w / "run", "-q"],
         w / "pre_payload" / "model.pt"),
        ("online with a NaN learning rate", ["online", "--config", str(ROOT / "configs/online_procgen_maze_cpu.yaml"),
                                            "--pretrained", w / "pre", "--out", w / "run", "-q", "--set",
                                            "agent.lr=nan"], "agent.lr=nan"),
        ("online with an infinite fast coefficient", ["online", "--config",
                                                      str(ROOT / "configs/online_procgen_maze_cpu.yaml"), "--pretrained",
                                                      w / "pre", "--out", w / "run", "-q", "--set",
                                                      "agent.fast_coef=inf"], "agent.fast_coef"),
        ("experiment --out a folder of someone's", ["experiment", w / "exp.yaml", "--seeds", "1", "--out", w / "mine",
                                                    "-q"], w / "mine"),
    ]
    return ([(name, "data-tools", [str(a) for a in argv], str(f)) for name, argv, f in ingest]
            + [(name, "vision-mscp", [str(a) for a in argv], str(f)) for name, argv, f in vision])


CASE_IDS = [c[0] for c in _cases(Path("/w"))]


@pytest.mark.parametrize("case", CASE_IDS)
def test_bad_input_is_one_line_naming_the_file_and_changes_nothing(corpus, capsys, case):
    name, tool, argv, named = next(c for c in _cases(corpus) if c[0] == case)
    before = digests(corpus)
    capsys.readouterr()
    rc = (data_tools_main if tool == "data-tools" else vision_mscp_main)(argv)
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    if tool == "data-tools" and argv[0] == "check":  # check reports on stdout: every problem, one line each
        lines = [ln for ln in captured.out.strip().splitlines() if not ln.startswith("  ")]
        assert rc == 1 and len(lines) == 1 and "CORRUPT" in lines[0], lines
        assert named in captured.out
    else:
        assert rc != 0, (rc, captured)
        assert len(lines) == 1 and lines[0].startswith("error: "), lines
        assert named in lines[0], lines[0]
        assert "Errno" not in lines[0] and "Traceback" not in captured.err
    assert digests(corpus) == before, "a file that existed before was changed, or a new one left behind"
    assert not (corpus.parent / "PAYLOAD_RAN").exists()


@pytest.mark.parametrize("argv, flag", [
    (["ingest", "A", "--out", "B", "--fps", "nan"], "--fps"),
    (["ingest", "A", "--out", "B", "--source-fps", "inf"], "--source-fps"),
    (["ingest", "A", "--out", "B", "--size", "20000"], "--size"),
])
def test_flags_that_are_not_finite_or_too_large_are_refused_by_the_parser(tmp_path, capsys, argv, flag):
    with pytest.raises(SystemExit) as stop:
        data_tools_main(argv)
    assert stop.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: data-tools ingest: ") and flag in lines[0], lines


def test_pretraining_onto_a_full_disk_is_one_line_and_resumes_from_the_last_checkpoint(corpus, tmp_path, capsys,
                                                                                        monkeypatch):
    from collections import namedtuple

    from vision_mscp.training import checkpoint as checkpoint_mod
    from vision_mscp.training.checkpoint import list_checkpoints

    real_save, calls = torch.save, []

    def save_until_full(obj, f, *a, **k):
        calls.append(f)
        if len(calls) >= 2:  # the first checkpoint is written, the next write finds the disk full
            raise RuntimeError("[enforce fail at inline_container.cc:603] . PytorchStreamWriter failed writing file "
                               "data/0: file write failed")
        return real_save(obj, f, *a, **k)

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(checkpoint_mod.torch, "save", save_until_full)
    monkeypatch.setattr(checkpoint_mod.shutil, "disk_usage", lambda p: usage(1 << 30, (1 << 30) - 4096, 4096))
    run = tmp_path / "run"
    argv = ["pretrain", "--config", str(ROOT / "configs/tiny_cpu.yaml"), "--dataset", str(corpus / "maze"),
            "--out", str(run), "-q", *[x for kv in [*TINY, "train.steps=4"] for x in ("--set", kv)]]
    assert vision_mscp_main(argv) == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "step_00000004.pt: no space left on the device" in lines[0], lines
    assert "--resume" in lines[0]
    assert [s for s, _ in list_checkpoints(run)] == [2]
    assert not [p for p in (run / "checkpoints").iterdir() if p.name.startswith(".tmp-")]
    monkeypatch.setattr(checkpoint_mod.torch, "save", real_save)
    assert vision_mscp_main([*argv, "--resume"]) == 0
    assert json.loads((run / "summary.json").read_text())["finished"]


def test_online_onto_a_full_disk_is_one_line_and_resumes_from_the_last_checkpoint(corpus, tmp_path, capsys,
                                                                                   monkeypatch):
    from collections import namedtuple

    from vision_mscp.training import checkpoint as checkpoint_mod
    from vision_mscp.training.checkpoint import list_checkpoints

    real_save, calls = torch.save, []

    def save_until_full(obj, f, *a, **k):
        calls.append(f)
        if len(calls) >= 2:  # the first checkpoint is written, the next write finds the disk full
            raise RuntimeError("PytorchStreamWriter failed writing file data/0: file write failed")
        return real_save(obj, f, *a, **k)

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(checkpoint_mod.torch, "save", save_until_full)
    monkeypatch.setattr(checkpoint_mod.shutil, "disk_usage", lambda p: usage(1 << 30, (1 << 30) - 4096, 4096))
    run = tmp_path / "online"
    sets = ["online.num_levels=2", "online.num_envs=2", "online.env_steps=32", "online.warmup_steps=4",
            "online.batch_size=8", "online.update_ratio=1", "online.eval_every=0", "online.eval_episodes=2",
            "online.eval_num_envs=2", "online.log_every=16", "online.checkpoint_every=16", "online.max_episode_steps=8"]
    argv = ["online", "--config", str(ROOT / "configs/online_procgen_maze_cpu.yaml"), "--pretrained",
            str(corpus / "pre"), "--out", str(run), "-q", *[x for kv in sets for x in ("--set", kv)]]
    assert vision_mscp_main(argv) == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "no space left on the device" in lines[0], lines
    assert f"vision-mscp online --out {run} --resume" in lines[0]
    assert len(list_checkpoints(run)) == 1
    assert not [p for p in (run / "checkpoints").iterdir() if p.name.startswith(".tmp-")]
    monkeypatch.setattr(checkpoint_mod.torch, "save", real_save)
    assert vision_mscp_main(["online", "--out", str(run), "--resume", "-q"]) == 0
    assert json.loads((run / "summary.json").read_text())["finished"]
