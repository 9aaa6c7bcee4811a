"""Play one of our MP4s in headless Chromium and report what the browser decoded.

    python scripts/browser_video_check.py [--browser chromium] [--video FILE.mp4]

Without ``--video`` it writes a short maze-like clip with :func:`vision_mscp.video.write_mp4` (what collect,
preview and viz use). The page plays the video, draws the frame at 0.5 s on a canvas and writes the
browser's view of it (decoded size, duration, the frame's mean colour, any media error) into the page,
which ``--dump-dom`` prints. Exit 0 when the browser decoded frames of the right size, 1 otherwise.
Needs a Chromium (Debian: ``apt-get install chromium``); not part of the test suite.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

PAGE = """<!doctype html><html><body><video id="v" muted playsinline src="{src}"></video>
<canvas id="c"></canvas><pre id="out">pending</pre><script>
const v = document.getElementById("v"), out = document.getElementById("out");
v.addEventListener("error", () => {{ out.textContent = JSON.stringify({{error: v.error && v.error.code}}); }});
v.addEventListener("loadeddata", () => {{ v.currentTime = 0.5; }});
v.addEventListener("seeked", () => {{
  const c = document.getElementById("c"); c.width = v.videoWidth; c.height = v.videoHeight;
  const g = c.getContext("2d"); g.drawImage(v, 0, 0);
  const d = g.getImageData(0, 0, c.width, c.height).data; let s = [0, 0, 0];
  for (let i = 0; i < d.length; i += 4) {{ s[0] += d[i]; s[1] += d[i + 1]; s[2] += d[i + 2]; }}
  const n = d.length / 4;
  out.textContent = JSON.stringify({{width: v.videoWidth, height: v.videoHeight, duration: v.duration,
                                     mean_rgb: s.map(x => x / n)}});
}});
</script></body></html>"""


def sample_video(path: Path) -> tuple[int, int, np.ndarray]:
    """A 2-second, 15 fps clip of a moving square on a coloured floor; returns (width, height, mean RGB at 0.5 s)."""
    from vision_mscp.video import write_mp4

    frames = np.zeros((30, 64, 64, 3), np.uint8)
    frames[...] = (40, 120, 200)
    for t in range(30):
        frames[t, 20:36, 2 * t : 2 * t + 16] = (250, 220, 40)
    write_mp4(path, frames, fps=15, scale=4)
    return 256, 256, frames[7].reshape(-1, 3).mean(axis=0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--browser", default=None, help="browser executable (default: the first of chromium, "
                                                   "chromium-browser, google-chrome on PATH)")
    p.add_argument("--video", type=Path, default=None, help="an MP4 to play (default: a clip written here)")
    args = p.parse_args(argv)
    browser = args.browser or next((b for b in ("chromium", "chromium-browser", "google-chrome")
                                    if shutil.which(b)), None)
    if browser is None:
        sys.exit("browser_video_check: no Chromium on PATH; install one (Debian: apt-get install chromium)")
    with tempfile.TemporaryDirectory(prefix="browser_video_") as tmp:
        folder = Path(tmp)
        expected = None
        video = args.video.resolve() if args.video else folder / "clip.mp4"
        if args.video is None:
            expected = sample_video(video)
        page = folder / "page.html"
        page.write_text(PAGE.format(src=video.as_uri()))
        cmd = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--autoplay-policy=no-user-gesture-required",
               "--allow-file-access-from-files", "--virtual-time-budget=10000", "--dump-dom", page.as_uri()]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    m = re.search(r'<pre id="out">(.*?)</pre>', proc.stdout, re.S)
    seen = json.loads(m.group(1)) if m and m.group(1) != "pending" else None
    version = subprocess.run([browser, "--version"], capture_output=True, text=True).stdout.strip()
    print(f"{version}: {video.name}: {seen if seen is not None else 'no frame decoded'}")
    if not seen or "error" in seen:
        return 1
    if expected is not None:
        width, height, rgb = expected
        off = float(np.abs(np.asarray(seen["mean_rgb"]) - rgb).max())
        print(f"expected {width}x{height}, mean RGB {np.round(rgb, 1).tolist()}; browser's differs by at most {off:.1f}")
        return 0 if (seen["width"], seen["height"]) == (width, height) and off < 8 else 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
