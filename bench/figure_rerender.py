"""Stack a few re-render figures (photo | re-render | 4x difference) into one picture.

Usage: python bench/figure_rerender.py RESULTS/SCENE OUT.png [--count 4] [--width 1200]

Takes the photos of RESULTS/SCENE/relight/rerender.json at evenly spaced ranks of their sRGB
RMSE (best, middle, worst ...), so the picture shows the spread rather than the best cases, and
writes them one under the other, each labelled with its RMSE in the file name order.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("scene", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--count", type=int, default=4)
    parser.add_argument("--width", type=int, default=1200)
    args = parser.parse_args()
    folder = args.scene / "relight" / "rerender"
    entries = []
    for path in sorted(folder.glob("*.json")):
        info = json.loads(path.read_text())
        if np.isfinite(info["rmse_srgb"]):
            entries.append((info["rmse_srgb"], path.with_suffix(".png"), info["photo"]))
    if not entries:
        raise SystemExit(f"{folder}: no re-render metrics")
    entries.sort()
    picks = np.unique(np.linspace(0, len(entries) - 1, args.count).round().astype(int))
    rows = []
    for k in picks:
        rmse, png, photo = entries[int(k)]
        im = Image.open(png).convert("RGB")
        im = im.resize(
            (args.width, round(im.height * args.width / im.width)), Image.Resampling.LANCZOS
        )
        ImageDraw.Draw(im).text(
            (8, 8), f"{photo}: sRGB RMSE {rmse:.3f} (rank {k + 1} of {len(entries)})", fill="white"
        )
        rows.append(np.asarray(im))
    Image.fromarray(np.concatenate(rows, axis=0)).save(args.out)
    print(f"{args.out}: {len(rows)} of {len(entries)} photos")


if __name__ == "__main__":
    main()
