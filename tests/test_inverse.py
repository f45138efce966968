"""The inverse renderer: transport layout, the Haar-domain lighting solve, the alternation."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import scipy.sparse as sp

from relight.brdf import BRDFBasis, Lambert, Phong, default_basis
from relight.haar import haar2d, haar_matrix
from relight.inverse import (
    InverseOptions,
    SampleSet,
    invert,
    options_from_config,
    photo_ranges,
    with_unresolved_lobes,
)
from relight.lighting import IRLS, LightingOptions, robust_loss, solve_lighting
from relight.metrics import psnr_hdr
from relight.model import RelightModel, basis_from_config, basis_from_spec, basis_to_spec
from relight.transport import Transport, TransportOptions, assemble_transport


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _views_around(rng: np.random.Generator, normals: np.ndarray) -> np.ndarray:
    """Unit view directions within about 40 degrees of each normal."""
    t = rng.normal(size=normals.shape)
    t -= np.einsum("ij,ij->i", t, normals)[:, None] * normals
    t /= np.maximum(1.0, np.linalg.norm(t, axis=1, keepdims=True))
    return _unit(normals + 0.8 * t)


def _light(rng: np.random.Generator, n: int) -> np.ndarray:
    """A smooth positive world map (n, n, 3): ambient plus one broad coloured lobe."""
    from relight.sphere import oct_texel_directions

    dirs = oct_texel_directions(n)
    sun = _unit(rng.normal(size=3) + np.array([0, 0, 1.0]))
    lobe = np.maximum(dirs @ sun, 0.0) ** 8
    colour = rng.uniform(0.6, 1.0, size=3)
    return 0.2 + 3.0 * lobe[..., None] * colour


@pytest.fixture(scope="module")
def problem():
    """Samples rendered by the model itself: 2 materials, 8 photos, n = 8."""
    rng = np.random.default_rng(11)
    n, n_v, n_i = 8, 240, 8
    normals = _unit(rng.normal(size=(n_v, 3)))
    material = (normals[:, 0] > 0).astype(int)
    c_true = np.zeros((2, 3, 3))
    c_true[0, 0] = [0.8, 0.25, 0.15]
    c_true[1, 0] = [0.15, 0.35, 0.8]
    c_true[1, 1] = 0.3
    texture = rng.uniform(0.7, 1.3, size=n_v)
    w_true = c_true[material] * texture[:, None, None]
    vertex, photo, views = [], [], []
    for i in range(n_i):
        seen = np.sort(rng.choice(n_v, size=180, replace=False))
        vertex.append(seen)
        photo.append(np.full(len(seen), i))
        views.append(_views_around(rng, normals[seen]))
    vertex_a = np.concatenate(vertex)
    photo_a = np.concatenate(photo)
    views_a = np.concatenate(views)
    vis = np.ones((len(vertex_a), n, n), np.float32)
    basis = default_basis()
    transport = assemble_transport(
        basis,
        normals[vertex_a],
        views_a,
        lambda s: vis[s],
        TransportOptions(resolution=n, keep=n * n),
    )
    lights = np.stack([_light(rng, n) for _ in range(n_i)])
    rgb = np.zeros((len(vertex_a), 3))
    for i, sl in enumerate(photo_ranges(photo_a, n_i)):
        hat = haar2d(lights[i].transpose(2, 0, 1)).transpose(1, 2, 0)
        rgb[sl] = transport.subset(sl).radiance(hat, w_true[vertex_a[sl]])
    samples = SampleSet(
        vertex=vertex_a,
        photo=photo_a,
        rgb=rgb,
        confidence=np.ones(len(vertex_a)),
        n_vertices=n_v,
        n_photos=n_i,
    )
    return {"transport": transport, "samples": samples, "w_true": w_true, "lights": lights}


def _diffuse_truth(problem) -> SampleSet:
    """The problem's samples re-rendered with every specular weight of the truth at 0."""
    t: Transport = problem["transport"]
    s: SampleSet = problem["samples"]
    w_true = problem["w_true"].copy()
    w_true[:, 1:] = 0.0
    rgb = np.zeros_like(s.rgb)
    for i, sl in enumerate(photo_ranges(s.photo, s.n_photos)):
        hat = haar2d(problem["lights"][i].transpose(2, 0, 1)).transpose(1, 2, 0)
        rgb[sl] = t.subset(sl).radiance(hat, w_true[s.vertex[sl]])
    return dataclasses.replace(s, rgb=rgb)


class TestTransportLayout:
    def test_rows_combined_and_subset_agree(self, problem):
        t: Transport = problem["transport"]
        rng = np.random.default_rng(0)
        w = rng.uniform(size=(t.n_samples, t.n_lobes))
        dense = t.combined(w).toarray()
        expected = sum(w[:, b : b + 1] * t.rows[b].toarray() for b in range(t.n_lobes))
        np.testing.assert_allclose(dense, expected, rtol=1e-5, atol=1e-7)
        idx = np.array([3, 7, 100])
        np.testing.assert_array_equal(
            t.subset(idx).matrix.toarray(),
            t.matrix[(idx[:, None] * t.n_lobes + np.arange(t.n_lobes)).ravel()].toarray(),
        )
        view = t.subset(slice(10, 20))
        np.testing.assert_array_equal(
            view.matrix.toarray(), t.matrix[10 * t.n_lobes : 20 * t.n_lobes].toarray()
        )

    def test_lobes_selects_each_samples_rows_of_those_lobes(self, problem):
        t: Transport = problem["transport"]
        sub = t.lobes([2, 0])
        assert (sub.n_lobes, sub.n_samples) == (2, t.n_samples)
        for k, b in enumerate((2, 0)):
            assert (sub.rows[k] != t.rows[b]).nnz == 0
        w = np.random.default_rng(1).uniform(size=(t.n_samples, 2))
        full_w = np.zeros((t.n_samples, t.n_lobes))
        full_w[:, [2, 0]] = w
        np.testing.assert_allclose(
            sub.combined(w).toarray(), t.combined(full_w).toarray(), rtol=1e-6, atol=1e-9
        )
        for bad in ([], [0, 3], [1, 1]):
            with pytest.raises(ValueError, match="keep="):
                t.lobes(bad)

    def test_save_load_round_trip(self, problem, tmp_path):
        t: Transport = problem["transport"]
        index = np.arange(t.n_samples) * 2
        Transport(t.resolution, t.keep, t.n_lobes, t.matrix, sample_index=index).save(
            tmp_path / "t.npz"
        )
        back = Transport.load(tmp_path / "t.npz")
        assert (back.resolution, back.keep, back.n_lobes) == (t.resolution, t.keep, t.n_lobes)
        assert (back.matrix != t.matrix).nnz == 0
        np.testing.assert_array_equal(back.sample_index, index)

    def test_rejects_wrong_shapes(self, problem):
        t: Transport = problem["transport"]
        with pytest.raises(ValueError, match=r"expected \(k \* 3, 64\)"):
            Transport(8, 64, 3, sp.csr_matrix((10, 64)))
        with pytest.raises(ValueError, match="expected"):
            t.combined(np.ones((t.n_samples, 2)))

    def test_load_rejects_other_files(self, tmp_path):
        np.savez(tmp_path / "x.npz", a=np.zeros(3))
        with pytest.raises(ValueError, match="not a transport file"):
            Transport.load(tmp_path / "x.npz")


class TestHaarDomainLighting:
    def test_transform_gives_the_pixel_solution(self):
        rng = np.random.default_rng(3)
        n = 8
        pixel_rows = rng.uniform(size=(300, n * n))
        truth = rng.uniform(0.5, 2.0, size=n * n)
        y = pixel_rows @ truth + 0.01 * rng.normal(size=300)
        hmat = haar_matrix(n)
        haar_rows = pixel_rows @ hmat.T  # each row's Haar coefficients
        opts = LightingOptions(irls="l1", irls_iterations=2)
        a = solve_lighting(pixel_rows, y, np.ones(300), n, opts)
        b = solve_lighting(sp.csr_matrix(haar_rows), y, np.ones(300), n, opts, transform=hmat)
        c = solve_lighting(sp.csr_matrix(haar_rows), y, np.ones(300), n, opts, transform="haar")
        for other in (b, c):
            np.testing.assert_allclose(other.light, a.light, rtol=1e-7, atol=1e-9)
            np.testing.assert_allclose(other.weights, a.weights, rtol=1e-6)

    def test_transform_shape_is_checked(self):
        with pytest.raises(ValueError, match=r"transform.shape=\(4, 4\)"):
            solve_lighting(np.ones((5, 16)), np.ones(5), np.ones(5), 4, transform=np.eye(4))
        with pytest.raises(ValueError, match="expected 'haar'"):
            solve_lighting(np.ones((5, 16)), np.ones(5), np.ones(5), 4, transform="dct")


class TestRobustLoss:
    def test_losses_and_their_weights(self):
        r = np.array([-3.0, -0.1, 0.0, 0.2, 5.0])
        used = np.array([True, True, True, True, False])
        l1 = robust_loss(r, used, LightingOptions(irls="l1"), 0.01)
        np.testing.assert_allclose(l1[:4], np.sqrt(r[:4] ** 2 + 1e-4) - 0.01)
        assert l1[4] == 0
        none = robust_loss(r, used, LightingOptions(irls=IRLS.NONE), 0.01)
        np.testing.assert_allclose(none[:4], 0.5 * r[:4] ** 2)
        huber = robust_loss(r, used, LightingOptions(irls="huber", huber_k=1.0), 0.01)
        assert huber[0] < 0.5 * 9.0  # linear beyond delta


class TestInvert:
    def test_recovers_a_self_rendered_scene(self, problem):
        opts = InverseOptions(
            n_materials=2,
            max_iterations=40,
            tol=1e-7,
            lighting=LightingOptions(smoothness=1e-6, irls="none"),
            blend_l1=1e-6,
        )
        res = invert(problem["transport"], problem["samples"], opts)
        y = problem["samples"].rgb
        assert np.all(np.isfinite(res.light)) and np.all(np.isfinite(res.weights))
        assert res.history[-1]["rmse"] < 0.01 * y.mean(), res.history[-1]
        assert res.history[-1]["objective"] < 0.01 * res.history[0]["objective"]
        albedo = psnr_hdr(res.weights[:, 0], problem["w_true"][:, 0], scale=True)
        assert albedo > 30.0, albedo
        # the gauge: mean diffuse albedo 0.5 in every channel over the observed vertices
        np.testing.assert_allclose(res.weights[res.observed, 0].mean(axis=0), 0.5, rtol=1e-6)
        assert np.all(res.light >= 0)

    def test_vertices_that_see_no_light_are_left_out(self, problem):
        """Vertices whose rows are ~0 (1e-12 of the others) would need an albedo of ~1e12.

        They are left unobserved, and the gauge (mean albedo 0.5) and the lights stay at the
        scale of the scene (light scale within 10x of the fit without them), by either guard:
        the unit-light response floor, or runaway albedos (> 100 x the median) left out.
        """
        t: Transport = problem["transport"]
        s: SampleSet = problem["samples"]
        dark = np.arange(0, 240, 40)  # 6 of 240 vertices
        hit = np.isin(s.vertex, dark)
        m = t.matrix.tocsr(copy=True)
        row_scale = np.repeat(np.where(hit, 1e-12, 1.0), t.n_lobes).astype(np.float32)
        m = sp.csr_matrix(sp.diags(row_scale) @ m)
        dim = Transport(resolution=t.resolution, keep=t.keep, n_lobes=t.n_lobes, matrix=m)
        ref = invert(t, s, InverseOptions(n_materials=2, max_iterations=3))
        # min_irradiance = 0: the second guard alone (runaway albedos out of the gauge) holds
        for floor in (1e-3, 0.0):
            opts = InverseOptions(n_materials=2, max_iterations=3, min_irradiance=floor)
            res = invert(dim, s, opts)
            assert not res.observed[dark].any()
            assert res.observed.sum() == ref.observed.sum() - 6
            ratio = np.array(res.gauge["light_scale_applied"]) / ref.gauge["light_scale_applied"]
            assert np.all((ratio > 0.1) & (ratio < 10)), (floor, ratio)
            assert np.all(np.isfinite(res.light)) and res.light.max() < 10 * ref.light.max()
            kept = res.observed
            albedo = psnr_hdr(res.weights[kept, 0], problem["w_true"][kept, 0], scale=True)
            assert albedo > 20.0, (floor, albedo)

    def test_a_lobe_that_predicts_nothing_is_dropped_without_changing_the_fit(self, problem):
        """A diffuse truth: Phong 50's share falls to 0 and it is dropped after two iterations.

        The fit with it dropped equals the fit that keeps it (RMSE and weights to 1e-6); its
        weights are exactly 0. Phong 500 keeps a small weight (max 0.009): not dropped.
        """
        t: Transport = problem["transport"]
        diffuse = _diffuse_truth(problem)
        fits = [
            invert(
                t,
                diffuse,
                InverseOptions(
                    n_materials=2,
                    max_iterations=8,
                    tol=1e-7,
                    drop_lobe_share=share,
                    specular_fraction=0.05,  # a start with specular weight, which then fades
                ),
            )
            for share in (1e-4, 0.0)
        ]
        dropped, kept = fits
        assert [d["lobes"] for d in dropped.lobes_dropped] == [[1]]
        assert kept.lobes_dropped == []
        assert np.all(dropped.weights[:, 1] == 0) and np.all(dropped.c[:, 1] == 0)
        assert dropped.history[-1]["rmse"] == pytest.approx(kept.history[-1]["rmse"], rel=1e-6)
        np.testing.assert_allclose(dropped.weights, kept.weights, rtol=1e-6, atol=1e-9)
        with pytest.raises(ValueError, match="drop_lobe_share"):
            InverseOptions(drop_lobe_share=-1.0)

    def test_several_specular_starts_go_on_from_the_lowest_first_objective(self, problem):
        """Each start's first iteration is scored; the best goes on as if it had run alone.

        On a diffuse truth the start without specular weight wins; the result then equals
        the single-start fit from it (the resumed iterations repeat nothing).
        """
        t: Transport = problem["transport"]
        diffuse = _diffuse_truth(problem)
        opts = InverseOptions(n_materials=2, max_iterations=4, specular_fraction=[0.0, 0.05])
        assert opts.specular_fraction == (0.0, 0.05)
        res = invert(t, diffuse, opts)
        start = res.start
        assert start["specular_fraction"] == [0.0, 0.05]
        assert start["chosen"] == 0.0
        assert start["objective"][0] < start["objective"][1]
        assert res.iterations == 4 and len(res.history) == 4
        alone = invert(t, diffuse, dataclasses.replace(opts, specular_fraction=0.0))
        assert alone.start == {}
        assert [h["objective"] for h in res.history] == pytest.approx(
            [h["objective"] for h in alone.history], rel=1e-6
        )
        np.testing.assert_allclose(res.weights, alone.weights, rtol=1e-5, atol=1e-9)
        np.testing.assert_allclose(res.light, alone.light, rtol=1e-5, atol=1e-9)
        one = invert(t, diffuse, dataclasses.replace(opts, max_iterations=1))
        assert one.iterations == 1 and one.start["chosen"] == 0.0
        for bad in ([], [0.1, -0.1], [float("nan")], "0.1", True):
            with pytest.raises(ValueError, match="specular_fraction"):
                InverseOptions(specular_fraction=bad)

    def test_the_extrapolated_step_lowers_the_objective_where_it_is_taken(self, problem):
        """Rounds 2 on try stepping on along the last round's change; kept if lower.

        One iteration of two rounds is the plain fit up to the second round's step, so with
        the step taken it ends lower. Measured over 8 iterations of 4 rounds: objective 91.1
        against 152.6 without.
        """
        t: Transport = problem["transport"]
        s: SampleSet = problem["samples"]
        base = InverseOptions(n_materials=2, max_iterations=1, specular_fraction=0.0)
        base.material_iterations = 2
        plain = invert(t, s, base)
        ext = invert(t, s, dataclasses.replace(base, extrapolation=True))
        assert plain.history[0]["extrapolated"] == []
        assert ext.history[0]["extrapolated"] == [1.0]
        assert ext.history[0]["objective"] < plain.history[0]["objective"]
        base = dataclasses.replace(base, max_iterations=8, material_iterations=4)
        plain = invert(t, s, base)
        ext_opts = dataclasses.replace(base, extrapolation=True)
        ext = invert(t, s, ext_opts)
        taken = [v for h in ext.history for v in h["extrapolated"]]
        assert len(taken) == 8 * 3 and all(v == 0 or v >= 1 for v in taken)
        assert ext.history[-1]["objective"] < 0.8 * plain.history[-1]["objective"]
        assert np.all(ext.light >= 0) and np.all(ext.weights >= 0)
        np.testing.assert_allclose(ext.weights[ext.observed, 0].mean(axis=0), 0.5, rtol=1e-6)
        # two starts: the chosen one goes on with its step, as if it had run alone
        two = invert(t, s, dataclasses.replace(ext_opts, specular_fraction=(0.0, 0.05)))
        alone = invert(t, s, dataclasses.replace(ext_opts, specular_fraction=0.05))
        assert two.start["chosen"] == 0.05  # measured: 0.05's first objective is the lower
        # the same steps taken; the objectives agree to the rounding of the resume's light
        # (stored scaled), which the steps amplify (measured: 8.7e-5 after 8 iterations)
        assert [h["extrapolated"] for h in two.history] == [
            h["extrapolated"] for h in alone.history
        ]
        assert [h["objective"] for h in two.history] == pytest.approx(
            [h["objective"] for h in alone.history], rel=1e-3
        )
        assert two.extrapolation_step == alone.extrapolation_step
        with pytest.raises(ValueError, match="extrapolation"):
            InverseOptions(extrapolation=1)  # type: ignore[arg-type]

    def test_smoothness_grid_is_chosen_per_photo_and_shared_by_its_channels(self, problem):
        """Each photo's weight comes from the grid, on green, and serves all three channels."""
        grid = (1e-2, 1e-3, 1e-4, 1e-5, 1e-6)
        opts = InverseOptions(
            n_materials=2, max_iterations=2, lighting=LightingOptions(smoothness_grid=grid)
        )
        res = invert(problem["transport"], problem["samples"], opts)
        chosen = [d["smoothness"] for d in res.lighting]
        assert all(len(set(c)) == 1 and c[0] in grid for c in chosen)
        assert len({c[0] for c in chosen}) > 1  # measured: 1e-5 to 1e-2 over the 8 photos
        lam = [d["lambda"] for d in res.lighting]
        assert all(v > 0 for row in lam for v in row)
        assert np.all(np.isfinite(res.light)) and np.all(np.isfinite(res.weights))

    def test_black_samples_are_refused(self, problem):
        s: SampleSet = problem["samples"]
        black = dataclasses.replace(s, rgb=np.zeros_like(s.rgb))
        with pytest.raises(ValueError, match="every sample of positive confidence is 0"):
            invert(problem["transport"], black, InverseOptions(n_materials=2))

    def test_a_channel_without_signal_is_reported(self, problem, caplog):
        """Blue 0 in every sample: its albedo cannot reach the gauge; a warning says so."""
        s: SampleSet = problem["samples"]
        rgb = s.rgb.copy()
        rgb[:, 2] = 0.0
        no_blue = dataclasses.replace(s, rgb=rgb)
        with caplog.at_level("WARNING", logger="relight.inverse"):
            res = invert(
                problem["transport"], no_blue, InverseOptions(n_materials=2, max_iterations=2)
            )
        assert res.gauge["unmet_channels"] == ["B"]
        assert "not met in channel(s) B" in caplog.text
        assert np.all(np.isfinite(res.light)) and np.all(res.light[..., 2] == 0)
        ok = invert(problem["transport"], s, InverseOptions(n_materials=2, max_iterations=2))
        assert ok.gauge["unmet_channels"] == []

    def test_the_lighting_subsample_is_logged(self, problem, caplog):
        """1 row per unknown: 64 of each photo's 180 samples reach the lighting step."""
        opts = InverseOptions(n_materials=2, max_iterations=1, lighting_rows_per_texel=1)
        with caplog.at_level("INFO", logger="relight.inverse"):
            res = invert(problem["transport"], problem["samples"], opts)
        assert list(res.photo_rows) == [64] * 8
        assert "the lighting step reads 512 of 1440 samples" in caplog.text

    def test_threads_do_not_change_the_result(self, problem):
        """Lighting solves on 1 and on 3 threads give the same fit, bit for bit."""
        results = [
            invert(
                problem["transport"],
                problem["samples"],
                InverseOptions(n_materials=2, max_iterations=2, threads=threads),
            )
            for threads in (1, 3)
        ]
        np.testing.assert_array_equal(results[0].light, results[1].light)
        np.testing.assert_array_equal(results[0].weights, results[1].weights)
        with pytest.raises(ValueError, match="threads"):
            InverseOptions(threads=-1)

    def test_unresolved_error_reweighs_a_final_blending_step(self, problem):
        """A planted error in the sharp lobe's radiance: the option gives a better albedo.

        The truth's second material gets Phong 500 (lobe 2), and each sample's Phong 500
        radiance is scaled by a random factor (1 + 0.8 N(0, 1), at least 0), as a transport
        that misplaces its highlights would. Measured over 10 iterations: albedo 20.41 dB
        without the option, 21.38 with ``unresolved_error`` 1 (21.37 at 0.3, 20.91 at 3).
        The step comes after the alternation, so the lights, the materials and the history
        are the same; the blending weights are not.
        """
        t: Transport = problem["transport"]
        s: SampleSet = problem["samples"]
        w_true = problem["w_true"].copy()
        shiny = w_true[:, 0, 2] > w_true[:, 0, 0]  # the blue material
        w_true[shiny, 2] = 0.3 * w_true[shiny, 0].mean(1, keepdims=True) / w_true[shiny, 0].mean()
        rng = np.random.default_rng(5)
        rgb = np.zeros_like(s.rgb)
        for i, sl in enumerate(photo_ranges(s.photo, s.n_photos)):
            hat = haar2d(problem["lights"][i].transpose(2, 0, 1)).transpose(1, 2, 0)
            a = t.subset(sl).basis_radiance(hat)
            w = w_true[s.vertex[sl]]
            sharp = a[:, 2] * w[:, 2]
            rgb[sl] = np.einsum("pbc,pbc->pc", a[:, :2], w[:, :2]) + sharp * np.maximum(
                0.0, 1 + 0.8 * rng.normal(size=(len(sharp), 1))
            )
        bad = dataclasses.replace(s, rgb=rgb)

        def fit(alpha, iterations=10, lobes=(2,)):
            opts = InverseOptions(
                n_materials=2,
                max_iterations=iterations,
                unresolved_error=alpha,
                unresolved_lobes=lobes,
            )
            return invert(t, bad, opts)

        plain, weighted = fit(0.0), fit(1.0)
        score = [psnr_hdr(r.weights[:, 0], w_true[:, 0], scale=True) for r in (plain, weighted)]
        assert score[1] > score[0] + 0.5, score
        # the same alternation: its lights before the final gauge, materials and history
        raw = [r.light * np.asarray(r.gauge["light_scale_applied"]) for r in (plain, weighted)]
        np.testing.assert_allclose(raw[0], raw[1], rtol=1e-12, atol=0)
        # the materials up to the final gauge's scales: their lobes over their diffuse part
        lobes = [r.c[:, 1:] / r.c[:, :1] for r in (plain, weighted)]
        np.testing.assert_allclose(lobes[0], lobes[1], rtol=1e-10, atol=0)
        assert [h["objective"] for h in plain.history] == [h["objective"] for h in weighted.history]
        assert not np.allclose(plain.beta, weighted.beta)
        step = weighted.unresolved
        assert step["alpha"] == 1.0 and step["lobes"] == [2]
        assert step["objective_before"] == plain.history[-1]["objective"]
        assert math.isfinite(step["objective_after"]) and plain.unresolved == {}
        # with no lobe listed the option changes nothing
        none = fit(1.0, iterations=2, lobes=())
        np.testing.assert_array_equal(none.weights, fit(0.0, iterations=2).weights)
        assert none.unresolved == {}
        # a start that the fit goes on from has no step of its own: two starts end as one
        starts = InverseOptions(
            n_materials=2, max_iterations=3, unresolved_error=1.0, unresolved_lobes=(2,)
        )
        two = invert(t, bad, dataclasses.replace(starts, specular_fraction=(0.0, 0.05)))
        chosen = two.start["chosen"]
        alone = invert(t, bad, dataclasses.replace(starts, specular_fraction=chosen))
        np.testing.assert_allclose(two.weights, alone.weights, rtol=1e-3, atol=1e-9)
        assert two.unresolved["objective_before"] == two.history[-1]["objective"]
        # a dropped lobe takes its step with it
        dropped = invert(t, bad, dataclasses.replace(starts, drop_lobe_share=0.9))
        assert any(2 in d["lobes"] for d in dropped.lobes_dropped)
        assert dropped.unresolved == {}

    def test_vertex_specular_frees_the_highlights_from_the_albedo(self, problem):
        """A textured albedo under a constant highlight, which the paper's model cannot fit.

        The truth's blue material gets a brightness texture of 0.4-1.6 in its albedo and a
        constant Phong 50 weight of 0.3. Blending weights scale a material's whole BRDF, so
        without the option the fitted highlights follow the albedo (correlation 0.995 over
        the blue vertices); with one pure material per lobe, added after the second
        iteration and blended per vertex, less so (0.73), and the fit is better after 10
        iterations: RMSE 0.0068 against 0.0124, albedo 28.42 against 27.19 dB.
        """
        t: Transport = problem["transport"]
        s: SampleSet = problem["samples"]
        rng = np.random.default_rng(3)
        w_true = problem["w_true"].copy()
        shiny = w_true[:, 0, 2] > w_true[:, 0, 0]
        shade = rng.uniform(0.4, 1.6, size=len(w_true))
        w_true[:, 0] *= (shade / problem["w_true"][:, 0].mean(1) * w_true[:, 0].mean())[:, None]
        w_true[shiny, 1] = 0.3
        rgb = np.zeros_like(s.rgb)
        for i, sl in enumerate(photo_ranges(s.photo, s.n_photos)):
            hat = haar2d(problem["lights"][i].transpose(2, 0, 1)).transpose(1, 2, 0)
            rgb[sl] = t.subset(sl).radiance(hat, w_true[s.vertex[sl]])
        textured = dataclasses.replace(s, rgb=rgb)
        fits = [
            invert(t, textured, InverseOptions(n_materials=2, vertex_specular=r)) for r in (0, 0.01)
        ]
        corr = []
        for res in fits:
            x = shiny & res.observed
            corr.append(np.corrcoef(res.weights[x, 1].mean(1), res.weights[x, 0].mean(1))[0, 1])
        assert corr[0] > 0.95 and corr[1] < 0.85, corr
        rmse = [res.history[-1]["rmse"] for res in fits]
        assert rmse[1] < 0.7 * rmse[0], rmse
        albedo = [psnr_hdr(res.weights[:, 0], w_true[:, 0], scale=True) for res in fits]
        assert albedo[1] > albedo[0] + 0.5, albedo
        plain, free = fits
        # both lobes carry over 1 % of the radiance after iteration 2 (8.6 % and 1.1 %)
        assert free.vertex_specular["iteration"] == 2 and free.vertex_specular["lobes"] == [1, 2]
        assert plain.vertex_specular == {}
        assert plain.c.shape == (2, 3, 3) and free.c.shape == (4, 3, 3)
        # the pure materials keep their one lobe (its colour fitted), nothing else
        assert np.all(free.c[2, [0, 2]] == 0) and np.all(free.c[3, :2] == 0)
        assert np.all(free.c[2, 1] > 0)
        # a lobe under vertex_specular_share gets none (Phong 500: 1.1 % of the radiance)
        one = invert(
            t,
            textured,
            InverseOptions(
                n_materials=2, max_iterations=3, vertex_specular=0.01, vertex_specular_share=0.05
            ),
        )
        assert one.vertex_specular["lobes"] == [1] and one.c.shape == (3, 3, 3)
        # a lobe dropped after its material was added (Phong 500 at iteration 3, its share
        # 1.9 % < 2 %): that material is all 0, and so are its blending weights
        late = invert(
            t,
            textured,
            InverseOptions(
                n_materials=2,
                max_iterations=5,
                vertex_specular=0.01,
                vertex_specular_share=0.005,
                drop_lobe_share=0.02,
            ),
        )
        assert late.vertex_specular["lobes"] == [1, 2]
        assert [(d["iteration"], d["lobes"]) for d in late.lobes_dropped] == [(3, [2])]
        np.testing.assert_array_equal(late.c[3], 0.0)
        np.testing.assert_array_equal(late.beta[:, 3], 0.0)
        assert np.all(late.beta[:, 2] >= 0) and late.beta[:, 2].max() > 0
        assert np.all(np.isfinite(late.weights))
        # a diffuse truth whose lobes are dropped at iteration 2 gets none
        diffuse = invert(
            t,
            _diffuse_truth(problem),
            InverseOptions(
                n_materials=2, max_iterations=4, vertex_specular=0.01, drop_lobe_share=0.5
            ),
        )
        assert diffuse.vertex_specular == {"iteration": 2, "lobes": [], "shares": []}
        assert diffuse.c.shape == (2, 3, 3)
        for bad in (-0.01, math.nan, True):
            with pytest.raises(ValueError, match="vertex_specular"):
                InverseOptions(vertex_specular=bad)

    def test_fewer_rows_than_texels_solve_in_the_pixel_domain(self, problem, monkeypatch):
        """A photo with fewer samples than texels: its rows are synthesised once to pixels.

        Each such solve is checked against the same solve on the Haar rows.
        """
        import relight.inverse as inv

        t: Transport = problem["transport"]
        s: SampleSet = problem["samples"]
        keep = np.concatenate([sl.start + np.arange(40) for sl in photo_ranges(s.photo, 8)])
        few = dataclasses.replace(
            s,
            vertex=s.vertex[keep],
            photo=s.photo[keep],
            rgb=s.rgb[keep],
            confidence=s.confidence[keep],
        )
        real, seen = inv.solve_lighting, []

        def checked(rows, *args, transform=None, **kwargs):
            got = real(rows, *args, transform=transform, **kwargs)
            if transform is None:
                n = args[2]
                hat = haar2d(rows.reshape(-1, n, n)).reshape(-1, n * n)
                want = real(hat, *args, transform="haar", **kwargs)
                scale = want.light.max()
                np.testing.assert_allclose(got.light, want.light, rtol=1e-4, atol=1e-5 * scale)
            seen.append(transform)
            return got

        monkeypatch.setattr(inv, "solve_lighting", checked)
        res = invert(t.subset(keep), few, InverseOptions(n_materials=2, max_iterations=2))
        assert seen and set(seen) == {None}
        assert np.all(np.isfinite(res.weights[res.observed]))

    def test_a_rise_of_the_objective_ends_the_fit_with_the_previous_iteration(
        self, problem, monkeypatch
    ):
        """From the third iteration on the lighting step returns rotated maps (a wrong light).

        The rise stops the fit (the rule of a fall below ``tol`` is met by a rise), and the
        result is the second iteration's: its lights, and a prediction whose objective is the
        one that iteration logged.
        """
        import relight.inverse as inv

        real, calls = inv.solve_lighting, []
        per_iteration = 3 * problem["samples"].n_photos

        def worse_from_the_third(*args, **kwargs):
            got = real(*args, **kwargs)
            calls.append(1)
            if len(calls) > 2 * per_iteration:
                return dataclasses.replace(got, light=np.roll(got.light, 3, axis=1))
            return got

        opts = InverseOptions(
            n_materials=2, max_iterations=6, tol=1e-9, specular_fraction=0.05, drop_lobe_share=0.0
        )
        clean = invert(problem["transport"], problem["samples"], opts)
        two = invert(
            problem["transport"], problem["samples"], dataclasses.replace(opts, max_iterations=2)
        )
        monkeypatch.setattr(inv, "solve_lighting", worse_from_the_third)
        res = invert(problem["transport"], problem["samples"], opts)
        assert res.iterations == 3 and res.converged
        objectives = [h["objective"] for h in res.history]
        assert objectives[2] > objectives[1]
        assert res.history[2]["discarded"] and "discarded" not in res.history[1]
        # the second iteration's fit, as the run without the wrong light had it
        np.testing.assert_allclose(objectives[:2], [h["objective"] for h in clean.history[:2]])
        np.testing.assert_allclose(res.light, two.light, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(res.weights, two.weights, rtol=1e-9, atol=1e-12)

    def test_unresolved_error_options_are_checked(self, problem):
        for bad in (-0.1, float("nan"), "1", True):
            with pytest.raises(ValueError, match="unresolved_error"):
                InverseOptions(unresolved_error=bad)
        for lobes in ((0,), (1, -1), (1.5,), "2", (True,)):
            with pytest.raises(ValueError, match="unresolved_lobes"):
                InverseOptions(unresolved_lobes=lobes)
        assert InverseOptions(unresolved_lobes=[2, 1, 2]).unresolved_lobes == (1, 2)
        # filled in from the basis (Lambert, Phong 50, Phong 500) and n only when switched on
        on = InverseOptions(unresolved_error=0.5)
        assert with_unresolved_lobes(on, default_basis(), 32).unresolved_lobes == (2,)
        assert with_unresolved_lobes(on, default_basis(), 16).unresolved_lobes == (1, 2)
        given = InverseOptions(unresolved_error=0.5, unresolved_lobes=(1,))
        assert with_unresolved_lobes(given, default_basis(), 32) is given
        off = InverseOptions()
        assert with_unresolved_lobes(off, default_basis(), 32) is off
        opts = InverseOptions(n_materials=2, max_iterations=1, unresolved_lobes=(3,))
        with pytest.raises(ValueError, match=r"unresolved_lobes=\(3,\) but the transport has 3"):
            invert(problem["transport"], problem["samples"], opts)

    def test_rejects_mismatched_inputs(self, problem):
        s: SampleSet = problem["samples"]
        small = SampleSet(
            vertex=s.vertex[:10],
            photo=s.photo[:10],
            rgb=s.rgb[:10],
            confidence=s.confidence[:10],
            n_vertices=s.n_vertices,
            n_photos=1,
        )
        with pytest.raises(ValueError, match="transport has"):
            invert(problem["transport"], small)

    def test_photo_without_samples_is_an_error(self, problem):
        s: SampleSet = problem["samples"]
        conf = s.confidence.copy()
        conf[s.photo == 2] = 0.0
        bad = SampleSet(
            vertex=s.vertex,
            photo=s.photo,
            rgb=s.rgb,
            confidence=conf,
            n_vertices=s.n_vertices,
            n_photos=s.n_photos,
        )
        with pytest.raises(ValueError, match=r"photos \[2\] have no sample"):
            invert(problem["transport"], bad)

    @pytest.fixture
    def hued(self, problem):
        """The problem's samples re-rendered with a hue texture no blend of two colours holds
        (R by up to 40 %, G and B by up to 20 % the other way), and the options of the tests
        of the free albedo."""
        t: Transport = problem["transport"]
        s: SampleSet = problem["samples"]
        rng = np.random.default_rng(8)
        w_true = problem["w_true"].copy()
        tint = rng.uniform(-1, 1, size=s.n_vertices)
        w_true[:, 0] *= 1 + 0.4 * tint[:, None] * np.array([1.0, -0.5, -0.5])
        rgb = np.zeros_like(s.rgb)
        for i, sl in enumerate(photo_ranges(s.photo, s.n_photos)):
            hat = haar2d(problem["lights"][i].transpose(2, 0, 1)).transpose(1, 2, 0)
            rgb[sl] = t.subset(sl).radiance(hat, w_true[s.vertex[sl]])
        opts = InverseOptions(
            n_materials=2,
            max_iterations=20,
            tol=1e-9,
            lighting=LightingOptions(smoothness=1e-6, irls="none"),
            free_albedo=True,
        )
        return {"samples": dataclasses.replace(s, rgb=rgb), "w_true": w_true, "opts": opts}

    def test_free_albedo_takes_a_hue_the_materials_cannot(self, problem, hued):
        """The truth's albedo varies in hue within each material (the ``hued`` fixture), which
        no blend of two colours holds. Freeing each vertex's albedo after the alternation
        (lights and specular weights fixed) recovers more of it (measured: 30.91 -> 31.98 dB
        over 20 iterations; the lights took part of the hue in the alternation), meets the
        gauge again, and lowers the objective (6.99 -> 2.78)."""
        t: Transport = problem["transport"]
        samples, w_true = hued["samples"], hued["w_true"]
        opts = dataclasses.replace(hued["opts"], free_albedo=False)
        plain = invert(t, samples, opts)
        freed = invert(t, samples, dataclasses.replace(opts, free_albedo=True))
        scores = [
            psnr_hdr(r.weights[r.observed, 0], w_true[r.observed, 0], scale=True)
            for r in (plain, freed)
        ]
        assert scores[1] > scores[0] + 0.5, scores
        assert plain.free_albedo == {} and freed.free_albedo["vertices"] == freed.observed.sum()
        step = freed.free_albedo
        assert step["objective_after"] < 0.5 * step["objective_before"], step
        np.testing.assert_allclose(freed.weights[freed.observed, 0].mean(axis=0), 0.5, rtol=1e-9)
        # the alternation is the same; the lights and specular weights differ only by the
        # gauge's factor per channel
        assert [(h["objective"], h["rmse"]) for h in freed.history] == [
            (h["objective"], h["rmse"]) for h in plain.history
        ]
        ratio = freed.light / np.where(plain.light > 0, plain.light, np.nan)
        spread = np.nanmax(ratio, axis=(0, 1, 2)) - np.nanmin(ratio, axis=(0, 1, 2))
        assert np.all(spread < 1e-9 * np.nanmax(ratio, axis=(0, 1, 2))), spread
        np.testing.assert_allclose(
            freed.weights[:, 1:] * np.nanmax(ratio, axis=(0, 1, 2)), plain.weights[:, 1:], rtol=1e-9
        )

    def test_free_albedo_rounds_let_the_lights_follow_the_albedo(self, problem, hued):
        """Rounds of the lighting step and the free albedo after that step lower the objective
        in every round, meet the gauge, leave the alternation as it was and recover more of
        the hue (measured: 31.98 -> 32.55 dB; objective 2.78 -> 1.96 in 8 rounds)."""
        t: Transport = problem["transport"]
        w_true = hued["w_true"]
        once = invert(t, hued["samples"], hued["opts"])
        more = invert(
            t, hued["samples"], dataclasses.replace(hued["opts"], free_albedo_iterations=8)
        )
        scores = [
            psnr_hdr(r.weights[r.observed, 0], w_true[r.observed, 0], scale=True)
            for r in (once, more)
        ]
        assert scores[1] > scores[0] + 0.3, scores
        assert "rounds" not in once.free_albedo
        step = more.free_albedo
        objectives = [step["objective_after"]] + [r["objective"] for r in step["rounds"]]
        assert len(step["rounds"]) == 8 and not step["converged"]  # tol 1e-9: the cap ends it
        assert np.all(np.diff(objectives) < 0), objectives
        assert step["objective_final"] == objectives[-1] < 0.8 * objectives[0], objectives
        assert step["objective_after"] == once.free_albedo["objective_after"]
        np.testing.assert_allclose(more.weights[more.observed, 0].mean(axis=0), 0.5, rtol=1e-9)
        assert [(h["objective"], h["rmse"]) for h in more.history] == [
            (h["objective"], h["rmse"]) for h in once.history
        ]
        # the lights moved (beyond the gauge's factor per channel)
        ratio = more.light / np.where(once.light > 0, once.light, np.nan)
        spread = np.nanmax(ratio, axis=(0, 1, 2)) - np.nanmin(ratio, axis=(0, 1, 2))
        assert np.all(spread > 1e-3), spread
        # without the free albedo there are no rounds (a scene may switch it off alone)
        off = dataclasses.replace(hued["opts"], free_albedo=False, free_albedo_iterations=8)
        assert invert(t, hued["samples"], off).free_albedo == {}

    def test_albedo_deblur_takes_the_footprints_blur_out(self, problem, hued):
        """Samples that see each vertex blended with its 1-ring (b = 0.27, the blur of 2.2 px
        footprints; faces from a convex hull) give a blurred free albedo; the
        deblur step recovers more of the truth (measured: 23.90 -> 31.87 dB), meets the gauge
        again and is recorded; without footprints or faces it is skipped and says so."""
        from scipy.spatial import ConvexHull

        from relight.deblur import footprint_blur, ring_mean

        t: Transport = problem["transport"]
        s: SampleSet = hued["samples"]
        w_true = hued["w_true"]
        # a triangulation over the vertices: the blur's 1-rings (the problem has no mesh)
        faces = ConvexHull(_unit(np.random.default_rng(5).normal(size=(s.n_vertices, 3)))).simplices
        footprint = np.full(len(s.vertex), 2.2)
        b = footprint_blur(footprint, s.vertex, s.n_vertices)
        mean, _ = ring_mean(faces, np.ones(s.n_vertices, bool))
        w_blur = (1 - b)[:, None, None] * w_true + b[:, None, None] * np.einsum(
            "uv,vbc->ubc", mean.toarray(), w_true
        )
        rgb = np.zeros_like(s.rgb)
        for i, sl in enumerate(photo_ranges(s.photo, s.n_photos)):
            hat = haar2d(problem["lights"][i].transpose(2, 0, 1)).transpose(1, 2, 0)
            rgb[sl] = t.subset(sl).radiance(hat, w_blur[s.vertex[sl]])
        blurred = dataclasses.replace(s, rgb=rgb, footprint_px=footprint)
        opts = hued["opts"]
        plain = invert(t, blurred, opts, faces=faces)
        sharp = invert(t, blurred, dataclasses.replace(opts, albedo_deblur=True), faces=faces)
        scores = [
            psnr_hdr(r.weights[r.observed, 0], w_true[r.observed, 0], scale=True)
            for r in (plain, sharp)
        ]
        assert scores[1] > scores[0] + 4.0, scores
        step = sharp.free_albedo["deblur"]
        assert step["vertices"] == sharp.observed.sum() and all(step["cg_converged"])
        np.testing.assert_allclose(step["median_blur"], 0.269, atol=0.002)
        np.testing.assert_allclose(sharp.weights[sharp.observed, 0].mean(axis=0), 0.5, rtol=1e-9)
        assert "deblur" not in plain.free_albedo
        skipped = invert(t, blurred, dataclasses.replace(opts, albedo_deblur=True))
        assert "skipped" in skipped.free_albedo["deblur"]
        np.testing.assert_array_equal(skipped.weights, plain.weights)

    def test_free_albedo_rounds_stop_by_tol_and_undo_a_rise(self, problem, hued, monkeypatch):
        """With ``tol`` 1e-2 the rounds stop before the cap; a round whose lights
        raise the objective (maps rotated from the second round's on) is undone: the result
        is the first round's."""
        import relight.inverse as inv

        t: Transport = problem["transport"]
        opts = dataclasses.replace(hued["opts"], free_albedo_iterations=50)
        ruled = invert(t, hued["samples"], dataclasses.replace(opts, tol=1e-2))
        step = ruled.free_albedo
        assert step["converged"] and len(step["rounds"]) < 50
        last = step["rounds"][-1]
        before = (
            step["rounds"][-2]["objective"] if len(step["rounds"]) > 1 else step["objective_after"]
        )
        assert 0 <= (before - last["objective"]) / before < 1e-2
        real, calls = inv.solve_lighting, []

        def counted(*args, **kwargs):
            calls.append(1)
            return real(*args, **kwargs)

        monkeypatch.setattr(inv, "solve_lighting", counted)
        one = invert(t, hued["samples"], dataclasses.replace(opts, free_albedo_iterations=1))
        through_the_first_round = len(calls)
        calls.clear()

        def worse_in_the_second_round(*args, **kwargs):
            got = counted(*args, **kwargs)
            if len(calls) > through_the_first_round:
                return dataclasses.replace(got, light=np.roll(got.light, 3, axis=1))
            return got

        monkeypatch.setattr(inv, "solve_lighting", worse_in_the_second_round)
        res = invert(t, hued["samples"], dataclasses.replace(opts, free_albedo_iterations=3))
        rounds = res.free_albedo["rounds"]
        assert len(rounds) == 2 and rounds[1]["discarded"] and res.free_albedo["converged"]
        assert rounds[1]["objective"] > rounds[0]["objective"] == res.free_albedo["objective_final"]
        np.testing.assert_allclose(res.light, one.light, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(res.weights, one.weights, rtol=1e-9, atol=1e-12)

    def test_sample_set_checks(self):
        with pytest.raises(ValueError, match="sorted"):
            SampleSet(
                vertex=np.zeros(3, int),
                photo=np.array([1, 0, 0]),
                rgb=np.ones((3, 3)),
                confidence=np.ones(3),
                n_vertices=1,
                n_photos=2,
            )
        with pytest.raises(ValueError, match="NaN"):
            SampleSet(
                vertex=np.zeros(2, int),
                photo=np.zeros(2, int),
                rgb=np.array([[1.0, np.nan, 1.0], [1, 1, 1]]),
                confidence=np.ones(2),
                n_vertices=1,
                n_photos=1,
            )

    def test_options_from_config(self):
        opts = options_from_config(
            {"max_iterations": 3, "smoothness": 1e-4, "irls": "huber", "qp_tol": 1e-9}, 4
        )
        assert opts.n_materials == 4 and opts.max_iterations == 3
        assert opts.lighting.smoothness == 1e-4 and opts.lighting.irls is IRLS.HUBER
        assert opts.lighting.smoothness_grid == ()
        # The schema's defaults where a key is missing: 2 IRLS passes, lambda from the first.
        assert opts.lighting.irls_iterations == 2
        assert opts.lighting.reweighted_smoothness == "first_pass"
        assert opts.lighting.gram_precision == "float32"
        assert opts.lighting.smoothness_huber == 0.0
        assert options_from_config({"smoothness_huber": 2}, 2).lighting.smoothness_huber == 2
        assert options_from_config({"free_albedo": True}, 2).free_albedo is True
        with pytest.raises(ValueError, match="free_albedo"):
            InverseOptions(free_albedo=1)
        for bad in (-1, 1.5, True):
            with pytest.raises(ValueError, match="free_albedo_iterations"):
                InverseOptions(free_albedo=True, free_albedo_iterations=bad)
        rounds = options_from_config({"free_albedo": True, "free_albedo_iterations": 4}, 2)
        assert rounds.free_albedo_iterations == 4
        off = options_from_config({"free_albedo": False, "free_albedo_iterations": 30}, 2)
        assert off.free_albedo is False and off.free_albedo_iterations == 30
        old = options_from_config({"reweighted_smoothness": "each_pass"}, 2)
        assert old.lighting.reweighted_smoothness == "each_pass"
        grid = options_from_config({"smoothness_grid": [1e-4, 1e-2], "holdout_fraction": 0.1}, 2)
        assert grid.lighting.smoothness_grid == (1e-2, 1e-4)
        assert grid.lighting.holdout_fraction == 0.1
        with pytest.raises(ValueError, match="max_iterations"):
            InverseOptions(max_iterations=0)


class TestModelFile:
    def test_basis_spec_round_trip(self):
        basis = BRDFBasis((Lambert(), Phong(50.0), Phong(500.0)))
        spec = basis_to_spec(basis)
        assert json.loads(json.dumps(spec)) == spec
        assert basis_from_spec(spec).names == basis.names
        assert basis_from_config({"basis": "phong", "exponents": [20]}).names == (
            "lambert",
            "phong_n20",
        )
        with pytest.raises(ValueError, match="merl_fits"):
            basis_from_config({"basis": "merl"})

    def test_model_round_trip(self, tmp_path):
        rng = np.random.default_rng(2)
        model = RelightModel(
            light=rng.uniform(size=(2, 8, 8, 3)),
            photo_names=["a.png", "b.png"],
            weights=rng.uniform(size=(5, 3, 3)),
            c=rng.uniform(size=(2, 3, 3)),
            beta=rng.uniform(size=(5, 2)),
            observed=np.array([True, True, False, True, True]),
            basis=default_basis(),
            gauge={"reference_albedo": 0.5},
        )
        model.save(tmp_path / "m.npz")
        back = RelightModel.load(tmp_path / "m.npz")
        np.testing.assert_allclose(back.light_of("b"), model.light[1], rtol=1e-6)
        assert back.basis.names == model.basis.names and back.gauge == model.gauge
        with pytest.raises(KeyError, match="no photo 'c'"):
            back.light_of("c")
