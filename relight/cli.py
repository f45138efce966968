"""``relight-render``: relight a mesh with per-vertex reflectance from a camera.

Renders a camera of a COLMAP model (chosen by image name) under an environment map (lat-long
.hdr/.exr in the world frame) or a point/distant light, to a linear EXR and an sRGB PNG::

    relight-render --mesh results/demo/geometry/mesh.ply \\
        --materials results/demo/relight/model.npz \\
        --cameras results/demo/geometry/cameras --image view_000.png \\
        --envmap my_probe.hdr --out relit/view_000

Reflectance files: the inverse renderer's ``relight/model.npz``, or a synthetic ground truth
``truth.npz`` (``albedo`` (n, 3), ``lobe_weights`` (n, L), ``lobe_exponents`` (L,): a Lambertian
term plus normalised Phong lobes).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np

from relight.brdf import BRDFBasis, Lambert, Phong
from relight.cameras import CameraError, read_colmap_model
from relight.imageio import ImageError, read_photo
from relight.logs import configure
from relight.mesh import MeshError, load_mesh

__all__ = ["load_materials", "main"]

log = logging.getLogger(__name__)


def load_materials(
    path: str | Path, n_vertices: int, faces: np.ndarray | None = None
) -> tuple[BRDFBasis, np.ndarray]:
    """Read per-vertex reflectance into a basis and weights (n, n_lobes, 3).

    ``path`` is the inverse renderer's ``relight/model.npz`` (its basis and weights;
    unobserved vertices take their neighbours' reflectance when ``faces`` is given) or a
    synthetic ground truth ``truth.npz``.
    """
    path = Path(path)
    try:
        with np.load(path) as data:
            is_model = "format" in data.files
    except (OSError, ValueError) as err:
        raise ValueError(f"{path}: not a readable .npz reflectance file ({err})") from err
    if is_model:
        from relight.model import RelightModel, fill_unobserved

        model = RelightModel.load(path)
        if model.weights.shape[0] != n_vertices:
            raise ValueError(
                f"{path}: weights for {model.weights.shape[0]} vertices but the mesh has "
                f"{n_vertices}"
            )
        weights = np.asarray(model.weights, dtype=np.float32)
        if faces is not None:
            weights = fill_unobserved(faces, weights, model.observed).astype(np.float32)
        return model.basis, weights
    try:
        with np.load(path) as data:
            albedo = np.asarray(data["albedo"], dtype=np.float32)
            lobes = np.asarray(data["lobe_weights"], dtype=np.float32)
            exponents = [float(e) for e in data["lobe_exponents"]]
    except (OSError, ValueError, KeyError) as err:
        raise ValueError(
            f"{path}: not a reflectance file with albedo, lobe_weights and lobe_exponents ({err})"
        ) from err
    if albedo.shape != (n_vertices, 3) or lobes.shape != (n_vertices, len(exponents)):
        raise ValueError(
            f"{path}: albedo {albedo.shape} and lobe_weights {lobes.shape} do not "
            f"match the mesh's {n_vertices} vertices and {len(exponents)} lobes"
        )
    basis = BRDFBasis(lobes=(Lambert(), *(Phong(e) for e in exponents)))
    weights = np.concatenate([albedo[:, None, :], np.repeat(lobes[:, :, None], 3, axis=2)], 1)
    return basis, weights


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="relight-render", description=__doc__.split("\n\n")[0])
    p.add_argument("--mesh", required=True, help="mesh (PLY/OBJ) in the cameras' world frame")
    p.add_argument("--materials", required=True, help="per-vertex reflectance (.npz)")
    p.add_argument("--cameras", required=True, help="COLMAP model folder")
    p.add_argument("--image", required=True, help="name of the camera's image in the model")
    light = p.add_mutually_exclusive_group(required=True)
    light.add_argument("--envmap", help="lat-long environment map (.hdr/.exr), world frame")
    light.add_argument("--point-light", nargs=3, type=float, metavar=("X", "Y", "Z"))
    light.add_argument(
        "--light-direction",
        nargs=3,
        type=float,
        metavar=("X", "Y", "Z"),
        help="direction towards a distant light",
    )
    p.add_argument(
        "--intensity", type=float, default=1.0, help="point light W/sr, or distant light irradiance"
    )
    p.add_argument(
        "--resolution", type=int, default=32, help="octahedral map side for environment lighting"
    )
    p.add_argument("--exposure", type=float, default=1.0, help="scale before sRGB encoding")
    p.add_argument("--out", required=True, help="output prefix: writes PREFIX.exr, PREFIX.png")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    configure(None)
    from relight.render import render_image, write_render
    from relight.visibility import VisibilityOptions, compute_visibility

    try:
        mesh = load_mesh(args.mesh)
        basis, weights = load_materials(args.materials, mesh.n_vertices, mesh.faces)
        views = {Path(v.name).name: v for v in read_colmap_model(args.cameras)}
        if args.image not in views:
            raise ValueError(
                f"{args.cameras}: no camera for image {args.image!r} "
                f"(has {', '.join(sorted(views)[:5])}...)"
            )
        view = views[args.image]
        envmap = visibility = None
        if args.envmap:
            photo = read_photo(args.envmap)
            if not photo.is_float:
                raise ValueError(f"{args.envmap}: an environment map must be linear HDR")
            envmap = photo.pixels
            if envmap.shape[1] != 2 * envmap.shape[0]:
                raise ValueError(
                    f"{args.envmap}: lat-long maps are 2:1, got "
                    f"{envmap.shape[1]} x {envmap.shape[0]}"
                )
            visibility = compute_visibility(
                mesh.vertices,
                mesh.faces,
                mesh.normals,
                mesh.valid,
                VisibilityOptions(resolution=args.resolution, supersample=2),
            )
        image, _, _ = render_image(
            mesh,
            view,
            weights,
            basis,
            envmap=envmap,
            visibility=visibility,
            resolution=args.resolution,
            point_light=np.array(args.point_light) if args.point_light else None,
            light_direction=np.array(args.light_direction) if args.light_direction else None,
            intensity=args.intensity,
        )
    except (ValueError, MeshError, CameraError, ImageError) as err:
        print(f"relight-render: error: {err}", file=sys.stderr)
        return 2
    out = Path(args.out)
    write_render(out.with_suffix(".exr"), out.with_suffix(".png"), image, args.exposure)
    log.info("wrote %s.exr and %s.png", out, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
