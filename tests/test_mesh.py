"""Tests of relight.mesh: loading without reordering, normals, areas, PLY output."""

import numpy as np
import pytest
import trimesh

from relight.mesh import (
    MeshError,
    load_mesh,
    make_mesh,
    save_mesh_ply,
    vertex_areas,
    vertex_normals,
)


@pytest.fixture
def sphere():
    ico = trimesh.creation.icosphere(subdivisions=3)
    return np.asarray(ico.vertices), np.asarray(ico.faces)


class TestVertexNormals:
    def test_sphere_normals_are_radial(self, sphere):
        v, f = sphere
        n, valid = vertex_normals(v, f)
        assert valid.all()
        cos = np.einsum("ij,ij->i", n, v / np.linalg.norm(v, axis=1, keepdims=True))
        assert cos.min() > 0.999

    def test_unused_vertex_invalid(self, sphere):
        v, f = sphere
        v2 = np.vstack([v, [[5.0, 5, 5]]])
        n, valid = vertex_normals(v2, f)
        assert not valid[-1] and np.all(n[-1] == 0)

    def test_shape_errors(self):
        with pytest.raises(ValueError, match=r"expected \(n, 3\)"):
            vertex_normals(np.zeros((3, 2)), np.zeros((1, 3), int))
        with pytest.raises(ValueError, match=r"expected \(m, 3\)"):
            vertex_normals(np.zeros((3, 3)), np.zeros((1, 4), int))


class TestVertexAreas:
    def test_sum_is_surface_area(self, sphere):
        v, f = sphere
        ref = trimesh.Trimesh(v, f, process=False).area
        assert vertex_areas(v, f).sum() == pytest.approx(ref, rel=1e-12)


class TestMakeMesh:
    def test_degenerate_faces_dropped_vertices_kept(self, sphere):
        v, f = sphere
        f2 = np.vstack([f, [[0, 0, 1], [2, 3, 3]]])
        mesh = make_mesh(v, f2)
        assert len(mesh.faces) == len(f) and mesh.n_vertices == len(v)

    def test_errors(self, sphere):
        v, f = sphere
        with pytest.raises(MeshError, match="no faces"):
            make_mesh(v, np.zeros((0, 3), int))
        with pytest.raises(MeshError, match="face indices span"):
            make_mesh(v, f + len(v))
        with pytest.raises(MeshError, match="degenerate"):
            make_mesh(v, np.array([[0, 0, 1], [1, 1, 2]]))
        v_nan = v.copy()
        v_nan[3] = np.nan
        with pytest.raises(MeshError, match="NaN"):
            make_mesh(v_nan, f)


class TestPly:
    def test_round_trip_keeps_order_and_normals(self, sphere, tmp_path):
        v, f = sphere
        rng = np.random.default_rng(0)
        perm = rng.permutation(len(v))  # a vertex order trimesh would not produce by itself
        inv = np.argsort(perm)
        mesh = make_mesh(v[perm], inv[f])
        save_mesh_ply(tmp_path / "m.ply", mesh, colors=rng.uniform(0, 1, (len(v), 3)))
        back = load_mesh(tmp_path / "m.ply")
        np.testing.assert_allclose(back.vertices, mesh.vertices, atol=1e-6)
        np.testing.assert_array_equal(back.faces, mesh.faces)
        np.testing.assert_allclose(back.normals, mesh.normals, atol=1e-6)

    def test_load_errors(self, tmp_path):
        with pytest.raises(MeshError, match="does not exist"):
            load_mesh(tmp_path / "x.ply")
        (tmp_path / "empty.ply").write_bytes(b"")
        with pytest.raises(MeshError, match="empty"):
            load_mesh(tmp_path / "empty.ply")
        (tmp_path / "bad.ply").write_bytes(b"ply\nformat nonsense\n")
        with pytest.raises(MeshError, match=r"bad\.ply"):
            load_mesh(tmp_path / "bad.ply")
