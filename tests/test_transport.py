"""transport_for_samples: the transport rule's reading of mesh, samples and visibility files.

The kernels it calls (``assemble_transport``, the triple products) are tested in
test_triple.py and test_render.py; this file checks what the file-level entry adds: the sample
selection, the resolution taken from the visibility file, K capped at n^2 with it, and the
errors for files that do not belong together.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest

from relight.brdf import BRDFBasis, Lambert, Phong
from relight.mesh import Mesh, make_mesh, save_mesh_ply
from relight.samples import PhotoSamples, gather
from relight.synthetic import procedural_mesh
from relight.transport import (
    Transport,
    TransportOptions,
    assemble_transport,
    transport_for_samples,
)
from relight.visibility import Visibility, VisibilityOptions, compute_visibility

BASIS = BRDFBasis((Lambert(), Phong(50)))


def _photo_samples(rng: np.random.Generator, vertices: np.ndarray, count: int) -> PhotoSamples:
    """``count`` samples of random vertices seen from random upper-hemisphere directions."""
    vertex = np.sort(rng.choice(len(vertices), count, replace=False)).astype(np.int32)
    view = rng.normal(size=(count, 3))
    view[:, 2] = np.abs(view[:, 2]) + 0.2
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    return PhotoSamples(
        vertex=vertex,
        rgb=rng.uniform(size=(count, 3)).astype(np.float32),
        confidence=np.where(np.arange(count) % 5 == 0, 0.0, 1.0).astype(np.float32),
        flags=np.zeros(count, np.uint8),
        view_world=view.astype(np.float32),
        view_local=view.astype(np.float32),
        uv=rng.uniform(0, 100, (count, 2)).astype(np.float32),
        footprint_px=np.ones(count, np.float32),
        valid_fraction=np.ones(count, np.float32),
    )


class Files(NamedTuple):
    root: Path
    mesh: Mesh
    vis: Visibility


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> Files:
    """A 162-vertex bumpy sphere, its visibility at n = 8, and two photos of 40 samples."""
    root = tmp_path_factory.mktemp("transport")
    v, f = procedural_mesh(2, seed=3)
    mesh = make_mesh(v / np.linalg.norm(v, axis=1).max(), f)
    save_mesh_ply(root / "mesh.ply", mesh)
    vis = compute_visibility(
        mesh.vertices,
        mesh.faces,
        mesh.normals,
        mesh.valid,
        VisibilityOptions(resolution=8, threads=1),
    )
    vis.save(root / "visibility.npz")
    rng = np.random.default_rng(11)
    paths: list[str | Path] = []
    for name in ("a.png", "b.png"):
        path = root / f"{name}.npz"
        _photo_samples(rng, mesh.vertices, 40).save(path, photo=name)
        paths.append(path)
    gather(paths, root / "samples.npz")
    return Files(root, mesh, vis)


def _transport_of(samples: PhotoSamples, root: Path, tmp_path: Path) -> Transport:
    """transport_for_samples of one photo's ``samples`` with the fixture's mesh and visibility."""
    samples.save(tmp_path / "one.npz", photo="one.png")
    gather([tmp_path / "one.npz"], tmp_path / "samples.npz")
    return transport_for_samples(
        root / "mesh.ply",
        tmp_path / "samples.npz",
        root / "visibility.npz",
        BASIS,
        TransportOptions(),
    )


class TestTransportForSamples:
    def test_resolution_from_visibility_and_k_capped(self, files: Files) -> None:
        """n = 8 from the visibility file, K = 128 capped at n^2 = 64; rows as the kernel's."""
        root, mesh, vis = files
        options = TransportOptions(resolution=32, keep=128)
        got = transport_for_samples(
            root / "mesh.ply", root / "samples.npz", root / "visibility.npz", BASIS, options
        )
        assert (got.resolution, got.keep, got.n_lobes) == (8, 64, 2)
        data = np.load(root / "samples.npz")
        index = np.flatnonzero(data["confidence"] > 0)
        assert got.sample_index is not None
        np.testing.assert_array_equal(got.sample_index, index)
        assert len(index) == 64  # every fifth of 2 x 40 samples has confidence 0
        vertex = data["vertex"][index].astype(np.int64)
        want = assemble_transport(
            BASIS,
            mesh.normals[vertex],
            data["view_world"][index].astype(np.float64),
            lambda sel: vis.fraction(vertex[sel]),
            replace(options, resolution=8, keep=64),
        )
        assert got.matrix.shape == want.matrix.shape
        np.testing.assert_allclose(got.matrix.toarray(), want.matrix.toarray(), rtol=1e-6)

    def test_k_below_n_squared_is_kept(self, files: Files) -> None:
        """K = 16 < n^2 stays: each (sample, lobe) row keeps at most 16 Haar coefficients."""
        root = files.root
        got = transport_for_samples(
            root / "mesh.ply",
            root / "samples.npz",
            root / "visibility.npz",
            BASIS,
            TransportOptions(keep=16),
        )
        assert (got.resolution, got.keep) == (8, 16)
        assert got.matrix.shape == (64 * 2, 64)  # a row per sample and basis BRDF
        nnz_per_row = np.diff(got.matrix.tocsr().indptr)
        assert 8 < nnz_per_row.max() <= 16

    def test_no_sample_of_positive_confidence(self, files: Files, tmp_path: Path) -> None:
        root = files.root
        rng = np.random.default_rng(2)
        s = _photo_samples(rng, files.mesh.vertices, 10)
        s = replace(s, confidence=np.zeros(10, np.float32))
        with pytest.raises(ValueError, match=r"samples\.npz: no sample has positive confidence"):
            _transport_of(s, root, tmp_path)

    def test_samples_of_another_mesh(self, files: Files, tmp_path: Path) -> None:
        """A vertex index past the mesh: the error names both files and the counts."""
        root = files.root
        rng = np.random.default_rng(4)
        s = _photo_samples(rng, np.zeros((1000, 3)), 10)
        s = replace(s, vertex=np.arange(990, 1000, dtype=np.int32))
        with pytest.raises(ValueError, match=r"do not match the mesh .*\(162 vertices"):
            _transport_of(s, root, tmp_path)
