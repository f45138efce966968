"""relight.export: the glTF binary, the PLY and the environment-map pictures."""

from __future__ import annotations

import io
import json
import struct

import numpy as np
import pytest
import trimesh

from relight.brdf import BRDFBasis, Lambert, Phong
from relight.export import (
    GLTF_FROM_WORLD,
    check_model_arrays,
    export_envmap,
    export_model,
    glb_attributes,
    glb_bytes,
    tonemap_envmap,
    vertex_export,
)
from relight.imageio import read_exr, read_photo, write_exr
from relight.linearise import linear_to_srgb
from relight.mesh import load_mesh, make_mesh, save_mesh_ply
from relight.model import RelightModel, fill_unobserved

LOBES = ["lambert", "phong_n50"]
_COMPONENTS = {5126: np.float32, 5125: np.uint32, 5123: np.uint16, 5121: np.uint8}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


def read_glb(data: bytes) -> tuple[dict, dict[str, np.ndarray]]:
    """The JSON tree and the first primitive's attributes of a .glb (tightly packed views)."""
    magic, version, total = struct.unpack("<4sII", data[:12])
    assert (magic, version, total) == (b"glTF", 2, len(data))
    json_len, json_type = struct.unpack("<I4s", data[12:20])
    assert json_type == b"JSON"
    tree = json.loads(data[20 : 20 + json_len])
    start = 20 + json_len
    bin_len, bin_type = struct.unpack("<I4s", data[start : start + 8])
    assert bin_type == b"BIN\x00"
    blob = data[start + 8 : start + 8 + bin_len]
    out = {}
    for name, index in tree["meshes"][0]["primitives"][0]["attributes"].items():
        acc = tree["accessors"][index]
        view = tree["bufferViews"][acc["bufferView"]]
        dtype = np.dtype(_COMPONENTS[acc["componentType"]]).newbyteorder("<")
        width = _WIDTH[acc["type"]]
        offset = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
        values = np.frombuffer(blob, dtype=dtype, count=acc["count"] * width, offset=offset)
        out[name] = values.reshape(acc["count"], width)
    return tree, out


def two_part_mesh():
    """An icosphere (42 vertices) plus one far triangle (3 vertices) and a lone vertex."""
    sphere = trimesh.creation.icosphere(subdivisions=1)
    n = len(sphere.vertices)
    island = np.array([[5.0, 0.0, 0.0], [6.0, 0.0, 0.0], [5.0, 1.0, 0.0]])
    lone = np.array([[0.0, 0.0, 9.0]])
    vertices = np.vstack([sphere.vertices, island, lone])
    faces = np.vstack([sphere.faces, [[n, n + 1, n + 2]]])
    return make_mesh(vertices, faces, source="test")


def synthetic_fit(n_vertices: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    weights = rng.uniform(0.0, 1.3, (n_vertices, 2, 3)).astype(np.float32)
    beta = rng.uniform(0.0, 1.0, (n_vertices, 3)).astype(np.float32)
    observed = rng.uniform(size=n_vertices) < 0.7
    observed[:4] = True
    observed[-4:] = False  # the island and the lone vertex: nothing reaches them
    return weights, beta, observed


@pytest.fixture
def model_files(tmp_path):
    mesh = two_part_mesh()
    weights, beta, observed = synthetic_fit(mesh.n_vertices)
    rng = np.random.default_rng(1)
    model = RelightModel(
        light=rng.uniform(0.0, 2.0, (2, 8, 8, 3)).astype(np.float32),
        photo_names=["a.png", "b.png"],
        weights=weights,
        c=rng.uniform(0.0, 1.0, (3, 2, 3)),
        beta=beta,
        observed=observed,
        basis=BRDFBasis((Lambert(), Phong(50.0))),
        gauge={"convention": "test"},
    )
    model.save(tmp_path / "model.npz")
    save_mesh_ply(tmp_path / "mesh.ply", mesh)
    return tmp_path / "model.npz", tmp_path / "mesh.ply", model, mesh


class TestVertexExport:
    def test_shapes_and_dtypes(self):
        mesh = two_part_mesh()
        weights, beta, observed = synthetic_fit(mesh.n_vertices)
        data = vertex_export(mesh.faces, weights, beta, observed)
        n = mesh.n_vertices
        assert data.weights.shape == (n, 2, 3) and data.weights.dtype == np.float32
        assert data.beta.shape == (n, 3) and data.colour_linear.shape == (n, 3)
        assert data.colour_srgb.dtype == np.uint8 and data.albedo.shape == (n, 3)

    def test_fill_by_hand_on_a_strip(self):
        faces = np.array([[0, 1, 2], [1, 3, 2]])
        weights = np.zeros((4, 1, 3), np.float32)
        weights[0, 0], weights[1, 0] = (0.2, 0.4, 0.6), (0.6, 0.8, 1.0)
        weights[2:, 0] = 7.0  # unobserved: overwritten
        observed = np.array([True, True, False, False])
        data = vertex_export(faces, weights, np.ones((4, 1)), observed)
        np.testing.assert_allclose(data.albedo[2], (0.4, 0.6, 0.8), atol=1e-7)  # mean of 0, 1
        np.testing.assert_allclose(data.albedo[3], (0.6, 0.8, 1.0), atol=1e-7)  # only 1 is done
        np.testing.assert_array_equal(data.albedo[:2], weights[:2, 0])
        assert data.reached.all()

    def test_matches_the_models_fill(self):
        mesh = two_part_mesh()
        weights, beta, observed = synthetic_fit(mesh.n_vertices, seed=3)
        data = vertex_export(mesh.faces, weights, beta, observed)
        expected = fill_unobserved(mesh.faces, weights.astype(np.float64), observed)
        np.testing.assert_allclose(data.weights, expected, rtol=1e-6)
        # nothing reaches the island and the lone vertex
        assert not data.reached[-4:].any() and data.reached[:-4].all()
        np.testing.assert_array_equal(data.weights[-4:], 0.0)

    def test_colours_by_hand(self):
        faces = np.array([[0, 1, 2]])
        weights = np.array([[[0.5, 0.0, 1.0]], [[1.5, -0.1, 0.0031308]], [[0.2, 0.2, 0.2]]])
        data = vertex_export(faces, weights, np.ones((3, 1)), np.ones(3, bool))
        # sRGB(0.5) = 1.055 0.5^(1/2.4) - 0.055 = 0.7354 -> 188; 0.0031308 -> 0.04045 -> 10
        np.testing.assert_array_equal(data.colour_srgb[0], (188, 0, 255))
        np.testing.assert_array_equal(data.colour_srgb[1], (255, 0, 10))
        np.testing.assert_allclose(data.colour_linear[1], (1.0, 0.0, 0.0031308), atol=1e-7)
        assert data.n_clipped == 1

    def test_srgb_round_trip_within_half_a_code(self):
        rng = np.random.default_rng(5)
        albedo = rng.uniform(0.0, 1.0, (200, 1, 3))
        faces = np.arange(198)[:, None] + np.arange(3)
        data = vertex_export(faces, albedo, np.ones((200, 1)), np.ones(200, bool))
        exact = linear_to_srgb(albedo[:, 0].astype(np.float32))
        assert np.abs(data.colour_srgb / 255.0 - exact).max() <= 0.5 / 255 + 1e-6

    @pytest.mark.parametrize(
        ("weights", "beta", "observed", "error", "match"),
        [
            ((4, 3), (4, 1), (4,), ValueError, r"weights.shape=\(4, 3\)"),
            ((4, 1, 3), (5, 1), (4,), ValueError, r"beta.shape=\(5, 1\) but expected \(4, M\)"),
            ((4, 1, 3), (4, 1), (3,), ValueError, r"observed.shape=\(3,\) but expected \(4,\)"),
        ],
    )
    def test_shape_errors(self, weights, beta, observed, error, match):
        faces = np.array([[0, 1, 2]])
        with pytest.raises(error, match=match):
            vertex_export(faces, np.ones(weights), np.ones(beta), np.ones(observed, bool))

    def test_other_errors(self):
        w, b = np.ones((3, 1, 3)), np.ones((3, 1))
        with pytest.raises(TypeError, match=r"observed\.dtype=float64 but expected bool"):
            vertex_export(np.array([[0, 1, 2]]), w, b, np.ones(3))
        with pytest.raises(ValueError, match=r"faces index \[0, 3\] but there are 3 vertices"):
            vertex_export(np.array([[0, 1, 3]]), w, b, np.ones(3, bool))


class TestGlbBytes:
    @pytest.fixture
    def glb(self):
        mesh = two_part_mesh()
        weights, beta, observed = synthetic_fit(mesh.n_vertices)
        data = vertex_export(mesh.faces, weights, beta, observed)
        out = glb_bytes(mesh.vertices, mesh.faces, mesh.normals, data, LOBES, {"scene": "t"})
        return out, mesh, data

    def test_container_and_tree(self, glb):
        out, _, _ = glb
        tree, attrs = read_glb(out)
        assert len(tree["meshes"]) == 1 and len(tree["nodes"]) == 1
        # glTF matrices are column-major
        matrix = np.array(tree["nodes"][0]["matrix"]).reshape(4, 4).T
        np.testing.assert_array_equal(matrix, GLTF_FROM_WORLD)
        (material,) = tree["materials"]
        pbr = material["pbrMetallicRoughness"]
        assert pbr["metallicFactor"] == 0.0 and pbr["roughnessFactor"] == 1.0
        assert tree["meshes"][0]["primitives"][0]["material"] == 0
        extras = tree["meshes"][0]["extras"]["relight"]
        assert extras["scene"] == "t" and set(extras["attributes"]) == set(attrs) - {
            "POSITION",
            "NORMAL",
            "COLOR_0",
        }

    def test_colour_is_float_linear_albedo(self, glb):
        out, _, data = glb
        tree, attrs = read_glb(out)
        accessor = tree["meshes"][0]["primitives"][0]["attributes"]["COLOR_0"]
        assert tree["accessors"][accessor]["componentType"] == 5126
        assert tree["accessors"][accessor]["type"] == "VEC3"
        np.testing.assert_array_equal(attrs["COLOR_0"], data.colour_linear)
        assert attrs["COLOR_0"].min() >= 0.0 and attrs["COLOR_0"].max() <= 1.0

    def test_every_per_vertex_value_is_kept(self, glb):
        out, mesh, data = glb
        _, attrs = read_glb(out)
        np.testing.assert_allclose(attrs["POSITION"], mesh.vertices, rtol=1e-7, atol=1e-7)
        np.testing.assert_array_equal(attrs["_ALBEDO"], data.albedo)
        np.testing.assert_array_equal(attrs["_W_PHONG_N50"], data.weights[:, 1])
        np.testing.assert_array_equal(attrs["_BETA_2"][:, 0], data.beta[:, 2])
        np.testing.assert_array_equal(attrs["_OBSERVED"][:, 0], data.observed)

    def test_normals_are_unit_and_the_lone_vertex_gets_plus_z(self, glb):
        out, mesh, _ = glb
        _, attrs = read_glb(out)
        np.testing.assert_allclose(np.linalg.norm(attrs["NORMAL"], axis=1), 1.0, atol=1e-6)
        assert not mesh.valid[-1]
        np.testing.assert_array_equal(attrs["NORMAL"][-1], (0.0, 0.0, 1.0))
        np.testing.assert_allclose(attrs["NORMAL"][:-1], mesh.normals[:-1], atol=1e-6)

    def test_trimesh_reads_it_back(self, glb):
        out, mesh, data = glb
        scene = trimesh.load(io.BytesIO(out), file_type="glb", process=False)
        (geometry,) = scene.geometry.values()
        assert len(geometry.vertices) == mesh.n_vertices
        np.testing.assert_array_equal(geometry.faces, mesh.faces)
        np.testing.assert_allclose(geometry.visual.vertex_attributes["color"], data.colour_linear)
        np.testing.assert_array_equal(geometry.vertex_attributes["_ALBEDO"], data.albedo)
        assert geometry.metadata["relight"]["format"] == "relight-export-1"
        # the node turns world +Z up into glTF +Y up
        up = scene.to_geometry().vertices[-1]
        np.testing.assert_allclose(up, (0.0, 9.0, 0.0), atol=1e-6)

    def test_attribute_names(self):
        names = glb_attributes(["lambert", "cook_torrance_m0.3_eta1.5"], 2)
        assert list(names) == [
            "_ALBEDO",
            "_W_LAMBERT",
            "_W_COOK_TORRANCE_M0_3_ETA1_5",
            "_BETA_0",
            "_BETA_1",
            "_OBSERVED",
        ]
        with pytest.raises(ValueError, match="clashing attribute names"):
            glb_attributes(["phong_n1.5", "phong_n1-5"], 1)

    def test_errors(self, glb):
        _, mesh, data = glb
        with pytest.raises(ValueError, match="1 lobe names but the weights have 2 lobes"):
            glb_bytes(mesh.vertices, mesh.faces, mesh.normals, data, ["lambert"])
        with pytest.raises(ValueError, match=r"normals.shape=\(3, 3\) but expected \(46, 3\)"):
            glb_bytes(mesh.vertices, mesh.faces, np.ones((3, 3)), data, LOBES)


class TestTonemapEnvmap:
    def test_constant_map_maps_to_white(self):
        image, info = tonemap_envmap(np.full((4, 8, 3), 2.0))
        assert image.dtype == np.uint8 and image.shape == (4, 8, 3)
        np.testing.assert_array_equal(image, 255)
        assert info["exposure"] == pytest.approx(0.5) and info["clipped_fraction"] == 0.0

    def test_values_by_hand(self):
        latlong = np.zeros((10, 20, 3))
        latlong[:, :, :] = 4.0  # luminance 4 everywhere but
        latlong[0, 0] = (1.0, 1.0, 1.0)  # one pixel at a quarter of the reference
        latlong[0, 1] = (400.0, 0.0, 0.0)  # and one bright red pixel
        image, info = tonemap_envmap(latlong)
        assert info["reference_luminance"] == pytest.approx(4.0)
        # sRGB(0.25) = 1.055 0.25^(1/2.4) - 0.055 = 0.5371 -> 137
        np.testing.assert_array_equal(image[0, 0], (137, 137, 137))
        np.testing.assert_array_equal(image[0, 1], (255, 0, 0))
        assert info["clipped_fraction"] == pytest.approx(1 / 200)

    def test_sparse_map_uses_the_maximum(self):
        latlong = np.zeros((10, 20, 3))
        latlong[3, 4] = (0.0, 3.0, 0.0)  # one pixel: the 99th percentile is 0
        image, info = tonemap_envmap(latlong)
        assert info["reference_luminance"] == pytest.approx(0.7152 * 3.0)
        assert image[3, 4, 1] == 255 and image.sum() == 255

    def test_black_and_invalid_values(self):
        latlong = np.zeros((4, 8, 3))
        latlong[0, 0] = (np.nan, -1.0, np.inf)
        image, info = tonemap_envmap(latlong)
        np.testing.assert_array_equal(image, 0)
        assert info["exposure"] == 1.0

    def test_monotone_in_radiance(self):
        rng = np.random.default_rng(2)
        latlong = rng.lognormal(0.0, 1.0, (16, 32, 3))
        image, _ = tonemap_envmap(latlong)
        grey = latlong.mean(axis=2).ravel()
        order = np.argsort(grey)
        flat = np.tile(grey[:, None], 3).reshape(16, 32, 3)
        image_grey, _ = tonemap_envmap(flat)
        assert np.all(np.diff(image_grey.reshape(-1, 3)[order, 0].astype(int)) >= 0)
        assert image.shape == latlong.shape

    def test_errors(self):
        with pytest.raises(ValueError, match=r"latlong.shape=\(4, 8\) but expected \(H, W, 3\)"):
            tonemap_envmap(np.ones((4, 8)))
        with pytest.raises(ValueError, match=r"percentile=0.0 but expected a value in \(0, 100\]"):
            tonemap_envmap(np.ones((4, 8, 3)), 0.0)


class TestExportModel:
    def test_writes_the_files(self, model_files, tmp_path):
        model_path, mesh_path, model, mesh = model_files
        out = tmp_path / "export"
        manifest = export_model(
            model=model_path,
            mesh=mesh_path,
            glb_out=out / "model.glb",
            ply_out=out / "model.ply",
            manifest_out=out / "manifest.json",
            scene="t",
        )
        assert json.loads((out / "manifest.json").read_text()) == manifest
        assert manifest["n_vertices"] == 46 and manifest["n_unreached"] == 4
        assert manifest["n_observed"] + manifest["n_filled"] + 4 == 46
        assert manifest["glb"]["file"] == "model.glb"
        assert list(manifest["envmaps"]) == ["a", "b"]
        assert manifest["envmaps"]["a"] == {
            "exr": "envmaps/a.exr",
            "png": "envmaps/a.png",
            "json": "envmaps/a.json",
        }
        _, attrs = read_glb((out / "model.glb").read_bytes())
        assert attrs["POSITION"].shape == (46, 3)
        ply = trimesh.load(out / "model.ply", process=False)
        raw = ply.metadata["_ply_raw"]["vertex"]["data"]
        expected = fill_unobserved(mesh.faces, model.weights.astype(np.float64), model.observed)
        np.testing.assert_allclose(raw["albedo_g"], expected[:, 0, 1], rtol=1e-6)
        np.testing.assert_array_equal(raw["quality"], model.observed)
        assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary left

    def test_missing_arrays_are_named(self, model_files, tmp_path):
        model_path, mesh_path, _, _ = model_files
        with np.load(model_path) as f:
            arrays = {k: f[k] for k in f.files if k not in ("beta", "observed")}
        broken = tmp_path / "broken.npz"
        np.savez(broken, **arrays)
        with pytest.raises(
            ValueError, match=r"broken\.npz: the relight model lacks beta, observed"
        ):
            check_model_arrays(broken)
        with pytest.raises(ValueError, match=r"broken\.npz: the relight model lacks"):
            export_model(
                model=broken,
                mesh=mesh_path,
                glb_out=tmp_path / "m.glb",
                ply_out=tmp_path / "m.ply",
                manifest_out=tmp_path / "m.json",
            )
        assert not (tmp_path / "m.glb").exists()

    def test_a_model_of_another_mesh_is_refused(self, model_files, tmp_path):
        model_path, _, _, _ = model_files
        sphere = trimesh.creation.icosphere(subdivisions=2)
        save_mesh_ply(tmp_path / "other.ply", make_mesh(sphere.vertices, sphere.faces))
        with pytest.raises(ValueError, match=r"model.npz: weights has 46 vertices but .*other.ply"):
            export_model(
                model=model_path,
                mesh=tmp_path / "other.ply",
                glb_out=tmp_path / "m.glb",
                ply_out=tmp_path / "m.ply",
                manifest_out=tmp_path / "m.json",
            )


class TestExportEnvmap:
    def test_copy_and_picture(self, tmp_path):
        rng = np.random.default_rng(4)
        latlong = rng.uniform(0.0, 3.0, (8, 16, 3)).astype(np.float32)
        write_exr(tmp_path / "in.exr", latlong)
        out = tmp_path / "o"
        info = export_envmap(tmp_path / "in.exr", out / "x.exr", out / "x.png", out / "x.json")
        assert (tmp_path / "o/x.exr").read_bytes() == (tmp_path / "in.exr").read_bytes()
        picture = read_photo(tmp_path / "o/x.png")
        assert picture.bit_depth == 8 and picture.shape == (8, 16)
        expected, expected_info = tonemap_envmap(latlong)
        np.testing.assert_array_equal(np.round(picture.pixels * 255), expected)
        assert json.loads((out / "x.json").read_text()) == info
        assert info["exposure"] == expected_info["exposure"]
        assert "99th percentile" in info["tone_map"]

    def test_not_a_latlong_map(self, tmp_path):
        write_exr(tmp_path / "square.exr", np.ones((8, 8, 3), np.float32))
        with pytest.raises(ValueError, match=r"square.exr: 8 x 8 pixels but a lat-long map"):
            export_envmap(
                tmp_path / "square.exr", *(tmp_path / f"a.{x}" for x in ("exr", "png", "json"))
            )


@pytest.mark.slow
@pytest.mark.xdist_group("tiny")
class TestTinyRunExports:
    """The exports of the session's tiny run (tests/conftest.py), read back with trimesh."""

    @pytest.fixture
    def run(self, tiny_run):
        base = tiny_run / "results" / "tiny"
        model = RelightModel.load(base / "relight" / "model.npz")
        mesh = load_mesh(base / "geometry" / "mesh.ply")
        filled = fill_unobserved(mesh.faces, model.weights.astype(np.float64), model.observed)
        return base, model, mesh, filled[:, 0, :]

    def test_glb(self, run):
        base, model, mesh, albedo = run
        scene = trimesh.load(base / "export" / "model.glb", process=False)
        (geometry,) = scene.geometry.values()
        assert len(geometry.vertices) == mesh.n_vertices
        linear = geometry.visual.vertex_attributes["color"]
        np.testing.assert_allclose(linear, np.clip(albedo, 0.0, 1.0), atol=1e-6)
        srgb = linear_to_srgb(np.clip(albedo, 0.0, 1.0).astype(np.float32))
        assert np.abs(linear_to_srgb(linear.astype(np.float32)) - srgb).max() <= 1 / 255
        np.testing.assert_array_equal(geometry.vertex_attributes["_OBSERVED"][:, 0], model.observed)
        extras = geometry.metadata["relight"]
        assert extras["lobes"] == list(model.basis.names) and extras["gauge"] == model.gauge

    def test_ply(self, run):
        base, model, mesh, albedo = run
        ply = trimesh.load(base / "export" / "model.ply", process=False)
        raw = ply.metadata["_ply_raw"]["vertex"]["data"]
        assert len(raw) == mesh.n_vertices
        for ch, key in enumerate("rgb"):
            np.testing.assert_allclose(raw[f"albedo_{key}"], albedo[:, ch], rtol=1e-6)
        np.testing.assert_array_equal(raw["observed"], model.observed)
        np.testing.assert_array_equal(raw["quality"], model.observed)
        srgb = linear_to_srgb(np.clip(albedo, 0.0, 1.0).astype(np.float32))
        colours = np.stack([raw["red"], raw["green"], raw["blue"]], axis=1) / 255.0
        assert np.abs(colours - srgb).max() <= 1 / 255
        materials = trimesh.load(base / "relight" / "materials.ply", process=False)
        np.testing.assert_array_equal(
            ply.visual.vertex_colors, materials.visual.vertex_colors
        )  # the same colours as the relight stage's PLY

    def test_envmaps(self, run):
        base, model, _, _ = run
        from relight.sphere import oct_to_latlong

        manifest = json.loads((base / "export" / "manifest.json").read_text())
        assert set(manifest["envmaps"]) == {name.removesuffix(".png") for name in model.photo_names}
        for name in model.photo_names[:3]:
            stem = name.removesuffix(".png")
            exr = read_exr(base / "export" / "envmaps" / f"{stem}.exr")
            expected = np.maximum(oct_to_latlong(model.light_of(name), 128, 256), 0.0)
            np.testing.assert_allclose(exr, expected, rtol=1e-5, atol=1e-7)
            picture = read_photo(base / "export" / "envmaps" / f"{stem}.png")
            assert picture.bit_depth == 8 and picture.shape == exr.shape[:2]
            info = json.loads((base / "export" / "envmaps" / f"{stem}.json").read_text())
            assert info["exposure"] == pytest.approx(tonemap_envmap(exr)[1]["exposure"])
