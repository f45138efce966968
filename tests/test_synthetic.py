"""Tests of relight.synthetic: the conventions shared with Mitsuba, the BSDF, determinism."""

import math

import numpy as np
import pytest
import trimesh

from relight import sphere
from relight.cameras import pinhole_view
from relight.mesh import make_mesh
from relight.synthetic import (
    MaterialSpec,
    SyntheticOptions,
    _look_at,
    generate_scene,
    mitsuba_scene,
    trace_radiance,
    vertex_targets,
)

mi = pytest.importorskip("mitsuba")


@pytest.fixture(scope="module")
def ball():
    ico = trimesh.creation.icosphere(subdivisions=4)
    return make_mesh(ico.vertices, ico.faces)


def _view(width=64, height=48, focal=60.0, centre=(0.3, -4.0, 1.0)):
    return pinhole_view(
        "cam.png",
        width=width,
        height=height,
        focal=focal,
        cam_from_world=_look_at(np.array(centre), np.zeros(3)),
    )


def _lit_scene(mesh, env, albedo=0.5, lobes=(), exps=(), view=None):
    n = mesh.n_vertices
    return mitsuba_scene(
        mesh,
        np.full((n, 3), albedo),
        np.tile(np.asarray(lobes, float), (n, 1)),
        list(exps),
        env,
        view or _view(),
        spp=4,
    )


class TestEnvmapConvention:
    def test_mitsuba_reads_our_latlong(self, ball):
        h = 64
        dirs = sphere.latlong_directions(h, 2 * h)
        env = (1.5 + dirs).astype(np.float32)  # R = 1.5 + x, G = 1.5 + y, B = 1.5 + z
        scene = _lit_scene(ball, env)
        emitter = scene.emitters()[0]
        rng = np.random.default_rng(0)
        d = rng.normal(size=(500, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        si = mi.SurfaceInteraction3f()
        si.wi = mi.Vector3f(*(-d.T.astype(np.float32)))
        got = np.asarray(emitter.eval(si))
        got = got.T if got.shape == (3, len(d)) else got
        ours = sphere.latlong_bilinear(env, d)
        # The same look-up up to float32 and the re-interpolation of mitsuba_envmap_bitmap.
        np.testing.assert_allclose(got, ours, rtol=0, atol=2e-3)
        # and the map is what we think: R - 1.5 is x, etc.
        assert np.abs(got - 1.5 - d).max() < 0.03

    def test_random_map_needs_the_resampling(self, ball):
        """A map with texel-scale detail: handed over raw, Mitsuba's rows are off by up to half."""
        rng = np.random.default_rng(5)
        env = rng.uniform(0.5, 2.0, (16, 32, 3)).astype(np.float32)
        emitter = _lit_scene(ball, env).emitters()[0]
        d = rng.normal(size=(2000, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        si = mi.SurfaceInteraction3f()
        si.wi = mi.Vector3f(*(-d.T.astype(np.float32)))
        got = np.asarray(emitter.eval(si))
        got = got.T if got.shape == (3, len(d)) else got
        err = np.abs(got - sphere.latlong_bilinear(env, d))
        assert err.mean() < 0.02 and err.max() < 0.25  # raw map: mean 0.066, max 0.53


class TestCameraConvention:
    def test_mitsuba_rays_match_colmap_rays(self, ball):
        view = _view()
        scene = _lit_scene(ball, np.ones((8, 16, 3), np.float32), view=view)
        sensor = scene.sensors()[0]
        rng = np.random.default_rng(1)
        uv = rng.uniform([0, 0], [view.width, view.height], size=(200, 2))
        ray, _ = sensor.sample_ray(
            mi.Float(0.0),
            mi.Float(0.5),
            mi.Point2f(*(uv / [view.width, view.height]).T.astype(np.float32)),
            mi.Point2f(0.5, 0.5),
        )
        d_mi = np.asarray(ray.d)
        d_mi = d_mi.T if d_mi.shape == (3, len(uv)) else d_mi
        o_mi = np.asarray(ray.o)
        o_mi = o_mi.T if o_mi.shape == (3, len(uv)) else o_mi
        cam = view.camera.cam_from_img(uv)
        d_ours = np.concatenate([cam, np.ones((len(cam), 1))], 1) @ view.cam_from_world[:, :3]
        d_ours /= np.linalg.norm(d_ours, axis=1, keepdims=True)
        np.testing.assert_allclose(d_mi, d_ours, atol=1e-5)
        # Mitsuba starts rays on the near clip plane: on our ray, a little ahead of the centre
        ahead = o_mi - view.centre
        along = np.einsum("ij,ij->i", ahead, d_ours)
        assert np.all(along > 0)
        np.testing.assert_allclose(ahead, along[:, None] * d_ours, atol=1e-5)


def _directional_albedo(cos_o, exponent, n=64, ss=4):
    """Our own quadrature of the normalised Phong lobe's albedo at view angle acos(cos_o)."""
    dirs, w = sphere.hemioct_supersample(n, ss)
    dirs, w = dirs.reshape(-1, 3), w.reshape(-1)
    out = []
    for c in np.atleast_1d(cos_o):
        wo = np.array([math.sqrt(max(0.0, 1 - c * c)), 0.0, c])
        mirror = np.array([-wo[0], -wo[1], wo[2]])
        lobe = (exponent + 2) / (2 * math.pi) * np.maximum(dirs @ mirror, 0) ** exponent
        out.append(float((lobe * dirs[:, 2] * w).sum()))
    return np.array(out)


class TestBSDF:
    """White-furnace checks: a convex ball under constant unit light reflects its albedo."""

    def _trace(self, mesh, scene, view, k=150, spp=256):
        rng = np.random.default_rng(2)
        to_cam = view.centre - mesh.vertices
        cos = np.einsum(
            "ij,ij->i", to_cam / np.linalg.norm(to_cam, axis=1, keepdims=True), mesh.normals
        )
        ids = rng.choice(np.nonzero(cos > 0.3)[0], size=k, replace=False)
        mean, err = trace_radiance(
            scene, np.broadcast_to(view.centre, (k, 3)), vertex_targets(mesh, ids), spp=spp
        )
        return ids, cos[ids], mean, err

    def test_lambert_furnace(self, ball):
        view = _view()
        env = np.ones((16, 32, 3), np.float32)
        scene = _lit_scene(ball, env, albedo=0.6, view=view)
        _, _, mean, err = self._trace(ball, scene, view, spp=64)
        # Constant light, cosine-sampled: zero variance up to the emitter sampling.
        assert np.abs(mean - 0.6).max() < 0.01 + 4 * err.max()

    @pytest.mark.parametrize("exponent", [50.0, 500.0])
    def test_phong_lobe_albedo_against_quadrature(self, ball, exponent):
        view = _view()
        env = np.ones((16, 32, 3), np.float32)
        scene = _lit_scene(ball, env, albedo=0.0, lobes=(0.5,), exps=(exponent,), view=view)
        _, cos, mean, err = self._trace(ball, scene, view, k=60, spp=512)
        expected = 0.5 * _directional_albedo(cos, exponent)
        # the ball is faceted (subdivision 4): shading normals differ a little from the
        # per-vertex ones along the ray's hit point; allow 1.5 % on top of the noise
        tol = 0.015 * expected[:, None] + 4 * err
        assert np.all(np.abs(mean - expected[:, None]) < tol)
        assert expected.max() > 0.45  # a near-normal view sees almost all of the lobe


class TestOptions:
    def test_defaults_valid(self):
        opts = SyntheticOptions()
        assert opts.photo_names()[0] == "view_000.png" and len(opts.photo_names()) == 12

    @pytest.mark.parametrize(
        ("kwargs", "match"),
        [
            ({"format": "jpg"}, "format"),
            ({"n_photos": 0}, "n_photos"),
            ({"n_test_photos": -1}, "n_test_photos"),
            ({"width": 8}, "at least 16"),
            ({"materials": [{"colour": [0.5, 0.5, 0.5], "lobes": [0.1]}]}, "lobe_exponents"),
            ({"materials": [{"colour": [1.5, 0.5, 0.5], "lobes": [0, 0]}]}, "outside"),
            ({"clip_fraction": 0.7}, "clip_fraction"),
        ],
    )
    def test_errors(self, kwargs, match):
        with pytest.raises(ValueError, match=match):
            SyntheticOptions(**kwargs)

    def test_materials_from_dicts(self):
        opts = SyntheticOptions(materials=[{"colour": [0.1, 0.2, 0.3], "lobes": [0, 0]}])
        assert isinstance(opts.materials[0], MaterialSpec)


class TestGenerateScene:
    def test_deterministic_and_complete(self, tmp_path):
        opts = SyntheticOptions(
            subdivisions=3, n_photos=2, width=32, height=32, spp=4, envmap_height=16, seed=3
        )
        a = generate_scene(opts, tmp_path / "a")
        b = generate_scene(opts, tmp_path / "b")
        for rel in [
            "photos/view_000.png",
            "photos/view_001.png",
            "masks/view_000.png",
            "envmaps/view_001.exr",
            "mesh.ply",
            "truth.npz",
            "sparse/images.txt",
        ]:
            assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel
        assert a["n_vertices"] == b["n_vertices"] == 642
        truth = np.load(tmp_path / "a" / "truth.npz")
        assert truth["albedo"].shape == (642, 3) and truth["lobe_weights"].shape == (642, 2)
        assert set(np.unique(truth["material"])) <= {0, 1, 2}
        assert not list((tmp_path / "a").rglob("*.tmp*"))  # atomic writes left nothing behind

    def test_bad_probe(self, tmp_path):
        png = tmp_path / "probe.png"
        from relight.imageio import write_png

        write_png(png, np.zeros((8, 16, 3), np.uint8))
        opts = SyntheticOptions(
            subdivisions=2, n_photos=1, width=16, height=16, spp=1, envmaps=[str(png)]
        )
        with pytest.raises(ValueError, match="must be linear HDR"):
            generate_scene(opts, tmp_path / "out")


# The small scene of the held-out tests (without its held-out photos).
SMALL_SCENE = {
    "subdivisions": 3,
    "n_photos": 3,
    "width": 32,
    "height": 32,
    "spp": 4,
    "envmap_height": 16,
    "seed": 3,
}


@pytest.fixture(scope="module")
def held_out(tmp_path_factory):
    """The same small scene without and with 2 held-out photos."""
    root = tmp_path_factory.mktemp("held_out")
    without = generate_scene(SyntheticOptions(**SMALL_SCENE), root / "without")
    with_ = generate_scene(SyntheticOptions(**SMALL_SCENE, n_test_photos=2), root / "with")
    return root, without, with_


class TestTestPhotos:
    """Held-out photos: other cameras, other lights, linear EXR, and no effect on the others."""

    def test_training_photos_unchanged(self, held_out):
        root, without, with_ = held_out
        files = [
            p.relative_to(root / "without")
            for p in sorted((root / "without").rglob("*"))
            if p.is_file() and p.name != "manifest.json" and "test" not in p.parts
        ]
        assert len(files) == 3 * 3 + 3 + 2  # photos, masks, envmaps; sparse; mesh, truth
        for rel in files:
            assert (root / "with" / rel).read_bytes() == (root / "without" / rel).read_bytes(), rel
        assert without["photos"] == [
            {**p, "seconds": q["seconds"]}
            for p, q in zip(with_["photos"], without["photos"], strict=True)
        ]

    def test_no_test_photos_gives_empty_folders(self, held_out):
        root, without, _ = held_out
        assert without["test_photos"] == []
        for sub in ("photos", "masks", "envmaps", "sparse"):
            folder = root / "without" / "test" / sub
            assert folder.is_dir() and not list(folder.iterdir()), sub

    def test_held_out_set(self, held_out):
        from relight.cameras import read_colmap_model
        from relight.imageio import read_exr, read_mask

        root, _, with_ = held_out
        out = root / "with"
        entries = with_["test_photos"]
        assert [e["name"] for e in entries] == ["test_000.exr", "test_001.exr"]
        for e in entries:
            photo = read_exr(out / e["photo"])  # linear EXR although the training set is PNG
            assert photo.shape == (32, 32, 3) and photo.max() > 0
            assert read_mask(out / e["mask"]).sum() == e["object_pixels"] > 50
            assert read_exr(out / e["envmap"]).shape == (16, 32, 3)
            assert e["photo"].startswith("test/photos/") and e["envmap"].startswith("test/")
        test_views = read_colmap_model(out / "test" / "sparse")
        train_views = read_colmap_model(out / "sparse")
        assert [v.name for v in test_views] == ["test_000.exr", "test_001.exr"]
        gaps = np.linalg.norm(
            np.array([v.centre for v in test_views])[:, None]
            - np.array([v.centre for v in train_views])[None],
            axis=2,
        )
        assert gaps.min() > 0.1  # other viewpoints (camera distance about 3.4)
        train_suns = np.array([p["sun_direction"] for p in with_["photos"]])
        test_suns = np.array([e["sun_direction"] for e in entries])
        assert (test_suns @ train_suns.T).max() < 0.9999  # other lights

    def test_deterministic(self, held_out, tmp_path):
        root, _, _ = held_out
        generate_scene(SyntheticOptions(**SMALL_SCENE, n_test_photos=2), tmp_path)
        for rel in (
            "test/photos/test_001.exr",
            "test/envmaps/test_000.exr",
            "test/sparse/images.txt",
        ):
            assert (tmp_path / rel).read_bytes() == (root / "with" / rel).read_bytes(), rel

    def test_test_spp_renders_only_the_references_cleaner(self, held_out, tmp_path):
        from relight.imageio import read_exr, read_mask

        root, _, with_ = held_out
        kwargs = {**SMALL_SCENE, "n_test_photos": 2}
        clean = generate_scene(SyntheticOptions(**kwargs, test_spp=64), tmp_path / "clean")
        ref = generate_scene(SyntheticOptions(**kwargs, test_spp=1024), tmp_path / "ref")
        for rel in ("photos/view_002.png", "envmaps/view_000.exr", "test/sparse/images.txt"):
            assert (tmp_path / "clean" / rel).read_bytes() == (root / "with" / rel).read_bytes()
        assert [e["spp"] for e in with_["test_photos"]] == [4, 4]
        assert [e["spp"] for e in clean["test_photos"]] == [64, 64]
        assert [p["spp"] for p in clean["photos"]] == [4, 4, 4]
        for e in ref["test_photos"]:
            mask = read_mask(tmp_path / "ref" / e["mask"])
            truth = read_exr(tmp_path / "ref" / e["photo"])[mask]
            err4 = np.mean((read_exr(root / "with" / e["photo"])[mask] - truth) ** 2)
            err64 = np.mean((read_exr(tmp_path / "clean" / e["photo"])[mask] - truth) ** 2)
            assert err64 < 0.25 * err4, e["name"]  # 16 x the samples: about 1/16 the variance

    def test_test_spp_checked(self):
        with pytest.raises(ValueError, match="test_spp"):
            SyntheticOptions(test_spp=0)


class TestFromSharedData:
    """A scanned mesh (Y up) under a real light probe, when ../shared/data is there."""

    def test_bunny_under_uffizi(self, tmp_path):
        from .conftest import SHARED_DATA

        mesh = SHARED_DATA / "meshes" / "bunny_28k.obj"
        probe = SHARED_DATA / "envmaps" / "uffizi.hdr"
        if not (mesh.is_file() and probe.is_file()):
            pytest.skip("no ../shared/data")
        opts = SyntheticOptions(
            mesh=str(mesh),
            up_axis="y",
            n_photos=2,
            width=48,
            height=48,
            spp=4,
            envmaps=[str(probe)],
            envmap_height=32,
        )
        manifest = generate_scene(opts, tmp_path)
        assert manifest["n_vertices"] > 20000
        assert [p["probe"] for p in manifest["photos"]] == ["uffizi.hdr", "uffizi.hdr"]
        from relight.imageio import read_exr
        from relight.mesh import load_mesh

        out = load_mesh(tmp_path / "mesh.ply")
        extent = out.vertices.max(0) - out.vertices.min(0)
        # the bunny is taller than deep: after the Y-up -> Z-up turn, z is not the thinnest axis
        assert extent[2] > extent[1]
        assert np.linalg.norm(out.vertices, axis=1).max() == pytest.approx(1.0, abs=1e-6)
        env = read_exr(tmp_path / "envmaps" / "view_000.exr")
        assert env.shape == (32, 64, 3) and env.min() >= 0


class TestCorruption:
    def test_noise_and_outliers_follow_the_options(self):
        from relight.synthetic import SyntheticOptions, _corrupt

        rng = np.random.default_rng(0)
        image = np.full((200, 200, 3), 0.5, np.float32)
        mask = np.zeros((200, 200), bool)
        mask[50:150, 50:150] = True
        opts = SyntheticOptions(noise=0.01, outlier_fraction=0.05)
        out = _corrupt(image, mask, opts, rng)
        rel = out / 0.5 - 1.0
        inliers = np.abs(rel).max(axis=2) < 0.06
        assert abs(float(rel[inliers].std()) - 0.01) < 0.001
        outliers = mask & ~inliers
        assert 0.04 < outliers.sum() / mask.sum() < 0.06
        assert not (~mask & ~inliers).any()  # outliers only on the object
        assert out.dtype == np.float32 and np.all(out >= 0)

    def test_options_are_checked(self):
        from relight.synthetic import SyntheticOptions

        with pytest.raises(ValueError, match="noise"):
            SyntheticOptions(noise=-0.1)
        with pytest.raises(ValueError, match="outlier_fraction"):
            SyntheticOptions(outlier_fraction=1.0)


class TestSameLight:
    """``same_light``: every training photo under one light, the held-out photos under others."""

    @staticmethod
    def _options(same_light):
        return SyntheticOptions(
            subdivisions=2,
            n_photos=3,
            n_test_photos=2,
            width=32,
            height=32,
            spp=2,
            envmap_height=16,
            format="exr",
            same_light=same_light,
            seed=3,
        )

    def test_one_light_for_every_training_photo(self, tmp_path):
        from relight.imageio import read_exr

        manifest = generate_scene(self._options(True), tmp_path)
        suns = [p["sun_direction"] for p in manifest["photos"]]
        assert suns[0] == suns[1] == suns[2]
        # the written maps carry each photo's exposure: equal once it is divided out
        maps = [read_exr(tmp_path / p["envmap"]) / p["exposure"] for p in manifest["photos"]]
        np.testing.assert_allclose(maps[1], maps[0], rtol=1e-5)
        np.testing.assert_allclose(maps[2], maps[0], rtol=1e-5)
        test_suns = [p["sun_direction"] for p in manifest["test_photos"]]
        assert test_suns[0] != suns[0] and test_suns[1] != test_suns[0]

    def test_default_is_a_light_per_photo(self, tmp_path):
        manifest = generate_scene(self._options(False), tmp_path)
        suns = [tuple(p["sun_direction"]) for p in manifest["photos"]]
        assert len(set(suns)) == 3

    def test_held_out_set_does_not_depend_on_it(self, tmp_path):
        same = generate_scene(self._options(True), tmp_path / "same")
        per_photo = generate_scene(self._options(False), tmp_path / "per_photo")
        assert [p["sun_direction"] for p in same["test_photos"]] == [
            p["sun_direction"] for p in per_photo["test_photos"]
        ]

    def test_checked(self):
        with pytest.raises(ValueError, match="same_light"):
            SyntheticOptions(same_light="yes")
