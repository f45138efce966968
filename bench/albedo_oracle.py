"""The albedo the samples allow: a per-vertex fit with the true lights and specular weights.

Usage: python bench/albedo_oracle.py RESULTS/SCENE [RESULTS/SCENE ...]

For a finished synthetic scene (samples, transport and synthetic/ ground truth), the diffuse
albedo of every vertex is fitted by weighted least squares to its samples, given each photo's
true environment map (``synthetic/envmaps``, converted to the transport's octahedral map) and
the true specular weights. Its PSNR against the true albedo (per-channel scale) is the ceiling
that the samples and the forward model set for the inverse renderer; the script prints it
overall, by samples per vertex, by normal direction and for vertices on and off material
boundaries, with the samples' relative error against the true model's prediction, and the fitted
model's albedo PSNR when ``relight/model.npz`` exists. Where the scene has held-out photos, it
also prints the oracle's albedo PSNR in their images, the figure that ``evaluate`` reports as
"in images" (the held-out views' masked pixels pooled, one scale per channel; vertices no
sample saw take their neighbours' albedo, as in every render of the product).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from relight import sphere
from relight.evaluation import albedo_pixels_in_view, albedo_psnr, held_out_photos
from relight.haar import haar2d
from relight.imageio import read_mask, read_photo
from relight.inverse import photo_ranges
from relight.mesh import Mesh, load_mesh
from relight.metrics import psnr_hdr
from relight.model import fill_unobserved
from relight.raycast import RayCaster
from relight.samples import load_samples
from relight.transport import Transport


@dataclass(frozen=True)
class OracleData:
    """A finished synthetic scene's fitted samples, transport rows and true reflectance."""

    names: list[str]
    photo: np.ndarray  # (P,) photo of each transport row's sample
    vertex: np.ndarray  # (P,)
    y: np.ndarray  # (P, 3) linear RGB
    kappa: np.ndarray  # (P,)
    rows: Transport
    mesh: Mesh
    truth: Any  # synthetic/truth.npz
    w_true: np.ndarray  # (V, B, 3): true Lambert albedo, then the true lobe weights


def load_rows(base: Path) -> tuple[dict[str, Any], Transport, np.ndarray]:
    """A finished scene's samples, its transport rows and which samples those rows are."""
    data = load_samples(base / "samples" / "samples.npz")
    rows = Transport.load(base / "transport" / "transport.npz")
    if rows.sample_index is None:
        raise SystemExit(f"{base}: transport has no sample_index")
    return data, rows, rows.sample_index


def load(base: Path) -> OracleData:
    """Read ``base`` (a scene's results folder); the true weights in the transport's basis.

    The transport's basis is taken to be Lambert followed by the generator's lobes in order
    (the workflow's default Phong 50 and 500 and the scenes' ``lobe_exponents``).
    """
    data, rows, index = load_rows(base)
    truth = np.load(base / "synthetic" / "truth.npz")
    mesh = load_mesh(base / "geometry" / "mesh.ply")
    n_v, n_b = mesh.n_vertices, rows.n_lobes
    w_true = np.zeros((n_v, n_b, 3))
    w_true[:, 0] = truth["albedo"]
    lobes = truth["lobe_weights"]
    for b in range(1, min(n_b, lobes.shape[1] + 1)):
        w_true[:, b] = lobes[:, b - 1, None]
    return OracleData(
        names=[str(x) for x in data["photo_names"]],
        photo=data["photo"][index],
        vertex=data["vertex"][index].astype(np.intp),
        y=data["rgb"][index].astype(np.float64),
        kappa=data["confidence"][index].astype(np.float64),
        rows=rows,
        mesh=mesh,
        truth=truth,
        w_true=w_true,
    )


def true_light(base: Path, name: str, n: int) -> np.ndarray:
    """A training photo's true environment map as the transport's octahedral map (n, n, 3)."""
    env = read_photo(base / "synthetic" / "envmaps" / f"{Path(name).stem}.exr").pixels
    return np.asarray(sphere.latlong_to_oct(env, n, ss=4))


def oracle(base: Path) -> None:
    d = load(base)
    names, photo, vertex, y, kappa = d.names, d.photo, d.vertex, d.y, d.kappa
    rows, mesh, truth, w_true = d.rows, d.mesh, d.truth, d.w_true
    n_v, n_b, n = mesh.n_vertices, rows.n_lobes, rows.resolution
    a = np.zeros((len(y), n_b, 3))
    for i, sl in enumerate(photo_ranges(photo, len(names))):
        light = true_light(base, names[i], n)
        a[sl] = rows.subset(sl).basis_radiance(haar2d(light.transpose(2, 0, 1)).transpose(1, 2, 0))
    used = kappa > 0
    pred = np.einsum("pbc,pbc->pc", a, w_true[vertex])
    ratio = y[used].sum(1) / np.maximum(pred[used].sum(1), 1e-12)
    print(f"{base.name}: {int(used.sum())} samples, relative error of the true model's prediction")
    print(f"  median {np.median(np.abs(ratio - 1)):.4f}")
    specular = np.einsum("pbc,pbc->pc", a[:, 1:], w_true[vertex][:, 1:])
    num, den, count = np.zeros((n_v, 3)), np.zeros((n_v, 3)), np.zeros(n_v)
    k = kappa[used, None]
    np.add.at(num, vertex[used], k * a[used, 0] * (y[used] - specular[used]))
    np.add.at(den, vertex[used], k * a[used, 0] ** 2)
    np.add.at(count, vertex[used], 1)
    est = num / np.maximum(den, 1e-300)
    albedo = truth["albedo"]
    seen = count > 0

    def show(label: str, sel: np.ndarray) -> None:
        value = psnr_hdr(est[sel], albedo[sel], scale=True)
        print(f"  {label}: {int(sel.sum())} vertices, {value:.2f} dB")

    show("oracle albedo PSNR, all seen", seen)
    for least in (2, 4, 8):
        show(f">= {least} samples", count >= least)
    nz = mesh.normals[:, 2]
    for lo, hi in ((-1.0, -0.5), (-0.5, 0.0), (0.0, 0.5), (0.5, 1.01)):
        show(f"normal z in [{lo}, {hi})", seen & (nz >= lo) & (nz < hi))
    material = truth["material"]
    boundary = np.zeros(n_v, dtype=bool)
    for i0, i1 in ((0, 1), (1, 2), (2, 0)):
        f = mesh.faces
        cut = material[f[:, i0]] != material[f[:, i1]]
        boundary[f[cut, i0]] = boundary[f[cut, i1]] = True
    show("on material boundaries", seen & boundary)
    show("off material boundaries", seen & ~boundary)
    images(base, mesh, est, albedo, seen)
    model = base / "relight" / "model.npz"
    if model.is_file():
        fit = np.load(model)
        observed = fit["observed"].astype(bool)
        value = psnr_hdr(fit["weights"][observed, 0], albedo[observed], scale=True)
        print(f"  fitted model: {value:.2f} dB; against the oracle: ", end="")
        both = observed & seen
        print(f"{psnr_hdr(fit['weights'][both, 0], est[both], scale=True):.2f} dB")


def images(base: Path, mesh: Mesh, est: np.ndarray, albedo: np.ndarray, seen: np.ndarray) -> None:
    """Print the oracle's albedo PSNR in the held-out images (as ``evaluate`` scores it)."""
    synthetic = base / "synthetic"
    tests = held_out_photos(synthetic)
    if not tests:
        print("  in the held-out images: the scene has none")
        return
    filled = fill_unobserved(mesh.faces, est[:, None, :], seen)[:, 0, :]
    caster = RayCaster(mesh.vertices, mesh.faces)
    pixels = []
    for entry in tests:
        view = entry["view"]
        mask = read_mask(synthetic / entry["mask"], shape=(view.height, view.width))
        pixels.append(albedo_pixels_in_view(mesh, view, mask, filled, albedo, caster))
    both = np.concatenate(pixels)
    score = albedo_psnr(both[:, :3], both[:, 3:], np.ones(len(both), bool))
    print(f"  oracle albedo PSNR in the {len(tests)} held-out images: {score['psnr']:.2f} dB")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("scenes", type=Path, nargs="+")
    for base in parser.parse_args().scenes:
        oracle(base)


if __name__ == "__main__":
    main()
