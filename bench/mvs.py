"""CPU multi-view stereo (relight.mvs) on a synthetic scene: time per depth map and accuracy.

Usage: python bench/mvs.py [--photos 16] [--size 512] [--scales 0.5 1.0] [--threads 2]

Renders a Lambertian synthetic scene with a fine albedo texture (Mitsuba, 8 spp), samples
sparse points with tracks on the true mesh (the scene has no SfM), runs ``run_mvs`` at each
image scale, meshes the fused points with Poisson, and prints a Markdown table: seconds per
depth map (wall time of the depth-map step over the number of maps, ``--threads`` maps at
once), fused points, and precision / recall / F-score at 1 % of the bounding-box diagonal
against 200 000 area-uniform samples of the whole true mesh (hidden parts included).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh

from relight import mvs
from relight.cameras import read_colmap_model
from relight.mesh import load_mesh
from relight.synthetic import MaterialSpec, SyntheticOptions, generate_scene


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--photos", type=int, default=16)
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--scales", type=float, nargs="+", default=[0.5, 1.0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        scene = Path(tmp) / "scene"
        t0 = time.perf_counter()
        generate_scene(
            SyntheticOptions(
                n_photos=args.photos,
                width=args.size,
                height=args.size,
                spp=8,
                texture_wavelength=0.04,
                texture_contrast=0.8,
                materials=[MaterialSpec(colour=(0.7, 0.6, 0.5), lobes=(0.0, 0.0))],
                seed=args.seed,
            ),
            scene,
        )
        print(f"rendered {args.photos} photos of {args.size}^2 in {time.perf_counter() - t0:.1f} s")
        mesh = load_mesh(scene / "mesh.ply")
        views = read_colmap_model(scene / "sparse")
        sparse = mvs.visible_surface_points(mesh.vertices, mesh.faces, views, 5000, seed=0)
        truth = mvs.sample_surface(mesh.vertices, mesh.faces, 200_000, np.random.default_rng(1))
        threshold = 0.01 * mesh.diagonal
        print(
            "| MVS size | s / depth map | depth maps (s) | fusion (s) | fused points "
            "| fused P / R / F | Poisson (s) | Poisson P / R / F |"
        )
        print("|---|---|---|---|---|---|---|---|")
        for scale in args.scales:
            ws = Path(tmp) / f"ws_{scale}"
            report = mvs.run_mvs(
                scene / "sparse",
                scene / "photos",
                ws,
                masks_dir=scene / "masks",
                points=sparse,
                options=mvs.MvsOptions(image_scale=scale, num_threads=args.threads),
            )
            fused = mvs.read_fused_ply(report.fused_ply)[0]
            fp = mvs.f_score(fused, truth, threshold)
            t1 = time.perf_counter()
            mvs.surface_from_points(report.fused_ply, ws / "meshed.ply")
            t_poisson = time.perf_counter() - t1
            surface = trimesh.load_mesh(ws / "meshed.ply", process=False)
            samples = np.asarray(surface.sample(200_000, seed=0))
            mp = mvs.f_score(samples, truth, threshold)
            w, h = report.image_size
            print(
                f"| {w} x {h} | {report.seconds_per_depth_map:.2f} "
                f"| {report.seconds['depth_maps']:.1f} | {report.seconds['fusion']:.2f} "
                f"| {report.n_fused_points} "
                f"| {fp.precision:.3f} / {fp.recall:.3f} / {fp.f_score:.3f} | {t_poisson:.1f} "
                f"| {mp.precision:.3f} / {mp.recall:.3f} / {mp.f_score:.3f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
