"""One photo's lighting solve with Haar-domain rows against pixel-domain rows.

Usage: python bench/lighting_rows.py RESULTS/SCENE [--photos 4] [--repeats 3]

Reads a finished scene's transport (``transport/transport.npz``), samples and fitted model
(``relight/model.npz``), builds each photo's green-channel lighting rows under the fitted
reflectance as the alternation does, and times :func:`relight.lighting.solve_lighting` on
them two ways: the Haar rows with ``transform="haar"`` (each pass's Gram carried to the pixel
domain) and the rows synthesised to pixels once (``relight.haar.ihaar2d``, timed with the
solve) with no transform. The inverse renderer takes the second where a photo has fewer rows
than texels. Prints one Markdown row per photo: rows, the median seconds of each, their
ratio, and the largest difference of the two maps relative to the map's peak.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from albedo_oracle import load_rows

from relight.haar import ihaar2d
from relight.inverse import photo_ranges
from relight.lighting import LightingOptions, solve_lighting
from relight.model import RelightModel


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("scene", type=Path, help="RESULTS/SCENE of a finished run")
    parser.add_argument("--photos", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    data, transport, index = load_rows(args.scene)
    model = RelightModel.load(args.scene / "relight" / "model.npz")
    n = transport.resolution
    vertex = data["vertex"][index].astype(np.int64)
    photo = data["photo"][index].astype(np.int64)
    rgb = data["rgb"][index].astype(np.float64)
    kappa = data["confidence"][index].astype(np.float64)
    y_scale = float(np.median(rgb[kappa > 0]))
    opts = LightingOptions()
    print(f"n = {n}, {transport.n_lobes} lobes; green channel; median of {args.repeats}\n")
    print("| photo | rows | Haar rows s | pixel rows s | ratio | max map difference / peak |")
    print("|---|---|---|---|---|---|")
    ranges = photo_ranges(photo, int(photo.max()) + 1)
    for i, sl in enumerate(ranges[: args.photos]):
        w = model.weights[vertex[sl], :, 1]
        hat = transport.subset(sl).combined(w).toarray()
        y, c = rgb[sl, 1] / y_scale, kappa[sl]

        def haar(hat_: np.ndarray = hat, y_: np.ndarray = y, c_: np.ndarray = c) -> np.ndarray:
            return solve_lighting(hat_, y_, c_, n, opts, transform="haar").light

        def pixel(hat_: np.ndarray = hat, y_: np.ndarray = y, c_: np.ndarray = c) -> np.ndarray:
            rows = ihaar2d(hat_.reshape(-1, n, n)).reshape(-1, n * n)
            return solve_lighting(rows, y_, c_, n, opts).light

        times: dict[str, list[float]] = {"haar": [], "pixel": []}
        maps: dict[str, np.ndarray] = {}
        for _ in range(args.repeats):
            for name, fn in (("haar", haar), ("pixel", pixel)):
                t0 = time.perf_counter()
                maps[name] = fn()
                times[name].append(time.perf_counter() - t0)
        th, tp = (statistics.median(times[k]) for k in ("haar", "pixel"))
        diff = float(np.abs(maps["haar"] - maps["pixel"]).max() / maps["haar"].max())
        print(f"| {i} | {hat.shape[0]} | {th:.2f} | {tp:.2f} | {tp / th:.2f} | {diff:.1e} |")


if __name__ == "__main__":
    main()
