"""Tests of relight.mvs: dense maps, view selection, plane sweep, filtering, fusion, F-score."""

import dataclasses
import math

import cv2
import numpy as np
import pycolmap
import pytest

from relight import mvs
from relight.cameras import read_colmap_model
from relight.mesh import load_mesh

# The hand-made scene: a textured plane z = 0 over [-1, 1]^2 (a random texture of 512 x 512
# texels), seen by 160 x 120 pinhole cameras of focal 150 px from about 3 units away.
W, H, F = 160, 120, 150.0
K = np.array([[F, 0, W / 2 - 0.5], [0, F, H / 2 - 0.5], [0, 0, 1.0]])  # integer centres


def _look_at(centre, target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0)):
    """cam_from_world (3, 4) of a camera at ``centre`` looking at ``target`` (x right, y down)."""
    centre = np.asarray(centre, float)
    forward = np.asarray(target, float) - centre
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    rot = np.stack([right, np.cross(forward, right), forward])
    return np.column_stack([rot, -rot @ centre])


def _texture(seed=0, n=512):
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.random((n, n)).astype(np.float32), (0, 0), 1.5)
    return (tex - tex.min()) / (tex.max() - tex.min())


def _pixel_rays(cam_from_world, k=K, shape=(H, W)):
    """World directions (h, w, 3) through the integer pixel centres, and the camera centre."""
    rows, cols = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float64)
    pix = np.stack([cols, rows, np.ones_like(cols)], axis=-1)
    rot, t = cam_from_world[:, :3], cam_from_world[:, 3]
    return pix @ np.linalg.inv(k).T @ rot, -rot.T @ t


def _plane_view(name, centre, texture, target=(0.0, 0.0, 0.0)):
    """A DenseView of the textured plane and its exact z-depth map."""
    cam_from_world = _look_at(centre, target)
    dirs, origin = _pixel_rays(cam_from_world)
    t = -origin[2] / dirs[..., 2]
    hit = origin + t[..., None] * dirs
    n = texture.shape[0]
    map_x = ((hit[..., 0] + 1) / 2 * (n - 1)).astype(np.float32)
    map_y = ((hit[..., 1] + 1) / 2 * (n - 1)).astype(np.float32)
    gray = cv2.remap(texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    z_cam = (hit - origin) @ cam_from_world[2, :3]
    mask = (np.abs(hit[..., 0]) < 1) & (np.abs(hit[..., 1]) < 1)
    view = mvs.DenseView(name=name, K=K.copy(), cam_from_world=cam_from_world, gray=gray, mask=mask)
    return view, z_cam.astype(np.float32)


@pytest.fixture(scope="module")
def plane_views():
    texture = _texture()
    centres = [(0.0, 0.0, 3.0), (0.6, 0.1, 2.9), (-0.5, 0.3, 2.95), (0.1, -0.6, 2.9)]
    return [_plane_view(f"v{k}.png", c, texture) for k, c in enumerate(centres)]


def _sphere_depth(cam_from_world, radius=1.0):
    """Exact z-depth (h, w) of a sphere at the origin, 0 where the ray misses, and normals."""
    dirs, origin = _pixel_rays(cam_from_world)
    b = dirs @ origin
    a = (dirs * dirs).sum(-1)
    disc = b * b - a * (origin @ origin - radius**2)
    hit = disc > 0
    t = np.where(hit, (-b - np.sqrt(np.maximum(disc, 0))) / a, 0.0)
    points = origin + t[..., None] * dirs
    z = np.where(hit, (points - origin) @ cam_from_world[2, :3], 0.0)
    normals_world = points / radius
    normals_cam = normals_world @ cam_from_world[:, :3].T
    normals_cam[~hit] = 0
    return z.astype(np.float32), normals_cam.astype(np.float32)


class TestMvsOptions:
    def test_defaults_valid(self):
        opts = mvs.MvsOptions()
        assert opts.best_k <= opts.num_sources

    @pytest.mark.parametrize(
        ("kwargs", "match"),
        [
            ({"num_sources": 0}, "num_sources"),
            ({"best_k": 7, "num_sources": 6}, "best_k"),
            ({"image_scale": 1.5}, "image_scale"),
            ({"num_tilted": 2}, "num_tilted"),
            ({"window_radius": 2.5}, "window_radius"),
            ({"depth_percentiles": (50, 10)}, "depth_percentiles"),
            ({"max_reprojection_px": 0}, "max_reprojection_px"),
            ({"min_triangulation_deg": 20, "target_triangulation_deg": 10}, "min"),
        ],
    )
    def test_rejects(self, kwargs, match):
        with pytest.raises((ValueError, TypeError), match=match):
            mvs.MvsOptions(**kwargs)

    def test_plane_normals(self):
        normals = mvs.MvsOptions(num_tilted=4, normal_tilt_deg=30).plane_normals()
        assert normals.shape == (5, 3)
        np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-12)
        np.testing.assert_allclose(normals[0], [0, 0, 1])
        np.testing.assert_allclose(normals[1:, 2], math.cos(math.radians(30)), atol=1e-12)
        assert mvs.MvsOptions(num_tilted=0).plane_normals().shape == (1, 3)


class TestDenseMap:
    @pytest.mark.parametrize("dtype", [np.float32, np.float64])
    @pytest.mark.parametrize("shape", [(7, 5), (7, 5, 3)])
    def test_round_trip(self, tmp_path, dtype, shape):
        arr = np.random.default_rng(0).random(shape).astype(dtype)
        mvs.write_dense_map(tmp_path / "m.bin", arr)
        back = mvs.read_dense_map(tmp_path / "m.bin")
        assert back.shape == shape and back.dtype == np.float32
        np.testing.assert_allclose(back, arr, rtol=1e-7 if dtype == np.float32 else 1e-6)

    def test_planar_layout_by_hand(self, tmp_path):
        arr = np.arange(2 * 3 * 2, dtype=np.float32).reshape(2, 3, 2)  # h=2, w=3, c=2
        mvs.write_dense_map(tmp_path / "m.bin", arr)
        data = (tmp_path / "m.bin").read_bytes()
        assert data.startswith(b"3&2&2&")
        body = np.frombuffer(data[len(b"3&2&2&") :], dtype="<f4")
        # channel 0 of all pixels row by row, then channel 1
        np.testing.assert_array_equal(body, [0, 2, 4, 6, 8, 10, 1, 3, 5, 7, 9, 11])

    def test_colmap_reads_it(self, tmp_path):
        depth = np.random.default_rng(1).random((6, 9)).astype(np.float32) + 1
        mvs.write_dense_map(tmp_path / "d.bin", depth)
        colmap = pycolmap.DepthMap()
        colmap.read(str(tmp_path / "d.bin"))
        np.testing.assert_array_equal(np.asarray(colmap.to_array()), depth)

    def test_rejects(self, tmp_path):
        (tmp_path / "bad.bin").write_bytes(b"3&2&1&" + b"\0" * 8)
        with pytest.raises(ValueError, match=r"bad\.bin.*24 bytes"):
            mvs.read_dense_map(tmp_path / "bad.bin")
        (tmp_path / "junk.bin").write_bytes(b"hello")
        with pytest.raises(ValueError, match="header"):
            mvs.read_dense_map(tmp_path / "junk.bin")
        with pytest.raises(ValueError, match="expected"):
            mvs.write_dense_map(tmp_path / "x.bin", np.zeros(5))


class TestSelectNeighbours:
    def _arc(self):
        """Five cameras on an arc of radius 3 round the origin at 0, 8, 16, 40 and 90 deg."""
        angles = np.radians([0, 8, 16, 40, 90])
        centres = 3 * np.stack([np.sin(angles), np.zeros(5), np.cos(angles)], axis=1)
        xyz = np.random.default_rng(0).normal(scale=0.05, size=(50, 3))
        return centres, xyz

    def test_prefers_target_angle(self):
        centres, xyz = self._arc()
        points = mvs.SparsePoints(xyz=xyz, observed=np.ones((50, 5), bool))
        nbrs = mvs.select_neighbours(
            centres, points, num_sources=4, min_triangulation_deg=3, target_triangulation_deg=15
        )
        assert list(nbrs[0]) == [2, 1, 3, 4]  # 16 deg, then 8, then 40, then 90
        for i, nb in enumerate(nbrs):
            assert i not in nb
            assert len(nb) <= 4

    def test_needs_shared_points_and_angle(self):
        centres, xyz = self._arc()
        observed = np.ones((50, 5), bool)
        observed[:, 4] = False  # view 4 shares nothing
        points = mvs.SparsePoints(xyz=xyz, observed=observed)
        nbrs = mvs.select_neighbours(
            centres, points, num_sources=4, min_triangulation_deg=3, target_triangulation_deg=15
        )
        assert 4 not in nbrs[0] and len(nbrs[4]) == 0
        # raising the minimum above 8 deg drops view 1 as a neighbour of view 0
        nbrs = mvs.select_neighbours(
            centres, points, num_sources=4, min_triangulation_deg=9, target_triangulation_deg=15
        )
        assert 1 not in nbrs[0]

    def test_rejects(self):
        centres, xyz = self._arc()
        points = mvs.SparsePoints(xyz=xyz, observed=np.ones((50, 4), bool))
        with pytest.raises(ValueError, match="n_points, 5"):
            mvs.select_neighbours(centres, points, num_sources=2)
        with pytest.raises(ValueError, match="observed"):
            mvs.SparsePoints(xyz=xyz, observed=np.ones((49, 5), bool))


class TestPlaneSweep:
    def test_plane_depth_is_exact(self, plane_views):
        (ref, z_true), *others = plane_views
        opts = mvs.MvsOptions(num_sources=3, best_k=2, num_depths=48, min_ncc=0.5)
        depth, score, _ = mvs.plane_sweep_depth(ref, [v for v, _ in others], (2.5, 3.6), opts)
        valid = depth > 0
        inner = ref.mask & (cv2.erode(ref.mask.astype(np.uint8), np.ones((15, 15))) > 0)
        assert valid[inner].mean() > 0.95
        rel = np.abs(depth[valid] - z_true[valid]) / z_true[valid]
        assert np.median(rel) < 1e-3
        assert np.percentile(rel, 95) < 5e-3
        assert score[valid].min() >= 0.5

    def test_slanted_plane_and_refinement(self):
        texture = _texture(seed=3)
        ref, z_true = _plane_view("r.png", (1.8, 0.2, 2.4), texture)  # plane 37 deg from frontal
        centres = [(2.2, 0.5, 2.0), (1.2, -0.2, 2.7)]
        srcs = [_plane_view(f"s{k}.png", c, texture)[0] for k, c in enumerate(centres)]
        found = []
        for rounds in (0, 4):
            opts = mvs.MvsOptions(
                num_sources=2, best_k=2, num_depths=48, min_ncc=0.5, refine_iterations=rounds
            )
            depth, _, _ = mvs.plane_sweep_depth(ref, srcs, (2.0, 4.0), opts)
            valid = depth > 0
            rel = np.abs(depth[valid] - z_true[valid]) / z_true[valid]
            assert np.median(rel) < 4e-3
            found.append(valid[ref.mask].mean())
        # fronto-parallel windows match a slanted plane poorly; the refinement follows it
        assert found[1] > 0.7 and found[1] > 1.2 * found[0]

    def test_mask_limits_depth(self, plane_views):
        (ref, _), *others = plane_views
        masked = dataclasses.replace(ref, mask=np.zeros_like(ref.mask))
        masked.mask[40:80, 60:100] = True
        depth, _, _ = mvs.plane_sweep_depth(
            masked,
            [v for v, _ in others],
            (2.5, 3.6),
            mvs.MvsOptions(num_sources=3, best_k=2, num_depths=16),
        )
        assert (depth[~masked.mask] == 0).all()
        assert (depth[masked.mask] > 0).mean() > 0.8

    def test_rejects(self, plane_views):
        (ref, _), (src, _), *_ = plane_views
        with pytest.raises(ValueError, match="near < far"):
            mvs.plane_sweep_depth(ref, [src], (3.0, 2.0), mvs.MvsOptions(num_sources=1, best_k=1))
        with pytest.raises(ValueError, match="best_k"):
            mvs.plane_sweep_depth(ref, [src], (2.0, 3.0), mvs.MvsOptions(num_sources=2, best_k=2))


class TestNormalsFromDepth:
    def test_plane_normals(self, plane_views):
        view, z_true = plane_views[1]
        normals = mvs.normals_from_depth(np.where(view.mask, z_true, 0), view.K, radius=2)
        expected = view.cam_from_world[:, :3] @ np.array([0, 0, 1.0])  # +z faces the cameras
        inner = cv2.erode(view.mask.astype(np.uint8), np.ones((5, 5))) > 0
        np.testing.assert_allclose(
            normals[inner], np.broadcast_to(expected, normals[inner].shape), atol=1e-4
        )
        assert (normals[~view.mask] == 0).all()

    def test_sphere_faces_camera(self):
        cam = _look_at((0.0, 0.0, 3.0))
        z, n_true = _sphere_depth(cam)
        normals = mvs.normals_from_depth(z, K, radius=1)
        inner = cv2.erode((z > 0).astype(np.uint8), np.ones((7, 7))) > 0
        cos = np.einsum("ijk,ijk->ij", normals, n_true)[inner]
        assert np.percentile(cos, 1) > math.cos(math.radians(2))

    def test_rejects(self):
        with pytest.raises(ValueError, match=r"\(h, w\)"):
            mvs.normals_from_depth(np.zeros((3, 4, 2)), K)


class TestFilterGeometric:
    def test_keeps_consistent_drops_wrong(self, plane_views):
        views = [v for v, _ in plane_views]
        depths = [np.where(v.mask, z, 0).astype(np.float32) for v, z in plane_views]
        neighbours = [np.array([j for j in range(4) if j != i]) for i in range(4)]
        opts = mvs.MvsOptions(num_sources=3, best_k=1, min_consistent=2)
        kept, counts = mvs.filter_geometric(views, depths, neighbours, opts)
        inner = cv2.erode(views[0].mask.astype(np.uint8), np.ones((41, 41))) > 0
        assert (kept[0][inner] > 0).all() and (counts[0][inner] == 3).all()
        bad = [d.copy() for d in depths]
        bad[0][:, : W // 2] *= 1.05  # 5 % too far on the left half
        kept, _ = mvs.filter_geometric(views, bad, neighbours, opts)
        assert (kept[0][:, : W // 2] == 0).all()
        assert (kept[0][inner[:, :]][..., None] > 0).sum() > 0  # the right half survives

    def test_rejects(self, plane_views):
        views = [v for v, _ in plane_views]
        with pytest.raises(ValueError, match="equal lengths"):
            mvs.filter_geometric(views, [], [], mvs.MvsOptions())


class TestFScore:
    def test_values_by_hand(self):
        true = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0.0]])
        assert mvs.f_score(true, true, 0.1) == (1.0, 1.0, 1.0)
        pred = true[:2] + np.array([0, 0.05, 0])  # half the truth, all close
        f, p, r = mvs.f_score(pred, true, 0.1)
        assert (p, r) == (1.0, 0.5) and f == pytest.approx(2 / 3)
        assert mvs.f_score(true + np.array([0, 0, 0.5]), true, 0.1) == (0.0, 0.0, 0.0)
        assert mvs.f_score(np.zeros((0, 3)), true, 0.1) == (0.0, 0.0, 0.0)

    def test_rejects(self):
        with pytest.raises(ValueError, match="points_pred"):
            mvs.f_score(np.zeros((3, 2)), np.zeros((3, 3)), 0.1)
        with pytest.raises(ValueError, match="threshold"):
            mvs.f_score(np.zeros((3, 3)), np.zeros((3, 3)), 0.0)


class TestVisibleSurfacePoints:
    def test_tracks(self):
        from relight.cameras import pinhole_view

        vertices = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0.0]])
        faces = np.array([[0, 1, 2], [0, 2, 3]])
        views = [
            pinhole_view("a", width=W, height=H, focal=F, cam_from_world=_look_at((0, 0, 3.0))),
            pinhole_view("b", width=W, height=H, focal=F, cam_from_world=_look_at((0.5, 0, 3.0))),
            pinhole_view("c", width=W, height=H, focal=F, cam_from_world=_look_at((0, 0, -3.0))),
        ]
        pts = mvs.visible_surface_points(vertices, faces, views, 500, min_views=1, seed=0)
        assert pts.observed.shape == (len(pts.xyz), 3)
        np.testing.assert_allclose(pts.xyz[:, 2], 0, atol=1e-12)
        assert pts.observed[:, 0].mean() > 0.5 and pts.observed[:, 1].mean() > 0.5
        # the back camera sees the plane too (no backface test), not through it
        pts2 = mvs.visible_surface_points(vertices, faces, views[:2], 500, min_views=2, seed=0)
        assert pts2.observed.all()


class TestWorkspaceFusion:
    def test_fusion_reads_our_maps(self, tmp_path):
        """Exact sphere depth maps -> pycolmap fusion: points on the sphere, normals outward."""
        centres = [
            3 * np.array([math.sin(a), 0.2, math.cos(a)]) for a in np.radians([0, 12, 24, -12])
        ]
        views, colours, depths = [], [], []
        for k, c in enumerate(centres):
            cam = _look_at(c, up=(0, 1.0, 0))
            z, n = _sphere_depth(cam)
            views.append(
                mvs.DenseView(
                    name=f"im{k}.png",
                    K=K.copy(),
                    cam_from_world=cam,
                    gray=np.zeros((H, W), np.float32),
                    mask=z > 0,
                )
            )
            colours.append(np.full((H, W, 3), 128, np.uint8))
            depths.append((z, n))
        rng = np.random.default_rng(0)
        xyz = rng.normal(size=(200, 3))
        xyz /= np.linalg.norm(xyz, axis=1, keepdims=True)
        xyz = xyz[xyz[:, 2] > 0.3]
        points = mvs.SparsePoints(xyz=xyz, observed=np.ones((len(xyz), 4), bool))
        nbrs = [np.array([j for j in range(4) if j != i]) for i in range(4)]
        mvs.write_workspace(tmp_path, views, colours, points, nbrs)
        for v, (z, n) in zip(views, depths, strict=True):
            mvs.write_dense_map(tmp_path / "stereo/depth_maps" / f"{v.name}.geometric.bin", z)
            mvs.write_dense_map(tmp_path / "stereo/normal_maps" / f"{v.name}.geometric.bin", n)
        opts = pycolmap.StereoFusionOptions()
        opts.min_num_pixels = 3
        opts.num_threads = 1
        pycolmap.stereo_fusion(
            str(tmp_path / "fused.ply"), str(tmp_path), options=opts, output_type="PLY"
        )
        fused, normals, _ = mvs.read_fused_ply(tmp_path / "fused.ply")
        assert len(fused) > 1000
        radius = np.linalg.norm(fused, axis=1)
        # measured: median 1.8e-4; with the principal point not moved by -0.5 px (COLMAP's
        # integer pixel centres), 3.2e-3
        assert np.median(np.abs(radius - 1)) < 1e-3
        assert np.percentile(np.abs(radius - 1), 95) < 3e-3
        assert np.median(np.einsum("ij,ij->i", normals, fused / radius[:, None])) > 0.999
        rec = pycolmap.Reconstruction(str(tmp_path / "sparse"))
        assert rec.num_points3D() == len(xyz)
        cam = rec.cameras[1]
        np.testing.assert_allclose(cam.params, [F, F, W / 2 - 0.5, H / 2 - 0.5])

    def test_rejects_counts(self, tmp_path):
        points = mvs.SparsePoints(xyz=np.zeros((1, 3)), observed=np.ones((1, 2), bool))
        with pytest.raises(ValueError, match="equal counts"):
            mvs.write_workspace(tmp_path, [], [], points, [])


class TestCuda:
    def test_has_cuda_is_bool(self):
        assert isinstance(mvs.has_cuda(), bool)

    @pytest.mark.skipif(mvs.has_cuda(), reason="pycolmap has CUDA here")
    def test_patch_match_needs_cuda(self, tmp_path):
        with pytest.raises(RuntimeError, match="without CUDA"):
            mvs.run_patch_match_cuda(tmp_path)


class TestSurface:
    def test_empty_cloud_refused(self, tmp_path):
        header = "\n".join(
            ["ply", "format binary_little_endian 1.0", "element vertex 0"]
            + [f"property float {c}" for c in "xyz"]
            + ["end_header", ""]
        )
        (tmp_path / "empty.ply").write_bytes(header.encode())
        with pytest.raises(ValueError, match="0 points"):
            mvs.surface_from_points(tmp_path / "empty.ply", tmp_path / "m.ply")


@pytest.fixture(scope="module")
def synthetic_scene(tmp_path_factory):
    from relight.synthetic import MaterialSpec, SyntheticOptions, generate_scene

    out = tmp_path_factory.mktemp("mvs_scene")
    generate_scene(
        SyntheticOptions(
            n_photos=16,
            width=256,
            height=256,
            spp=8,
            texture_wavelength=0.04,
            texture_contrast=0.8,
            materials=[MaterialSpec(colour=(0.7, 0.6, 0.5), lobes=(0.0, 0.0))],
            seed=3,
        ),
        out,
    )
    return out


@pytest.mark.slow
@pytest.mark.xdist_group("mvs")
class TestRunMvs:
    def test_synthetic_f_score(self, synthetic_scene, tmp_path):
        mesh = load_mesh(synthetic_scene / "mesh.ply")
        views = read_colmap_model(synthetic_scene / "sparse")
        sparse = mvs.visible_surface_points(mesh.vertices, mesh.faces, views, 3000, seed=0)
        report = mvs.run_mvs(
            synthetic_scene / "sparse",
            synthetic_scene / "photos",
            tmp_path / "ws",
            masks_dir=synthetic_scene / "masks",
            points=sparse,
            options=mvs.MvsOptions(num_threads=2),
        )
        assert report.n_views == 16 and report.n_fused_points > 10000
        assert set(report.seconds) >= {"depth_maps", "fusion", "total"}
        for name in report.neighbours:
            assert (tmp_path / "ws/stereo/depth_maps" / f"{name}.geometric.bin").exists()
        fused = mvs.read_fused_ply(report.fused_ply)[0]
        truth = mvs.sample_surface(mesh.vertices, mesh.faces, 50000, np.random.default_rng(1))
        threshold = 0.01 * mesh.diagonal
        f, precision, recall = mvs.f_score(fused, truth, threshold)
        print(f"fused: F {f:.3f} P {precision:.3f} R {recall:.3f}, {report.seconds}")
        assert f >= 0.8 and precision >= 0.95

        import trimesh

        n_vertices = mvs.surface_from_points(report.fused_ply, tmp_path / "meshed.ply")
        surface = trimesh.load_mesh(tmp_path / "meshed.ply", process=False)
        assert n_vertices == len(surface.vertices) > 1000
        samples = np.asarray(surface.sample(50000, seed=0))
        f, precision, recall = mvs.f_score(samples, truth, threshold)
        print(f"poisson: F {f:.3f} P {precision:.3f} R {recall:.3f}")
        assert f >= 0.8
