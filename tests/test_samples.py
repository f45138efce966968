"""Tests of relight.samples: summed-area tables, exact box means, per-photo sampling, gather."""

import numpy as np
import pytest

from relight.cameras import pinhole_view
from relight.mesh import make_mesh, vertex_areas
from relight.raycast import RayCaster
from relight.samples import (
    FLAG_GRAZING,
    FLAG_INVALID_PIXELS,
    PhotoSamples,
    SampleOptions,
    box_means,
    gather,
    load_samples,
    sample_photo,
    summed_area_table,
)

# The hand-made scene: a plane z = 0 of 30 x 30 vertices over [-1.5, 1.5]^2, seen from
# (0, 0, H) looking straight down by a 128 x 96 pinhole camera of focal 100 px, so that a
# plane point (x, y, 0) projects at u = F x / H + W / 2, v = -F y / H + h / 2.
W, H_IMG, F, H_CAM = 128, 96, 100.0, 2.0
N_GRID, HALF = 30, 1.5


def _grid(n=N_GRID, half=HALF):
    """Vertices (n*n, 3) in z = 0, index i * n + j at (xs[j], xs[i]), faces CCW from +z."""
    xs = np.linspace(-half, half, n)
    gx, gy = np.meshgrid(xs, xs)
    vertices = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(n * n)])
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    b, c, d = a + 1, a + n, a + n + 1
    faces = np.concatenate([np.column_stack([a, b, d]), np.column_stack([a, d, c])])
    return vertices, faces


def _down_view(height=H_CAM, name="down.png"):
    """Camera at (0, 0, height) looking down -z: rows right=(1,0,0), down=(0,-1,0), fwd=(0,0,-1)."""
    rot = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])
    centre = np.array([0.0, 0.0, height])
    cam_from_world = np.column_stack([rot, -rot @ centre])
    return pinhole_view(name, width=W, height=H_IMG, focal=F, cam_from_world=cam_from_world)


def _look_at(centre, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)):
    """cam_from_world of a camera at ``centre`` looking at ``target`` (x right, y down, z fwd)."""
    centre = np.asarray(centre, float)
    forward = np.asarray(target, float) - centre
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    rot = np.stack([right, np.cross(forward, right), forward])
    return np.column_stack([rot, -rot @ centre])


def _ramp_image(a=(0.1, 0.2, 0.3), b=(0.004, 0.006, 0.0)):
    """Linear ramps: R and B are a + b * (c + 0.5) along columns, G a + b * (r + 0.5) along rows."""
    cols = np.arange(W) + 0.5
    rows = np.arange(H_IMG) + 0.5
    img = np.empty((H_IMG, W, 3), np.float32)
    img[..., 0] = a[0] + b[0] * cols[None, :]
    img[..., 1] = a[1] + b[1] * rows[:, None]
    img[..., 2] = a[2] + b[2] * cols[None, :]
    return img


def _overlap(lo, hi, a, b):
    """Length of [lo, hi] (arrays) inside [a, b]."""
    return np.clip(np.minimum(hi, b) - np.maximum(lo, a), 0.0, None)


def _staircase_mean(lo, hi, a, b):
    """Exact mean over [lo, hi] of the piecewise-constant ramp a + b * (floor(x) + 0.5)."""
    cells = np.arange(int(np.floor(lo.min())) - 1, int(np.ceil(hi.max())) + 1)
    ov = _overlap(lo[:, None], hi[:, None], cells[None, :], cells[None, :] + 1.0)
    return (ov * (a + b * (cells + 0.5))[None, :]).sum(1) / (hi - lo)


def _sample(mesh, view, image, valid=None, **options):
    if valid is None:
        valid = np.ones(image.shape[:2], bool)
    caster = RayCaster(mesh.vertices, mesh.faces, threads=1)
    return sample_photo(mesh, view, image, valid, caster, SampleOptions(**options))


@pytest.fixture
def plane():
    v, f = _grid()
    return make_mesh(v, f)


# ----------------------------------------------------------------------------------------------
class TestSummedAreaTable:
    @pytest.mark.parametrize("shape", [(7, 5), (4, 9, 3), (1, 1)])
    def test_shape_zero_border_and_total(self, shape):
        img = np.random.default_rng(0).uniform(size=shape)
        table = summed_area_table(img)
        assert table.shape == (shape[0] + 1, shape[1] + 1, *shape[2:])
        assert table.dtype == np.float64
        assert np.all(table[0] == 0) and np.all(table[:, 0] == 0)
        np.testing.assert_allclose(table[-1, -1], img.sum(axis=(0, 1)), rtol=1e-12)

    def test_every_entry_by_brute_force(self):
        img = np.random.default_rng(1).integers(0, 10, size=(6, 8)).astype(np.float32)
        table = summed_area_table(img)
        for r in range(7):
            for c in range(9):
                assert table[r, c] == img[:r, :c].sum()

    @pytest.mark.parametrize("shape", [(5,), (2, 3, 4, 5)])
    def test_shape_error(self, shape):
        with pytest.raises(ValueError, match=r"expected \(h, w\) or \(h, w, c\)"):
            summed_area_table(np.zeros(shape))


# ----------------------------------------------------------------------------------------------
def _brute_box(img, valid, uv, side):
    """Exact integral by pixel-overlap areas: pixel (r, c) covers [c, c+1] x [r, r+1]."""
    h, w = valid.shape
    half = 0.5 * np.maximum(side, 1.0)
    means, fracs = [], []
    for (u, v), s in zip(uv, half, strict=True):
        ox = _overlap(u - s, u + s, np.arange(w), np.arange(w) + 1.0)
        oy = _overlap(v - s, v + s, np.arange(h), np.arange(h) + 1.0)
        weight = oy[:, None] * ox[None, :] * valid
        count = weight.sum()
        means.append((weight[..., None] * img).sum((0, 1)) / count if count > 0 else 0 * img[0, 0])
        fracs.append(count / (2 * s) ** 2)
    return np.array(means), np.array(fracs)


def _tables(img, valid):
    vm = valid.astype(np.float64)
    return summed_area_table(img * vm[..., None]), summed_area_table(vm)


class TestBoxMeans:
    def test_against_exact_pixel_overlaps(self):
        rng = np.random.default_rng(2)
        h, w = 23, 31
        img = rng.uniform(size=(h, w, 3))
        valid = np.ones((h, w), bool)
        side = rng.uniform(1.0, 9.0, 200)
        uv = np.column_stack(
            [rng.uniform(side / 2, w - side / 2), rng.uniform(side / 2, h - side / 2)]
        )
        mean, frac = box_means(*_tables(img, valid), uv, side)
        ref_mean, ref_frac = _brute_box(img, valid, uv, side)
        assert mean.dtype == np.float32 and mean.shape == (200, 3) and frac.shape == (200,)
        np.testing.assert_allclose(mean, ref_mean, atol=1e-5)
        np.testing.assert_allclose(frac, 1.0, atol=1e-6)
        assert ref_frac == pytest.approx(1.0)

    def test_against_supersampling(self):
        # An independent check of the overlap reference: 64 x 64 point samples per box.
        rng = np.random.default_rng(3)
        img = rng.uniform(size=(10, 12, 1))
        uv, side = np.array([[5.3, 4.1], [3.77, 6.02]]), np.array([3.4, 2.6])
        mean, _ = box_means(*_tables(img, np.ones((10, 12), bool)), uv, side)
        t = (np.arange(64) + 0.5) / 64 - 0.5
        for k in range(2):
            xs = uv[k, 0] + side[k] * t
            ys = uv[k, 1] + side[k] * t
            ref = img[np.floor(ys).astype(int)][:, np.floor(xs).astype(int)].mean()
            assert mean[k, 0] == pytest.approx(ref, abs=2 / 64 * np.ptp(img))

    def test_linear_image_mean_is_centre_value(self):
        # A bilinear image integrated with its exact SAT: integer boxes on a linear ramp.
        img = (2.0 + 0.5 * np.arange(20))[None, :, None] * np.ones((15, 1, 1))
        uv, side = np.array([[10.0, 7.5], [6.5, 4.0]]), np.array([4.0, 3.0])
        mean, _ = box_means(*_tables(img, np.ones((15, 20), bool)), uv, side)
        # pixel c holds 2 + 0.5 c; the box [8, 12] covers c = 8..11, [5, 8] covers 5..7
        np.testing.assert_allclose(mean[:, 0], [2 + 0.5 * 9.5, 2 + 0.5 * 6], rtol=1e-6)

    def test_invalid_pixels_left_out(self):
        rng = np.random.default_rng(4)
        h, w = 20, 20
        img = rng.uniform(size=(h, w, 3))
        valid = rng.uniform(size=(h, w)) > 0.4
        side = rng.uniform(1.5, 6.0, 100)
        uv = np.column_stack(
            [rng.uniform(side / 2, w - side / 2), rng.uniform(side / 2, h - side / 2)]
        )
        mean, frac = box_means(*_tables(img, valid), uv, side)
        ref_mean, ref_frac = _brute_box(img, valid, uv, side)
        np.testing.assert_allclose(mean, ref_mean, atol=1e-5)
        np.testing.assert_allclose(frac, ref_frac, atol=1e-6)
        assert (frac < 0.99).any()

    def test_box_straddling_an_invalid_half(self):
        img = np.zeros((10, 10, 1))
        img[:, :5] = 3.0  # valid left half
        img[:, 5:] = 100.0  # invalid right half
        valid = np.zeros((10, 10), bool)
        valid[:, :5] = True
        # box [3.5, 7.5] x [2, 6]: 1.5 of its 4 px width is on the valid side
        mean, frac = box_means(*_tables(img, valid), np.array([[5.5, 4.0]]), np.array([4.0]))
        assert mean[0, 0] == pytest.approx(3.0)
        assert frac[0] == pytest.approx(1.5 / 4)

    def test_fully_invalid_box_is_zero(self):
        img = np.ones((10, 10, 2))
        valid = np.zeros((10, 10), bool)
        mean, frac = box_means(*_tables(img, valid), np.array([[5.0, 5.0]]), np.array([3.0]))
        assert np.all(mean == 0) and frac[0] == 0

    def test_box_partly_outside(self):
        rng = np.random.default_rng(5)
        img = rng.uniform(size=(12, 16, 3))
        valid = np.ones((12, 16), bool)
        # square of side 4 at (1, 11): x in [-1, 3] (3 inside), y in [9, 13] (3 inside)
        uv, side = np.array([[1.0, 11.0], [15.5, 0.25]]), np.array([4.0, 2.0])
        mean, frac = box_means(*_tables(img, valid), uv, side)
        # second: x in [14.5, 16.5] (1.5 inside), y in [-0.75, 1.25] (1.25 inside)
        np.testing.assert_allclose(frac, [9 / 16, 1.5 * 1.25 / 4], rtol=1e-6)
        np.testing.assert_allclose(mean[0], img[9:12, 0:3].mean((0, 1)), rtol=1e-5)
        ref_mean, ref_frac = _brute_box(img, valid, uv, side)
        np.testing.assert_allclose(mean, ref_mean, atol=1e-5)
        np.testing.assert_allclose(frac, ref_frac, atol=1e-6)

    def test_box_entirely_outside(self):
        img = np.ones((8, 8, 3))
        mean, frac = box_means(
            *_tables(img, np.ones((8, 8), bool)), np.array([[-5.0, 4.0]]), np.array([2.0])
        )
        assert frac[0] == 0 and np.all(mean == 0)

    def test_side_below_one_pixel_is_one_pixel(self):
        rng = np.random.default_rng(6)
        img = rng.uniform(size=(9, 9, 3))
        tables = _tables(img, np.ones((9, 9), bool))
        uv = np.array([[4.3, 5.8], [4.3, 5.8], [4.3, 5.8], [4.5, 4.5]])
        mean, frac = box_means(*tables, uv, np.array([0.0, 0.3, 1.0, 0.01]))
        np.testing.assert_array_equal(mean[0], mean[2])
        np.testing.assert_array_equal(mean[1], mean[2])
        np.testing.assert_allclose(mean[3], img[4, 4], rtol=1e-6)  # exactly pixel (4, 4)
        np.testing.assert_allclose(frac, 1.0, atol=1e-6)

    @pytest.mark.parametrize("shape", [(4,), (4, 3), (2, 2, 2)])
    def test_uv_shape_error(self, shape):
        tables = _tables(np.ones((8, 8, 3)), np.ones((8, 8), bool))
        with pytest.raises(ValueError, match=r"expected \(k, 2\)"):
            box_means(*tables, np.zeros(shape), np.ones(4))


# ----------------------------------------------------------------------------------------------
class TestSampleOptions:
    def test_defaults_accepted(self):
        opts = SampleOptions()
        assert 0 < opts.min_valid_fraction <= 1 and 0 <= opts.min_cos_view <= 1

    @pytest.mark.parametrize(
        ("kwargs", "match"),
        [
            ({"min_valid_fraction": 0.0}, "min_valid_fraction"),
            ({"min_valid_fraction": 1.5}, "min_valid_fraction"),
            ({"min_cos_view": -0.1}, "min_cos_view"),
            ({"min_cos_view": 1.1}, "min_cos_view"),
            ({"occlusion_offset": 0.0}, "occlusion_offset"),
            ({"footprint_scale": -1.0}, "footprint_scale"),
            ({"border_px": -1.0}, "border_px"),
        ],
    )
    def test_out_of_range(self, kwargs, match):
        with pytest.raises(ValueError, match=match):
            SampleOptions(**kwargs)

    def test_keyword_only(self):
        with pytest.raises(TypeError):
            SampleOptions(0.2)  # type: ignore[misc]


# ----------------------------------------------------------------------------------------------
class TestSamplePhoto:
    def _projection(self, vertices, height=H_CAM):
        u = F * vertices[:, 0] / (height - vertices[:, 2]) + W / 2
        v = -F * vertices[:, 1] / (height - vertices[:, 2]) + H_IMG / 2
        return u, v

    def test_ramp_values_view_and_confidence(self, plane):
        img = _ramp_image()
        view = _down_view()
        s = _sample(plane, view, img, border_px=5.0)
        assert len(s.vertex) > 300
        u, v = self._projection(plane.vertices[s.vertex])
        np.testing.assert_allclose(s.uv, np.column_stack([u, v]), atol=1e-4)
        # rgb: the exact box mean of the staircase ramp over the footprint square
        half = s.footprint_px.astype(np.float64) / 2
        exact_r = _staircase_mean(u - half, u + half, 0.1, 0.004)
        exact_g = _staircase_mean(v - half, v + half, 0.2, 0.006)
        np.testing.assert_allclose(s.rgb[:, 0], exact_r, atol=1e-5)
        np.testing.assert_allclose(s.rgb[:, 1], exact_g, atol=1e-5)
        np.testing.assert_allclose(s.rgb[:, 2], 0.3, atol=1e-6)
        # ... which is the ramp at the centre up to the staircase's ripple (at most b / 8)
        assert np.abs(s.rgb[:, 0] - (0.1 + 0.004 * u)).max() <= 0.004 / 8 + 1e-6
        assert np.abs(s.rgb[:, 1] - (0.2 + 0.006 * v)).max() <= 0.006 / 8 + 1e-6
        # views and confidence: cos(view angle) = H / |C - x| on a plane facing up
        to_cam = view.centre - plane.vertices[s.vertex]
        dist = np.linalg.norm(to_cam, axis=1)
        cos = H_CAM / dist
        np.testing.assert_allclose(s.view_world, to_cam / dist[:, None], atol=1e-6)
        np.testing.assert_allclose(s.view_local[:, 2], cos, atol=1e-6)
        np.testing.assert_allclose(np.linalg.norm(s.view_local, axis=1), 1.0, atol=1e-6)
        np.testing.assert_allclose(s.confidence, cos, atol=1e-6)
        assert np.all(s.flags == 0)
        np.testing.assert_allclose(s.valid_fraction, 1.0, atol=1e-6)
        assert s.vertex.dtype == np.int32 and s.rgb.dtype == np.float32
        assert s.flags.dtype == np.uint8

    def test_footprint_by_hand(self, plane):
        s = _sample(plane, _down_view(), _ramp_image(), footprint_scale=1.0)
        areas = vertex_areas(plane.vertices, plane.faces)[s.vertex]
        # A disc of radius sqrt(A / pi) in the plane, as the square of the same area: side
        # sqrt(A) in the world. The plane is parallel to the image plane, so a pinhole maps it
        # by the one magnification F / H whatever the angle off the axis: sqrt(A) F / H pixels,
        # for vertices seen straight on and obliquely alike (a disc facing the camera instead
        # would grow off the axis by 1 / cos(alpha)^2 along the radius).
        ref = np.sqrt(areas) * F / H_CAM
        np.testing.assert_allclose(s.footprint_px, np.maximum(ref, 1.0), rtol=1e-3)
        dist = np.linalg.norm(_down_view().centre - plane.vertices[s.vertex], axis=1)
        oblique = H_CAM / dist < 0.9
        assert oblique.sum() >= 16
        assert np.all(s.footprint_px >= 1.0)
        twice = _sample(plane, _down_view(), _ramp_image(), footprint_scale=2.0)
        half = _sample(plane, _down_view(), _ramp_image())  # the default, 0.5
        np.testing.assert_allclose(half.footprint_px, np.maximum(ref / 2, 1.0), rtol=1e-3)
        np.testing.assert_array_equal(twice.vertex, s.vertex)
        np.testing.assert_allclose(twice.footprint_px, 2 * s.footprint_px, rtol=0.02)

    def test_each_vertex_in_frame_sampled_once_border_excluded(self, plane):
        b = 5.0
        s = _sample(plane, _down_view(), _ramp_image(), border_px=b)
        u, v = self._projection(plane.vertices)
        in_frame = (u >= b) & (u <= W - b) & (v >= b) & (v <= H_IMG - b)
        in_border = (u >= 0) & (u <= W) & (v >= 0) & (v <= H_IMG) & ~in_frame
        assert len(np.unique(s.vertex)) == len(s.vertex)
        np.testing.assert_array_equal(np.sort(s.vertex), np.flatnonzero(in_frame))
        # the scene puts vertices inside the image but within the border, and some outside
        assert in_border.sum() > 20 and (~in_frame & ~in_border).sum() > 100
        assert not np.isin(np.flatnonzero(in_border), s.vertex).any()

    def test_occluder_hides_what_it_covers(self):
        pv, pf = _grid()
        z0 = 1.0
        sq = np.array([[-0.3, -0.1, z0], [0.2, -0.1, z0], [-0.3, 0.4, z0], [0.2, 0.4, z0]])
        faces = np.vstack([pf, np.array([[0, 1, 3], [0, 3, 2]]) + len(pv)])
        mesh = make_mesh(np.vstack([pv, sq]), faces)
        s = _sample(mesh, _down_view(), _ramp_image(), border_px=5.0)
        u, v = self._projection(pv)
        in_frame = (u >= 5) & (u <= W - 5) & (v >= 5) & (v <= H_IMG - 5)
        # the segment vertex -> camera crosses z = z0 at x * (1 - z0 / H)
        at = pv[:, :2] * (1 - z0 / H_CAM)
        dx = np.maximum(np.maximum(-0.3 - at[:, 0], at[:, 0] - 0.2), 0)
        dy = np.maximum(np.maximum(-0.1 - at[:, 1], at[:, 1] - 0.4), 0)
        inside = (at[:, 0] > -0.3) & (at[:, 0] < 0.2) & (at[:, 1] > -0.1) & (at[:, 1] < 0.4)
        edge = np.minimum(
            np.minimum(np.abs(at[:, 0] + 0.3), np.abs(at[:, 0] - 0.2)),
            np.minimum(np.abs(at[:, 1] + 0.1), np.abs(at[:, 1] - 0.4)),
        )
        clear = (np.hypot(dx, dy) > 0.01) | (inside & (edge > 0.01))
        hidden = in_frame & inside & clear
        shown = in_frame & ~inside & clear
        assert hidden.sum() >= 20 and shown.sum() > 200
        sampled = np.isin(np.arange(len(pv)), s.vertex)
        assert not sampled[hidden].any()
        assert sampled[shown].all()
        # the occluder's own corners are seen
        assert np.isin(np.arange(len(pv), len(pv) + 4), s.vertex).all()

    def test_invalid_mask_region(self, plane):
        img = np.full((H_IMG, W, 3), 0.25, np.float32)
        valid = np.ones((H_IMG, W), bool)
        r0, r1, c0, c1 = 40, 60, 50, 80
        valid[r0:r1, c0:c1] = False
        img[r0:r1, c0:c1] = 1000.0  # must never leak into a mean
        s = _sample(plane, _down_view(), img, valid)
        u, v = s.uv[:, 0].astype(np.float64), s.uv[:, 1].astype(np.float64)
        half = s.footprint_px.astype(np.float64) / 2
        bad = _overlap(u - half, u + half, c0, c1) * _overlap(v - half, v + half, r0, r1)
        bad /= (2 * half) ** 2
        np.testing.assert_allclose(s.valid_fraction, 1 - bad, atol=1e-5)
        cos = H_CAM / np.linalg.norm(_down_view().centre - plane.vertices[s.vertex], axis=1)
        flagged = bad > 0.02 + 1e-4
        clean = bad < 0.02 - 1e-4
        far = bad == 0
        assert flagged.sum() >= 10 and far.sum() > 200
        assert np.all(s.confidence[flagged] == 0)
        assert np.all(s.flags[flagged] == FLAG_INVALID_PIXELS)
        assert np.all(s.flags[clean] == 0)
        np.testing.assert_allclose(s.confidence[clean], cos[clean], atol=1e-6)
        # the mean is over the valid pixels only, and zero where nothing is valid
        some = s.valid_fraction > 1e-3
        np.testing.assert_allclose(s.rgb[some], 0.25, atol=1e-4)
        none = bad > 1 - 1e-9
        assert none.sum() >= 4
        assert np.all(s.rgb[none] == 0)
        np.testing.assert_allclose(s.valid_fraction[none], 0.0, atol=1e-6)

    @pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
    def test_non_finite_invalid_pixels_are_left_out(self, plane):
        img = np.full((H_IMG, W, 3), 0.25, np.float32)
        valid = np.ones((H_IMG, W), bool)
        img[0, 0] = np.nan
        img[0, 1] = np.inf
        valid[0, :2] = False
        s = _sample(plane, _down_view(), img, valid)
        assert len(s.vertex) > 300
        np.testing.assert_allclose(s.rgb, 0.25, atol=1e-4)

    def test_grazing_views(self):
        # the plane turned by 85 degrees about x: normal (0, -sin, cos); camera 5 above
        theta = np.deg2rad(85.0)
        rot = np.array(
            [[1, 0, 0], [0, np.cos(theta), -np.sin(theta)], [0, np.sin(theta), np.cos(theta)]]
        )
        pv, pf = _grid(20, 1.0)
        mesh = make_mesh(pv @ rot.T, pf)
        np.testing.assert_allclose(mesh.normals[0], [0, -np.sin(theta), np.cos(theta)], atol=1e-9)
        view = _down_view(height=5.0)
        s = _sample(mesh, view, np.full((H_IMG, W, 3), 0.5, np.float32), min_cos_view=0.1)
        to_cam = view.centre - mesh.vertices[s.vertex]
        cos = np.einsum(
            "ij,ij->i", to_cam / np.linalg.norm(to_cam, axis=1)[:, None], mesh.normals[s.vertex]
        )
        np.testing.assert_allclose(s.view_local[:, 2], cos, atol=1e-6)
        grazing = cos < 0.1 - 1e-6
        steep = cos > 0.1 + 1e-6
        assert grazing.sum() > 20 and steep.sum() > 20
        assert np.all(s.confidence[grazing] == 0)
        assert np.all(s.flags[grazing] == FLAG_GRAZING)
        assert np.all(s.flags[steep] == 0)
        np.testing.assert_allclose(s.confidence[steep], cos[steep], atol=1e-6)

    def test_grazing_and_invalid_flags_combine(self, plane):
        valid = np.ones((H_IMG, W), bool)
        valid[:, : W // 2] = False
        s = _sample(plane, _down_view(), _ramp_image(), valid, min_cos_view=0.95)
        cos = s.view_local[:, 2]
        both = (cos < 0.95 - 1e-6) & (s.valid_fraction < 0.5)
        assert both.sum() > 10
        assert np.all(s.flags[both] == FLAG_GRAZING | FLAG_INVALID_PIXELS)
        assert np.all(s.confidence[both] == 0)

    def test_back_facing_camera_sees_nothing(self, plane):
        # camera at (0, 0, -2) looking up +z: everything is in front and in frame
        view = pinhole_view(
            "below.png",
            width=W,
            height=H_IMG,
            focal=F,
            cam_from_world=np.column_stack([np.eye(3), [0.0, 0.0, H_CAM]]),
        )
        uv, depth = view.project(plane.vertices)
        in_frame = (depth > 0) & (uv[:, 0] > 5) & (uv[:, 0] < W - 5)
        in_frame &= (uv[:, 1] > 5) & (uv[:, 1] < H_IMG - 5)
        assert in_frame.sum() > 300
        s = _sample(plane, view, _ramp_image())
        assert len(s.vertex) == 0
        assert s.rgb.shape == (0, 3) and s.view_local.shape == (0, 3)

    def test_back_facing_beside_the_plane(self, plane):
        # Below the plane and off its edge: the lines of sight of the edge vertices nearest
        # the camera cross no triangle, so only the facing test can reject them.
        view = pinhole_view(
            "side.png", width=W, height=H_IMG, focal=F, cam_from_world=_look_at((5.0, 0.3, -0.5))
        )
        uv, depth = view.project(plane.vertices)
        in_frame = (depth > 0) & (uv[:, 0] > 5) & (uv[:, 0] < W - 5)
        in_frame &= (uv[:, 1] > 5) & (uv[:, 1] < H_IMG - 5)
        edge = np.isclose(plane.vertices[:, 0], HALF)
        assert (in_frame & edge).sum() >= 10
        s = _sample(plane, view, _ramp_image())
        assert len(s.vertex) == 0

    def test_given_areas_are_used(self, plane):
        areas = vertex_areas(plane.vertices, plane.faces)
        caster = RayCaster(plane.vertices, plane.faces, threads=1)
        valid = np.ones((H_IMG, W), bool)
        s1 = sample_photo(plane, _down_view(), _ramp_image(), valid, caster, SampleOptions())
        s4 = sample_photo(
            plane, _down_view(), _ramp_image(), valid, caster, SampleOptions(), areas=4 * areas
        )
        np.testing.assert_array_equal(s1.vertex, s4.vertex)
        np.testing.assert_allclose(s4.footprint_px, 2 * s1.footprint_px, rtol=0.02)

    def test_image_shape_errors(self, plane):
        caster = RayCaster(plane.vertices, plane.faces, threads=1)
        view = _down_view()
        valid = np.ones((H_IMG, W), bool)
        with pytest.raises(ValueError, match=r"down\.png expects \(96, 128, 3\)"):
            sample_photo(plane, view, np.zeros((W, H_IMG, 3)), valid, caster, SampleOptions())
        with pytest.raises(ValueError, match=r"expects \(96, 128, 3\)"):
            sample_photo(plane, view, np.zeros((H_IMG, W)), valid, caster, SampleOptions())
        with pytest.raises(ValueError, match=r"valid\.shape=\(96, 127\) but expected \(96, 128\)"):
            sample_photo(plane, view, _ramp_image(), valid[:, :-1], caster, SampleOptions())


# ----------------------------------------------------------------------------------------------
def _random_samples(rng, k):
    return PhotoSamples(
        vertex=rng.integers(0, 1000, k).astype(np.int32),
        rgb=rng.uniform(size=(k, 3)).astype(np.float32),
        confidence=rng.uniform(size=k).astype(np.float32),
        flags=rng.integers(0, 4, k).astype(np.uint8),
        view_world=rng.normal(size=(k, 3)).astype(np.float32),
        view_local=rng.normal(size=(k, 3)).astype(np.float32),
        uv=rng.uniform(0, 100, (k, 2)).astype(np.float32),
        footprint_px=rng.uniform(1, 5, k).astype(np.float32),
        valid_fraction=rng.uniform(size=k).astype(np.float32),
    )


FIELDS = list(PhotoSamples.__dataclass_fields__)


class TestPhotoSamplesIO:
    def test_save_load_round_trip(self, tmp_path):
        s = _random_samples(np.random.default_rng(7), 17)
        s.save(tmp_path / "a.npz", photo="img_a.png")
        name, back = PhotoSamples.load(tmp_path / "a.npz")
        assert name == "img_a.png"
        for k in FIELDS:
            got, want = getattr(back, k), getattr(s, k)
            assert got.dtype == want.dtype, k
            np.testing.assert_array_equal(got, want, err_msg=k)
        assert not list(tmp_path.glob("*.tmp*"))  # atomic write leaves no temporaries

    def test_sample_photo_result_round_trips(self, plane, tmp_path):
        s = _sample(plane, _down_view(), _ramp_image())
        s.save(tmp_path / "s.npz", photo="down.png")
        _, back = PhotoSamples.load(tmp_path / "s.npz")
        for k in FIELDS:
            np.testing.assert_array_equal(getattr(back, k), getattr(s, k), err_msg=k)


class TestGather:
    def test_two_photos_concatenated_in_order(self, tmp_path):
        rng = np.random.default_rng(8)
        a, b = _random_samples(rng, 5), _random_samples(rng, 3)
        a.save(tmp_path / "a.npz", photo="b_second_name.png")
        b.save(tmp_path / "b.npz", photo="a_first_name.png")
        counts = gather([tmp_path / "a.npz", tmp_path / "b.npz"], tmp_path / "all.npz")
        assert counts == {"b_second_name.png": 5, "a_first_name.png": 3}
        data = load_samples(tmp_path / "all.npz")
        # the order is that of the paths, not of the names
        assert list(data["photo_names"]) == ["b_second_name.png", "a_first_name.png"]
        np.testing.assert_array_equal(data["photo"], [0, 0, 0, 0, 0, 1, 1, 1])
        for k in FIELDS:
            want = np.concatenate([getattr(a, k), getattr(b, k)])
            np.testing.assert_array_equal(data[k], want, err_msg=k)
            assert data[k].dtype == want.dtype
        assert set(data) == {"photo_names", "photo", *FIELDS}

    def test_photo_index_selects_each_photo(self, tmp_path):
        rng = np.random.default_rng(9)
        parts = [_random_samples(rng, k) for k in (4, 0, 6)]
        paths = []
        for i, p in enumerate(parts):
            p.save(tmp_path / f"{i}.npz", photo=f"p{i}.jpg")
            paths.append(tmp_path / f"{i}.npz")
        counts = gather(paths, tmp_path / "all.npz")
        assert counts == {"p0.jpg": 4, "p1.jpg": 0, "p2.jpg": 6}
        data = load_samples(tmp_path / "all.npz")
        for i, p in enumerate(parts):
            np.testing.assert_array_equal(data["rgb"][data["photo"] == i], p.rgb)

    def test_no_photos_is_an_error(self, tmp_path):
        with pytest.raises(ValueError, match="at least one"):
            gather([], tmp_path / "all.npz")
        assert not (tmp_path / "all.npz").exists()
