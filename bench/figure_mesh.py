"""Picture of a reconstructed mesh seen through registered cameras, beside the photos.

    python bench/figure_mesh.py RESULTS/SCENE docs/img/liberty_mesh.png [--views 3]

Headless: the mesh is ray cast (relight.render.rasterize) through the scene's cameras
(``sfm/cameras``, the registered photos' own cameras, distortion included) and shaded with a
headlight plus a little light from above; each column is a photo (top) and the mesh from its
camera (bottom). The views are the registered photos with the most mesh coverage, spread over
the azimuth around the object.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from relight.cameras import read_colmap_model
from relight.imageio import read_photo
from relight.mesh import load_mesh
from relight.raycast import RayCaster
from relight.render import rasterize


def shade(mesh, view, caster, height: int) -> tuple[np.ndarray, np.ndarray]:
    scale = height / view.height
    normals, coverage = rasterize(mesh, view, mesh.normals, caster, supersample=1)
    n = normals / np.maximum(np.linalg.norm(normals, axis=2, keepdims=True), 1e-9)
    rot = view.cam_from_world[:, :3]
    to_camera = -rot[2]  # world direction from the object towards the camera (its -z axis)
    light = 0.75 * np.clip(n @ to_camera, 0, 1) + 0.25 * np.clip(n @ np.array([0, 0, 1.0]), 0, 1)
    grey = np.where(coverage > 0, 0.08 + 0.85 * light, 1.0)
    size = (round(view.width * scale), height)
    grey = cv2.resize(grey.astype(np.float32), size, interpolation=cv2.INTER_AREA)
    return grey, coverage


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scene_results", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--views", type=int, default=3)
    parser.add_argument("--height", type=int, default=420)
    args = parser.parse_args()
    base = args.scene_results
    mesh = load_mesh(base / "mesh" / "mesh.ply")
    caster = RayCaster(mesh.vertices, mesh.faces, threads=2)
    inventory = json.loads((base / "inventory.json").read_text())
    paths = {p["name"]: p["path"] for p in inventory["photos"]}
    views = read_colmap_model(base / "sfm" / "cameras")
    # spread the chosen views over the azimuth of the camera centres (the object is at 0)
    azimuth = np.array([np.arctan2(v.centre[1], v.centre[0]) for v in views])
    order = np.argsort(azimuth)
    picks = [views[order[int(k)]] for k in np.linspace(0, len(views) - 1, args.views).round()]
    columns = []
    for view in picks:
        grey, _ = shade(mesh, view, caster, args.height)
        pixels = read_photo(paths[view.name]).pixels[..., :3].astype(np.float32)
        photo = cv2.resize(pixels, grey.shape[::-1], interpolation=cv2.INTER_AREA)
        render = np.repeat(grey[..., None], 3, axis=2)
        columns.append(np.concatenate([photo, render], axis=0))
    gap = np.ones((columns[0].shape[0], 8, 3), np.float32)
    strip = columns[0]
    for col in columns[1:]:
        strip = np.concatenate([strip, gap, col], axis=1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    code = np.round(np.clip(strip, 0, 1) * 255).astype(np.uint8)
    cv2.imwrite(str(args.out), cv2.cvtColor(code, cv2.COLOR_RGB2BGR))
    names = [v.name for v in picks]
    print(f"{args.out}: {len(picks)} views of {mesh.n_vertices} vertices: {names}")


if __name__ == "__main__":
    main()
