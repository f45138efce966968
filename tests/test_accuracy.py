"""Samples against Mitsuba's ground truth on a synthetic scene with linear (EXR) photos.

For each sample the reference is the radiance the camera sees over the sample's footprint,
traced by Mitsuba independently of the photo (``footprint_radiance``); the photo itself has
Monte Carlo noise, measured by rendering it again with another seed and sampling that too.
"""

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from relight.cameras import read_colmap_model
from relight.imageio import read_exr, read_mask
from relight.mesh import load_mesh
from relight.raycast import RayCaster
from relight.samples import SampleOptions, load_samples, sample_photo
from relight.synthetic import (
    footprint_radiance,
    mitsuba_scene,
    render,
    trace_hits,
    vertex_targets,
)

from .conftest import run_snakemake

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("linear")]

SCENE = {
    "description": "accuracy test: linear photos, 10K vertices",
    "synthetic": {"subdivisions": 5, "n_photos": 3, "spp": 256, "format": "exr", "seed": 7},
}


@pytest.fixture(scope="module")
def linear_run(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("linear")
    scene = workdir / "linear.yaml"
    scene.write_text(yaml.safe_dump(SCENE))
    run_snakemake(workdir, "results/linear/samples/samples.npz", "--config", f"scene={scene}")
    base = workdir / "results" / "linear"
    syn = base / "synthetic"
    mesh = load_mesh(syn / "mesh.ply")
    truth = np.load(syn / "truth.npz")
    views = {v.name: v for v in read_colmap_model(syn / "sparse")}
    samples = load_samples(base / "samples" / "samples.npz")
    return base, mesh, truth, views, samples


def _scene_for(base: Path, mesh, truth, view, spp=4):
    env = read_exr(base / "synthetic" / "envmaps" / f"{Path(view.name).stem}.exr")
    return mitsuba_scene(
        mesh, truth["albedo"], truth["lobe_weights"], truth["lobe_exponents"], env, view, spp=spp
    )


class TestHiddenVertices:
    def test_no_hidden_vertex_gets_a_sample(self, linear_run):
        base, mesh, truth, views, samples = linear_run
        ids = np.nonzero(mesh.valid)[0]
        targets = vertex_targets(mesh, ids)
        total_hidden = 0
        for p, name in enumerate(samples["photo_names"]):
            view = views[str(name)]
            scene = _scene_for(base, mesh, truth, view)
            origins = np.broadcast_to(view.centre, targets.shape)
            t = trace_hits(scene, origins, targets)
            dist = np.linalg.norm(targets - view.centre, axis=1)
            hidden = ids[t < dist - 1e-3 * mesh.diagonal]  # Mitsuba sees something in front
            sampled = samples["vertex"][samples["photo"] == p]
            assert len(hidden) > 1000 and len(sampled) > 1000
            assert not np.isin(sampled, hidden).any(), np.intersect1d(sampled, hidden)[:10]
            total_hidden += len(hidden)
        print(f"\n0 of {total_hidden} hidden (vertex, photo) pairs got a sample")
        assert total_hidden > 3 * 1000


class TestRadiance:
    def test_samples_match_mitsuba_within_noise(self, linear_run):
        base, mesh, truth, views, samples = linear_run
        name = str(samples["photo_names"][0])
        view = views[name]
        sel = (samples["photo"] == 0) & (samples["confidence"] > 0)
        uv, side, rgb = samples["uv"][sel], samples["footprint_px"][sel], samples["rgb"][sel]
        scene = _scene_for(base, mesh, truth, view)
        # The photo's pixels are box-filtered too: a square of side s over pixels of side 1
        # has the second moment of a square of side sqrt(s^2 + 1).
        ref, ref_err = footprint_radiance(scene, view, uv, np.sqrt(side**2 + 1), spp=1024, seed=3)

        # The photo's own noise: render it again with another seed, sample it the same way.
        again = render(_scene_for(base, mesh, truth, view, spp=256), seed=12345)
        meta = json.loads((base / "synthetic" / "manifest.json").read_text())
        valid = read_mask(base / "images" / f"{Path(name).stem}.mask.png")
        resampled = sample_photo(
            mesh, view, again, valid, RayCaster(mesh.vertices, mesh.faces), SampleOptions()
        )
        pos = {v: i for i, v in enumerate(resampled.vertex)}
        idx = np.array([pos[v] for v in samples["vertex"][sel]])
        photo_noise = np.abs(resampled.rgb[idx] - rgb) / np.sqrt(2)

        lum = ref.mean(axis=1)
        bright = lum > 0.02 * np.median(lum)  # relative errors of near-black samples mean little
        rel_err = (np.abs(rgb - ref).mean(axis=1) / lum)[bright]
        rel_noise = (np.sqrt(ref_err**2 + photo_noise**2).mean(axis=1) / lum)[bright]
        bias = rgb[bright].sum() / ref[bright].sum() - 1
        print(
            f"\n{name}: {bright.sum()} samples, median relative error {np.median(rel_err):.4f}, "
            f"median relative noise {np.median(rel_noise):.4f} (reference "
            f"{np.median(ref_err.mean(1)[bright] / lum[bright]):.4f}, photo "
            f"{np.median(photo_noise.mean(1)[bright] / lum[bright]):.4f}), bias {bias:+.4f}, "
            f"exposure {meta['photos'][0]['exposure']:.3f}"
        )
        assert bright.sum() > 1500
        # The median |error| of an unbiased estimate is 0.67 sigma (measured: 0.71 of the
        # combined noise, bias -0.2 %): anything systematic pushes it past 1.
        assert np.median(rel_err) < np.median(rel_noise)
        assert abs(bias) < 0.005
