"""data-tools ingest: every source type, frame processing, bad input, atomicity, the other commands."""

from __future__ import annotations

import errno
import json
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from synthetic import expect_data_tools_error as expect_cli_error
from synthetic import (
    frame_index,
    index_frames,
    psnr,
    smooth_frames,
    tree_bytes,
    write_image_folder,
    write_video,
)
from synthetic import run_data_tools as run_cli

from data_tools import ingest as ingest_mod
from data_tools.frames import VideoFrameFitter, to_rgb
from data_tools.ingest import ingest
from data_tools.readers import _iter_video, natural_key
from data_tools.sources import BadSourceError, DecodeOptions, SourceMeta
from vision_mscp.data import open_dataset
from vision_mscp.data.writer import NpyAppender
from vision_mscp.errors import UserError


def read_frames_rgb(path) -> np.ndarray:
    """Every frame of one video file, RGB uint8 at native size and upright."""
    meta, upright = SourceMeta(), VideoFrameFitter(None)
    frames = [to_rgb(f) if isinstance(f, np.ndarray) else upright(f) for f in _iter_video(Path(path), meta)]
    if not frames:
        raise BadSourceError(f"{path}: the recording has zero frames")
    return np.stack(frames)


# ---------------------------------------------------------------- round trips, per source type


def test_png_folder_round_trip_is_exact(tmp_path):
    frames = np.random.default_rng(0).integers(0, 255, (12, 64, 64, 3), dtype=np.uint8)
    write_image_folder(tmp_path / "rec" / "ep0", frames)
    assert run_cli("ingest", tmp_path / "rec", "--out", tmp_path / "ds", "-q") == 0
    ds = open_dataset(tmp_path / "ds")
    np.testing.assert_array_equal(ds.frames[:], frames)
    assert ds.num_episodes == 1


@pytest.mark.parametrize("ext", ["bmp", "webp", "jpg"])
def test_other_image_formats(tmp_path, ext):
    frames = smooth_frames(5)
    write_image_folder(tmp_path / "rec", frames, ext=ext)
    ds = open_dataset(ingest([tmp_path / "rec"], tmp_path / "ds", progress=False).out)
    assert psnr(ds.frames[:], frames) >= (30 if ext == "jpg" else 60)


def test_natural_order(tmp_path):
    folder = tmp_path / "rec"
    folder.mkdir()
    order = [0, 1, 2, 10, 11, 20, 100]
    frames = index_frames(len(order), size=16)
    for rank, i in enumerate(order):  # written in lexical-unfriendly names
        cv2.imwrite(str(folder / f"frame_{i}.png"), frames[rank][..., ::-1])
    assert sorted(["frame_10.png", "frame_2.png", "frame_1.png"], key=natural_key) == [
        "frame_1.png", "frame_2.png", "frame_10.png"]
    ds = open_dataset(ingest([folder], tmp_path / "ds", DecodeOptions(size=16), progress=False).out)
    np.testing.assert_array_equal(frame_index(ds.frames[:]), np.arange(len(order)))


@pytest.mark.parametrize(
    "ext,fourcc", [("mp4", "mp4v"), ("avi", "MJPG"), ("webm", "VP80"), ("mkv", "mp4v"), ("mov", "mp4v"), ("gif", None)]
)
def test_video_round_trip_within_codec_loss(tmp_path, ext, fourcc):
    frames = smooth_frames(24)
    path = write_video(tmp_path / f"clip.{ext}", frames, fps=12, fourcc=fourcc or "")
    ds = open_dataset(ingest([path], tmp_path / "ds", progress=False).out)
    assert ds.num_frames == 24 and ds.num_episodes == 1
    assert psnr(ds.frames[:], frames) >= 30.0
    assert ds.fps == pytest.approx(12, rel=0.05)
    src = ds.info["sources"][0]
    assert src["kind"] == "video" and src["frames"] == [0, 24] and len(src["sha256"]) == 64


def _opencv_reference(path, size: int = 64, fit: str = "crop") -> np.ndarray:
    """What ingest made of a video before PyAV: OpenCV's BGR frames through process_frame."""
    from data_tools.frames import process_frame

    cap, out = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG), []
    while True:
        ok, frame = cap.read()
        if not ok:
            return np.stack(out)
        out.append(process_frame(frame, size, fit, bgr=True))


def _exact_area(frames: np.ndarray, size: int, fit: str) -> np.ndarray:
    """The recorded frames, centre-cropped or padded to a square and area-resized in one step."""
    out = []
    for f in frames:
        h, w = f.shape[:2]
        s = min(h, w) if fit == "crop" else max(h, w)
        if fit == "crop":
            f = f[(h - s) // 2 : (h - s) // 2 + s, (w - s) // 2 : (w - s) // 2 + s]
        else:
            f = np.pad(f, (((s - h) // 2, s - h - (s - h) // 2), ((s - w) // 2, s - w - (s - w) // 2), (0, 0)))
        out.append(cv2.resize(np.ascontiguousarray(f), (size, size), interpolation=cv2.INTER_AREA))
    return np.stack(out)


@pytest.mark.parametrize("shape", [(96, 96), (48, 96), (96, 48), (64, 64)])
def test_video_frames_are_as_close_to_the_recording_as_opencv_decoding(tmp_path, shape):
    """The FFmpeg filter graph (crop or pad, area resize, RGB) gives what OpenCV's BGR frames
    through process_frame give, to about a level, and is no further from the recorded frames:
    channels in RGB order, crops centred, bars black."""
    h, w = shape
    frames = smooth_frames(12, h, w, seed=3)
    frames[:, : h // 4, : w // 4] = (230, 20, 20)  # a red corner: a BGR/RGB swap would turn it blue
    path = write_video(tmp_path / "clip.mp4", frames, fps=10)
    for size in (32, 64):
        for fit in ("crop", "pad"):
            ds = open_dataset(ingest([path], tmp_path / f"{fit}{size}", DecodeOptions(size=size, fit=fit),
                                     progress=False).out)
            ref, truth = _opencv_reference(path, size, fit), _exact_area(frames, size, fit)
            assert ds.frames.shape == ref.shape == (12, size, size, 3)
            assert psnr(ds.frames[:], ref) >= 38.0, (fit, size)
            assert psnr(ds.frames[:], truth) >= psnr(ref, truth) - 0.3, (fit, size)
    assert ds.info["sources"][0]["original_size"] == [h, w]


def test_rotated_video_is_turned_upright_like_opencv_does(tmp_path):
    """A phone-style recording: 64x32 pixels stored, with a display matrix of 90 degrees."""
    import av

    frames = smooth_frames(6, 32, 64, seed=1)
    frames[:, :, :16] = 250  # the stored frame's left edge, which is the bottom once upright
    path = tmp_path / "rotated.mp4"
    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=10)
        stream.width, stream.height, stream.pix_fmt = 64, 32, "yuv420p"
        stream.set_display_rotation(90)
        for f in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")))
        container.mux(stream.encode())
    ds = open_dataset(ingest([path], tmp_path / "ds", DecodeOptions(size=32, fit="pad"), progress=False).out)
    ref = _opencv_reference(path, 32, "pad")  # OpenCV applies the display matrix by default
    assert psnr(ds.frames[:], ref) >= 35.0
    rows = ds.frames[0][:, 8:24].mean(axis=(1, 2))  # the upright frame, between the black bars
    assert rows[-6:].mean() > 200 and rows[:6].mean() < 150  # bright along the bottom
    assert read_frames_rgb(path).shape == (6, 64, 32, 3)


@pytest.mark.parametrize("name,codec,pix_fmt", [
    ("h264_with_audio.mp4", "libx264", "yuv420p"),
    ("h264_10bit.mkv", "libx264", "yuv420p10le"),
    ("gray.mkv", "ffv1", "gray"),
    ("rgba.mov", "png", "rgba"),
])
def test_video_codecs_and_pixel_formats(tmp_path, name, codec, pix_fmt):
    """What phones, screen recorders and lab cameras write: H.264 beside an audio stream, 10-bit,
    grayscale, RGBA. Each becomes centre-cropped RGB frames close to the recorded ones."""
    import av

    frames = smooth_frames(8, 48, 64, seed=2)
    path = tmp_path / name
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=10)
        stream.width, stream.height, stream.pix_fmt = 64, 48, pix_fmt
        if "audio" in name:
            container.add_stream("aac", rate=44100)  # listed first by some muxers; never frames
        for f in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24").reformat(format=pix_fmt)))
        container.mux(stream.encode())
    ds = open_dataset(ingest([path], tmp_path / "ds", DecodeOptions(size=32), progress=False).out)
    truth = _exact_area(frames, 32, "crop")
    if pix_fmt == "gray":
        truth = np.repeat(np.stack([cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in truth])[..., None], 3, axis=3)
    assert ds.num_frames == 8
    assert psnr(ds.frames[:], truth) >= 38.0


def test_video_stride_keeps_every_kth_frame(tmp_path):
    frames = np.repeat(np.repeat(index_frames(30, size=2) * 8, 16, axis=1), 16, axis=2)  # 32x32 flat blocks
    path = write_video(tmp_path / "idx.avi", frames, fps=30, fourcc="MJPG")
    ds = open_dataset(ingest([path], tmp_path / "ds", DecodeOptions(size=32, stride=4), progress=False).out)
    assert ds.num_frames == 8
    np.testing.assert_allclose(ds.frames[:, 16, 16, 0], np.arange(0, 30, 4) * 8, atol=3)
    assert ds.fps == pytest.approx(7.5)


@pytest.mark.parametrize("shape_kind", ["rgb", "gray1", "gray", "rgba", "uint16"])
def test_npy_layouts(tmp_path, shape_kind):
    rgb = smooth_frames(6, 32, 32)
    gray = rgb[..., 0]
    arr = {
        "rgb": rgb,
        "gray1": gray[..., None],
        "gray": gray,
        "rgba": np.concatenate([rgb, np.full(rgb.shape[:3] + (1,), 7, np.uint8)], axis=3),
        "uint16": rgb.astype(np.uint16) * 257,
    }[shape_kind]
    np.save(tmp_path / "a.npy", arr)
    ds = open_dataset(ingest([tmp_path / "a.npy"], tmp_path / "ds", DecodeOptions(size=32), progress=False).out)
    expected = np.repeat(gray[..., None], 3, axis=3) if shape_kind.startswith("gray") else rgb
    np.testing.assert_array_equal(ds.frames[:], expected)


def test_ogbench_npz_splits_on_terminals_and_keeps_actions_out_of_frames(tmp_path):
    obs = index_frames(25, size=8)
    terminals = np.zeros(25, np.float32)
    terminals[[9, 19]] = 1
    actions = np.arange(50, dtype=np.float32).reshape(25, 2)
    np.savez(tmp_path / "og.npz", observations=obs, terminals=terminals, actions=actions)
    ds = open_dataset(ingest([tmp_path / "og.npz"], tmp_path / "ds", DecodeOptions(size=8), progress=False).out)
    assert ds.episodes.lengths.tolist() == [10, 10, 5]
    np.testing.assert_array_equal(ds.frames[:], obs)
    np.testing.assert_array_equal(ds.sidecar("actions"), actions)
    assert not (ds.root / "frames.npy").read_bytes().count(actions.tobytes())  # not in the passive part

    # export back: OGBench keys, terminals on each episode's last frame
    assert run_cli("export", ds.root, "--format", "npz", "--out", tmp_path / "out.npz") == 0
    with np.load(tmp_path / "out.npz") as z:
        assert set(z.files) == {"observations", "terminals", "actions"}  # actions from the sidecar
        np.testing.assert_array_equal(z["actions"], actions)
        np.testing.assert_array_equal(z["observations"], obs)
        np.testing.assert_array_equal(np.flatnonzero(z["terminals"]), [9, 19, 24])


# ---------------------------------------------------------------- frame processing


def test_non_square_crop_and_pad(tmp_path):
    frame = np.zeros((1, 32, 64, 3), np.uint8)
    frame[:, :, :16] = 200  # left quarter bright: cropped away, kept when padding
    frame[:, :, 16:48] = 100
    np.save(tmp_path / "wide.npy", np.repeat(frame, 2, axis=0))
    crop = open_dataset(ingest([tmp_path / "wide.npy"], tmp_path / "c", DecodeOptions(size=32), progress=False).out)
    assert np.all(crop.frames[:] == 100)
    pad = open_dataset(ingest([tmp_path / "wide.npy"], tmp_path / "p", DecodeOptions(size=32, fit="pad"),
                              progress=False).out)
    f = pad.frames[0]
    assert f[:8].max() == 0 and f[-8:].max() == 0  # black bars top and bottom
    assert f[16, 2, 0] == 200 and f[16, 16, 0] == 100


@pytest.mark.parametrize("side", [256, 96, 480])  # exact halvings first; a general scale; 7.5x, no halving
def test_resize_uses_area_interpolation(tmp_path, side):
    big = np.random.default_rng(1).integers(0, 255, (2, side, side, 3), dtype=np.uint8)
    np.save(tmp_path / "big.npy", big)
    ds = open_dataset(ingest([tmp_path / "big.npy"], tmp_path / "ds", progress=False).out)
    area = cv2.resize(big[0], (64, 64), interpolation=cv2.INTER_AREA).astype(int)
    box = big[0].reshape(64, side // 64, 64, side // 64, 3).mean(axis=(1, 3)) if side % 64 == 0 else area
    assert np.abs(ds.frames[0].astype(int) - area).max() <= (1 if side == 256 else 0)
    assert np.abs(ds.frames[0] - box).max() <= 1.0  # each pixel is its block's mean


def test_stride_fps_and_max_episode_len(tmp_path):
    np.save(tmp_path / "a.npy", index_frames(30, size=8))
    by_stride = open_dataset(ingest([tmp_path / "a.npy"], tmp_path / "s", DecodeOptions(size=8, stride=4),
                                    progress=False).out)
    np.testing.assert_array_equal(frame_index(by_stride.frames[:]), np.arange(0, 30, 4))
    by_fps = open_dataset(ingest([tmp_path / "a.npy"], tmp_path / "f",
                                 DecodeOptions(size=8, fps=10, source_fps=30), progress=False).out)
    np.testing.assert_array_equal(frame_index(by_fps.frames[:]), np.arange(0, 30, 3))
    assert by_fps.fps == pytest.approx(10)
    split = open_dataset(ingest([tmp_path / "a.npy"], tmp_path / "m", DecodeOptions(size=8, max_episode_len=8),
                                progress=False).out)
    assert split.episodes.lengths.tolist() == [8, 8, 8, 6]
    assert split.info["sources"][0]["frames"] == [0, 30] and split.info["sources"][0]["episodes"] == [0, 4]


def test_fps_without_source_rate_is_an_error(tmp_path):
    np.save(tmp_path / "a.npy", index_frames(5))
    with pytest.raises(UserError, match=r"a\.npy: --fps needs the source frame rate"):
        ingest([tmp_path / "a.npy"], tmp_path / "ds", DecodeOptions(size=8, fps=5), progress=False)


def test_workers_give_the_same_dataset(tmp_path):
    (tmp_path / "rec").mkdir()
    for i in range(4):
        write_video(tmp_path / "rec" / f"v{i}.avi", smooth_frames(10, seed=i), fourcc="MJPG")
    one = open_dataset(ingest([tmp_path / "rec"], tmp_path / "one", workers=1, progress=False).out)
    two = open_dataset(ingest([tmp_path / "rec"], tmp_path / "two", workers=2, progress=False).out)
    np.testing.assert_array_equal(one.frames[:], two.frames[:])
    assert [s["path"] for s in one.info["sources"]] == [s["path"] for s in two.info["sources"]]



def test_a_failure_stops_the_other_workers_and_leaves_nothing(tmp_path, monkeypatch):
    """With two workers, the first bad file cancels the file still decoding in the other thread."""
    from data_tools import readers

    np.save(tmp_path / "a_slow.npy", index_frames(400, size=8))
    (tmp_path / "b_bad.npy").write_bytes(b"corrupt")
    real_process = readers.process_frame

    def slow_process(*a, **k):  # 400 frames at 10 ms: 4 s unless the failure stops it
        time.sleep(0.01)
        return real_process(*a, **k)

    ended: list[str] = []
    real_decode = readers.decode_source

    def spy_decode(source, *a, **k):
        try:
            res = real_decode(source, *a, **k)
        except readers.DecodeCancelled:
            ended.append(f"{source.path.name} cancelled")
            raise
        except readers.BadSourceError:
            ended.append(f"{source.path.name} bad")
            raise
        ended.append(f"{source.path.name} done")
        return res

    monkeypatch.setattr(readers, "process_frame", slow_process)
    monkeypatch.setattr(ingest_mod, "decode_source", spy_decode)
    with pytest.raises(UserError, match="b_bad.npy"):
        ingest([tmp_path / "a_slow.npy", tmp_path / "b_bad.npy"], tmp_path / "ds", DecodeOptions(size=8),
               workers=2, progress=False)
    assert sorted(ended) == ["a_slow.npy cancelled", "b_bad.npy bad"]  # the slow file never finished
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_slow.npy", "b_bad.npy"]  # no parts, no dataset


def test_a_killed_ingest_leaves_no_dataset_and_the_next_run_cleans_up(tmp_path):
    """SIGKILL mid-ingest: no dataset appears; the rerun removes the killed run's temporaries."""
    import signal
    import subprocess
    import sys

    np.save(tmp_path / "a.npy", index_frames(400, size=8))
    slow = ("import sys, time, data_tools.readers as r; f = r.process_frame; "
            "r.process_frame = lambda *a, **k: (time.sleep(0.05), f(*a, **k))[1]; "
            "from data_tools.cli import main; sys.exit(main(sys.argv[1:]))")
    proc = subprocess.Popen([sys.executable, "-c", slow, "ingest", str(tmp_path / "a.npy"), "--out",
                             str(tmp_path / "ds"), "--size", "8", "-q"])
    try:
        deadline = time.monotonic() + 60
        while not any((p / "000000.npy").exists() for p in tmp_path.glob(".tmp-ds-parts.*")):
            assert proc.poll() is None and time.monotonic() < deadline, "the ingest never started decoding"
            time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert not (tmp_path / "ds").exists()
    assert [p.name for p in tmp_path.glob(".tmp-*")]  # what the killed run left behind
    ingest([tmp_path / "a.npy"], tmp_path / "ds", DecodeOptions(size=8), progress=False)
    assert open_dataset(tmp_path / "ds").num_frames == 400
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npy", "ds"]


def test_ctrl_c_stops_every_worker_and_leaves_nothing(tmp_path):
    """SIGINT during a two-worker ingest: exit 130 soon, and no dataset, parts or temporaries."""
    import signal
    import subprocess
    import sys

    for name in ("a", "b"):
        np.save(tmp_path / f"{name}.npy", index_frames(400, size=8))
    slow = ("import signal, sys, time, data_tools.readers as r; f = r.process_frame; "  # 400 frames x 50 ms: 20 s each
            # Ctrl-C as in a terminal, even where this test runs in a background job that ignores SIGINT
            "signal.signal(signal.SIGINT, signal.default_int_handler); "
            "r.process_frame = lambda *a, **k: (time.sleep(0.05), f(*a, **k))[1]; "
            "from data_tools.cli import main; sys.exit(main(sys.argv[1:]))")
    proc = subprocess.Popen([sys.executable, "-c", slow, "ingest", str(tmp_path / "a.npy"), str(tmp_path / "b.npy"),
                             "--out", str(tmp_path / "ds"), "--size", "8", "--workers", "2", "-q"])
    try:
        deadline = time.monotonic() + 60
        while len(list(tmp_path.glob(".tmp-ds-parts.*/*.npy"))) < 2:  # both workers are decoding
            assert proc.poll() is None and time.monotonic() < deadline, "the ingest never started decoding"
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=15) == 130  # far less than the 20 s a worker would need to finish
    finally:
        proc.kill()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npy", "b.npy"]


def test_decode_source_stops_when_cancelled_and_removes_its_part(tmp_path):
    import threading

    from data_tools.readers import decode_source
    from data_tools.sources import DecodeCancelled, Source

    np.save(tmp_path / "a.npy", index_frames(5, size=8))
    cancel = threading.Event()
    part = tmp_path / "part.npy"
    assert decode_source(Source("array", tmp_path / "a.npy"), DecodeOptions(size=8), part, cancel=cancel).num_frames == 5
    cancel.set()
    with pytest.raises(DecodeCancelled, match="a.npy: cancelled"):
        decode_source(Source("array", tmp_path / "a.npy"), DecodeOptions(size=8), part, cancel=cancel)
    assert not part.exists()


def test_ingest_restores_opencv_threads(tmp_path):
    np.save(tmp_path / "a.npy", index_frames(5, size=8))
    before = cv2.getNumThreads()
    cv2.setNumThreads(2)
    try:
        ingest([tmp_path / "a.npy"], tmp_path / "ds", DecodeOptions(size=8), progress=False)
        assert cv2.getNumThreads() == 2
    finally:
        cv2.setNumThreads(before)


# ---------------------------------------------------------------- bad input: one line, non-zero exit, nothing written


def test_bad_inputs_each_give_one_line(tmp_path, capsys):
    out = tmp_path / "ds"
    corrupt = tmp_path / "corrupt.mp4"
    corrupt.write_bytes(np.random.default_rng(0).integers(0, 255, 4000, dtype=np.uint8).tobytes())
    expect_cli_error(capsys, ["ingest", corrupt, "--out", out], "corrupt.mp4", "cannot open")

    empty_video = tmp_path / "empty.mp4"
    empty_video.write_bytes(b"")
    expect_cli_error(capsys, ["ingest", empty_video, "--out", out], "empty.mp4", "zero frames")
    np.save(tmp_path / "zero.npy", np.zeros((0, 8, 8, 3), np.uint8))
    expect_cli_error(capsys, ["ingest", tmp_path / "zero.npy", "--out", out], "zero.npy", "zero frames")

    full = write_video(tmp_path / "full.avi", smooth_frames(60), fourcc="MJPG")
    truncated = tmp_path / "truncated.avi"
    truncated.write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    expect_cli_error(capsys, ["ingest", truncated, "--out", out], "truncated.avi", "truncated")
    for ext, fourcc in (("mkv", "mp4v"), ("webm", "VP80")):  # counted by the DURATION tag of Matroska
        full = write_video(tmp_path / f"full.{ext}", smooth_frames(60), fourcc=fourcc)
        truncated = tmp_path / f"truncated.{ext}"
        truncated.write_bytes(full.read_bytes()[: full.stat().st_size // 2])
        expect_cli_error(capsys, ["ingest", truncated, "--out", out], f"truncated.{ext}", "truncated")
    moov_lost = tmp_path / "moov_lost.mp4"  # an MP4 cut before its index
    full = write_video(tmp_path / "full.mp4", smooth_frames(30))
    moov_lost.write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    expect_cli_error(capsys, ["ingest", moov_lost, "--out", out], "moov_lost.mp4", "cannot open")

    folder = write_image_folder(tmp_path / "imgs", smooth_frames(3))
    (folder / "notes.txt").write_text("not a frame")
    expect_cli_error(capsys, ["ingest", folder, "--out", out], "notes.txt", "not an image")

    bad_png = write_image_folder(tmp_path / "imgs2", smooth_frames(3))
    (bad_png / "frame_1.png").write_bytes(b"\x89PNG garbage")
    expect_cli_error(capsys, ["ingest", bad_png, "--out", out], "frame_1.png", "not a readable image")

    (tmp_path / "nothing").mkdir()
    expect_cli_error(capsys, ["ingest", tmp_path / "nothing", "--out", out], "nothing", "empty")

    sizes = write_image_folder(tmp_path / "sizes", smooth_frames(2, 32, 32))
    cv2.imwrite(str(sizes / "frame_9.png"), smooth_frames(1, 32, 48)[0])
    expect_cli_error(capsys, ["ingest", sizes, "--out", out], "frame_9.png", "share a size")

    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]


def test_a_webm_written_live_without_a_duration_is_not_called_truncated(tmp_path):
    import av

    path = tmp_path / "live.webm"
    with av.open(str(path), "w", options={"live": "1"}) as container:
        stream = container.add_stream("libvpx", rate=10)
        stream.width, stream.height, stream.pix_fmt = 64, 64, "yuv420p"
        for f in smooth_frames(20):
            container.mux(stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")))
        container.mux(stream.encode())
    with av.open(str(path)) as container:
        assert "DURATION" not in container.streams.video[0].metadata
    ds = open_dataset(ingest([path], tmp_path / "ds", progress=False).out)
    assert ds.num_frames == 20
    assert psnr(ds.frames[:], smooth_frames(20)) >= 30.0


def test_same_aspect_different_sizes_are_resized_equal(tmp_path):
    folder = write_image_folder(tmp_path / "mixed", smooth_frames(2, 64, 64))
    cv2.imwrite(str(folder / "frame_2.png"), smooth_frames(1, 128, 128)[0])
    ds = open_dataset(ingest([folder], tmp_path / "ds", progress=False).out)
    assert ds.num_frames == 3


def test_existing_output_refused_unless_overwrite(tmp_path, capsys):
    np.save(tmp_path / "a.npy", index_frames(4))
    np.save(tmp_path / "b.npy", index_frames(6))
    assert run_cli("ingest", tmp_path / "a.npy", "--out", tmp_path / "ds", "--size", 8, "-q") == 0
    expect_cli_error(capsys, ["ingest", tmp_path / "b.npy", "--out", tmp_path / "ds", "--size", 8], "already exists",
                     "--overwrite")
    assert run_cli("ingest", tmp_path / "b.npy", "--out", tmp_path / "ds", "--size", 8, "--overwrite", "-q") == 0
    assert open_dataset(tmp_path / "ds").num_frames == 6


def test_full_disk_is_a_clean_error(tmp_path, monkeypatch, capsys):
    np.save(tmp_path / "a.npy", index_frames(4))
    existing = ingest([tmp_path / "a.npy"], tmp_path / "ds", DecodeOptions(size=8), progress=False)
    before = tree_bytes(tmp_path / existing.out)
    real_append = NpyAppender.append

    def append_until_full(self, rows):
        if self.rows >= 4:
            raise OSError(errno.ENOSPC, "No space left on device")
        real_append(self, rows)

    monkeypatch.setattr(NpyAppender, "append", append_until_full)
    expect_cli_error(capsys, ["ingest", tmp_path / "a.npy", "--out", tmp_path / "ds", "--size", 8, "--append"],
                     "no space left", "ds")
    assert tree_bytes(tmp_path / "ds") == before
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]


# ---------------------------------------------------------------- atomicity, skip-bad, append


def test_failure_mid_ingest_leaves_no_output_and_existing_dataset_identical(tmp_path, monkeypatch):
    rec = tmp_path / "rec"
    rec.mkdir()
    for i in range(3):
        np.save(rec / f"a{i}.npy", index_frames(5, start=5 * i))
    (rec / "a3.npy").write_bytes(b"corrupt")  # the last source fails after the others decoded
    with pytest.raises(UserError, match="a3.npy"):
        ingest([rec], tmp_path / "new", DecodeOptions(size=8), progress=False)
    assert not (tmp_path / "new").exists()

    (rec / "a3.npy").unlink()
    ingest([rec], tmp_path / "ds", DecodeOptions(size=8), progress=False)
    before = tree_bytes(tmp_path / "ds")
    (rec / "z.npy").write_bytes(b"corrupt")
    for flags in ({"append": True}, {"overwrite": True}):
        with pytest.raises(UserError, match="z.npy"):
            ingest([rec], tmp_path / "ds", DecodeOptions(size=8), progress=False, **flags)
        assert tree_bytes(tmp_path / "ds") == before

    # a crash while the dataset itself is being assembled (after decoding)
    def explode(*a, **k):
        raise RuntimeError("killed while writing")

    (rec / "z.npy").unlink()
    monkeypatch.setattr(ingest_mod.DatasetWriter, "add_episode", explode)
    with pytest.raises(RuntimeError, match="killed while writing"):
        ingest([rec], tmp_path / "ds", DecodeOptions(size=8), progress=False, append=True)
    assert tree_bytes(tmp_path / "ds") == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "rec"]


def test_skip_bad_goes_on_and_lists_what_it_skipped(tmp_path, capsys):
    rec = tmp_path / "rec"
    rec.mkdir()
    np.save(rec / "good.npy", index_frames(5))
    (rec / "bad.npy").write_bytes(b"corrupt")
    assert run_cli("ingest", rec, "--out", tmp_path / "ds", "--size", 8, "--skip-bad", "--json", "-q") == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == 5 and summary["files"] == 1
    assert [s["path"].endswith("bad.npy") for s in summary["skipped"]] == [True]
    assert open_dataset(tmp_path / "ds").num_frames == 5


def test_append_adds_episodes_and_provenance(tmp_path):
    np.save(tmp_path / "a.npy", index_frames(4))
    np.save(tmp_path / "b.npy", index_frames(6, start=4))
    ingest([tmp_path / "a.npy"], tmp_path / "ds", DecodeOptions(size=8), progress=False)
    s = ingest([tmp_path / "b.npy"], tmp_path / "ds", DecodeOptions(size=8), progress=False, append=True)
    assert (s.frames, s.total_frames, s.total_episodes) == (6, 10, 2)
    ds = open_dataset(tmp_path / "ds")
    np.testing.assert_array_equal(frame_index(ds.frames[:]), np.arange(10))
    assert [src["frames"] for src in ds.info["sources"]] == [[0, 4], [4, 10]]
    assert run_cli("check", ds.root) == 0


# ---------------------------------------------------------------- inspect and preview


def test_inspect_json_and_text(tmp_path, capsys):
    np.save(tmp_path / "a.npy", index_frames(7))
    ingest([tmp_path / "a.npy"], tmp_path / "ds", DecodeOptions(size=8, max_episode_len=3), progress=False)
    assert run_cli("inspect", tmp_path / "ds", "--json") == 0
    d = json.loads(capsys.readouterr().out)
    assert (d["frames"], d["episodes"], d["height"], d["width"]) == (7, 3, 8, 8)
    assert d["episode_length"]["max"] == 3 and d["episode_length"]["min"] == 1
    assert run_cli("inspect", tmp_path / "ds") == 0
    assert "episodes  3" in capsys.readouterr().out


def test_preview_png_and_mp4(tmp_path):
    frames = smooth_frames(20)
    write_image_folder(tmp_path / "rec" / "e0", frames)
    write_image_folder(tmp_path / "rec" / "e1", frames[::-1])
    ingest([tmp_path / "rec"], tmp_path / "ds", progress=False)
    assert run_cli("preview", tmp_path / "ds", "--out", tmp_path / "sheet.png", "--per-row", 5) == 0
    sheet = cv2.imread(str(tmp_path / "sheet.png"))
    assert sheet.shape[0] > 2 * 128 and sheet.shape[1] > 5 * 128  # 2 rows, 5 tiles of 2x-scaled frames
    assert sheet.std() > 10
    assert run_cli("preview", tmp_path / "ds", "--out", tmp_path / "v.mp4") == 0
    cap = cv2.VideoCapture(str(tmp_path / "v.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 40


def test_decoder_threads_share_out_the_cores_without_oversubscribing_a_lone_core():
    from data_tools.ingest import decoder_threads

    assert decoder_threads(1, 1) == 1  # decode and fit in one thread
    assert decoder_threads(1, 2) == 3  # FFmpeg on both cores, one thread more for the fitting thread's gaps
    assert decoder_threads(2, 2) == 1  # each worker on its own core
    assert decoder_threads(8, 2) == 1
    assert decoder_threads(4, 8) == 3
    assert decoder_threads(1, 16) == 17


# ---------------------------------------------------------------- --overwrite replaces only a dataset of ours


def _sha_tree(root):
    """sha256 of every file under root (relative path -> digest), links as their target text."""
    import hashlib
    import os

    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_symlink():
            out[str(p.relative_to(root))] = "link:" + os.readlink(p)
        elif p.is_file():
            out[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def test_overwrite_refuses_a_source_folder_and_a_folder_that_is_not_a_dataset(tmp_path, capsys):
    rec = tmp_path / "rec"
    rec.mkdir()
    write_video(rec / "clip.mp4", smooth_frames(6))
    docs = tmp_path / "mydocs"
    docs.mkdir()
    (docs / "thesis.txt").write_text("four years of work")
    before = _sha_tree(tmp_path)
    expect_cli_error(capsys, ["ingest", rec, "--out", rec, "--overwrite", "-q"], "rec", "output folder")
    expect_cli_error(capsys, ["ingest", rec / "clip.mp4", "--out", docs, "--overwrite", "-q"], "mydocs",
                     "not a vision-mscp dataset")
    expect_cli_error(capsys, ["ingest", rec / "clip.mp4", "--out", tmp_path, "--overwrite", "-q"],
                     str(tmp_path), "inside the output folder")  # a folder that holds a source
    assert _sha_tree(tmp_path) == before


def test_overwrite_refuses_a_dataset_holding_files_of_someone_else(tmp_path, capsys):
    np.save(tmp_path / "a.npy", index_frames(4))
    ingest([tmp_path / "a.npy"], tmp_path / "ds", DecodeOptions(size=8), progress=False)
    (tmp_path / "ds" / "notes.txt").write_text("mine")
    (tmp_path / "ds" / "meta" / "extra").mkdir()
    before = _sha_tree(tmp_path)
    expect_cli_error(capsys, ["ingest", tmp_path / "a.npy", "--out", tmp_path / "ds", "--size", 8, "--overwrite"],
                     "notes.txt", "is not part of the dataset")
    (tmp_path / "ds" / "notes.txt").unlink()
    expect_cli_error(capsys, ["ingest", tmp_path / "a.npy", "--out", tmp_path / "ds", "--size", 8, "--overwrite"],
                     "extra", "is not part of the dataset")  # an empty folder is someone's too
    del before["ds/notes.txt"]
    assert _sha_tree(tmp_path) == before and (tmp_path / "ds" / "meta" / "extra").is_dir()
    (tmp_path / "ds" / "meta" / "extra").rmdir()  # a dataset of ours and nothing else: replaced
    assert run_cli("ingest", tmp_path / "a.npy", "--out", tmp_path / "ds", "--size", 8, "--overwrite", "-q") == 0


def test_output_onto_a_plain_file_or_a_link_is_refused_and_left_alone(tmp_path, capsys):
    np.save(tmp_path / "a.npy", index_frames(4))
    target = tmp_path / "report.pdf"
    target.write_bytes(b"%PDF precious")
    ingest([tmp_path / "a.npy"], tmp_path / "ds", DecodeOptions(size=8), progress=False)
    (tmp_path / "link").symlink_to(tmp_path / "ds")
    before = _sha_tree(tmp_path)
    for flags in ([], ["--overwrite"], ["--append"]):
        expect_cli_error(capsys, ["ingest", tmp_path / "a.npy", "--out", target, "--size", 8, *flags],
                         "report.pdf", "is a file, not a dataset folder")
        expect_cli_error(capsys, ["ingest", tmp_path / "a.npy", "--out", tmp_path / "link", "--size", 8, *flags],
                         "link", "symbolic link")
    assert _sha_tree(tmp_path) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npy", "ds", "link", "report.pdf"]  # no hidden temporaries


def test_dataset_writer_replaces_only_a_dataset_of_ours(tmp_path):
    from vision_mscp.data import write_dataset

    (tmp_path / "plain.txt").write_text("x")
    (tmp_path / "folder").mkdir()
    with pytest.raises(UserError, match="plain.txt: is a file, not a dataset folder"):
        write_dataset(tmp_path / "plain.txt", [index_frames(3)], overwrite=True)
    with pytest.raises(UserError, match="folder: not a vision-mscp dataset"):
        write_dataset(tmp_path / "folder", [index_frames(3)], overwrite=True)
    assert (tmp_path / "plain.txt").read_text() == "x" and (tmp_path / "folder").is_dir()
    write_dataset(tmp_path / "ds", [index_frames(3)])
    assert write_dataset(tmp_path / "ds", [index_frames(5)], overwrite=True).num_frames == 5


def test_replace_dir_never_replaces_a_file(tmp_path):
    from vision_mscp.atomic import replace_dir

    (tmp_path / "new").mkdir()
    (tmp_path / "file").write_text("keep")
    with pytest.raises(NotADirectoryError, match="only a folder is replaced"):
        replace_dir(tmp_path / "new", tmp_path / "file")
    assert (tmp_path / "file").read_text() == "keep" and (tmp_path / "new").is_dir()


def test_an_output_inside_a_source_or_a_source_inside_the_output_is_refused(tmp_path, capsys):
    rec = tmp_path / "rec"
    rec.mkdir()
    np.save(rec / "a.npy", index_frames(4))
    before = _sha_tree(tmp_path)
    expect_cli_error(capsys, ["ingest", rec, "--out", rec / "ds", "--size", 8], "rec", "inside the source folder")
    assert _sha_tree(tmp_path) == before and not (rec / "ds").exists()

    ingest([rec], tmp_path / "ds", DecodeOptions(size=8), progress=False)
    before = _sha_tree(tmp_path)
    for flags in (["--append"], ["--overwrite"]):
        expect_cli_error(capsys, ["ingest", tmp_path / "ds", "--out", tmp_path / "ds", "--size", 8, *flags],
                         "ds", "is also the output folder")
        expect_cli_error(capsys, ["ingest", tmp_path / "ds" / "frames.npy", "--out", tmp_path / "ds", "--size", 8,
                                  *flags], "frames.npy", "inside the output folder")
        expect_cli_error(capsys, ["ingest", tmp_path, "--out", tmp_path / "ds", "--size", 8, *flags],
                         "inside the source folder")
    (rec / "linked.npy").symlink_to(tmp_path / "ds" / "frames.npy")  # found by the folder walk
    expect_cli_error(capsys, ["ingest", rec, "--out", tmp_path / "ds", "--size", 8, "--append"],
                     "linked.npy", "inside the output folder")
    (rec / "linked.npy").unlink()
    assert _sha_tree(tmp_path) == before


# ---------------------------------------------------------------- array pixels: one scale per recording, no silent repairs


def test_float_frames_are_scaled_once_for_the_whole_recording(tmp_path):
    bright = smooth_frames(3, 16, 16).astype(np.float32)  # a 0-255 float recording
    bright[1] = np.where(bright[1] > 128, 1.0, 0.0)  # one dark frame, every value <= 1
    np.save(tmp_path / "f255.npy", bright)
    ds = open_dataset(ingest([tmp_path / "f255.npy"], tmp_path / "a", DecodeOptions(size=16), progress=False).out)
    np.testing.assert_array_equal(ds.frames[1], bright[1].astype(np.uint8))  # stays dark: not multiplied by 255
    np.testing.assert_array_equal(ds.frames[0], np.floor(bright[0] + 0.5).astype(np.uint8))
    unit = smooth_frames(2, 16, 16).astype(np.float64) / 255.0  # a 0-1 float recording
    np.save(tmp_path / "f1.npy", unit)
    ds = open_dataset(ingest([tmp_path / "f1.npy"], tmp_path / "b", DecodeOptions(size=16), progress=False).out)
    np.testing.assert_array_equal(ds.frames[:], smooth_frames(2, 16, 16))
    ints = smooth_frames(2, 16, 16).astype(np.int64)
    np.save(tmp_path / "i64.npy", ints)
    ds = open_dataset(ingest([tmp_path / "i64.npy"], tmp_path / "c", DecodeOptions(size=16), progress=False).out)
    np.testing.assert_array_equal(ds.frames[:], smooth_frames(2, 16, 16))


def test_nan_inf_negative_and_out_of_range_pixels_are_refused_naming_the_frame(tmp_path, capsys):
    def case(name, arr, *needles):
        np.save(tmp_path / name, arr)
        expect_cli_error(capsys, ["ingest", tmp_path / name, "--out", tmp_path / "ds", "--size", 8], name, *needles)

    unit = np.full((4, 8, 8, 3), 0.5, np.float32)
    with_inf = unit.copy()
    with_inf[2, 3, 3, 0] = np.inf  # would have turned the whole frame black
    case("inf.npy", with_inf, "frame 2: NaN or infinite")
    with_nan = unit.copy()
    with_nan[3, 0, 0, 1] = np.nan  # would have become 0 without a word
    case("nan.npy", with_nan, "frame 3: NaN or infinite")
    negative = np.full((3, 8, 8, 3), 10, np.int16)
    negative[1, 0, 0, 0] = -4
    case("neg.npy", negative, "frame 1: negative pixel values")
    case("big.npy", np.full((2, 8, 8, 3), 300, np.int32), "reach 300")
    case("range.npy", np.full((2, 8, 8, 3), -0.5, np.float32), "span [-0.5, -0.5]")
    assert not (tmp_path / "ds").exists()


def test_an_npz_ground_truth_key_that_is_not_a_plain_name_is_one_line(tmp_path, capsys):
    np.savez(tmp_path / "og.npz", observations=index_frames(5), **{"agent-xy": np.zeros((5, 2), np.float32)})
    expect_cli_error(capsys, ["ingest", tmp_path / "og.npz", "--out", tmp_path / "ds", "--size", 8], "og.npz",
                     "'agent-xy'", "rename it")
    assert not (tmp_path / "ds").exists()


# ---------------------------------------------------------------- skipped, repeated and linked sources; memory; full disk


def test_skip_bad_names_the_file_it_skipped_not_its_folder(tmp_path, capsys):
    write_image_folder(tmp_path / "rec" / "good", smooth_frames(3, 16, 16))
    bad = write_image_folder(tmp_path / "rec" / "bad", smooth_frames(3, 16, 16))
    (bad / "frame_2.png").write_bytes(b"\x89PNG garbage")
    (tmp_path / "rec" / "gone.mp4").symlink_to(tmp_path / "nowhere.mp4")
    assert run_cli("ingest", tmp_path / "rec", "--out", tmp_path / "ds", "--size", 16, "--skip-bad", "--json", "-q") == 0
    skipped = {s["path"]: s["reason"] for s in json.loads(capsys.readouterr().out)["skipped"]}
    assert set(skipped) == {str(bad / "frame_2.png"), str(tmp_path / "rec" / "gone.mp4")}
    assert "not a readable image" in skipped[str(bad / "frame_2.png")]
    assert "broken or looping link" in skipped[str(tmp_path / "rec" / "gone.mp4")]


def test_a_recording_given_twice_is_ingested_once_with_a_note(tmp_path):
    rec = tmp_path / "rec"
    write_image_folder(rec / "sub", smooth_frames(3, 16, 16))
    np.save(rec / "a.npy", index_frames(4, size=16))
    (tmp_path / "link.npy").symlink_to(rec / "a.npy")
    s = ingest([rec / "a.npy", rec, rec / "sub", tmp_path / "link.npy"], tmp_path / "ds", DecodeOptions(size=16),
               progress=False)
    assert (s.files, s.episodes, s.frames) == (2, 2, 7)
    assert sorted(n.split(": ")[0] for n in s.notes if "ingested once" in n) == sorted(
        [str(rec / "a.npy"), str(rec / "sub"), str(tmp_path / "link.npy")])


def test_a_frame_size_that_would_not_fit_in_memory_is_refused_before_decoding():
    from data_tools.ingest import check_memory

    check_memory(64, 2, available=1 << 30)
    with pytest.raises(UserError, match=r"--size 4096: 8 worker\(s\) would need about 1\.9 GiB .* 1\.0 GiB of memory"):
        check_memory(4096, 8, available=1 << 30)


def test_export_onto_a_full_disk_is_one_line_and_leaves_nothing(tmp_path, monkeypatch, capsys):
    np.save(tmp_path / "a.npy", index_frames(4))
    ingest([tmp_path / "a.npy"], tmp_path / "ds", DecodeOptions(size=8), progress=False)

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(np, "savez", full)
    expect_cli_error(capsys, ["export", tmp_path / "ds", "--out", tmp_path / "x.npz"], "x.npz", "no space left")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npy", "ds"]
