"""The relit model on disk: lighting per photo, reflectance per vertex, and the basis BRDFs.

``model.npz`` (written by the ``relight`` rule) holds

* ``light``: (I, n, n, 3) float32, texel-mean radiance of each photo's world-frame octahedral
  map (:mod:`relight.sphere`), in the gauge recorded in ``gauge``;
* ``photo_names``: (I,) the photos' file names, in the same order;
* ``weights``: (V, B, 3) float32, per-vertex RGB weights of the basis BRDFs (``weights[:, 0]``
  is the linear diffuse albedo), ``c`` (M, B, 3) and ``beta`` (V, M), the two-level model;
* ``observed``: (V,) bool, vertices fitted from data (the others are filled from neighbours
  for display only, see :func:`fill_unobserved`);
* ``basis``: JSON list of the lobes (:func:`basis_to_spec`), ``gauge``: JSON.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from relight.brdf import BRDFBasis, CookTorrance, Lafortune, Lambert, Phong
from relight.imageio import atomic_savez

__all__ = [
    "RelightModel",
    "basis_from_config",
    "basis_from_spec",
    "basis_to_spec",
    "fill_unobserved",
    "write_latlong",
]

_FORMAT = "relight-model-1"


def basis_to_spec(basis: BRDFBasis) -> list[dict[str, Any]]:
    """The basis as a JSON-able list of ``{"kind": ..., parameters}``."""
    spec: list[dict[str, Any]] = []
    for lobe in basis.lobes:
        if isinstance(lobe, Lambert):
            spec.append({"kind": "lambert"})
        elif isinstance(lobe, Phong):
            spec.append({"kind": "phong", "exponent": float(lobe.exponent)})
        elif isinstance(lobe, Lafortune):
            spec.append(
                {
                    "kind": "lafortune",
                    "cxy": float(lobe.cxy),
                    "cz": float(lobe.cz),
                    "exponent": float(lobe.exponent),
                }
            )
        elif isinstance(lobe, CookTorrance):
            spec.append(
                {
                    "kind": "cook_torrance",
                    "roughness": float(lobe.roughness),
                    "eta": float(lobe.eta),
                }
            )
        else:
            raise ValueError(f"lobe {lobe!r} cannot be written to a model file")
    return spec


def basis_from_spec(spec: list[dict[str, Any]]) -> BRDFBasis:
    """Inverse of :func:`basis_to_spec`."""
    lobes: list[Any] = []
    for k, entry in enumerate(spec):
        params = {key: v for key, v in entry.items() if key != "kind"}
        kind = entry.get("kind")
        if kind == "lambert":
            lobes.append(Lambert())
        elif kind == "phong":
            lobes.append(Phong(float(params["exponent"])))
        elif kind == "lafortune":
            lobes.append(Lafortune(float(params["cxy"]), float(params["cz"]), params["exponent"]))
        elif kind == "cook_torrance":
            lobes.append(CookTorrance(float(params["roughness"]), float(params["eta"])))
        else:
            raise ValueError(f"basis[{k}] has kind {kind!r} but expected lambert, phong, ...")
    return BRDFBasis(tuple(lobes))


def basis_from_config(reflectance: dict[str, Any], base_dir: str | Path = ".") -> BRDFBasis:
    """The basis BRDFs of a scene's ``reflectance:`` block (see the scene schema).

    ``basis: phong`` gives Lambert plus Phong lobes of ``exponents``; ``basis: merl`` gives
    Lambert plus the ``n_lobes`` largest of ``n_clusters`` k-means clusters of the Lafortune
    fits in ``merl_fits`` (:func:`relight.brdf.basis_from_merl`, Phong-shaped lobes).
    """
    kind = reflectance.get("basis", "phong")
    if kind == "phong":
        exponents = [float(e) for e in reflectance.get("exponents", [50.0, 500.0])]
        return BRDFBasis((Lambert(), *(Phong(e) for e in exponents)))
    if kind == "merl":
        from relight.brdf import basis_from_merl

        fits = reflectance.get("merl_fits")
        if not fits:
            raise ValueError("reflectance.basis is 'merl' but reflectance.merl_fits is not given")
        path = Path(fits) if Path(fits).is_absolute() else Path(base_dir) / fits
        if not path.is_file():
            raise ValueError(f"reflectance.merl_fits: {path} is not a file")
        basis, _ = basis_from_merl(
            path,
            n_clusters=int(reflectance.get("n_clusters", 10)),
            n_lobes=int(reflectance.get("n_lobes", 6)),
            shape="phong",
        )
        return basis
    raise ValueError(f"reflectance.basis={kind!r} but expected 'phong' or 'merl'")


def fill_unobserved(
    faces: np.ndarray, values: np.ndarray, observed: np.ndarray, sweeps: int = 200
) -> np.ndarray:
    """Give unobserved vertices the mean of their filled neighbours (for display and export).

    Parameters
    ----------
    faces : ndarray of shape (F, 3)
    values : ndarray of shape (V, ...)
    observed : ndarray of shape (V,), bool
    sweeps : int
        Most rounds of growing the filled region by one ring of neighbours.

    Returns
    -------
    filled : ndarray like ``values``
        Observed vertices unchanged; others the mean over filled neighbours, ring by ring
        from the observed region (vertices no path reaches stay 0).
    """
    n_v = values.shape[0]
    if observed.shape != (n_v,):
        raise ValueError(f"{observed.shape=} but expected ({n_v},)")
    out = np.where(observed.reshape((n_v,) + (1,) * (values.ndim - 1)), values, 0.0)
    from relight.mesh import vertex_adjacency

    adj = vertex_adjacency(faces, n_v)
    done = observed.copy()
    flat = out.reshape(n_v, -1)
    for _ in range(sweeps):
        if done.all():
            break
        counts = adj @ done.astype(np.float64)
        grow = (~done) & (counts > 0)
        if not grow.any():
            break
        sums = adj @ (flat * done[:, None])
        flat[grow] = sums[grow] / counts[grow, None]
        done |= grow
    return flat.reshape(values.shape)


@dataclass(frozen=True, kw_only=True)
class RelightModel:
    """The inverse renderer's result (see the module docstring for the fields)."""

    light: np.ndarray
    photo_names: list[str]
    weights: np.ndarray
    c: np.ndarray
    beta: np.ndarray
    observed: np.ndarray
    basis: BRDFBasis
    gauge: dict[str, Any]

    @property
    def resolution(self) -> int:
        return int(self.light.shape[1])

    def light_of(self, photo: str) -> np.ndarray:
        """The octahedral map (n, n, 3) of a photo, by file name or stem."""
        for k, name in enumerate(self.photo_names):
            if photo in (name, Path(name).stem):
                return np.asarray(self.light[k])
        raise KeyError(f"no photo {photo!r} in the model (photos: {self.photo_names[:5]}...)")

    def save(self, path: str | Path) -> None:
        atomic_savez(
            path,
            format=np.array(_FORMAT),
            light=self.light.astype(np.float32),
            photo_names=np.array(self.photo_names),
            weights=self.weights.astype(np.float32),
            c=self.c,
            beta=self.beta.astype(np.float32),
            observed=self.observed,
            basis=np.array(json.dumps(basis_to_spec(self.basis))),
            gauge=np.array(json.dumps(self.gauge)),
        )

    @classmethod
    def load(cls, path: str | Path) -> RelightModel:
        try:
            with np.load(path) as f:
                if "format" not in f.files or str(f["format"]) != _FORMAT:
                    raise ValueError(f"{path}: not a relight model (expected format {_FORMAT})")
                return cls(
                    light=f["light"],
                    photo_names=[str(x) for x in f["photo_names"]],
                    weights=f["weights"],
                    c=f["c"],
                    beta=f["beta"],
                    observed=f["observed"],
                    basis=basis_from_spec(json.loads(str(f["basis"]))),
                    gauge=json.loads(str(f["gauge"])),
                )
        except (OSError, KeyError) as err:
            raise ValueError(f"{path}: cannot read the relight model ({err})") from err


def write_latlong(model_path: str | Path, photo: str, out: str | Path, height: int = 128) -> None:
    """Write one photo's estimated lighting as a linear lat-long EXR (height, 2 height)."""
    from relight.imageio import write_exr
    from relight.sphere import oct_to_latlong

    model = RelightModel.load(model_path)
    latlong = oct_to_latlong(model.light_of(photo), height, 2 * height)
    write_exr(out, np.maximum(latlong, 0.0).astype(np.float32))
