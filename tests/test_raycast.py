"""Tests for relight.raycast: the Embree ray caster."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from relight.raycast import RayCaster, default_threads


def two_planes() -> tuple[np.ndarray, np.ndarray]:
    """Squares [-1, 1]^2 at z = 2 (faces 0, 1) and z = 3 (faces 2, 3)."""
    square = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64)
    vertices = np.concatenate(
        [np.column_stack([square, np.full(4, 2.0)]), np.column_stack([square, np.full(4, 3.0)])]
    )
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    return vertices, faces


def plane() -> RayCaster:
    vertices, faces = two_planes()
    return RayCaster(vertices[:4], faces[:2])


def random_rays(k: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    origins = rng.normal(scale=0.6, size=(k, 3))
    directions = rng.normal(size=(k, 3))
    return origins, directions


class TestRayCaster:
    def test_smoke(self) -> None:
        caster = plane()
        assert caster.n_vertices == 4
        assert caster.n_faces == 2
        assert caster.threads == default_threads()
        assert 1 <= caster.threads <= 2

    def test_vertices_shape(self) -> None:
        with pytest.raises(ValueError, match=r"vertices.shape=\(4, 2\) but expected \(k, 3\)"):
            RayCaster(np.zeros((4, 2)), np.array([[0, 1, 2]]))

    def test_faces_shape(self) -> None:
        with pytest.raises(ValueError, match=r"faces.shape=\(1, 4\) but expected \(m, 3\)"):
            RayCaster(np.zeros((4, 3)), np.array([[0, 1, 2, 3]]))

    def test_no_faces(self) -> None:
        with pytest.raises(ValueError, match=r"at least one face"):
            RayCaster(np.zeros((4, 3)), np.zeros((0, 3), dtype=int))

    @pytest.mark.parametrize("bad", [4, -1])
    def test_index_range(self, bad: int) -> None:
        with pytest.raises(ValueError, match=r"but expected \[0, 3\]"):
            RayCaster(np.zeros((4, 3)), np.array([[0, 1, 2], [1, 2, bad]]))

    def test_faces_dtype(self) -> None:
        with pytest.raises(TypeError, match=r"faces.dtype=dtype\('float64'\)"):
            RayCaster(np.zeros((4, 3)), np.array([[0.0, 1.0, 2.0]]))

    def test_non_finite_vertices(self) -> None:
        vertices = np.zeros((4, 3))
        vertices[2, 1] = np.nan
        with pytest.raises(ValueError, match=r"vertices holds non-finite values \(first in row 2"):
            RayCaster(vertices, np.array([[0, 1, 2]]))

    @pytest.mark.parametrize("threads", [0, -2, 1.5])
    def test_threads(self, threads: object) -> None:
        with pytest.raises(ValueError, match=r"threads=.* but expected an int >= 1"):
            RayCaster(np.eye(3), np.array([[0, 1, 2]]), threads=threads)  # type: ignore[arg-type]

    def test_chunk_size(self) -> None:
        with pytest.raises(ValueError, match=r"chunk_size=0 but expected an int >= 1"):
            RayCaster(np.eye(3), np.array([[0, 1, 2]]), chunk_size=0)


class TestOccluded:
    def test_hand_computed(self) -> None:
        caster = plane()
        origins = np.zeros((4, 3))
        directions = np.array([[0, 0, 1], [0, 0, -1], [1, 0, 0], [0.2, 0.1, 1]], dtype=float)
        np.testing.assert_array_equal(
            caster.occluded(origins, directions), [True, False, False, True]
        )

    @pytest.mark.parametrize(
        ("tnear", "tfar", "expected"),
        [
            (0.0, math.inf, True),
            (0.0, 2.5, True),
            (0.0, 1.5, False),  # tfar shorter than the hit at t = 2
            (1.0, math.inf, True),
            (2.5, math.inf, False),  # tnear beyond the hit
            (-1.0, 1.5, False),
            (1.5, 1.0, False),  # empty interval
        ],
    )
    def test_interval(self, tnear: float, tfar: float, expected: bool) -> None:
        caster = plane()
        hit = caster.occluded(np.zeros((1, 3)), np.array([[0, 0, 1.0]]), tnear, tfar)
        np.testing.assert_array_equal(hit, [expected])

    def test_directions_are_normalised(self) -> None:
        caster = plane()
        origins = np.zeros((2, 3))
        directions = np.array([[0, 0, 10.0], [0, 0, 0.1]])
        np.testing.assert_array_equal(caster.occluded(origins, directions, tfar=1.9), [0, 0])
        np.testing.assert_array_equal(caster.occluded(origins, directions, tfar=2.1), [1, 1])

    def test_per_ray_bounds(self) -> None:
        caster = plane()
        origins = np.zeros((3, 3))
        directions = np.tile([0, 0, 1.0], (3, 1))
        hit = caster.occluded(origins, directions, np.array([0, 0, 3.0]), np.array([1.0, 3, 4]))
        np.testing.assert_array_equal(hit, [False, True, False])

    def test_float32_and_int_input(self) -> None:
        caster = plane()
        hit = caster.occluded(np.zeros((1, 3), np.float32), np.array([[0, 0, 1]]))
        np.testing.assert_array_equal(hit, [True])

    def test_empty(self) -> None:
        hit = plane().occluded(np.zeros((0, 3)), np.zeros((0, 3)))
        assert hit.shape == (0,)
        assert hit.dtype == bool

    def test_zero_direction(self) -> None:
        directions = np.array([[0, 0, 1.0], [0, 0, 0]])
        with pytest.raises(ValueError, match=r"directions\[1\] has zero length"):
            plane().occluded(np.zeros((2, 3)), directions)

    def test_shape_mismatch(self) -> None:
        with pytest.raises(ValueError, match=r"directions.shape=\(3, 3\) but expected \(2, 3\)"):
            plane().occluded(np.zeros((2, 3)), np.ones((3, 3)))

    def test_origins_shape(self) -> None:
        with pytest.raises(ValueError, match=r"origins.shape=\(3,\) but expected \(k, 3\)"):
            plane().occluded(np.zeros(3), np.ones(3))

    def test_bound_shape(self) -> None:
        with pytest.raises(ValueError, match=r"tfar.shape=\(3,\) but expected a scalar or \(2,\)"):
            plane().occluded(np.zeros((2, 3)), np.ones((2, 3)), tfar=np.ones(3))

    def test_nan_bounds(self) -> None:
        with pytest.raises(ValueError, match=r"tfar holds NaN"):
            plane().occluded(np.zeros((1, 3)), np.ones((1, 3)), tfar=math.nan)
        with pytest.raises(ValueError, match=r"tnear holds non-finite"):
            plane().occluded(np.zeros((1, 3)), np.ones((1, 3)), tnear=math.inf)

    def test_closed_mesh_from_inside(self) -> None:
        sphere = trimesh.creation.icosphere(subdivisions=3)
        caster = RayCaster(sphere.vertices, sphere.faces)
        origins, directions = random_rays(20_000, seed=0)
        origins *= 0.5 / max(1.0, float(np.abs(origins).max()))
        assert caster.occluded(origins, directions).all()
        assert not caster.occluded(origins, directions, tfar=0.05).any()

    def test_threads_agree(self) -> None:
        sphere = trimesh.creation.icosphere(subdivisions=3)
        origins, directions = random_rays(50_000, seed=1)
        results = [
            RayCaster(sphere.vertices, sphere.faces, threads=threads, chunk_size=4096).occluded(
                origins, directions, tfar=0.7
            )
            for threads in (1, 2)
        ]
        assert 0.05 < results[0].mean() < 0.95
        np.testing.assert_array_equal(results[0], results[1])


class TestFirstHit:
    def test_hand_computed(self) -> None:
        vertices, faces = two_planes()
        caster = RayCaster(vertices, faces)
        origins = np.array([[0.5, -0.5, 0], [-0.5, 0.5, 0], [0, 0, 0], [0, 0, 0], [0.5, -0.5, 2.5]])
        directions = np.array([[0, 0, 1], [0, 0, 1], [0.5, 0, 2], [0, 0, -1], [0, 0, 1]])
        t, face = caster.first_hit(origins, directions)
        np.testing.assert_allclose(t, [2, 2, math.hypot(0.5, 2), math.inf, 0.5], rtol=1e-6)
        np.testing.assert_array_equal(face, [0, 1, 0, -1, 2])
        assert t.dtype == np.float64
        assert face.dtype == np.int64

    def test_interval(self) -> None:
        vertices, faces = two_planes()
        caster = RayCaster(vertices, faces)
        origins = np.tile([-0.5, 0.5, 0.0], (3, 1))
        directions = np.tile([0, 0, 1.0], (3, 1))
        t, face = caster.first_hit(origins, directions, np.array([2.5, 0, 0]), np.array([9, 1, 9]))
        np.testing.assert_allclose(t, [3, math.inf, 2], rtol=1e-6)
        np.testing.assert_array_equal(face, [3, -1, 1])

    def test_unit_cube_from_centre(self) -> None:
        cube = trimesh.creation.box(extents=(1, 1, 1))
        caster = RayCaster(cube.vertices, cube.faces)
        directions = np.concatenate([np.eye(3), -np.eye(3), [[1, 1, 1]]])
        t, face = caster.first_hit(np.zeros((7, 3)), directions)
        np.testing.assert_allclose(t, [0.5] * 6 + [math.sqrt(3) / 2], rtol=1e-6)
        normals = cube.face_normals[face[:6]]
        np.testing.assert_allclose(np.einsum("ij,ij->i", normals, directions[:6]), 1, atol=1e-12)

    def test_empty(self) -> None:
        t, face = plane().first_hit(np.zeros((0, 3)), np.zeros((0, 3)))
        assert t.shape == face.shape == (0,)

    def test_threads_agree(self) -> None:
        sphere = trimesh.creation.icosphere(subdivisions=3)
        origins, directions = random_rays(50_000, seed=2)
        results = [
            RayCaster(sphere.vertices, sphere.faces, threads=threads, chunk_size=4096).first_hit(
                origins, directions
            )
            for threads in (1, 2)
        ]
        np.testing.assert_array_equal(results[0][0], results[1][0])
        np.testing.assert_array_equal(results[0][1], results[1][1])
        hit = results[0][1] >= 0
        assert 0.5 < hit.mean() < 1
        # hits lie on the sphere of radius 1 (the icosphere's vertices do; faces slightly inside)
        unit = directions[hit] / np.linalg.norm(directions[hit], axis=1, keepdims=True)
        points = origins[hit] + results[0][0][hit, None] * unit
        radius = np.linalg.norm(points, axis=1)
        assert radius.max() < 1 + 1e-5
        assert radius.min() > 0.97
