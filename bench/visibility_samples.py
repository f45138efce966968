"""Visibility and samples at the size of a real scene: 100K vertices, 13 photos of 800 x 600.

Usage: python bench/visibility_samples.py [--runs N]

The mesh is a torus (self-occluding) of 100 000 vertices; the photos are random textures (only
the timing matters here, accuracy is in tests/test_accuracy.py). Prints a Markdown table of
medians over N runs (default 3).
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time

import numpy as np
import trimesh

from relight.cameras import pinhole_view
from relight.mesh import make_mesh, vertex_areas
from relight.raycast import RayCaster
from relight.samples import SampleOptions, sample_photo
from relight.synthetic import _look_at
from relight.visibility import VisibilityOptions, compute_visibility


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--photos", type=int, default=13)
    args = parser.parse_args()
    torus = trimesh.creation.torus(
        major_radius=1.0, minor_radius=0.4, major_sections=400, minor_sections=250
    )
    mesh = make_mesh(torus.vertices, torus.faces)
    rng = np.random.default_rng(0)
    w, h = 800, 600
    views = []
    for k in range(args.photos):
        az, el = 2 * math.pi * k / args.photos, math.radians(20 + 30 * (k % 3))
        centre = 4.0 * np.array(
            [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)]
        )
        views.append(
            pinhole_view(
                f"p{k}.jpg",
                width=w,
                height=h,
                focal=900.0,
                cam_from_world=_look_at(centre, np.zeros(3)),
            )
        )
    images = [rng.uniform(0, 1, (h, w, 3)).astype(np.float32) for _ in views]
    valid = np.ones((h, w), bool)
    caster = RayCaster(mesh.vertices, mesh.faces, threads=1)
    areas = vertex_areas(mesh.vertices, mesh.faces)
    rows: dict[str, list[float]] = {}
    for res in (16, 32, 64):
        times = []
        for _ in range(args.runs if res <= 32 else 1):
            t0 = time.perf_counter()
            compute_visibility(
                mesh.vertices,
                mesh.faces,
                mesh.normals,
                mesh.valid,
                VisibilityOptions(resolution=res, threads=2),
            )
            times.append(time.perf_counter() - t0)
        rows[f"visibility n={res} (2 threads), {mesh.n_vertices} vertices"] = times
    per_photo, counts = [], []
    for _ in range(args.runs):
        t0 = time.perf_counter()
        for view, image in zip(views, images, strict=True):
            s = sample_photo(mesh, view, image, valid, caster, SampleOptions(), areas=areas)
            counts.append(len(s.vertex))
        per_photo.append((time.perf_counter() - t0) / len(views))
    rows[f"samples, one 800x600 photo (1 thread; median {int(np.median(counts))} samples)"] = (
        per_photo
    )
    print(
        f"{os.cpu_count()} cores, {time.strftime('%Y-%m-%d')}, medians of {args.runs} runs "
        "(n=64: one run)\n"
    )
    print("| step | median s |")
    print("|---|---|")
    for name, times in rows.items():
        print(f"| {name} | {statistics.median(times):.2f} |")


if __name__ == "__main__":
    main()
