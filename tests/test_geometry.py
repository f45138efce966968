"""Tests of relight.geometry: importing a given mesh and camera model."""

import json
import re

import numpy as np
import pytest
import trimesh

from relight.cameras import CameraError, pinhole_view, read_colmap_model, write_colmap_text
from relight.geometry import import_given_geometry
from relight.mesh import MeshError, load_mesh


def _look_at(centre, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)):
    """cam_from_world of a camera at ``centre`` looking at ``target`` (x right, y down, z fwd)."""
    centre = np.asarray(centre, float)
    forward = np.asarray(target, float) - centre
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rot = np.stack([right, down, forward])
    return np.column_stack([rot, -rot @ centre])


def _views(centres):
    return [
        pinhole_view(f"v{i}.png", width=64, height=48, focal=70.0 + i, cam_from_world=_look_at(c))
        for i, c in enumerate(centres)
    ]


@pytest.fixture
def sphere():
    """An icosphere with a random vertex order (not one trimesh would produce)."""
    ico = trimesh.creation.icosphere(subdivisions=2)
    v, f = np.asarray(ico.vertices), np.asarray(ico.faces)
    perm = np.random.default_rng(0).permutation(len(v))
    inv = np.argsort(perm)
    return v[perm], inv[f]


def _write_obj(path, vertices, faces):
    lines = [f"v {x:.17g} {y:.17g} {z:.17g}" for x, y, z in vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")


def _ply_header(fmt, n_vertices, n_faces):
    return [
        "ply",
        f"format {fmt} 1.0",
        f"element vertex {n_vertices}",
        "property double x",
        "property double y",
        "property double z",
        f"element face {n_faces}",
        "property list uchar int vertex_indices",
        "end_header",
    ]


def _write_binary_ply(path, vertices, faces):
    face = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"], face["i"] = 3, faces
    header = "\n".join(_ply_header("binary_little_endian", len(vertices), len(faces))) + "\n"
    data = np.ascontiguousarray(vertices, dtype="<f8").tobytes() + face.tobytes()
    path.write_bytes(header.encode("ascii") + data)


def _write_ascii_ply(path, vertices, faces):
    body = [f"{x:.17g} {y:.17g} {z:.17g}" for x, y, z in vertices]
    body += [f"3 {a} {b} {c}" for a, b, c in faces]
    path.write_text("\n".join(_ply_header("ascii", len(vertices), len(faces)) + body) + "\n")


WRITERS = {"obj": _write_obj, "ply": _write_binary_ply}


def _run(tmp_path, mesh_path, cams):
    out = tmp_path / "out"
    report = import_given_geometry(
        mesh_path, cams, out / "mesh.ply", out / "sparse", out / "geometry.json"
    )
    return out, report


class TestImportGivenGeometry:
    @pytest.mark.parametrize("fmt", ["obj", "ply"])
    def test_mesh_cameras_and_report(self, sphere, tmp_path, fmt):
        v, f = sphere
        mesh_path = tmp_path / f"given.{fmt}"
        WRITERS[fmt](mesh_path, v, f)
        views = _views([(3.0, 0.5, 1.0), (-1.0, -3.5, 2.0)])
        write_colmap_text(tmp_path / "given_sparse", views)
        out, report = _run(tmp_path, mesh_path, tmp_path / "given_sparse")

        mesh = load_mesh(out / "mesh.ply")
        np.testing.assert_allclose(mesh.vertices, v, atol=1e-6)  # float32 in the PLY
        np.testing.assert_array_equal(mesh.faces, f)
        assert mesh.valid.all()
        cos = np.einsum("ij,ij->i", mesh.normals, v / np.linalg.norm(v, axis=1, keepdims=True))
        assert cos.min() > 0.99  # outward, area-weighted normals of a sphere are radial

        back = read_colmap_model(out / "sparse")
        assert [b.name for b in back] == ["v0.png", "v1.png"]
        for a, b in zip(views, back, strict=True):
            np.testing.assert_allclose(b.cam_from_world, a.cam_from_world, atol=1e-9)
            np.testing.assert_allclose(b.camera.params, a.camera.params, atol=1e-12)
            assert (b.width, b.height) == (64, 48)

        on_disk = json.loads((out / "geometry.json").read_text())
        assert on_disk == report
        assert report["vertices"] == 162 and report["faces"] == 320 and report["views"] == 2
        assert report["vertices_without_normal"] == 0
        assert report["mesh"] == str(mesh_path)
        assert report["cameras"] == str(tmp_path / "given_sparse")
        np.testing.assert_allclose(report["bounding_box"], [v.min(0), v.max(0)], atol=1e-12)

    def test_degenerate_faces_dropped_vertices_kept(self, sphere, tmp_path):
        v, f = sphere
        extra = np.vstack([v, [[5.0, 5.0, 5.0]]])  # a vertex on no face keeps its index
        faces = np.vstack([f, [[0, 0, 1]]])
        _write_binary_ply(tmp_path / "m.ply", extra, faces)
        write_colmap_text(tmp_path / "cams", _views([(4.0, 0, 0)]))
        out, report = _run(tmp_path, tmp_path / "m.ply", tmp_path / "cams")
        assert report["vertices"] == len(v) + 1 and report["faces"] == len(f)
        assert report["vertices_without_normal"] == 1
        mesh = load_mesh(out / "mesh.ply")
        np.testing.assert_allclose(mesh.vertices[-1], [5, 5, 5])
        assert not mesh.valid[-1] and mesh.valid[:-1].all()

    def test_camera_inside_bounding_box_warns(self, sphere, tmp_path, caplog):
        v, f = sphere
        _write_obj(tmp_path / "m.obj", v, f)
        write_colmap_text(tmp_path / "cams", _views([(0.1, 0.2, 0.0), (4.0, 0, 0)]))
        with caplog.at_level("WARNING", logger="relight.geometry"):
            _run(tmp_path, tmp_path / "m.obj", tmp_path / "cams")
        assert "1 camera centres lie inside the mesh's bounding box" in caplog.text

    def test_cameras_outside_do_not_warn(self, sphere, tmp_path, caplog):
        v, f = sphere
        _write_obj(tmp_path / "m.obj", v, f)
        write_colmap_text(tmp_path / "cams", _views([(3.0, 0, 0), (0.5, 0, -3.0)]))
        with caplog.at_level("WARNING", logger="relight.geometry"):
            _run(tmp_path, tmp_path / "m.obj", tmp_path / "cams")
        assert "bounding box" not in caplog.text

    @pytest.mark.parametrize("fmt", ["obj", "ply"])
    def test_mesh_without_faces(self, sphere, tmp_path, fmt):
        v, _ = sphere
        path = tmp_path / f"points.{fmt}"
        WRITERS[fmt](path, v, np.zeros((0, 3), int))
        write_colmap_text(tmp_path / "cams", _views([(4.0, 0, 0)]))
        with pytest.raises(MeshError, match=re.escape(str(path))):
            _run(tmp_path, path, tmp_path / "cams")
        assert not (tmp_path / "out").exists()

    def test_missing_mesh(self, tmp_path):
        write_colmap_text(tmp_path / "cams", _views([(4.0, 0, 0)]))
        path = tmp_path / "nope.obj"
        with pytest.raises(MeshError, match=re.escape(str(path)) + ": mesh file does not exist"):
            _run(tmp_path, path, tmp_path / "cams")

    def test_missing_camera_folder(self, sphere, tmp_path):
        v, f = sphere
        _write_obj(tmp_path / "m.obj", v, f)
        cams = tmp_path / "no_such_sparse"
        with pytest.raises(CameraError, match=re.escape(str(cams)) + ": camera model folder"):
            _run(tmp_path, tmp_path / "m.obj", cams)
        assert not (tmp_path / "out").exists()


class TestVertexOrderKept:
    """Per-vertex results are indexed by the given file's vertex list: it must come out as is."""

    @pytest.fixture
    def cams(self, tmp_path):
        write_colmap_text(tmp_path / "cams", _views([(4.0, 0.5, 0.5)]))
        return tmp_path / "cams"

    def test_ascii_ply(self, sphere, tmp_path, cams):
        v, f = sphere
        _write_ascii_ply(tmp_path / "m.ply", v, f)
        out, report = _run(tmp_path, tmp_path / "m.ply", cams)
        assert report["vertices"] == len(v)
        np.testing.assert_allclose(load_mesh(out / "mesh.ply").vertices, v, atol=1e-6)

    def test_obj_vertex_on_no_face(self, sphere, tmp_path, cams):
        v, f = sphere
        extra = np.vstack([v[:10], [[5.0, 5.0, 5.0]], v[10:]])
        _write_obj(tmp_path / "m.obj", extra, np.where(f >= 10, f + 1, f))
        out, report = _run(tmp_path, tmp_path / "m.obj", cams)
        assert report["vertices"] == len(extra)
        assert report["vertices_without_normal"] == 1
        np.testing.assert_allclose(load_mesh(out / "mesh.ply").vertices, extra, atol=1e-6)

    def test_obj_with_texture_seam(self, tmp_path, cams):
        v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
        text = "\n".join(f"v {x:g} {y:g} {z:g}" for x, y, z in v) + "\n"
        text += "vt 0 0\nvt 1 0\nvt 0 1\nvt 1 1\nvt 0.5 0.5\n"
        # vertex 1 (index 0) has texture coordinate 1 in three faces and 5 in one: a seam
        text += "f 1/1 3/3 2/2\nf 1/5 4/4 3/3\nf 1/1 2/2 4/4\nf 2/2 3/3 4/4\n"
        (tmp_path / "t.obj").write_text(text)
        out, report = _run(tmp_path, tmp_path / "t.obj", cams)
        assert report["vertices"] == 4 and report["faces"] == 4
        np.testing.assert_allclose(load_mesh(out / "mesh.ply").vertices, v, atol=1e-6)
