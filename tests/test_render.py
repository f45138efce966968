"""Tests of the forward model: relight.render, relight.transport, relight.metrics, the CLI."""

import numpy as np
import pycolmap
import pytest
import trimesh

from relight import sphere
from relight.brdf import BRDFBasis, Lambert, Phong
from relight.cameras import View, pinhole_view
from relight.haar import haar2d
from relight.mesh import make_mesh
from relight.metrics import channel_scale, psnr_hdr, psnr_ldr
from relight.raycast import RayCaster
from relight.render import RenderOptions, envmap_radiance, point_light_radiance, rasterize
from relight.rotation import build_rotation_table
from relight.transport import TransportOptions, assemble_transport, dense_rows

BASIS = BRDFBasis(lobes=(Lambert(), Phong(50.0), Phong(500.0)))


def _random_samples(rng, k):
    normals = rng.normal(size=(k, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    views = rng.normal(size=(k, 3))
    views /= np.linalg.norm(views, axis=1, keepdims=True)
    views = np.where(
        (np.einsum("ij,ij->i", views, normals) < 0.2)[:, None], normals * 0.8 + views * 0.2, views
    )
    views /= np.linalg.norm(views, axis=1, keepdims=True)
    return normals, views


def _weights(k, diffuse, glossy, specular):
    w = np.zeros((k, 3, 3), np.float32)
    w[:, 0], w[:, 1], w[:, 2] = diffuse, glossy, specular
    return w


class TestEnvmapRadiance:
    def test_white_furnace_lambert(self):
        rng = np.random.default_rng(0)
        normals, views = _random_samples(rng, 200)
        n = 16
        out = envmap_radiance(
            normals,
            views,
            np.ones((200, n, n)),
            _weights(200, 0.7, 0, 0),
            np.ones((n, n, 3)),
            BASIS,
        )
        np.testing.assert_allclose(out, 0.7, rtol=2e-3)

    def test_white_furnace_phong_equals_directional_albedo(self):
        rng = np.random.default_rng(1)
        normals, views = _random_samples(rng, 100)
        n = 32
        out = envmap_radiance(
            normals,
            views,
            np.ones((100, n, n)),
            _weights(100, 0, 0, 1.0),
            np.ones((n, n, 3)),
            BASIS,
        )
        frames, _ = sphere.local_frames(normals)
        wo = np.einsum("kij,kj->ki", frames, views)
        expected = Phong(500.0).directional_albedo(wo)
        np.testing.assert_allclose(out[:, 0], expected, rtol=5e-3)

    def test_linear_in_light_and_weights(self):
        rng = np.random.default_rng(2)
        normals, views = _random_samples(rng, 50)
        n = 8
        vis = rng.uniform(size=(50, n, n))
        la, lb = rng.uniform(size=(2, n, n, 3))
        w = rng.uniform(size=(50, 3, 3)).astype(np.float32)
        ra = envmap_radiance(normals, views, vis, w, la, BASIS)
        rb = envmap_radiance(normals, views, vis, w, lb, BASIS)
        rab = envmap_radiance(normals, views, vis, w, 2 * la + lb, BASIS)
        np.testing.assert_allclose(rab, 2 * ra + rb, rtol=1e-4, atol=1e-7)
        r2w = envmap_radiance(normals, views, vis, 2 * w, la, BASIS)
        np.testing.assert_allclose(r2w, 2 * ra, rtol=1e-5)

    def test_shadowed_half(self):
        rng = np.random.default_rng(3)
        normals = np.tile([[0.0, 0.0, 1.0]], (10, 1))
        views = normals.copy()
        n = 16
        dirs = sphere.oct_texel_directions(n)
        vis = np.broadcast_to((dirs[..., 0] > 0).astype(float), (10, n, n))
        full = envmap_radiance(
            normals, views, np.ones((10, n, n)), _weights(10, 1, 0, 0), np.ones((n, n, 3)), BASIS
        )
        half = envmap_radiance(
            normals, views, vis, _weights(10, 1, 0, 0), np.ones((n, n, 3)), BASIS
        )
        np.testing.assert_allclose(half, 0.5 * full, rtol=2e-2)
        assert rng is not None

    def test_shape_errors(self):
        with pytest.raises(ValueError, match=r"expected \(n, n, 3\)"):
            envmap_radiance(
                np.ones((2, 3)),
                np.ones((2, 3)),
                np.ones((2, 8, 8)),
                _weights(2, 1, 0, 0),
                np.ones((8, 4, 3)),
                BASIS,
            )
        with pytest.raises(ValueError, match="to match the light"):
            envmap_radiance(
                np.ones((2, 3)),
                np.ones((2, 3)),
                np.ones((2, 4, 4)),
                _weights(2, 1, 0, 0),
                np.ones((8, 8, 3)),
                BASIS,
            )
        with pytest.raises(ValueError, match="RGB weight"):
            envmap_radiance(
                np.ones((2, 3)),
                np.ones((2, 3)),
                np.ones((2, 8, 8)),
                np.ones((2, 2, 3)),
                np.ones((8, 8, 3)),
                BASIS,
            )
        with pytest.raises(ValueError, match="must be >= 1"):
            RenderOptions(chunk=0)


@pytest.fixture(scope="module")
def plane_with_roof():
    """A 2 x 2 plane at z = 0 and a small square roof at z = 1 over its centre."""
    plane = trimesh.creation.box(extents=(2, 2, 0.01))
    plane.apply_translation((0, 0, -0.005))
    roof = trimesh.creation.box(extents=(0.4, 0.4, 0.01))
    roof.apply_translation((0, 0, 1))
    both = trimesh.util.concatenate([plane, roof])
    return make_mesh(both.vertices, both.faces)


class TestPointLight:
    def test_lambert_cosine_and_shadow(self, plane_with_roof):
        caster = RayCaster(plane_with_roof.vertices, plane_with_roof.faces)
        pts = np.array([[0.0, 0.0, 0.0], [0.8, 0.8, 0.0]])
        normals = np.tile([[0.0, 0.0, 1.0]], (2, 1))
        views = normals.copy()
        out = point_light_radiance(
            pts,
            normals,
            views,
            _weights(2, 0.5, 0, 0),
            BASIS,
            caster,
            direction=np.array([0.0, 0.0, 1.0]),
            intensity=2.0,
        )
        np.testing.assert_allclose(out[0], 0)  # under the roof
        np.testing.assert_allclose(out[1], 0.5 / np.pi * 2.0, rtol=1e-6)
        tilted = np.array([1.0, 0.0, 1.0])
        out = point_light_radiance(
            pts[1:], normals[1:], views[1:], _weights(1, 0.5, 0, 0), BASIS, caster, direction=tilted
        )
        np.testing.assert_allclose(out, 0.5 / np.pi * np.cos(np.pi / 4), rtol=1e-6)

    def test_inverse_square(self, plane_with_roof):
        caster = RayCaster(plane_with_roof.vertices, plane_with_roof.faces)
        pts = np.array([[0.9, 0.9, 0.0]])
        nrm = np.array([[0.0, 0.0, 1.0]])
        near = point_light_radiance(
            pts, nrm, nrm, _weights(1, 1, 0, 0), BASIS, caster, position=np.array([0.9, 0.9, 0.5])
        )
        far = point_light_radiance(
            pts, nrm, nrm, _weights(1, 1, 0, 0), BASIS, caster, position=np.array([0.9, 0.9, 1.0])
        )
        np.testing.assert_allclose(near, 4 * far, rtol=1e-9)

    def test_exactly_one_light(self, plane_with_roof):
        caster = RayCaster(plane_with_roof.vertices, plane_with_roof.faces)
        with pytest.raises(ValueError, match="exactly one"):
            point_light_radiance(
                np.zeros((1, 3)),
                np.ones((1, 3)),
                np.ones((1, 3)),
                _weights(1, 1, 0, 0),
                BASIS,
                caster,
            )


class TestRasterize:
    def test_interpolates_a_linear_function_exactly(self, plane_with_roof):
        mesh = plane_with_roof
        cam = np.array([[1, 0, 0, 0.0], [0, -1, 0, 0.0], [0, 0, -1, 3.0]])  # 3 above, looking down
        view = pinhole_view("top", width=40, height=40, focal=80.0, cam_from_world=cam)
        values = np.stack([mesh.vertices[:, 0], np.ones(mesh.n_vertices)], axis=1)
        caster = RayCaster(mesh.vertices, mesh.faces)
        image, coverage = rasterize(mesh, view, values, caster, supersample=1)
        assert coverage.min() == 1.0  # the plane fills the view
        # pixel centre rays hit the plane at x = (u - 20) / 80 * depth
        u = np.arange(40) + 0.5
        x_plane = (u - 20) / 80 * 3.0
        row = image[5, :, 0]  # a row that sees the plane, away from the roof
        np.testing.assert_allclose(row, x_plane, atol=1e-6)
        np.testing.assert_allclose(image[..., 1], 1.0)

    def test_pixels_without_a_camera_ray_see_nothing(self, plane_with_roof):
        # SIMPLE_RADIAL with k = -2 at focal 40 on a 40 x 40 image: the distortion turns back
        # at distorted radius 0.27 (10.9 px), so the pixels farther from the centre have no ray.
        mesh = plane_with_roof
        camera = pycolmap.Camera(
            model="SIMPLE_RADIAL", width=40, height=40, params=[40.0, 20.0, 20.0, -2.0]
        )
        # 1.5 above the plane: its edges are at undistorted radius 0.67, beyond the fold's 0.41.
        cam = np.array([[1, 0, 0, 0.0], [0, -1, 0, 0.0], [0, 0, -1, 1.5]])
        view = View(name="fold", camera=camera, cam_from_world=cam)
        values = np.ones((mesh.n_vertices, 1))
        caster = RayCaster(mesh.vertices, mesh.faces)
        image, coverage = rasterize(mesh, view, values, caster, supersample=1)
        u = np.arange(40) + 0.5 - 20.0
        radius = np.hypot(u[None, :], u[:, None]) / 40.0
        fold = 2 / 3 / np.sqrt(6.0)  # r (1 + k r^2) at r = 1 / sqrt(-3 k)
        assert np.all(coverage[radius > fold + 1e-3] == 0.0)
        assert np.all(coverage[radius < fold - 1e-3] == 1.0)  # the plane fills the rest
        assert np.all(image[coverage == 0] == 0.0) and np.all(image[coverage == 1] == 1.0)

    def test_shape_error(self, plane_with_roof):
        view = pinhole_view(
            "a",
            width=8,
            height=8,
            focal=8.0,
            cam_from_world=np.array([[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 3.0]]),
        )
        caster = RayCaster(plane_with_roof.vertices, plane_with_roof.faces)
        with pytest.raises(ValueError, match="expected"):
            rasterize(plane_with_roof, view, np.ones((3, 1)), caster)


class TestTransport:
    def test_full_rows_reproduce_the_direct_radiance(self):
        rng = np.random.default_rng(4)
        normals, views = _random_samples(rng, 64)
        n = 16
        vis = rng.uniform(size=(64, n, n)).astype(np.float32)
        light = rng.uniform(size=(n, n, 3))
        w = rng.uniform(size=(64, 3, 3)).astype(np.float32)
        opts = TransportOptions(resolution=n, keep=n * n, chunk=20)
        transport = assemble_transport(BASIS, normals, views, lambda s: vis[s], opts)
        ours = transport.radiance(haar2d(light.transpose(2, 0, 1)).transpose(1, 2, 0), w)
        direct = envmap_radiance(normals, views, vis, w, light, BASIS)
        np.testing.assert_allclose(ours, direct, rtol=1e-4)

    def test_truncation_error_falls_with_k(self):
        rng = np.random.default_rng(5)
        normals, views = _random_samples(rng, 100)
        n = 16
        vis = np.ones((100, n, n), np.float32)
        light = np.exp(rng.normal(size=(n, n, 3)))
        light_hat = haar2d(light.transpose(2, 0, 1)).transpose(1, 2, 0)
        w = _weights(100, 0.5, 0.3, 0.2)
        exact = envmap_radiance(normals, views, vis, w, light, BASIS)
        errors = []
        for keep in (8, 32, 128):
            t = assemble_transport(
                BASIS, normals, views, lambda s: vis[s], TransportOptions(resolution=n, keep=keep)
            )
            assert all(r.nnz <= 100 * keep for r in t.rows)
            errors.append(np.abs(t.radiance(light_hat, w) - exact).mean() / exact.mean())
        assert errors[0] > errors[1] > errors[2]
        assert errors[2] < 0.02

    def test_rotation_agrees_with_direct(self):
        rng = np.random.default_rng(6)
        normals, views = _random_samples(rng, 80)
        n = 16
        table = build_rotation_table(n, 16, 16, ss=2, domain="pixel", threshold=0.0)
        vis = np.ones((80, n, n), np.float32)
        direct = dense_rows(BASIS, normals, views, vis, TransportOptions(resolution=n))
        rotated = dense_rows(
            BASIS,
            normals,
            views,
            vis,
            TransportOptions(
                resolution=n, method="rotation", local_resolution=16, rotation_grid=16
            ),
            table,
        )
        # same energy per lobe (both conserve the slice's integral)
        np.testing.assert_allclose(rotated.sum((2, 3)), direct.sum((2, 3)), rtol=3e-2)
        # and the same transport against a smooth light, to the blending's accuracy
        dirs = sphere.oct_texel_directions(n)
        light = 1.0 + dirs[..., 0] + 0.5 * dirs[..., 2]
        got = (rotated * light).sum((2, 3))
        ref = (direct * light).sum((2, 3))
        assert np.median(np.abs(got - ref) / np.abs(ref))[None] < 0.05

    def test_options_errors(self):
        with pytest.raises(ValueError, match="keep"):
            TransportOptions(resolution=8, keep=65)
        with pytest.raises(ValueError, match="rotation table"):
            assemble_transport(
                BASIS,
                np.ones((1, 3)),
                np.ones((1, 3)),
                lambda s: None,
                TransportOptions(resolution=8, keep=8, method="rotation"),
            )


class TestMetrics:
    def test_psnr_by_hand(self):
        ref = np.full((10, 3), 2.0)
        pred = ref + 0.02
        assert psnr_hdr(pred, ref) == pytest.approx(10 * np.log10(4 / 0.0004))
        assert psnr_hdr(ref, ref) == np.inf

    def test_channel_scale_removes_a_gain(self):
        rng = np.random.default_rng(7)
        ref = rng.uniform(0.1, 1, (100, 3))
        pred = ref / np.array([2.0, 3.0, 0.5])
        np.testing.assert_allclose(channel_scale(pred, ref), [2, 3, 0.5])
        assert psnr_hdr(pred, ref, scale=True) > 200  # exact up to rounding
        assert psnr_ldr(pred, ref, scale=True) > 100
        assert psnr_hdr(pred, ref) < 20

    def test_mask_and_errors(self):
        ref = np.ones((4, 4, 3))
        pred = ref.copy()
        pred[0, 0] = 100
        mask = np.ones((4, 4), bool)
        mask[0, 0] = False
        assert psnr_hdr(pred, ref, mask) == np.inf
        with pytest.raises(ValueError, match="equal shapes"):
            psnr_hdr(np.ones((2, 3)), np.ones((3, 3)))


@pytest.fixture(scope="module")
def mitsuba_setup():
    from relight.imageio import read_photo
    from relight.synthetic import _rotate_envmap_z, sky_envmap
    from relight.validate import default_view, validation_object

    from .conftest import SHARED_DATA

    probe = SHARED_DATA / "envmaps" / "uffizi.hdr"
    if probe.is_file():
        env = _rotate_envmap_z(read_photo(probe).pixels, 0.3, 128)
    else:
        env = sky_envmap(128, np.array([0.5, 0.3, 0.8]))
    return validation_object(subdivisions=4), default_view(192, 192), env


@pytest.mark.slow
@pytest.mark.xdist_group("mitsuba_forward")
class TestAgainstMitsuba:
    """Our per-vertex radiance against Mitsuba 3's under a real light probe (Uffizi if present,
    else the procedural sky), direct light with shadows, at n = 32."""

    @pytest.mark.parametrize("material", ["diffuse", "glossy", "specular"])
    def test_psnr_h_at_least_35_db(self, mitsuba_setup, material):
        from relight.validate import compare_with_mitsuba

        mesh, view, env = mitsuba_setup
        r = compare_with_mitsuba(mesh, view, env, material, 32, reference_spp=2048, image_spp=256)
        print(
            f"\n{material}, n = 32: {r.n_vertices} vertices, PSNR-H {r.psnr_h_vertices:.2f} dB "
            f"(PSNR-L {r.psnr_l_vertices:.2f}), image PSNR-H {r.psnr_h_image:.2f} dB, "
            f"reference noise {r.reference_noise:.4f}"
        )
        assert r.n_vertices > 500
        assert r.psnr_h_vertices >= 35.0


@pytest.fixture(scope="module")
def cli_scene(tmp_path_factory):
    from relight.synthetic import SyntheticOptions, generate_scene

    out = tmp_path_factory.mktemp("cli_scene")
    generate_scene(
        SyntheticOptions(subdivisions=3, n_photos=1, width=48, height=48, spp=4, envmap_height=16),
        out,
    )
    return out


class TestCLI:
    def _args(self, scene, tmp_path, *light):
        return [
            "--mesh",
            str(scene / "mesh.ply"),
            "--materials",
            str(scene / "truth.npz"),
            "--cameras",
            str(scene / "sparse"),
            "--image",
            "view_000.png",
            "--resolution",
            "16",
            *light,
            "--out",
            str(tmp_path / "relit"),
        ]

    def test_envmap_and_point_light(self, cli_scene, tmp_path):
        scene = cli_scene
        from relight.cli import main
        from relight.imageio import read_exr, read_photo

        assert (
            main(self._args(scene, tmp_path, "--envmap", str(scene / "envmaps" / "view_000.exr")))
            == 0
        )
        relit = read_exr(tmp_path / "relit.exr")
        photo = read_photo(scene / "photos" / "view_000.png")
        assert relit.shape == (48, 48, 3) and relit.max() > 0
        assert read_photo(tmp_path / "relit.png").pixels.shape == photo.pixels.shape
        # under the photo's own light, the relit image resembles the photo (8-bit, clipped)
        from relight.imageio import read_mask
        from relight.linearise import srgb_to_linear

        mask = read_mask(scene / "masks" / "view_000.png")
        lin = srgb_to_linear(photo.pixels)
        ok = mask & (photo.pixels.max(2) < 0.98)
        ratio = np.median(relit[ok].sum(1) / np.maximum(lin[ok].sum(1), 1e-6))
        assert 0.8 < ratio < 1.25
        assert main(self._args(scene, tmp_path, "--light-direction", "0", "0", "1")) == 0
        assert read_exr(tmp_path / "relit.exr").max() > 0

    def test_errors_name_the_problem(self, cli_scene, tmp_path, capsys):
        scene = cli_scene
        from relight.cli import main

        args = self._args(scene, tmp_path, "--point-light", "0", "0", "5")
        args[args.index("view_000.png")] = "nope.png"
        assert main(args) == 2
        assert "nope.png" in capsys.readouterr().err
        bad = tmp_path / "bad.npz"
        np.savez(bad, albedo=np.ones((3, 3)))
        args = self._args(scene, tmp_path, "--point-light", "0", "0", "5")
        args[args.index(str(scene / "truth.npz"))] = str(bad)
        assert main(args) == 2
        assert "bad.npz" in capsys.readouterr().err
