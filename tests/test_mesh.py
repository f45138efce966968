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

from .fresh_python import stdout_words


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


class TestBinaryPlyReader:
    """The NumPy reader of save_mesh_ply's layout, held to what trimesh reads from the same file."""

    @staticmethod
    def _trimesh_mesh(path):
        from relight.mesh import _ply_normals

        loaded = trimesh.load(path, process=False, force="mesh")
        return make_mesh(loaded.vertices, loaded.faces, _ply_normals(loaded))

    @pytest.mark.parametrize("with_colours", [False, True])
    def test_same_mesh_as_trimesh(self, sphere, tmp_path, with_colours):
        from relight.mesh import _read_binary_ply

        v, f = sphere
        rng = np.random.default_rng(3)
        perm = rng.permutation(len(v))
        mesh = make_mesh(v[perm] * 1.7, np.argsort(perm)[f])
        colours = rng.uniform(0, 1, (len(v), 3)) if with_colours else None
        extra = {"albedo_r": rng.uniform(size=len(v)), "beta_0": rng.uniform(size=len(v))}
        save_mesh_ply(tmp_path / "m.ply", mesh, colors=colours, extra=extra)
        assert _read_binary_ply(tmp_path / "m.ply") is not None  # the fast path is taken
        got, want = load_mesh(tmp_path / "m.ply"), self._trimesh_mesh(tmp_path / "m.ply")
        for name in ("vertices", "faces", "normals", "valid"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
            assert getattr(got, name).dtype == getattr(want, name).dtype, name

    def test_other_layouts_go_to_trimesh(self, sphere, tmp_path):
        """ASCII, quads, a third element, or trailing bytes: None, and trimesh reads them."""
        from relight.mesh import _read_binary_ply

        v, f = sphere
        ico = trimesh.Trimesh(v, f, process=False)
        ico.export(tmp_path / "ascii.ply", encoding="ascii")
        assert _read_binary_ply(tmp_path / "ascii.ply") is None
        np.testing.assert_array_equal(load_mesh(tmp_path / "ascii.ply").faces, f)
        quad = b"".join(
            [
                b"ply\nformat binary_little_endian 1.0\nelement vertex 4\n",
                b"property float x\nproperty float y\nproperty float z\n",
                b"element face 1\nproperty list uchar int vertex_indices\nend_header\n",
                np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], "<f4").tobytes(),
                bytes([4]) + np.arange(4, dtype="<i4").tobytes(),
            ]
        )
        (tmp_path / "quad.ply").write_bytes(quad)
        assert _read_binary_ply(tmp_path / "quad.ply") is None  # 17-byte face: size differs
        assert len(load_mesh(tmp_path / "quad.ply").faces) == 2  # trimesh splits the quad
        save_mesh_ply(tmp_path / "m.ply", make_mesh(v, f))
        (tmp_path / "tail.ply").write_bytes((tmp_path / "m.ply").read_bytes() + b"\0")
        assert _read_binary_ply(tmp_path / "tail.ply") is None
        text = (tmp_path / "m.ply").read_bytes()
        edge = text.replace(b"end_header\n", b"element edge 0\nproperty int v1\nend_header\n")
        (tmp_path / "edge.ply").write_bytes(edge)
        assert _read_binary_ply(tmp_path / "edge.ply") is None

    def test_truncated_file_is_a_mesh_error(self, sphere, tmp_path):
        v, f = sphere
        save_mesh_ply(tmp_path / "m.ply", make_mesh(v, f))
        (tmp_path / "cut.ply").write_bytes((tmp_path / "m.ply").read_bytes()[:-7])
        with pytest.raises(MeshError, match=r"cut\.ply"):
            load_mesh(tmp_path / "cut.ply")

    def test_reading_the_workflows_meshes_never_imports_trimesh(self, sphere, tmp_path):
        v, f = sphere
        save_mesh_ply(tmp_path / "m.ply", make_mesh(v, f))
        code = (
            "import sys\n"
            "from relight.mesh import load_mesh\n"
            f"m = load_mesh({str(tmp_path / 'm.ply')!r})\n"
            "print(m.n_vertices, 'trimesh' in sys.modules)\n"
        )
        assert stdout_words(code) == [str(len(v)), "False"]
