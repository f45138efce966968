"""The README's picture: demo photos, their validity masks, and the samples drawn back.

Usage: python bench/figure_demo.py [RESULTS_DIR] [OUT_PNG]
(defaults: results/demo, docs/img/demo.png; run `make demo` first)

Row 1: four of the synthetic photos. Row 2: the linearise stage's validity mask (white = usable;
the object less its overexposed highlights). Row 3: every vertex with a sample in that photo,
drawn at its projection in its sampled linear colour (sRGB-encoded for display), black where the
sample has zero confidence (grazing, or its footprint overexposed).
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from relight.imageio import read_mask, read_photo, write_png
from relight.linearise import linear_to_srgb
from relight.samples import load_samples


def main() -> None:
    base = Path(sys.argv[1] if len(sys.argv) > 1 else "results/demo")
    out = Path(sys.argv[2] if len(sys.argv) > 2 else "docs/img/demo.png")
    samples = load_samples(base / "samples" / "samples.npz")
    tiles = []
    for p, name in enumerate(list(samples["photo_names"])[:4]):
        stem = Path(str(name)).stem
        photo = read_photo(base / "synthetic" / "photos" / str(name)).pixels
        h, w = photo.shape[:2]
        valid = read_mask(base / "images" / f"{stem}.mask.png")
        splat = np.zeros((h, w, 3), np.float32)
        sel = samples["photo"] == p
        uv = samples["uv"][sel]
        colour = np.where(
            samples["confidence"][sel, None] > 0,
            linear_to_srgb(np.clip(samples["rgb"][sel], 0, 1)),
            0.0,
        )
        for (u, v), c in zip(uv, colour, strict=True):
            cv2.circle(
                splat,
                (int(u * 4), int(v * 4)),
                6,
                tuple(float(x) for x in c),
                -1,
                lineType=cv2.LINE_AA,
                shift=2,
            )
        column = np.concatenate(
            [photo, np.repeat(valid[..., None], 3, 2).astype(np.float32), splat], axis=0
        )
        tiles.append(column)
    grid = np.concatenate(tiles, axis=1)
    write_png(out, np.round(np.clip(grid, 0, 1) * 255).astype(np.uint8))
    print(f"wrote {out} ({grid.shape[1]} x {grid.shape[0]})")


if __name__ == "__main__":
    main()
