"""Transport assembly: time and error versus map resolution and K, direct versus rotation.

Usage: python bench/transport.py [--vertices-scene torus] [--full] [--subset N]

The scene is a self-occluding torus of 100 000 vertices seen by 13 cameras of 800 x 600 (as in
bench/visibility_samples.py). Its samples come from relight.samples (random textures: only the
geometry matters here).

- Error: on a random subset of samples (default 2000), the radiance predicted by the truncated
  rows under an environment map (the Uffizi probe when ../shared/data is present, else a sky),
  for a diffuse + glossy + specular mixture, against a reference of direct evaluation at n = 64,
  supersampling 4, nothing truncated. Relative L2 error over the subset.
- Time: with --full, the assembly of all samples' rows (every photo), 2 cores, per setting.

Prints Markdown tables.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from pathlib import Path

import numpy as np
import trimesh

from relight import sphere
from relight.brdf import BRDFBasis, Lambert, Phong
from relight.cameras import pinhole_view
from relight.haar import haar2d
from relight.mesh import make_mesh, vertex_areas
from relight.raycast import RayCaster
from relight.render import envmap_radiance
from relight.rotation import RotationTable, build_rotation_table
from relight.samples import SampleOptions, sample_photo
from relight.synthetic import _look_at, _rotate_envmap_z, sky_envmap
from relight.transport import Method, TransportOptions, assemble_transport
from relight.visibility import VisibilityOptions, compute_visibility

ROOT = Path(__file__).resolve().parents[1]
BASIS = BRDFBasis(lobes=(Lambert(), Phong(50.0), Phong(500.0)))


def scene(n_photos: int = 13):
    torus = trimesh.creation.torus(
        major_radius=1.0, minor_radius=0.4, major_sections=400, minor_sections=250
    )
    mesh = make_mesh(torus.vertices, torus.faces)
    caster = RayCaster(mesh.vertices, mesh.faces, threads=1)
    areas = vertex_areas(mesh.vertices, mesh.faces)
    rng = np.random.default_rng(0)
    vertex, views = [], []
    for k in range(n_photos):
        az, el = 2 * math.pi * k / n_photos, math.radians(20 + 30 * (k % 3))
        centre = 4.0 * np.array(
            [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)]
        )
        view = pinhole_view(
            f"p{k}.jpg",
            width=800,
            height=600,
            focal=900.0,
            cam_from_world=_look_at(centre, np.zeros(3)),
        )
        image = rng.uniform(0, 1, (600, 800, 3)).astype(np.float32)
        s = sample_photo(
            mesh, view, image, np.ones((600, 800), bool), caster, SampleOptions(), areas=areas
        )
        vertex.append(s.vertex)
        views.append(s.view_world)
    photo = np.concatenate([np.full(len(v), k) for k, v in enumerate(vertex)])
    return mesh, np.concatenate(vertex), np.concatenate(views).astype(np.float64), photo


def environment() -> np.ndarray:
    probe = ROOT.parent / "shared" / "data" / "envmaps" / "uffizi.hdr"
    if probe.is_file():
        from relight.imageio import read_photo

        return _rotate_envmap_z(read_photo(probe).pixels, 0.0, 128)
    return sky_envmap(128, np.array([0.5, 0.3, 0.8]))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--subset", type=int, default=2000)
    parser.add_argument("--full", action="store_true", help="also time all samples")
    args = parser.parse_args()
    t0 = time.perf_counter()
    mesh, vertex, views, _ = scene()
    print(
        f"{mesh.n_vertices} vertices, {len(vertex)} samples over 13 photos "
        f"({time.perf_counter() - t0:.1f} s to sample); {os.cpu_count()} cores, "
        f"{time.strftime('%Y-%m-%d')}\n"
    )
    env = environment()
    rng = np.random.default_rng(1)
    sub = np.sort(rng.choice(len(vertex), size=min(args.subset, len(vertex)), replace=False))
    weights = np.zeros((len(sub), 3, 3), np.float32)
    weights[:, 0], weights[:, 1], weights[:, 2] = 0.5, 0.3, 0.2
    vis_cache = {}

    def visibility(n):
        if n not in vis_cache:
            vis_cache[n] = compute_visibility(
                mesh.vertices, mesh.faces, mesh.normals, mesh.valid, VisibilityOptions(resolution=n)
            )
        return vis_cache[n]

    ref_n = 64
    ref_vis = visibility(ref_n)
    from relight.render import RenderOptions

    reference = envmap_radiance(
        mesh.normals[vertex[sub]],
        views[sub],
        ref_vis.fraction(vertex[sub]),
        weights,
        sphere.latlong_to_oct(env, ref_n, 4),
        BASIS,
        RenderOptions(supersample=4),
    )
    rows = []
    tables: dict[int, RotationTable] = {}
    for n in (8, 16, 32, 64):
        vis = visibility(n)
        light_hat = haar2d(sphere.latlong_to_oct(env, n, 4).transpose(2, 0, 1)).transpose(1, 2, 0)
        for method in (Method.DIRECT, Method.ROTATION):
            if method is Method.ROTATION and n > 32:
                continue  # a 64 x 64 pixel table for 1024 normals is about 1 GB
            table = None
            build = 0.0
            if method is Method.ROTATION:
                t1 = time.perf_counter()
                tables[n] = tables.get(n) or build_rotation_table(
                    n, n, 32, ss=4, domain="pixel", threshold=0.0
                )
                table = tables[n]
                build = time.perf_counter() - t1
            for keep in sorted({16, 64, 256, n * n}):
                if keep > n * n:
                    continue
                opts = TransportOptions(
                    resolution=n, keep=keep, method=method, local_resolution=n, rotation_grid=32
                )
                t1 = time.perf_counter()
                tr = assemble_transport(
                    BASIS,
                    mesh.normals[vertex[sub]],
                    views[sub],
                    lambda s, vis=vis: vis.fraction(vertex[sub][s]),
                    opts,
                    table=table,
                )
                secs = time.perf_counter() - t1
                pred = tr.radiance(light_hat, weights)
                err = float(np.linalg.norm(pred - reference) / np.linalg.norm(reference))
                rows.append((n, method, keep, err, secs / len(sub) * 1e6, build))
    print("| n | method | K | relative error | us per sample | table build s |")
    print("|---|---|---|---|---|---|")
    for n, method, keep, err, us, build in rows:
        print(
            f"| {n} | {method} | {keep} | {err:.4f} | {us:.1f} | {build:.1f} |"
            if method == "rotation"
            else f"| {n} | {method} | {keep} | {err:.4f} | {us:.1f} | |"
        )
    if args.full:
        print("\n| all samples | n | method | K | s |")
        print("|---|---|---|---|---|")
        for n, method, keep in (
            (16, Method.DIRECT, 128),
            (32, Method.DIRECT, 128),
            (32, Method.ROTATION, 128),
        ):
            vis = visibility(n)
            table = tables.get(n) if method is Method.ROTATION else None
            opts = TransportOptions(resolution=n, keep=keep, method=method, local_resolution=n)
            t1 = time.perf_counter()
            assemble_transport(
                BASIS,
                mesh.normals[vertex],
                views,
                lambda s, vis=vis: vis.fraction(vertex[s]),
                opts,
                table=table,
            )
            print(f"| {len(vertex)} | {n} | {method} | {keep} | {time.perf_counter() - t1:.1f} |")


if __name__ == "__main__":
    main()
