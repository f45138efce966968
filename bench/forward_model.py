"""The forward model against Mitsuba 3, per material and map resolution.

Usage: python bench/forward_model.py [--resolutions 16,32,64] [--spp 2048] [--image-spp 512]

The procedural test object (10 242 vertices) under the Uffizi probe (or a sky when
../shared/data is absent), one 256 x 256 camera. Prints a Markdown table of PSNR-H at the
visible vertices and in the image, and the time of each part.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from relight.imageio import read_photo
from relight.synthetic import _rotate_envmap_z, sky_envmap
from relight.validate import MATERIALS, compare_with_mitsuba, default_view, validation_object

PROBE = Path(__file__).resolve().parents[2] / "shared" / "data" / "envmaps" / "uffizi.hdr"


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--resolutions", default="16,32,64")
    parser.add_argument("--spp", type=int, default=2048)
    parser.add_argument("--image-spp", type=int, default=512)
    args = parser.parse_args()
    mesh = validation_object(5)
    view = default_view(256, 256)
    if PROBE.is_file():
        env, light = _rotate_envmap_z(read_photo(PROBE).pixels, 0.3, 128), "uffizi"
    else:
        env, light = sky_envmap(128, np.array([0.5, 0.3, 0.8])), "sky"
    print(
        f"light {light}, reference {args.spp} paths per vertex, image {args.image_spp} spp, "
        f"{time.strftime('%Y-%m-%d')}\n"
    )
    print(
        "| material | n | vertices | PSNR-H vertices | PSNR-L vertices | PSNR-H image | "
        "ref. noise | ours s | visibility s |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for material in MATERIALS:
        for n in (int(x) for x in args.resolutions.split(",")):
            r = compare_with_mitsuba(
                mesh, view, env, material, n, reference_spp=args.spp, image_spp=args.image_spp
            )
            print(
                f"| {material} | {n} | {r.n_vertices} | {r.psnr_h_vertices:.2f} | "
                f"{r.psnr_l_vertices:.2f} | {r.psnr_h_image:.2f} | "
                f"{r.reference_noise:.4f} | {r.seconds['ours_vertices']:.1f} | "
                f"{r.seconds['visibility']:.1f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
