"""The albedo the samples allow: a per-vertex fit with the true lights and specular weights.

Usage: python bench/albedo_oracle.py RESULTS/SCENE [RESULTS/SCENE ...] [--variants]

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

``--variants`` prints instead the same fit under the true or the fitted lights and specular
weights, with the samples' plain or ``unresolved_error`` weights (:func:`variants`).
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
    names, vertex, y, kappa = d.names, d.vertex, d.y, d.kappa
    rows, mesh, truth, w_true = d.rows, d.mesh, d.truth, d.w_true
    n_v, n = mesh.n_vertices, rows.resolution
    a = light_radiance(d, np.stack([true_light(base, name, n) for name in names]))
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


def light_radiance(d: OracleData, lights: np.ndarray) -> np.ndarray:
    """(P, B, 3): every sample's basis radiance under per-photo octahedral maps (I, n, n, 3)."""
    a = np.zeros((len(d.y), d.rows.n_lobes, 3))
    for i, sl in enumerate(photo_ranges(d.photo, len(d.names))):
        hat = haar2d(lights[i].transpose(2, 0, 1)).transpose(1, 2, 0)
        a[sl] = d.rows.subset(sl).basis_radiance(hat)
    return a


def variants(base: Path) -> None:
    """The albedo under the true or the fitted lights, specular weights and sample weights.

    Each line fits a free RGB albedo per vertex (weighted least squares, as :func:`oracle`) with
    the lights of the truth or of the fit (``relight/model.npz``), the specular weights of the
    truth or of the fit (not the true ones under the fitted lights: those carry the fit's scale
    per channel, the true weights the truth's), and the samples' confidences either as they are
    or divided by ``1 + (alpha s / tau)^2`` (``alpha`` 0.5, ``s`` the sharpest lobe's predicted
    radiance, ``tau`` the residuals' robust scale), the factor of ``inverse.unresolved_error``.
    It prints the albedo's PSNR per vertex and in the held-out images.
    """
    d = load(base)
    fit = np.load(base / "relight" / "model.npz")
    n_v, n = d.mesh.n_vertices, d.rows.resolution
    a_true = light_radiance(d, np.stack([true_light(base, name, n) for name in d.names]))
    a_fit = light_radiance(d, fit["light"])
    used = d.kappa > 0
    vertex, albedo = d.vertex, d.truth["albedo"]
    observed = fit["observed"].astype(bool)
    print(
        f"{base.name}: the fit itself, per vertex "
        f"{psnr_hdr(fit['weights'][observed, 0], albedo[observed], scale=True):.2f} dB"
    )
    for light_name, a in (("true", a_true), ("fitted", a_fit)):
        for spec_name, w in (("true", d.w_true), ("fitted", fit["weights"])):
            if light_name == "fitted" and spec_name == "true":
                continue  # the true weights carry the truth's gauge, the fitted lights the fit's
            for alpha in (0.0, 0.5):
                wv = w[vertex]
                specular = np.einsum("pbc,pbc->pc", a[:, 1:], wv[:, 1:])
                k = np.repeat(d.kappa[:, None], 3, axis=1)
                if alpha:
                    sharp = a[:, -1] * wv[:, -1]
                    resid = d.y - np.einsum("pbc,pbc->pc", a, wv)
                    tau = 1.4826 * np.median(np.abs(resid[used]))
                    k = k / (1.0 + (alpha * sharp / tau) ** 2)
                num, den = np.zeros((n_v, 3)), np.zeros((n_v, 3))
                np.add.at(num, vertex[used], k[used] * a[used, 0] * (d.y[used] - specular[used]))
                np.add.at(den, vertex[used], k[used] * a[used, 0] ** 2)
                seen = np.bincount(vertex[used], minlength=n_v) > 0
                est = num / np.maximum(den, 1e-300)
                value = psnr_hdr(est[seen], albedo[seen], scale=True)
                print(
                    f"  lights {light_name}, specular {spec_name}, alpha {alpha}: "
                    f"per vertex {value:.2f} dB;",
                    end="",
                )
                images(base, d.mesh, est, albedo, seen)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("scenes", type=Path, nargs="+")
    parser.add_argument(
        "--variants",
        action="store_true",
        help="the albedo under true or fitted lights and specular weights, with and without "
        "the unresolved lobe's sample weights (needs relight/model.npz)",
    )
    args = parser.parse_args()
    for base in args.scenes:
        if args.variants:
            variants(base)
        else:
            oracle(base)


if __name__ == "__main__":
    main()
