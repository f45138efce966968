"""Tests of relight.evaluation: the error measures of DESIGN.md section 6, and a scene scored."""

import json
import math

import numpy as np
import pytest

from relight import sphere
from relight.evaluation import (
    albedo_pixels_in_view,
    albedo_psnr,
    angular_error_deg,
    dominant_direction,
    evaluate_scene,
    held_out_photos,
    irradiance_map,
    light_errors,
    relit_metrics,
    scale_invariant_error,
)
from relight.synthetic import sky_envmap


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _texel_angle_deg(n):
    """Typical angular size of a texel of an n x n octahedral map."""
    return math.degrees(math.sqrt(4 * math.pi / n**2))


def _rotation_z(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


class TestDominantDirection:
    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_planted_sun_latlong(self, seed):
        rng = np.random.default_rng(seed)
        sun = _unit(rng.normal(size=3) * [1, 1, 0.3] + [0, 0, 0.6])
        got = dominant_direction(sky_envmap(64, sun))
        assert got.shape == (3,)
        assert np.linalg.norm(got) == pytest.approx(1.0)
        assert angular_error_deg(got, sun) < 0.5

    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_planted_sun_octahedral(self, seed):
        rng = np.random.default_rng(seed)
        sun = _unit(rng.normal(size=3) * [1, 1, 0.3] + [0, 0, 0.6])
        n = 32
        light = sphere.latlong_to_oct(sky_envmap(64, sun), n)
        assert angular_error_deg(dominant_direction(light), sun) < _texel_angle_deg(n)

    def test_single_noisy_texel_ignored(self):
        n = 32
        dirs = sphere.oct_texel_directions(n)
        area = _unit([0.0, 0.6, 0.8])
        light = np.full((n, n, 3), 0.05)
        light[dirs @ area > math.cos(math.radians(20))] = 10.0
        j, i = np.unravel_index(np.argmax(dirs @ _unit([-0.7, -0.5, 0.5])), (n, n))
        light[j, i] = 30.0  # three times brighter than the area light, a tenth of its power
        brightest = dirs[np.unravel_index(np.argmax(light[..., 1]), (n, n))]
        assert angular_error_deg(brightest, area) > 60  # the raw maximum is the noise
        assert angular_error_deg(dominant_direction(light), area) < 3.0

    def test_single_channel_is_luminance(self):
        sun = _unit([0.2, -0.9, 0.4])
        env = sky_envmap(32, sun)
        lum = env @ np.array([0.2126, 0.7152, 0.0722])
        np.testing.assert_allclose(dominant_direction(lum), dominant_direction(env), atol=1e-9)

    @pytest.mark.parametrize(
        ("light", "match"),
        [
            (np.ones((5, 7, 3)), "octahedral map"),
            (np.ones((8, 8, 4)), "octahedral map"),
            (np.zeros((8, 8, 3)), "no positive luminance"),
            (np.full((8, 8, 3), np.nan), "non-finite"),
        ],
    )
    def test_errors(self, light, match):
        with pytest.raises(ValueError, match=match):
            dominant_direction(light)

    def test_bad_exponent(self):
        with pytest.raises(ValueError, match="exponent"):
            dominant_direction(np.ones((8, 8, 3)), exponent=0.5)


class TestAngularError:
    def test_hand_values(self):
        assert angular_error_deg([1, 0, 0], [0, 2, 0]) == pytest.approx(90.0)
        assert angular_error_deg([1, 0, 0], [-3, 0, 0]) == pytest.approx(180.0)
        assert angular_error_deg([0, 0, 5], [0, 0, 1]) == pytest.approx(0.0, abs=1e-12)
        assert angular_error_deg([1, 1, 0], [1, 0, 0]) == pytest.approx(45.0)

    def test_small_angles_accurate(self):
        eps = 1e-9
        assert angular_error_deg([1, 0, 0], [1, eps, 0]) == pytest.approx(math.degrees(eps))

    def test_broadcast(self):
        rng = np.random.default_rng(0)
        a = rng.normal(size=(4, 5, 3))
        got = angular_error_deg(a, [0, 0, 1])
        assert got.shape == (4, 5)
        expected = np.degrees(np.arccos(a[..., 2] / np.linalg.norm(a, axis=-1)))
        np.testing.assert_allclose(got, expected, atol=1e-9)

    @pytest.mark.parametrize(
        ("a", "b", "match"), [([1, 0], [1, 0], r"\(\.\.\., 3\)"), ([0, 0, 0], [1, 0, 0], "zero")]
    )
    def test_errors(self, a, b, match):
        with pytest.raises(ValueError, match=match):
            angular_error_deg(a, b)


class TestIrradianceMap:
    @pytest.mark.parametrize("n", [16, 32])
    def test_constant_map_is_pi_l(self, n):
        colour = np.array([0.5, 1.0, 2.0])
        light = np.broadcast_to(colour, (n, n, 3))
        rgb = irradiance_map(light, rgb=True)
        assert rgb.shape == (n, n, 3)
        np.testing.assert_allclose(rgb, np.pi * np.broadcast_to(colour, (n, n, 3)), rtol=2e-3)
        lum = irradiance_map(light)
        assert lum.shape == (n, n)
        np.testing.assert_allclose(lum, np.pi * (colour @ [0.2126, 0.7152, 0.0722]), rtol=2e-3)

    def test_supersampling_converges(self):
        errs = [np.abs(irradiance_map(np.ones((16, 16)), ss=ss) / np.pi - 1).max() for ss in (1, 4)]
        assert errs[1] < errs[0] / 4

    def test_small_disc_follows_the_cosine_law(self):
        axis = _unit([0.5, -0.3, 0.6])
        radius = math.radians(10)
        radiance = 5.0
        lat = sphere.latlong_directions(256, 512)
        env = np.where((lat @ axis > math.cos(radius))[..., None], radiance, 0.0) * np.ones(3)
        n = 32
        irr = irradiance_map(sphere.latlong_to_oct(env, n))
        cos = sphere.oct_texel_directions(n) @ axis
        # a disc of radius r wholly above the horizon: E = pi L sin^2 r cos(theta)
        expected = math.pi * radiance * math.sin(radius) ** 2 * cos
        above = cos > math.sin(radius) + 0.05
        np.testing.assert_allclose(irr[above], expected[above], atol=0.015 * expected.max())
        below = cos < -math.sin(radius) - 0.05
        assert np.abs(irr[below]).max() < 1e-3 * expected.max()

    def test_latlong_refused(self):
        with pytest.raises(ValueError, match="latlong_to_oct"):
            irradiance_map(np.ones((8, 16, 3)))


class TestScaleInvariantError:
    @pytest.mark.parametrize("scale", [3.0, 0.01, -2.0])
    def test_scaled_copy_is_zero(self, scale):
        ref = np.random.default_rng(0).uniform(0.1, 2.0, size=(8, 8))
        assert scale_invariant_error(scale * ref, ref) == pytest.approx(0.0, abs=1e-7)

    def test_hand_case(self):
        # s = <e, r> / <e, e> = 1, residual (0, -1), |r| = sqrt(2)
        assert scale_invariant_error([1.0, 0.0], [1.0, 1.0]) == pytest.approx(1 / math.sqrt(2))
        # e = (1, 2), r = (2, 1): s = 4/5, residual (-6/5, 3/5), |.|^2 = 9/5, |r|^2 = 5
        assert scale_invariant_error([1.0, 2.0], [2.0, 1.0]) == pytest.approx(math.sqrt(9 / 25))

    def test_weights(self):
        # the second entry weighted zero: a perfect match on the first
        assert scale_invariant_error([1.0, 5.0], [2.0, 1.0], [1.0, 0.0]) == pytest.approx(0.0)
        # weight 4 on the second entry is the same as doubling both values there
        a = scale_invariant_error([1.0, 2.0], [2.0, 1.0], [1.0, 4.0])
        assert a == pytest.approx(scale_invariant_error([1.0, 4.0], [2.0, 2.0]))

    def test_degenerate(self):
        assert scale_invariant_error([0.0, 0.0], [1.0, 2.0]) == pytest.approx(1.0)
        assert math.isnan(scale_invariant_error([1.0, 2.0], [0.0, 0.0]))

    def test_errors(self):
        with pytest.raises(ValueError, match="equal shapes"):
            scale_invariant_error(np.ones(3), np.ones(4))
        with pytest.raises(ValueError, match="negative"):
            scale_invariant_error(np.ones(2), np.ones(2), [-1.0, 1.0])


@pytest.fixture(scope="module")
def sky():
    return sky_envmap(64, _unit([0.4, 0.3, 0.7]))


class TestLightErrors:
    def test_truth_against_itself(self, sky):
        est = sphere.latlong_to_oct(sky, 32)
        got = light_errors(est, sky)
        assert set(got) >= {"direction_error_deg", "irradiance_error", "irradiance_error_rgb"}
        assert got["direction_error_deg"] < _texel_angle_deg(32)
        assert got["irradiance_error"] < 1e-9
        assert max(got["irradiance_error_rgb"]) < 1e-9

    def test_scale_and_colour_invariant(self, sky):
        est = sphere.latlong_to_oct(sky, 32)
        got = light_errors(est * np.array([3.0, 2.0, 0.5]), est)
        assert got["direction_error_deg"] < 1.0  # the colour moves the luminance a little
        assert max(got["irradiance_error_rgb"]) < 1e-9
        assert light_errors(7.0 * est, est)["irradiance_error"] < 1e-9

    def test_rotated_light(self, sky):
        angle = math.radians(40)
        rot = _rotation_z(angle)
        sun = _unit([0.4, 0.3, 0.7])
        est = sphere.latlong_to_oct(sky_envmap(64, rot @ sun), 32)
        got = light_errors(est, sky)
        # the sun at elevation e turned by 40 degrees about Z moves by 2 asin(cos e sin 20)
        expected = math.degrees(2 * math.asin(math.hypot(sun[0], sun[1]) * math.sin(angle / 2)))
        assert got["direction_error_deg"] == pytest.approx(expected, abs=2.0)
        assert got["irradiance_error"] > 0.05

    def test_errors(self, sky):
        with pytest.raises(ValueError, match=r"\(n, n, 3\)"):
            light_errors(np.ones((8, 16, 3)), sky)
        with pytest.raises(ValueError, match="expected"):
            light_errors(np.ones((8, 8, 3)), np.ones((16, 16, 3)))


class TestAlbedoPsnr:
    def test_scale_invariant(self):
        rng = np.random.default_rng(0)
        true = rng.uniform(0.05, 0.9, size=(500, 3))
        noisy = true + rng.normal(scale=0.01, size=true.shape)
        mask = rng.uniform(size=500) > 0.2
        base = albedo_psnr(noisy, true, mask)
        scaled = albedo_psnr(noisy * np.array([0.3, 2.0, 5.0]), true, mask)
        assert scaled["psnr"] == pytest.approx(base["psnr"], abs=1e-9)
        np.testing.assert_allclose(scaled["scale"], np.array(base["scale"]) / [0.3, 2.0, 5.0])
        assert 30 < base["psnr"] < 45 and base["n_vertices"] == mask.sum()

    def test_exact_is_infinite(self):
        true = np.random.default_rng(1).uniform(0.1, 0.9, size=(50, 3))
        got = albedo_psnr(0.5 * true, true, np.ones(50, bool))
        assert got["psnr"] == math.inf
        np.testing.assert_allclose(got["scale"], 2.0)

    def test_mask_selects(self):
        true = np.full((4, 3), 0.5)
        est = np.array([[0.5] * 3, [0.5] * 3, [9.0, 0.0, 3.0], [0.5] * 3])
        assert albedo_psnr(est, true, np.array([1, 1, 0, 1], bool))["psnr"] == math.inf
        assert albedo_psnr(est, true, np.array([1, 1, 1, 1], bool))["psnr"] < 20
        empty = albedo_psnr(est, true, np.zeros(4, bool))
        assert math.isnan(empty["psnr"]) and empty["n_vertices"] == 0

    def test_errors(self):
        with pytest.raises(ValueError, match=r"\(V, 3\)"):
            albedo_psnr(np.ones((4, 3)), np.ones((4, 2)), np.ones(4, bool))
        with pytest.raises(ValueError, match=r"\(V,\)"):
            albedo_psnr(np.ones((4, 3)), np.ones((4, 3)), np.ones(5, bool))


class TestRelitMetrics:
    def test_hand_case(self):
        # two compared pixels, photo 1 and 2 (grey), render 1 and 1: s = 3/2, residuals
        # +-1/2, mse 1/4, peak 2: PSNR-H = 10 log10(4 / (1/4)) = 10 log10 16
        photo = np.array([[[1.0] * 3, [2.0] * 3, [7.0] * 3]])
        render = np.array([[[1.0] * 3, [1.0] * 3, [0.0] * 3]])
        coverage = np.array([[1.0, 0.8, 0.2]])  # the third pixel is barely covered
        mask = np.array([[True, True, True]])
        got = relit_metrics(render, coverage, photo, mask)
        assert got["n_pixels"] == 2
        np.testing.assert_allclose(got["scale"], 1.5)
        assert got["psnr_h"] == pytest.approx(10 * math.log10(16))
        # PSNR-L: tone mapped with white 2: sRGB(0.75) vs sRGB(0.5) and sRGB(0.75) vs 1
        from relight.linearise import linear_to_srgb

        a, b = (float(linear_to_srgb(np.float32(x))) for x in (0.75, 0.5))
        mse = ((a - b) ** 2 + (a - 1.0) ** 2) / 2
        assert got["psnr_l"] == pytest.approx(10 * math.log10(1 / mse), abs=1e-4)

    def test_scaled_copy_inside_the_mask(self):
        rng = np.random.default_rng(3)
        photo = rng.uniform(0.1, 3.0, size=(12, 10, 3))
        mask = rng.uniform(size=(12, 10)) > 0.3
        render = photo * np.array([0.5, 0.7, 2.0])
        render[~mask] = 100.0  # outside the mask: ignored
        got = relit_metrics(render, np.ones((12, 10)), photo, mask)
        assert got["psnr_h"] > 200 and got["psnr_l"] > 200  # exact up to rounding
        np.testing.assert_allclose(got["scale"], [2.0, 1 / 0.7, 0.5])

    def test_nothing_to_compare(self):
        got = relit_metrics(
            np.ones((2, 2, 3)), np.zeros((2, 2)), np.ones((2, 2, 3)), np.ones((2, 2))
        )
        assert got["n_pixels"] == 0 and math.isnan(got["psnr_h"])

    @pytest.mark.parametrize(
        ("shapes", "match"),
        [
            (((4, 4, 3), (4, 4), (4, 5, 3), (4, 4)), "expected"),
            (((4, 4, 3), (4, 3), (4, 4, 3), (4, 4)), "expected"),
            (((4, 4, 3), (4, 4), (4, 4, 3), (3, 4)), "mask.shape"),
        ],
    )
    def test_errors(self, shapes, match):
        arrays = [np.ones(s) for s in shapes]
        with pytest.raises(ValueError, match=match):
            relit_metrics(*arrays)


# --------------------------------------------------------------------------------------------
# A scene scored end to end
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A small synthetic scene with 2 held-out photos, its visibility, and the truth as a model."""
    pytest.importorskip("mitsuba")
    from relight.cli import load_materials
    from relight.imageio import read_exr
    from relight.mesh import load_mesh
    from relight.model import RelightModel
    from relight.synthetic import SyntheticOptions, generate_scene
    from relight.visibility import VisibilityOptions, compute_visibility

    root = tmp_path_factory.mktemp("evaluation")
    options = SyntheticOptions(
        subdivisions=4,
        n_photos=6,
        n_test_photos=2,
        width=128,
        height=128,
        spp=16,
        envmap_height=64,
        format="exr",
        seed=1,
    )
    manifest = generate_scene(options, root / "synthetic")
    mesh = load_mesh(root / "synthetic" / "mesh.ply")
    vis = compute_visibility(
        mesh.vertices, mesh.faces, mesh.normals, mesh.valid, VisibilityOptions(resolution=32)
    )
    vis.save(root / "visibility.npz")
    basis, weights = load_materials(root / "synthetic" / "truth.npz", mesh.n_vertices)
    names = [p["name"] for p in manifest["photos"]]
    light = np.stack(
        [
            sphere.latlong_to_oct(read_exr(root / "synthetic" / p["envmap"]), 32)
            for p in manifest["photos"]
        ]
    )
    n_v = mesh.n_vertices

    def save(path, light, weights, observed):
        RelightModel(
            light=light.astype(np.float32),
            photo_names=names,
            weights=weights,
            c=np.zeros((1, len(basis), 3)),
            beta=np.zeros((n_v, 1)),
            observed=observed,
            basis=basis,
            gauge={},
        ).save(path)

    save(root / "truth_model.npz", light, weights, np.ones(n_v, bool))
    # a worse model: flat albedo (the mean colour), each photo given the next photo's light
    flat = weights.copy()
    flat[:, 0, :] = weights[:, 0, :].mean(axis=0)
    observed = np.random.default_rng(0).uniform(size=n_v) > 0.3
    save(root / "worse_model.npz", np.roll(light, 1, axis=0), flat, observed)
    return root


def _evaluate(root, model, tag):
    return evaluate_scene(
        root / model,
        root / "synthetic" / "mesh.ply",
        root / "visibility.npz",
        root / "synthetic",
        root / tag / "evaluation.json",
        root / tag / "figures",
    )


@pytest.fixture(scope="module")
def truth_report(scene):
    return _evaluate(scene, "truth_model.npz", "truth")


@pytest.mark.slow
@pytest.mark.xdist_group("evaluation")
class TestEvaluateScene:
    def test_truth_model_scores_high(self, truth_report):
        report = truth_report
        assert report["skipped"] == []
        assert len(report["test_photos"]) == 2
        for row in report["test_photos"]:
            assert row["model"]["psnr_h"] >= 30.0  # measured 37.1 and 35.5 dB
            assert row["model"]["psnr_l"] >= 28.0  # measured 33.0 and 32.2 dB
            assert row["model"]["n_pixels"] > 5000
            np.testing.assert_allclose(row["model"]["scale"], 1.0, atol=0.1)
            # the model is the truth: the ceiling is reached exactly
            assert row["truth"]["psnr_h"] == pytest.approx(row["model"]["psnr_h"])
        assert report["relit"]["model"]["psnr_h"]["worst"] >= 30.0
        assert report["albedo"]["psnr"] == math.inf
        assert report["albedo"]["n_vertices"] == report["n_vertices"]
        assert report["albedo"]["images"]["psnr"] == math.inf
        assert report["albedo"]["images"]["n_pixels"] == sum(
            row["albedo_image"]["n_pixels"] for row in report["test_photos"]
        )
        for row in report["test_photos"]:
            assert row["albedo_image"]["psnr"] == math.inf
            # the same pixels as the relit comparison
            assert row["albedo_image"]["n_pixels"] == row["model"]["n_pixels"]
        assert len(report["lights"]) == 6
        assert report["light"]["direction_error_deg"]["worst"] < 3.0  # measured 1.5
        assert report["light"]["irradiance_error"]["worst"] < 1e-6

    def test_files(self, scene, truth_report):
        from relight.imageio import read_photo

        on_disk = json.loads((scene / "truth" / "evaluation.json").read_text())
        assert on_disk["relit"]["model"]["psnr_h"]["median"] == pytest.approx(
            truth_report["relit"]["model"]["psnr_h"]["median"]
        )
        figures = sorted((scene / "truth" / "figures").iterdir())
        assert [f.name for f in figures] == ["test_000.png", "test_001.png"]
        panel = read_photo(figures[0]).pixels
        assert panel.shape[:2] == (128, 3 * 128)

    def test_worse_model_scores_lower(self, scene, truth_report):
        report = _evaluate(scene, "worse_model.npz", "worse")
        for good, bad in zip(truth_report["test_photos"], report["test_photos"], strict=True):
            # measured: PSNR-H 35.6 and 32.7 dB against 37.1 and 35.5 (the highlights, which
            # set the peak, are right), PSNR-L 26.9 and 25.4 against 33.0 and 32.2
            assert bad["model"]["psnr_h"] < good["model"]["psnr_h"] - 1.0
            assert bad["model"]["psnr_l"] < good["model"]["psnr_l"] - 3.0
            # the truth render does not depend on the model
            assert bad["truth"]["psnr_h"] == pytest.approx(good["truth"]["psnr_h"])
        assert report["albedo"]["psnr"] < 25.0
        assert report["albedo"]["n_vertices"] < report["n_vertices"]
        # the flat albedo is wrong in the images too (at every pixel but where the mean is right)
        assert report["albedo"]["images"]["psnr"] < 25.0
        for row in report["test_photos"]:
            assert row["albedo_image"]["psnr"] < 25.0
        assert report["light"]["direction_error_deg"]["median"] > 10.0
        assert report["light"]["irradiance_error"]["median"] > 0.05

    def test_vertex_mismatch(self, scene, tmp_path):
        from relight.mesh import load_mesh, make_mesh, save_mesh_ply

        mesh = load_mesh(scene / "synthetic" / "mesh.ply")
        smaller = make_mesh(
            mesh.vertices[:-3], mesh.faces[(mesh.faces < mesh.n_vertices - 3).all(1)]
        )
        save_mesh_ply(tmp_path / "mesh.ply", smaller)
        with pytest.raises(ValueError, match="vertices"):
            evaluate_scene(
                scene / "truth_model.npz",
                tmp_path / "mesh.ply",
                scene / "visibility.npz",
                scene / "synthetic",
                tmp_path / "evaluation.json",
                tmp_path / "figures",
            )


@pytest.mark.slow
@pytest.mark.xdist_group("evaluation")
class TestHeldOutHelpers:
    def test_held_out_photos(self, scene):
        tests = held_out_photos(scene / "synthetic")
        assert [t["name"] for t in tests] == ["test_000.exr", "test_001.exr"]
        for t in tests:
            assert (t["view"].height, t["view"].width) == (128, 128)
            assert (scene / "synthetic" / t["mask"]).is_file()
        manifest = json.loads((scene / "synthetic" / "manifest.json").read_text())
        given = held_out_photos(scene / "synthetic", manifest)
        assert [t["view"].name for t in given] == [t["view"].name for t in tests]

    def test_held_out_photos_none_or_unknown(self, scene):
        manifest = json.loads((scene / "synthetic" / "manifest.json").read_text())
        assert held_out_photos(scene / "synthetic", {**manifest, "test_photos": []}) == []
        extra = {**manifest, "test_photos": [*manifest["test_photos"], {"name": "nothere.exr"}]}
        with pytest.raises(ValueError, match=r"no camera for nothere\.exr"):
            held_out_photos(scene / "synthetic", extra)

    def test_albedo_pixels_match_the_report(self, scene, truth_report):
        from relight.imageio import read_mask
        from relight.mesh import load_mesh
        from relight.raycast import RayCaster

        mesh = load_mesh(scene / "synthetic" / "mesh.ply")
        albedo = np.load(scene / "synthetic" / "truth.npz")["albedo"].astype(np.float64)
        caster = RayCaster(mesh.vertices, mesh.faces)
        rng = np.random.default_rng(3)
        wrong = albedo * rng.uniform(0.5, 1.5, size=albedo.shape)
        for entry, row in zip(
            held_out_photos(scene / "synthetic"), truth_report["test_photos"], strict=True
        ):
            view = entry["view"]
            mask = read_mask(scene / "synthetic" / entry["mask"], shape=(view.height, view.width))
            pixels = albedo_pixels_in_view(mesh, view, mask, albedo, albedo, caster)
            assert pixels.shape == (row["albedo_image"]["n_pixels"], 6)
            np.testing.assert_array_equal(pixels[:, :3], pixels[:, 3:])
            # the truth's columns do not depend on the estimate
            other = albedo_pixels_in_view(mesh, view, mask, wrong, albedo, caster)
            np.testing.assert_array_equal(other[:, 3:], pixels[:, 3:])
            assert not np.allclose(other[:, :3], pixels[:, :3])
            assert albedo_psnr(other[:, :3], other[:, 3:], np.ones(len(other), bool))["psnr"] < 30

    def test_albedo_pixels_errors(self, scene):
        from relight.mesh import load_mesh
        from relight.raycast import RayCaster

        mesh = load_mesh(scene / "synthetic" / "mesh.ply")
        caster = RayCaster(mesh.vertices, mesh.faces)
        view = held_out_photos(scene / "synthetic")[0]["view"]
        n_v = mesh.n_vertices
        mask = np.ones((128, 128), bool)
        ones = np.ones((n_v, 3))
        with pytest.raises(ValueError, match=rf"expected \({n_v}, 3\)"):
            albedo_pixels_in_view(mesh, view, mask, ones[1:], ones, caster)
        with pytest.raises(ValueError, match=r"expected \(128, 128\)"):
            albedo_pixels_in_view(mesh, view, np.ones((64, 64), bool), ones, ones, caster)
