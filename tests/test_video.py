"""vision_mscp.video.write_mp4: H.264 MP4s that browsers play, and that ingest reads back close to the frames."""

from __future__ import annotations

import struct
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest
from synthetic import psnr, smooth_frames

from data_tools.cli import main
from data_tools.collect import CollectConfig, collect
from vision_mscp import video
from vision_mscp.data import open_dataset
from vision_mscp.errors import UserError

MAZE = "vision_mscp/ProcgenMaze-v0"


def top_level_boxes(path: Path) -> list[str]:
    """The types of an MP4's top-level boxes, in file order (ISO/IEC 14496-12: 32-bit size, type, 64-bit size if 1)."""
    boxes, data = [], Path(path).read_bytes()
    pos = 0
    while pos + 8 <= len(data):
        size, kind = struct.unpack(">I4s", data[pos : pos + 8])
        if size == 1:
            size = struct.unpack(">Q", data[pos + 8 : pos + 16])[0]
        elif size == 0:
            size = len(data) - pos
        assert size >= 8, f"bad box size {size} at {pos}"
        boxes.append(kind.decode("latin-1"))
        pos += size
    assert pos == len(data), "the boxes do not end at the end of the file"
    return boxes


def probe(path: Path) -> dict:
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        decoded = np.stack([f.to_ndarray(format="rgb24") for f in c.decode(s)])
        return {"codec": s.codec_context.name, "pix_fmt": s.codec_context.pix_fmt, "rate": s.average_rate,
                "frames": s.frames, "width": s.codec_context.width, "height": s.codec_context.height,
                "colorspace": int(s.codec_context.colorspace), "decoded": decoded}


def test_h264_yuv420p_faststart_frame_count_and_rate(tmp_path):
    frames = smooth_frames(37, 48, 64, seed=1)
    info = video.write_mp4(tmp_path / "clip.mp4", frames, fps=12.5, scale=2)
    assert (info.frames, info.width, info.height, info.fps, info.codec) == (37, 128, 96, 12.5, "libx264")
    p = probe(tmp_path / "clip.mp4")
    assert p["codec"] == "h264" and p["pix_fmt"] == "yuv420p"
    assert p["rate"] == Fraction(25, 2) and p["frames"] == 37 and len(p["decoded"]) == 37
    assert (p["width"], p["height"]) == (128, 96)
    assert p["colorspace"] == 5  # tagged BT.601 (bt470bg), the matrix it was converted with
    boxes = top_level_boxes(tmp_path / "clip.mp4")
    assert boxes[0] == "ftyp" and boxes.index("moov") < boxes.index("mdat")  # +faststart
    up = frames.repeat(2, axis=1).repeat(2, axis=2)
    assert psnr(p["decoded"], up) >= 40.0
    assert not list(tmp_path.glob(".tmp-*"))
    first = (tmp_path / "clip.mp4").read_bytes()  # one encoder thread: the same bytes every time
    video.write_mp4(tmp_path / "clip.mp4", frames, fps=12.5, scale=2)
    assert (tmp_path / "clip.mp4").read_bytes() == first


@pytest.mark.parametrize("shape,scale,expect", [((33, 35), 1, (36, 34)), ((21, 20), 3, (60, 64)), ((50, 7), 2, (14, 100))])
def test_odd_sizes_are_padded_by_one_pixel_and_keep_the_picture(tmp_path, shape, scale, expect):
    """(height, width) -> upscaled, then padded on the right / bottom by repeating the last column / row."""
    h, w = shape
    frames = smooth_frames(5, h, w, seed=3)
    info = video.write_mp4(tmp_path / "odd.mp4", iter(frames), fps=10, scale=scale)  # an iterator works too
    assert (info.width, info.height) == expect and info.frames == 5
    p = probe(tmp_path / "odd.mp4")
    assert (p["width"], p["height"]) == expect and p["frames"] == 5 and p["pix_fmt"] == "yuv420p"
    up = frames.repeat(scale, axis=1).repeat(scale, axis=2)
    # The picture, unmoved and unscaled: as close as an even-sized clip of its size comes (~37 dB at
    # 34x36 crf 18), and clearly closer than the same picture one pixel off.
    kept = psnr(p["decoded"][:, : h * scale, : w * scale], up)
    assert kept >= 35.0 and kept > psnr(p["decoded"][:, 1 : h * scale, 1 : w * scale], up[:, :-1, :-1]) + 3
    assert video.even_size(w * scale, h * scale) == expect


def test_fractional_frame_rates_are_kept(tmp_path):
    video.write_mp4(tmp_path / "ntsc.mp4", smooth_frames(4, 16, 16), fps=30000 / 1001)
    assert probe(tmp_path / "ntsc.mp4")["rate"] == Fraction(30000, 1001)


def test_bad_input_leaves_the_previous_file_and_no_temporary(tmp_path):
    out = tmp_path / "v.mp4"
    video.write_mp4(out, smooth_frames(3, 16, 16), fps=5)
    before = out.read_bytes()

    def broken():
        yield from smooth_frames(3, 16, 16)
        yield np.zeros((8, 8, 3), np.uint8)

    with pytest.raises(ValueError, match="share a size"):
        video.write_mp4(out, broken(), fps=5)
    with pytest.raises(ValueError, match="no frames"):
        video.write_mp4(out, [], fps=5)
    with pytest.raises(ValueError, match="RGB uint8"):
        video.write_mp4(out, np.zeros((2, 8, 8), np.float32), fps=5)
    with pytest.raises(ValueError, match="fps"):
        video.write_mp4(out, smooth_frames(2, 8, 8), fps=0)
    assert out.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["v.mp4"]


def test_without_libx264_it_falls_back_with_a_one_line_note(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(av, "codecs_available", set(av.codecs_available) - {"libx264", "libopenh264"})
    video.pick_encoder.cache_clear()
    try:
        info = video.write_mp4(tmp_path / "v.mp4", smooth_frames(6, 32, 32), fps=10, scale=2)
    finally:
        video.pick_encoder.cache_clear()
    err = capsys.readouterr().err
    assert info.codec == "mpeg4" and err.count("\n") == 1 and "no libx264" in err
    p = probe(tmp_path / "v.mp4")
    assert p["codec"] == "mpeg4" and p["frames"] == 6 and p["pix_fmt"] == "yuv420p"


def test_viz_rollout_video_and_preview_write_h264(tmp_path, monkeypatch):
    from vision_mscp.viz import figures

    pictures = list(smooth_frames(4, 45, 61))  # an odd-sized summary picture
    monkeypatch.setattr(figures, "rollout_frames", lambda rollout, scale: pictures)
    info = figures.rollout_video(None, tmp_path / "viz.mp4", fps=2.0)
    assert (info.frames, info.width, info.height, info.fps) == (4, 62, 46, 2.0)
    p = probe(tmp_path / "viz.mp4")
    assert p["codec"] == "h264" and p["frames"] == 4 and p["rate"] == 2

    collect(CollectConfig(env=MAZE, levels=2, episodes=2, max_steps=9), tmp_path / "ds", fmt="dataset", progress=False)
    assert main(["preview", str(tmp_path / "ds"), "--out", str(tmp_path / "p.mp4")]) == 0
    p = probe(tmp_path / "p.mp4")
    assert p["codec"] == "h264" and p["pix_fmt"] == "yuv420p" and p["frames"] == 20 and p["rate"] == 15
    assert (p["width"], p["height"]) == (256, 256)
    assert top_level_boxes(tmp_path / "p.mp4").index("moov") < top_level_boxes(tmp_path / "p.mp4").index("mdat")


# collect --format mp4 -> ingest, PSNR against the exact frames (docs/benchmarks.md, "Ingest"): over
# four collections (this one; 4 x 40 steps; 8 x 100 steps; 5 x 200 steps of hard levels) 51.4-51.7 dB,
# single episodes 50.0-55.2 dB, with H.264 at crf 18 and area-averaged chroma. A 200-step episode
# gave 43.0 dB through OpenCV's mp4v (what collect wrote before) and 45.0 dB with swscale's default
# bilinear chroma. 48 dB lies 3 dB below every H.264 figure and above both of those, so it fails if
# either comes back; single episodes get 2 dB less.
ROUND_TRIP_PSNR = 48.0


def test_collect_mp4_then_ingest_round_trip(tmp_path):
    cfg = CollectConfig(env=MAZE, levels=3, episodes=3, max_steps=60, fps=15.0)
    collect(cfg, tmp_path / "direct", fmt="dataset", progress=False)
    collect(cfg, tmp_path / "rec", fmt="mp4", progress=False)
    for e in range(3):
        p = probe(tmp_path / "rec" / "frames" / f"episode_{e:05d}.mp4")
        assert p["codec"] == "h264" and p["pix_fmt"] == "yuv420p" and p["frames"] == 61 and p["rate"] == 15
        assert (p["width"], p["height"]) == (256, 256)  # 64x64 frames, --video-scale 4
    assert main(["ingest", str(tmp_path / "rec"), "--out", str(tmp_path / "ds"), "-q"]) == 0
    direct, ds = open_dataset(tmp_path / "direct"), open_dataset(tmp_path / "ds")
    assert ds.num_frames == direct.num_frames == 3 * 61 and ds.fps == direct.fps == 15.0
    np.testing.assert_array_equal(ds.episodes.lengths, direct.episodes.lengths)
    assert psnr(ds.frames[:], direct.frames[:]) >= ROUND_TRIP_PSNR
    for e in range(3):  # no episode much worse than the others
        sl = slice(ds.episodes.starts[e], ds.episodes.stops[e])
        assert psnr(ds.frames[sl], direct.frames[sl]) >= ROUND_TRIP_PSNR - 2
    np.testing.assert_array_equal(ds.sidecar("agent_cell"), direct.sidecar("agent_cell"))


def test_a_failing_encoder_is_one_line_naming_the_file(tmp_path):
    with pytest.raises(UserError, match="v.mp4: cannot write the video"):
        video.write_mp4(tmp_path / "v.mp4", smooth_frames(2, 16, 16), fps=5, preset="no-such-preset")
    assert not list(tmp_path.iterdir())
