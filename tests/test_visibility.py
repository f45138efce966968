"""Tests for relight.visibility: per-vertex visibility on the octahedral map."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest
import trimesh

from relight.sphere import oct_supersample, oct_texel_directions
from relight.visibility import Visibility, VisibilityOptions, compute_visibility


def icosphere(subdivisions: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices, faces and exact radial normals of a unit icosphere."""
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    vertices = np.asarray(sphere.vertices, dtype=np.float64)
    normals = vertices / np.linalg.norm(vertices, axis=1, keepdims=True)
    return vertices, np.asarray(sphere.faces), normals


def plane_and_box(
    side: float, height: float, half_width: float = 10.0
) -> tuple[np.ndarray, np.ndarray]:
    """A 3 x 3-vertex square plane z = 0 (vertex 4 at the origin) and a cube above it.

    The cube has side ``side``, its bottom face centred over the origin at ``z = height``.
    """
    grid = np.array([-half_width, 0.0, half_width])
    xs, ys = np.meshgrid(grid, grid)
    plane_vertices = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(9)])
    plane_faces = []
    for r in range(2):
        for c in range(2):
            a, b, d, e = 3 * r + c, 3 * r + c + 1, 3 * (r + 1) + c, 3 * (r + 1) + c + 1
            plane_faces += [[a, b, e], [a, e, d]]
    box = trimesh.creation.box(extents=(side, side, side))
    box_vertices = np.asarray(box.vertices) + np.array([0.0, 0.0, height + side / 2])
    vertices = np.concatenate([plane_vertices, box_vertices])
    faces = np.concatenate([np.array(plane_faces), np.asarray(box.faces) + 9])
    assert np.allclose(vertices[4], 0)
    return vertices, faces


def texel_solid_angles(n: int) -> np.ndarray:
    return oct_supersample(n, 1)[1].sum(axis=-1)


class TestVisibilityOptions:
    def test_defaults(self) -> None:
        options = VisibilityOptions()
        assert options.resolution == 32
        assert options.supersample == 1
        assert options.offset == 1e-4
        assert options.threads == 2
        assert options.chunk_vertices is None
        assert options.vertices_per_chunk == 1024

    def test_chunking(self) -> None:
        assert VisibilityOptions(resolution=64, supersample=4).vertices_per_chunk == 16
        assert VisibilityOptions(resolution=1024, supersample=4).vertices_per_chunk == 1
        assert VisibilityOptions(chunk_vertices=7).vertices_per_chunk == 7

    def test_keyword_only(self) -> None:
        with pytest.raises(TypeError):
            VisibilityOptions(32)  # type: ignore[call-arg]

    @pytest.mark.parametrize("resolution", [0, 1, 3, 6, 48, -8, 32.0, True])
    def test_resolution(self, resolution: object) -> None:
        with pytest.raises(ValueError, match=r"resolution=.* but expected a power of two >= 2"):
            VisibilityOptions(resolution=resolution)  # type: ignore[arg-type]

    @pytest.mark.parametrize(
        ("field", "value", "match"),
        [
            ("supersample", 0, r"supersample=0 but expected an int >= 1"),
            ("supersample", 2.0, r"supersample=2.0 but expected an int >= 1"),
            ("offset", -1e-4, r"offset=-0.0001 but expected a finite float >= 0"),
            ("offset", math.nan, r"offset=nan but expected a finite float >= 0"),
            ("threads", 0, r"threads=0 but expected an int >= 1"),
            ("chunk_vertices", 0, r"chunk_vertices=0 but expected an int >= 1 or None"),
        ],
    )
    def test_invalid(self, field: str, value: object, match: str) -> None:
        with pytest.raises(ValueError, match=match):
            VisibilityOptions(**{field: value})  # type: ignore[arg-type]


class TestComputeVisibility:
    def test_convex_sphere_sees_its_upper_hemisphere(self) -> None:
        vertices, faces, normals = icosphere(2)
        n = 16
        vis = compute_visibility(
            vertices, faces, normals, np.ones(len(vertices), bool), VisibilityOptions(resolution=n)
        )
        assert vis.data.shape == (len(vertices), n * n // 8)
        cosines = np.einsum("vk,jik->vji", normals, oct_texel_directions(n))
        # The icosphere lies inside its vertices' tangent planes: no ray with n . w > 0 hits it.
        np.testing.assert_array_equal(vis.fraction(), cosines > 0)

    def test_convex_sphere_with_mesh_normals(self) -> None:
        sphere = trimesh.creation.icosphere(subdivisions=2)
        n = 16
        vis = compute_visibility(
            sphere.vertices,
            sphere.faces,
            sphere.vertex_normals,
            np.ones(len(sphere.vertices), bool),
            VisibilityOptions(resolution=n),
        )
        cosines = np.einsum("vk,jik->vji", sphere.vertex_normals, oct_texel_directions(n))
        differ = vis.fraction() != (cosines > 0)
        # Averaged normals tilt the tangent plane a little: only texels at the horizon differ.
        assert differ.mean() < 0.01
        assert np.abs(cosines[differ]).max(initial=0.0) < 0.1

    @pytest.mark.parametrize(("side", "height"), [(1.0, 1.0), (2.0, 0.5)])
    def test_box_above_plane_blocks_its_solid_angle(self, side: float, height: float) -> None:
        vertices, faces = plane_and_box(side, height)
        normals = np.tile([0.0, 0.0, 1.0], (len(vertices), 1))
        valid = np.zeros(len(vertices), bool)
        valid[4] = True
        n, ss = 64, 8  # 512 x 512 sub-rays: the staircase error is 0.3 % (0.8 % at ss = 4)
        options = VisibilityOptions(resolution=n, supersample=ss)
        vis = compute_visibility(vertices, faces, normals, valid, options)
        fraction = vis.fraction(np.array([4]))[0]

        directions = oct_texel_directions(n)
        upper = directions[..., 2] > 0.2  # well above the horizon; the box is seen at z > 0.33
        blocked = np.sum((1.0 - fraction[upper]) * texel_solid_angles(n)[upper])
        diag = np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0))
        h = height - options.offset * diag  # the ray origin sits this far below the box
        expected = 4.0 * math.asin(side**2 / (side**2 + 4.0 * h**2))
        assert blocked == pytest.approx(expected, rel=0.01)
        # Nothing else blocks the sky, in particular not the plane the vertex lies on; texels
        # straddling the horizon or the box's outline are left out.
        z = directions[..., 2]
        tangent = np.abs(directions[..., :2]).max(axis=-1) / np.maximum(z, 1e-12)
        clear = (z > 0.1) & (tangent > 1.2 * side / (2 * h))
        inside = (z > 0.1) & (tangent < 0.8 * side / (2 * h))
        assert clear.sum() > 200
        assert inside.sum() > 20
        assert fraction[clear].min() == 1.0
        assert fraction[inside].max() == 0.0
        assert fraction[z < -0.1].max() == 0.0

    def test_no_offset_self_occludes(self) -> None:
        # Without the offset the rays start on the plane and Embree hits it at t = 0.
        vertices, faces = plane_and_box(1.0, 1.0)
        normals = np.tile([0.0, 0.0, 1.0], (len(vertices), 1))
        valid = np.zeros(len(vertices), bool)
        valid[4] = True
        options = VisibilityOptions(resolution=16, offset=0.0)
        fraction = compute_visibility(vertices, faces, normals, valid, options).fraction()
        assert fraction[4].mean() < 0.05

    def test_invalid_vertices_all_blocked(self) -> None:
        vertices, faces, normals = icosphere(1)
        valid = np.random.default_rng(3).random(len(vertices)) < 0.5
        normals[~valid] = np.nan  # ignored where invalid
        vis = compute_visibility(vertices, faces, normals, valid, VisibilityOptions(resolution=8))
        fraction = vis.fraction()
        assert (fraction[~valid] == 0).all()
        cosines = np.einsum("vk,jik->vji", normals[valid], oct_texel_directions(8))
        np.testing.assert_array_equal(fraction[valid], cosines > 0)

    def test_nothing_valid(self) -> None:
        vertices, faces, normals = icosphere(0)
        vis = compute_visibility(vertices, faces, normals, np.zeros(len(vertices), bool))
        assert vis.data.shape == (len(vertices), 128)
        assert not vis.data.any()

    def test_supersample_two_gives_quarters(self) -> None:
        vertices, faces, normals = icosphere(1)
        valid = np.ones(len(vertices), bool)
        vis = compute_visibility(
            vertices, faces, normals, valid, VisibilityOptions(resolution=8, supersample=2)
        )
        assert vis.data.shape == (len(vertices), 64)
        values = np.unique(vis.fraction())
        np.testing.assert_array_equal(values, [0, 0.25, 0.5, 0.75, 1])

    def test_supersample_equals_finer_map(self) -> None:
        # The ss x ss sub-directions of an n-map are the texel centres of the (n ss)-map.
        vertices, faces = plane_and_box(1.0, 0.5, half_width=2.0)
        normals = trimesh.Trimesh(vertices, faces, process=False).vertex_normals
        valid = np.ones(len(vertices), bool)
        coarse = compute_visibility(
            vertices, faces, normals, valid, VisibilityOptions(resolution=8, supersample=2)
        ).fraction()
        fine = compute_visibility(
            vertices, faces, normals, valid, VisibilityOptions(resolution=16)
        ).fraction()
        expected = fine.reshape(len(vertices), 8, 2, 8, 2).mean(axis=(2, 4))
        np.testing.assert_array_equal(coarse, expected)
        assert 0 < expected[4].mean() < 0.5  # the box hides part of the plane's centre's sky

    def test_threads_and_chunks_agree(self) -> None:
        sphere = trimesh.creation.torus(major_radius=1.0, minor_radius=0.4)
        valid = np.ones(len(sphere.vertices), bool)
        results = [
            compute_visibility(
                sphere.vertices,
                sphere.faces,
                sphere.vertex_normals,
                valid,
                VisibilityOptions(resolution=8, supersample=2, threads=threads, chunk_vertices=c),
            ).data
            for threads, c in [(1, None), (2, 7), (2, 1000)]
        ]
        np.testing.assert_array_equal(results[0], results[1])
        np.testing.assert_array_equal(results[0], results[2])

    def test_torus_self_occlusion(self) -> None:
        torus = trimesh.creation.torus(major_radius=1.0, minor_radius=0.4)
        # the vertex on the inner equator, facing the hole (normal -x at (0.6, 0, 0))
        v = int(np.argmin(np.linalg.norm(torus.vertices - [0.6, 0, 0], axis=1)))
        valid = np.zeros(len(torus.vertices), bool)
        valid[v] = True
        vis = compute_visibility(
            torus.vertices,
            torus.faces,
            torus.vertex_normals,
            valid,
            VisibilityOptions(resolution=16),
        )
        np.testing.assert_allclose(torus.vertex_normals[v], [-1, 0, 0], atol=1e-3)
        fraction = vis.fraction(np.array([v]))[0]
        directions = oct_texel_directions(16)
        # looking across the hole (-x) the ray meets the far side of the ring; up (+z) it escapes
        across = np.unravel_index(np.argmax(-directions[..., 0]), (16, 16))
        up = np.unravel_index(np.argmax(directions[..., 2] - 2 * directions[..., 0]), (16, 16))
        assert fraction[across] == 0
        assert fraction[up] == 1
        cosines = np.einsum("k,jik->ji", torus.vertex_normals[v], directions)
        assert 0.05 < fraction.sum() / (cosines > 0).sum() < 0.7

    def test_shapes(self) -> None:
        vertices, faces, normals = icosphere(0)
        valid = np.ones(len(vertices), bool)
        with pytest.raises(ValueError, match=r"normals.shape=\(11, 3\) but expected \(12, 3\)"):
            compute_visibility(vertices, faces, normals[:11], valid)
        with pytest.raises(ValueError, match=r"valid.shape=\(12, 1\) but expected \(12,\)"):
            compute_visibility(vertices, faces, normals, valid[:, None])
        with pytest.raises(ValueError, match=r"vertices.shape=\(12, 2\) but expected \(n, 3\)"):
            compute_visibility(vertices[:, :2], faces, normals, valid)
        with pytest.raises(ValueError, match=r"faces.shape=\(20, 2\) but expected \(m, 3\)"):
            compute_visibility(vertices, faces[:, :2], normals, valid)

    def test_valid_dtype(self) -> None:
        vertices, faces, normals = icosphere(0)
        with pytest.raises(TypeError, match=r"valid.dtype=dtype\('int64'\) but expected bool"):
            compute_visibility(vertices, faces, normals, np.ones(len(vertices), dtype=np.int64))

    def test_zero_normal(self) -> None:
        vertices, faces, normals = icosphere(0)
        normals[5] = 0
        with pytest.raises(ValueError, match=r"1 valid vertices have a zero or non-finite normal"):
            compute_visibility(vertices, faces, normals, np.ones(len(vertices), bool))

    def test_options_type(self) -> None:
        vertices, faces, normals = icosphere(0)
        with pytest.raises(TypeError, match=r"options is dict but expected VisibilityOptions"):
            compute_visibility(
                vertices,
                faces,
                normals,
                np.ones(len(vertices), bool),
                {"resolution": 8},  # type: ignore[arg-type]
            )


class TestVisibility:
    @pytest.mark.parametrize("n", [2, 4, 16])
    def test_packing_round_trip(self, n: int) -> None:
        maps = np.random.default_rng(7).random((5, n, n)) < 0.5
        vis = Visibility(resolution=n, supersample=1, data=np.packbits(maps.reshape(5, -1), axis=1))
        fraction = vis.fraction()
        assert fraction.dtype == np.float32
        assert fraction.shape == (5, n, n)
        np.testing.assert_array_equal(fraction, maps)
        np.testing.assert_array_equal(vis.fraction(np.array([3, 1])), maps[[3, 1]])

    @pytest.mark.parametrize("ss", [2, 3, 15])
    def test_quantised_fractions_are_exact(self, ss: int) -> None:
        counts = np.arange(ss * ss + 1) % (ss * ss + 1)
        counts = np.resize(counts, (3, 16))
        data = np.rint(counts * (255 / ss**2)).astype(np.uint8)
        vis = Visibility(resolution=4, supersample=ss, data=data)
        np.testing.assert_array_equal(
            vis.fraction(), (counts / np.float32(ss * ss)).astype(np.float32).reshape(3, 4, 4)
        )

    def test_large_supersample_divides_by_255(self) -> None:
        data = np.arange(48, dtype=np.uint8).reshape(3, 16) * 5
        vis = Visibility(resolution=4, supersample=16, data=data)
        np.testing.assert_allclose(vis.fraction().reshape(3, 16), data / 255, rtol=1e-6)

    def test_invalid(self) -> None:
        with pytest.raises(
            ValueError, match=r"data.shape=\(3, 16\) but expected \(n_vertices, 2\)"
        ):
            Visibility(resolution=4, supersample=1, data=np.zeros((3, 16), np.uint8))
        with pytest.raises(
            ValueError, match=r"data.shape=\(3, 2\) but expected \(n_vertices, 16\)"
        ):
            Visibility(resolution=4, supersample=2, data=np.zeros((3, 2), np.uint8))
        with pytest.raises(TypeError, match=r"data.dtype=float64 but expected uint8"):
            Visibility(resolution=4, supersample=1, data=np.zeros((3, 2)))
        with pytest.raises(ValueError, match=r"resolution=12 but expected a power of two"):
            Visibility(resolution=12, supersample=1, data=np.zeros((3, 18), np.uint8))

    def test_vertex_indices(self) -> None:
        vis = Visibility(resolution=4, supersample=1, data=np.zeros((3, 2), np.uint8))
        assert vis.n_vertices == 3
        assert vis.fraction(np.array([], dtype=int)).shape == (0, 4, 4)
        with pytest.raises(ValueError, match=r"vertex_indices in \[0, 3\] but expected \[0, 2\]"):
            vis.fraction(np.array([0, 3]))
        with pytest.raises(ValueError, match=r"but expected a 1-D integer array"):
            vis.fraction(np.array([[0]]))

    @pytest.mark.parametrize(("ss", "offset"), [(1, 1e-4), (2, None)])
    def test_save_load_round_trip(self, tmp_path: Path, ss: int, offset: float | None) -> None:
        cols = 8 if ss == 1 else 64
        data = np.random.default_rng(11).integers(0, 256, (20, cols), dtype=np.uint8)
        vis = Visibility(resolution=8, supersample=ss, data=data, offset=offset)
        path = tmp_path / "sub" / "visibility.vis"
        path.parent.mkdir()
        vis.save(path)
        assert sorted(os.listdir(path.parent)) == ["visibility.vis"]  # no temp file left behind
        back = Visibility.load(path)
        assert (back.resolution, back.supersample, back.offset) == (8, ss, offset)
        np.testing.assert_array_equal(back.data, data)
        np.testing.assert_array_equal(back.fraction(), vis.fraction())
        vis.save(path)  # overwrites
        assert Visibility.load(str(path)).n_vertices == 20

    def test_save_computed(self, tmp_path: Path) -> None:
        vertices, faces, normals = icosphere(0)
        vis = compute_visibility(
            vertices, faces, normals, np.ones(12, bool), VisibilityOptions(resolution=4)
        )
        vis.save(tmp_path / "v.npz")
        back = Visibility.load(tmp_path / "v.npz")
        assert back.offset == 1e-4
        np.testing.assert_array_equal(back.fraction(), vis.fraction())

    def test_corrupt_file(self, tmp_path: Path) -> None:
        path = tmp_path / "broken.npz"
        path.write_bytes(b"PK\x03\x04 this is not a zip archive")
        with pytest.raises(ValueError, match=r"broken.npz: not a readable visibility file"):
            Visibility.load(path)

    def test_truncated_file(self, tmp_path: Path) -> None:
        data = np.random.default_rng(5).integers(0, 256, (500, 128), dtype=np.uint8)
        path = tmp_path / "cut.npz"
        Visibility(resolution=32, supersample=1, data=data).save(path)
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
        with pytest.raises(ValueError, match=r"cut.npz: not a readable visibility file"):
            Visibility.load(path)

    def test_wrong_file(self, tmp_path: Path) -> None:
        path = tmp_path / "other.npz"
        np.savez(path, data=np.zeros((3, 2), np.uint8))
        with pytest.raises(ValueError, match=r"other.npz: .*format tag is None"):
            Visibility.load(path)

    def test_missing_file(self, tmp_path: Path) -> None:
        with pytest.raises(FileNotFoundError, match=r"nothing.npz: no such visibility file"):
            Visibility.load(tmp_path / "nothing.npz")
