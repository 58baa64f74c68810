"""Regenerate the plots shown in the docs (docs/images/*.png) with the commands that make them.

    python docs/make_images.py          # about 3 minutes: a deployment, two runs, an excitation

Every image is what the command writes, scaled to at most 1000 px wide (small in the repo).
The commands run against an `omniwheel up` on a free loopback port ($OMNIWHEEL_ENDPOINT).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

IMAGES = Path(__file__).resolve().parent / "images"
SLALOM = {"task": {"type": "waypoints", "points": [[0.9, -0.25], [1.7, 0.25],
                                                   [2.5, -0.25, 3.14159]], "duration": 5.0},
          "objective": "energy",
          "obstacles": [{"type": "circle", "center": [0.9, 0.25], "radius": 0.12},
                        {"type": "circle", "center": [1.7, -0.25], "radius": 0.12},
                        {"type": "circle", "center": [2.5, 0.25], "radius": 0.12}]}
PAST_POSTS = {"task": {"type": "waypoints", "points": [[0.9, -0.25], [1.7, 0.25],
                                                       [2.5, -0.25, 3.14159]]},
              "obstacles": SLALOM["obstacles"][:2]}


def omniwheel(*args: str, env=None) -> None:
    print("$ omniwheel " + " ".join(args), flush=True)
    subprocess.run([sys.executable, "-m", "omniwheel", *args], check=True, env=env)


def shrink(path: Path, width: int = 1000) -> None:
    """Scale ``path`` down to ``width`` px (keeping its aspect) and save it optimised."""
    from PIL import Image

    with Image.open(path) as im:
        im = im.convert("RGB")
        if im.width > width:
            im = im.resize((width, round(im.height * width / im.width)), Image.LANCZOS)
        im.quantize(colors=96, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)


def main() -> None:
    from omniwheel.bridge.demo import free_endpoint

    IMAGES.mkdir(exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="omniwheel-images-"))
    env = dict(os.environ, OMNIWHEEL_ENDPOINT=free_endpoint())
    omniwheel("plan", json.dumps(PAST_POSTS), "--plot", str(IMAGES / "plan.png"))
    omniwheel("tune", "pid", "--no-progress", "--json", "--plot", str(IMAGES / "fig7.png"))
    up = subprocess.Popen([sys.executable, "-m", "omniwheel", "up", "--log-dir", str(work)],
                          env=env, stdout=subprocess.DEVNULL)
    try:
        run = str(work / "run.mcap")
        omniwheel("track", json.dumps(SLALOM), "--plot", str(IMAGES / "track.png"),
                  "--record", run, env=env)
        omniwheel("replay", run, "--plot", str(IMAGES / "replay.png"), env=env)
        excite = str(work / "excite.mcap")
        omniwheel("identify", "excite", "--record", excite, env=env)
        omniwheel("identify", excite, "--out", str(work / "fitted.toml"), "--plot",
                  str(IMAGES / "fit.png"), env=env)
    finally:
        up.send_signal(signal.SIGINT)
        up.wait()
    omniwheel("experiments", "paper", "--seeds", "2", "--out", str(work / "experiments"))
    for name in ("figure8_lines.png", "figure10_circle_with_rotation.png"):
        shutil.copy(work / "experiments" / name, IMAGES / name)
    for png in IMAGES.glob("*.png"):
        shrink(png)
        print(f"{png.relative_to(IMAGES.parent.parent)}: {png.stat().st_size // 1024} kB")
    shutil.rmtree(work)


if __name__ == "__main__":
    main()
