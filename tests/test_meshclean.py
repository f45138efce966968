"""Tests of the mesh stage (relight.meshclean): crop, clean, simplify, orient."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from relight.mesh import vertex_normals
from relight.meshclean import (
    MeshCleanOptions,
    clean_mesh,
    crop_box_from_points,
    poisson_surface,
    signed_volume,
    trim_by_density,
)
from relight.synthetic import _icosphere, procedural_mesh


def _one_sided(a_v, b_v, b_f) -> np.ndarray:
    """Distance of the points ``a_v`` to surface b: to the tangent plane at b's nearest vertex.

    For smooth surfaces sampled more finely than their curvature this matches the
    point-to-triangle distance to second order, without a BVH.
    """
    b_n, _ = vertex_normals(b_v, b_f)
    nearest = cKDTree(b_v).query(a_v)[1]
    return np.abs(((a_v - b_v[nearest]) * b_n[nearest]).sum(1))


def _distances(a_v, a_f, b_v, b_f) -> tuple[float, float]:
    """Symmetric (RMS, max) surface distance between meshes a and b."""
    d = np.concatenate([_one_sided(a_v, b_v, b_f), _one_sided(b_v, a_v, a_f)])
    return float(np.sqrt((d**2).mean())), float(d.max())


@pytest.fixture(scope="module")
def clean_original() -> tuple[np.ndarray, np.ndarray]:
    """The procedural synthetic mesh: 40962 vertices, closed, outward, genus 0."""
    return procedural_mesh(6, 0)


def _damaged(v: np.ndarray, f: np.ndarray, rng: np.random.Generator) -> dict:
    """Add every kind of defect the stage must remove; returns the arrays and what was done."""
    n = len(v)
    normals, _ = vertex_normals(v, f)
    v = v.copy()
    f = f.copy()
    # a spike: one vertex pulled out by a quarter of the bounding radius
    spike = 1234
    v[spike] += 0.25 * normals[spike]
    # a hole: the faces around one vertex
    hole_vertex = 20000
    around = np.flatnonzero((f == hole_vertex).any(axis=1))
    f = np.delete(f, around, axis=0)
    # flipped faces: a patch around another vertex is reversed
    near = np.flatnonzero(np.linalg.norm(v - v[30000], axis=1) < 0.1)
    patch = np.flatnonzero(np.isin(f, near).any(axis=1))
    f[patch] = f[patch][:, ::-1]
    # duplicate vertices: 200 vertices get copies, and their faces use the copies
    dup = rng.choice(np.setdiff1d(np.arange(n), [spike]), size=200, replace=False)
    copies = n + np.arange(len(dup))
    v = np.concatenate([v, v[dup]])
    lookup = np.arange(len(v))
    lookup[dup] = copies
    use_copy = rng.random(len(f)) < 0.5
    f[use_copy] = lookup[f[use_copy]]
    # duplicate faces
    f = np.concatenate([f, f[:40]])
    # degenerate faces: repeated index and collinear (zero area) with a new midpoint vertex
    mid = len(v)
    v = np.concatenate([v, [(v[0] + v[1]) / 2]])
    f = np.concatenate([f, [[5, 5, 6], [7, 8, 8], [0, 1, mid]]])
    # a floating small component: a tiny sphere next to the object
    sv, sf = _icosphere(1)
    f = np.concatenate([f, sf + len(v)])
    v = np.concatenate([v, 0.05 * sv + [2.0, 0.0, 0.0]])
    # unreferenced vertices
    v = np.concatenate([v, rng.normal(size=(30, 3))])
    return {"v": v, "f": f, "n_patch": len(patch), "n_small": len(sf)}


@pytest.fixture(scope="module")
def result(clean_original):
    """The damaged mesh and what clean_mesh makes of it (40K -> 10K vertices)."""
    damaged = _damaged(*clean_original, np.random.default_rng(0))
    out = clean_mesh(damaged["v"], damaged["f"], options=MeshCleanOptions(vertex_budget=10_000))
    return damaged, out


class TestCleanMesh:
    def _step(self, report, name):
        return next(s for s in report.steps if s["step"] == name)

    def test_defects_reported(self, result):
        damaged, (_v, _f, _n, report) = result
        assert report.input_vertices == len(damaged["v"])
        assert report.input_faces == len(damaged["f"])
        assert self._step(report, "remove_duplicate_vertices")["removed_vertices"] >= 200
        assert self._step(report, "remove_duplicate_faces")["removed_faces"] >= 40
        assert self._step(report, "remove_degenerate_faces")["removed_faces"] == 3
        assert self._step(report, "remove_unreferenced_vertices")["removed_vertices"] >= 30
        assert self._step(report, "remove_small_components")["removed_components"] == 1
        assert self._step(report, "fix_spikes")["spikes"] >= 1
        holes = self._step(report, "close_holes")
        assert holes["holes_before"] >= 1
        assert holes["holes_closed"] == holes["holes_before"]
        assert report.steps[0]["step"] == "input"
        assert all(s["seconds"] >= 0 for s in report.steps)

    def test_result_is_a_clean_closed_surface(self, result):
        _, (v, f, _n, report) = result
        topo = report.topology
        assert topo["connected_components_number"] == 1
        assert topo["boundary_edges"] == 0
        assert topo["is_mesh_two_manifold"]
        assert topo["unreferenced_vertices"] == 0
        assert np.unique(f).size == len(v)
        area = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
        assert area.min() > 0

    def test_budget_met(self, result):
        _, (v, _f, _n, report) = result
        assert 9_000 <= len(v) <= 10_000
        assert report.output_vertices == len(v)

    def test_close_to_original(self, result, clean_original):
        _, (v, f, _n, _report) = result
        rms, worst = _distances(v, f, *clean_original)
        # Bounding radius 1; edges ~0.02 long in the original, ~0.04 in the result.
        # Measured (seed 0): RMS 0.00087 and max 0.0126, against 0.00087 and 0.0088 for the
        # undamaged mesh simplified alike: the repairs leave no visible trace.
        assert rms < 0.0015, rms
        assert worst < 0.02, worst

    def test_normals_outward(self, result, clean_original):
        _, (v, f, normals, report) = result
        ov, of = clean_original
        assert report.signed_volume > 0
        assert report.signed_volume == pytest.approx(signed_volume(ov, of), rel=0.01)
        on, _ = vertex_normals(ov, of)
        nearest = cKDTree(ov).query(v)[1]
        cos = (normals * on[nearest]).sum(1)
        assert np.median(cos) > 0.98
        assert (cos > 0).mean() > 0.995
        np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-9)
        expected, _ = vertex_normals(v, f)
        np.testing.assert_allclose(normals, expected)

    def test_inside_out_mesh_is_flipped(self, clean_original):
        v, f = clean_original
        out_v, out_f, _, report = clean_mesh(
            v, f[:, ::-1], options=MeshCleanOptions(vertex_budget=50_000)
        )
        assert report.steps[-1]["flipped_components"] == 1
        assert signed_volume(out_v, out_f) > 0
        assert len(out_v) == len(v)  # under budget: not simplified

    def test_crop_box_removes_outside(self, clean_original):
        v, f = clean_original
        box = np.array([[-2.0, -2.0, -2.0], [2.0, 2.0, 0.2]])
        out_v, _, _, report = clean_mesh(
            v, f, crop_box=box, options=MeshCleanOptions(vertex_budget=50_000, max_hole_edges=0)
        )
        assert out_v[:, 2].max() <= 0.2
        assert self._step(report, "crop")["faces"] < len(f)

    def test_crop_function_and_points(self, clean_original):
        v, f = clean_original
        opts = MeshCleanOptions(vertex_budget=50_000, max_hole_edges=0)
        out_v, _, _, _ = clean_mesh(v, f, crop_box=lambda x: x[:, 0] < 0.3, options=opts)
        assert out_v[:, 0].max() < 0.3
        rng = np.random.default_rng(1)
        points = rng.uniform(-0.5, 0.5, size=(2000, 3))
        points[:5] = 50.0  # strays the percentiles ignore
        out_v, _, _, _ = clean_mesh(v, f, crop_points=points, options=opts)
        assert np.abs(out_v).max() < 0.5 + 0.1 * np.sqrt(3)

    @pytest.mark.parametrize(
        ("vertices", "faces", "match"),
        [
            (np.zeros((0, 3)), np.zeros((0, 3), int), r"vertices.shape=\(0, 3\)"),
            (np.zeros((4, 2)), np.zeros((1, 3), int), r"vertices.shape=\(4, 2\)"),
            (np.eye(3), np.zeros((0, 3), int), r"faces.shape=\(0, 3\)"),
            (np.eye(3), np.array([[0, 1, 3]]), r"index vertices 0..3 .* allows 0..2"),
            (np.eye(3), np.array([[0, -1, 2]]), r"index vertices -1..2"),
            (np.array([[0, 0, np.nan], [1, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]), "NaN"),
        ],
    )
    def test_bad_input(self, vertices, faces, match):
        with pytest.raises(ValueError, match=match):
            clean_mesh(vertices, faces)

    def test_bad_types_and_crop(self):
        with pytest.raises(TypeError, match="integer dtype"):
            clean_mesh(np.eye(3), np.array([[0.0, 1.0, 2.0]]))
        with pytest.raises(ValueError, match=r"crop_box of shape \(3,\)"):
            clean_mesh(np.eye(3), np.array([[0, 1, 2]]), crop_box=np.zeros(3))
        with pytest.raises(ValueError, match="no face is left after cropping"):
            clean_mesh(np.eye(3), np.array([[0, 1, 2]]), crop_box=np.array([[5.0] * 3, [6.0] * 3]))


class TestMeshCleanOptions:
    @pytest.mark.parametrize(
        ("kwargs", "match"),
        [
            ({"vertex_budget": 2}, "vertex_budget"),
            ({"min_component_fraction": 1.5}, "min_component_fraction"),
            ({"max_hole_edges": -1}, "max_hole_edges"),
            ({"spike_factor": -1.0}, "spike_factor"),
            ({"crop_percentile": 60.0}, "crop_percentile"),
            ({"simplify_aggressiveness": 11.0}, "simplify_aggressiveness"),
        ],
    )
    def test_rejects(self, kwargs, match):
        with pytest.raises(ValueError, match=match):
            MeshCleanOptions(**kwargs)


class TestSignedVolume:
    def test_unit_cube_by_hand(self):
        v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=float)
        # outward counter-clockwise faces of the unit cube
        quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
        f = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
        assert signed_volume(v, f) == pytest.approx(1.0)
        assert signed_volume(v + 10.0, f) == pytest.approx(1.0)
        assert signed_volume(v, f[:, ::-1]) == pytest.approx(-1.0)

    def test_sphere(self):
        v, f = _icosphere(5)
        assert signed_volume(v, f) == pytest.approx(4 / 3 * np.pi, rel=2e-3)


class TestCropBoxFromPoints:
    def test_percentiles_and_margin(self):
        rng = np.random.default_rng(0)
        p = rng.uniform(0.0, 1.0, size=(100_000, 3))
        p[:10] = 1e6
        box = crop_box_from_points(p, percentile=1.0, margin=0.0)
        np.testing.assert_allclose(box, [[0.01] * 3, [0.99] * 3], atol=3e-3)
        wide = crop_box_from_points(p, percentile=1.0, margin=0.1)
        pad = 0.1 * np.linalg.norm(box[1] - box[0])
        np.testing.assert_allclose(wide, box + np.array([[-pad], [pad]]))

    def test_rejects(self):
        with pytest.raises(ValueError, match=r"points.shape=\(4,\)"):
            crop_box_from_points(np.zeros(4))
        with pytest.raises(ValueError, match="percentile"):
            crop_box_from_points(np.zeros((4, 3)), percentile=50.0)


class TestTrimByDensity:
    def test_removes_low_density_and_renumbers(self):
        v, f = _icosphere(3)
        dens = v[:, 2].copy()  # low density at the bottom
        out_v, out_f = trim_by_density(v, f, dens, 0.25)
        assert out_v[:, 2].min() >= np.quantile(dens, 0.25) - 1e-12
        assert out_f.max() == len(out_v) - 1
        assert np.unique(out_f).size == len(out_v)
        assert len(out_f) < len(f)
        # zero quantile keeps everything
        keep_v, keep_f = trim_by_density(v, f, dens, 0.0)
        assert len(keep_v) == len(v) and len(keep_f) == len(f)

    def test_rejects(self):
        v, f = _icosphere(1)
        with pytest.raises(ValueError, match=r"densities.shape=\(3,\) but expected \(42,\)"):
            trim_by_density(v, f, np.ones(3), 0.1)
        with pytest.raises(ValueError, match="quantile"):
            trim_by_density(v, f, np.ones(len(v)), 1.0)


class TestPoissonSurface:
    def test_sphere_from_points(self):
        rng = np.random.default_rng(0)
        p = rng.normal(size=(5_000, 3))
        p /= np.linalg.norm(p, axis=1, keepdims=True)
        v, f, dens = poisson_surface(p, p, depth=6, threads=1)
        assert len(f) > 1000
        assert dens.shape == (len(v),)
        radius = np.linalg.norm(v, axis=1)
        assert np.abs(radius - 1.0).max() < 0.02
        assert signed_volume(v, f) == pytest.approx(4 / 3 * np.pi, rel=0.02)

    def test_rejects(self):
        with pytest.raises(ValueError, match=r"points.shape=\(20, 3\) and normals.shape=\(20, 2\)"):
            poisson_surface(np.zeros((20, 3)), np.zeros((20, 2)))
