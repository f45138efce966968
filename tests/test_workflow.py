"""The workflow end to end on the tiny synthetic scene: outputs, reruns, targets, bad input."""

import json

import numpy as np
import pytest
import yaml

from relight.imageio import read_exr, read_mask, read_photo
from relight.mesh import load_mesh
from relight.samples import load_samples
from relight.visibility import Visibility

from .conftest import TINY_CONFIG, planned_jobs, run_snakemake, tiny_config

TINY = ("--configfile", str(TINY_CONFIG))
# Everything downstream of the samples, per photo or once.
# What reruns below the samples: the inverse renderer, its per-photo outputs, exports, report.
INVERSE = {
    "transport": 1,
    "relight": 1,
    "envmap": 12,
    "rerender": 12,
    "rerender_summary": 1,
    "export_envmap": 12,
    "export": 1,
    "report": 1,
}

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("tiny")]


class TestOutputs:
    def test_every_stage_wrote_its_artifact(self, tiny_run):
        base = tiny_run / "results" / "tiny"
        inventory = json.loads((base / "inventory.json").read_text())
        stems = [p["stem"] for p in inventory["photos"]]
        assert len(stems) == 12 and inventory["skipped"] == []
        mesh = load_mesh(base / "geometry" / "mesh.ply")
        truth_mesh = load_mesh(base / "synthetic" / "mesh.ply")
        np.testing.assert_array_equal(mesh.vertices, truth_mesh.vertices)  # order kept
        vis = Visibility.load(base / "visibility" / "visibility.npz")
        assert vis.n_vertices == mesh.n_vertices and vis.resolution == 32
        samples = load_samples(base / "samples" / "samples.npz")
        assert list(samples["photo_names"]) == [f"{s}.png" for s in stems]
        k = len(samples["vertex"])
        assert k > 12 * 300
        for key, shape in [
            ("rgb", (k, 3)),
            ("view_world", (k, 3)),
            ("view_local", (k, 3)),
            ("confidence", (k,)),
            ("photo", (k,)),
            ("uv", (k, 2)),
        ]:
            assert samples[key].shape == shape, key
        assert (samples["confidence"] > 0).mean() > 0.5
        np.testing.assert_allclose(np.linalg.norm(samples["view_local"], axis=1), 1, atol=1e-5)
        # local z is the cosine to the normal: positive, since back-facing vertices get none
        assert samples["view_local"][:, 2].min() > 0

    def test_overexposed_pixels_are_masked(self, tiny_run):
        base = tiny_run / "results" / "tiny"
        clipped_total = 0
        for stem in ("view_000", "view_001", "view_002"):
            photo = read_photo(base / "synthetic" / "photos" / f"{stem}.png")
            obj = read_mask(base / "synthetic" / "masks" / f"{stem}.png")
            valid = read_mask(base / "images" / f"{stem}.mask.png")
            clipped = (photo.pixels.max(axis=2) >= 0.98) & obj
            clipped_total += clipped.sum()
            assert not (valid & clipped).any()
            assert not (valid & ~obj).any()
            stats = json.loads((base / "images" / f"{stem}.json").read_text())
            assert stats["overexposed"] >= clipped.sum()
            linear = read_exr(base / "images" / f"{stem}.exr")
            assert linear.dtype == np.float32 and linear.shape == (256, 256, 3)
        assert clipped_total > 100  # the scene does overexpose (clip_fraction 2 %)


class TestInverseOutputs:
    """The relight, envmap, rerender and evaluate stages on the tiny scene (3 iterations)."""

    def test_model_lights_and_materials(self, tiny_run):
        from relight.model import RelightModel

        base = tiny_run / "results" / "tiny" / "relight"
        model = RelightModel.load(base / "model.npz")
        assert len(model.photo_names) == 12 and model.light.shape == (12, 32, 32, 3)
        assert np.all(np.isfinite(model.light)) and model.light.min() >= 0
        assert model.observed.mean() > 0.8
        albedo = model.weights[model.observed, 0]
        np.testing.assert_allclose(albedo.mean(axis=0), 0.5, rtol=1e-4)  # the gauge
        for stem in model.photo_names:
            env = read_exr(base / stem.replace(".png", ".exr"))
            assert env.shape == (128, 256, 3) and np.all(np.isfinite(env))

    def test_materials_ply_holds_the_reflectance(self, tiny_run):
        import trimesh

        ply = trimesh.load(tiny_run / "results" / "tiny" / "relight" / "materials.ply")
        props = ply.metadata["_ply_raw"]["vertex"]["data"].dtype.names
        for key in ("albedo_r", "w_lambert_g", "w_phong_n500_b", "beta_0", "observed"):
            assert key in props

    def test_metrics_show_the_fit_improving(self, tiny_run):
        metrics = json.loads((tiny_run / "results/tiny/relight/metrics.json").read_text())
        history = metrics["history"]
        assert metrics["iterations"] == len(history) == 3
        assert history[-1]["objective"] < history[0]["objective"]
        assert set(metrics["photos"]) == {f"view_{k:03d}.png" for k in range(12)}
        assert "mean diffuse albedo" in metrics["gauge"]["convention"]

    def test_rerenders_resemble_the_photos(self, tiny_run):
        summary = json.loads((tiny_run / "results/tiny/relight/rerender.json").read_text())
        assert summary["n_fitted"] == 12
        # 8-bit photos of 32 spp renders: the noise alone is about 0.03 in sRGB
        assert summary["rmse_srgb_mean"] < 0.1, summary["rmse_srgb_mean"]
        figure = read_photo(tiny_run / "results/tiny/relight/rerender/view_000.png")
        assert figure.pixels.shape[1] > 3 * 256  # photo | render | difference

    def test_evaluation_reports_every_measure(self, tiny_run):
        report = json.loads((tiny_run / "results/tiny/evaluation/evaluation.json").read_text())
        assert np.isfinite(report["albedo"]["psnr"])
        assert report["light"]["direction_error_deg"]["n"] == 12

    def test_render_cli_relights_the_fitted_model(self, tiny_run, tmp_path):
        import subprocess
        import sys
        from pathlib import Path

        base = tiny_run / "results" / "tiny"
        exe = Path(sys.executable).with_name("relight-render")
        proc = subprocess.run(
            [
                str(exe),
                "--mesh",
                str(base / "geometry" / "mesh.ply"),
                "--materials",
                str(base / "relight" / "model.npz"),
                "--cameras",
                str(base / "geometry" / "cameras"),
                "--image",
                "view_001.png",
                "--light-direction",
                "0",
                "0",
                "1",
                "--out",
                str(tmp_path / "sun"),
            ],
            capture_output=True,
            text=True,
        )
        assert proc.returncode == 0, proc.stderr
        image = read_exr(tmp_path / "sun.exr")
        assert image.max() > 0 and np.all(np.isfinite(image))


class TestReruns:
    def test_second_run_plans_nothing(self, tiny_run):
        proc = run_snakemake(tiny_run, "-n", *TINY, "--config", "scene=tiny")
        assert planned_jobs(proc) == {}

    def test_linearise_parameter_reruns_only_what_depends_on_it(self, tiny_run, tmp_path):
        extra = tiny_config({"linearise": {"dilate_px": 3}}, tmp_path / "extra.yaml")
        proc = run_snakemake(tiny_run, "-n", "--configfile", str(extra), "--config", "scene=tiny")
        assert planned_jobs(proc) == {
            "linearise": 12,
            "samples_photo": 12,
            "samples": 1,
            **INVERSE,
            "evaluate": 1,
            "all": 1,
        }

    def test_visibility_parameter_reruns_only_visibility(self, tiny_run, tmp_path):
        extra = tiny_config({"visibility": {"resolution": 16}}, tmp_path / "extra.yaml")
        proc = run_snakemake(tiny_run, "-n", "--configfile", str(extra), "--config", "scene=tiny")
        assert planned_jobs(proc) == {"visibility": 1, **INVERSE, "evaluate": 1, "all": 1}

    def test_samples_parameter_reruns_samples_only(self, tiny_run, tmp_path):
        extra = tiny_config({"samples": {"min_cos_view": 0.2}}, tmp_path / "extra.yaml")
        proc = run_snakemake(tiny_run, "-n", "--configfile", str(extra), "--config", "scene=tiny")
        assert planned_jobs(proc) == {
            "samples_photo": 12,
            "samples": 1,
            **INVERSE,
            "evaluate": 1,
            "all": 1,
        }

    def test_one_stage_reruns_alone(self, tiny_run):
        proc = run_snakemake(
            tiny_run, "-n", *TINY, "--forcerun", "visibility", "--config", "scene=tiny"
        )
        assert planned_jobs(proc) == {"visibility": 1, **INVERSE, "evaluate": 1, "all": 1}


class TestTargets:
    def test_literal_scene_target(self, tiny_run):
        # the target before --configfile, which takes every argument after it
        proc = run_snakemake(tiny_run, "-n", "scene=tiny", *TINY)
        assert planned_jobs(proc) == {"scene_target": 1}
        run_snakemake(tiny_run, "scene=tiny", *TINY)
        assert (tiny_run / "scene=tiny").exists()
        assert planned_jobs(run_snakemake(tiny_run, "-n", "scene=tiny", *TINY)) == {}


class TestBadInput:
    def test_unknown_config_key_is_named(self, tmp_path):
        proc = run_snakemake(tmp_path, "-n", "--config", "scene=tiny", "bogus_key=1", check=False)
        assert proc.returncode != 0 and "bogus_key" in proc.stdout + proc.stderr

    def test_a_number_yaml_read_as_text_is_explained(self, tmp_path):
        extra = tmp_path / "extra.yaml"
        extra.write_text("inverse:\n  smoothness: 1e-2\n")
        proc = run_snakemake(
            tmp_path, "-n", "--configfile", str(extra), "--config", "scene=tiny", check=False
        )
        out = proc.stdout + proc.stderr
        assert proc.returncode != 0
        assert "inverse/smoothness" in out and "write 0.01" in out, out[-2000:]

    @pytest.mark.parametrize("name", ["../tiny", "a/../../b", ".."])
    def test_unsafe_scene_name(self, tmp_path, name):
        proc = run_snakemake(tmp_path, "-n", f"scene={name}", check=False)
        out = proc.stdout + proc.stderr
        assert proc.returncode != 0
        assert not (tmp_path / "results").exists()
        assert "not allowed" in out or "No rule to produce" in out or "does not exist" in out

    def test_reconstruct_scene_says_what_is_missing(self, tmp_path):
        (tmp_path / "pics").mkdir()
        scene = tmp_path / "mine.yaml"
        scene.write_text(yaml.safe_dump({"photos": "pics"}))
        proc = run_snakemake(tmp_path, "-n", "--config", f"scene={scene}", check=False)
        assert proc.returncode != 0 and "reconstruct" in proc.stdout + proc.stderr


def _digest(folder):
    import hashlib

    return {
        p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def given_run(tiny_run, tmp_path_factory):
    import shutil

    src = tiny_run / "results" / "tiny" / "synthetic"
    data = tmp_path_factory.mktemp("given_data")
    for sub in ("photos", "masks", "sparse"):
        shutil.copytree(src / sub, data / sub)
    shutil.copy(src / "mesh.ply", data / "scan.ply")
    # one photo that cannot be decoded, with a mask and a camera, to be skipped
    (data / "photos" / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 40)
    shutil.copy(data / "masks" / "view_000.png", data / "masks" / "broken.png")
    images = (data / "sparse" / "images.txt").read_text().splitlines()
    first = next(line for line in images if line and not line.startswith("#"))
    fields = first.split()
    fields[0], fields[-1] = "99", "broken.png"
    # a byte-identical copy of a photo, with its mask and camera: skipped as adding nothing
    shutil.copy(data / "photos" / "view_003.png", data / "photos" / "view_003_copy.png")
    shutil.copy(data / "masks" / "view_003.png", data / "masks" / "view_003_copy.png")
    third = next(line for line in images if line.endswith(" view_003.png")).split()
    third[0], third[-1] = "98", "view_003_copy.png"
    lines = [*images, " ".join(fields), "", " ".join(third), ""]
    (data / "sparse" / "images.txt").write_text("\n".join(lines) + "\n")
    scene = data / "given.yaml"
    scene.write_text(
        yaml.safe_dump(
            {
                "photos": "photos",
                "masks": "masks",
                "encoding": "srgb",
                "geometry": {"source": "given", "mesh": "scan.ply", "cameras": "sparse"},
                # diffuse only: Lambert, no specular lobe (the samples do not depend on it)
                "reflectance": {"basis": "phong", "exponents": []},
            }
        )
    )
    before = _digest(data)
    workdir = tmp_path_factory.mktemp("given_run")
    # The front half only: this scene checks inputs, inventory and samples.
    run_snakemake(workdir, "results/given/samples/samples.npz", "--config", f"scene={scene}")
    return data, before, workdir / "results" / "given"


class TestGivenGeometryScene:
    """The tiny scene's photos, masks, mesh and cameras handed in as a user's scene."""

    def test_inputs_never_modified(self, given_run):
        data, before, _ = given_run
        assert _digest(data) == before

    def test_unreadable_photo_skipped_with_a_warning(self, given_run):
        _, _, base = given_run
        inventory = json.loads((base / "inventory.json").read_text())
        skipped = {s["path"].rsplit("/", 1)[1]: s for s in inventory["skipped"]}
        assert sorted(skipped) == ["broken.png", "view_003_copy.png"]
        assert "broken.png" in skipped["broken.png"]["reason"]
        assert len(inventory["photos"]) == 12
        assert "broken.png" in (base / "logs" / "inventory.log").read_text()

    def test_duplicate_photo_skipped_and_not_fanned_out(self, given_run):
        _, _, base = given_run
        inventory = json.loads((base / "inventory.json").read_text())
        (dup,) = [s for s in inventory["skipped"] if "duplicate_of" in s]
        assert dup["path"].endswith("view_003_copy.png")
        assert dup["duplicate_of"].endswith("view_003.png") and dup["difference"] == 0.0
        log = (base / "logs" / "inventory.log").read_text()
        assert "WARNING" in log and "view_003_copy.png: byte-identical to view_003.png" in log
        assert not list((base / "images").glob("view_003_copy*"))
        assert not (base / "samples" / "per_photo" / "view_003_copy.npz").exists()

    def test_given_geometry_plans_no_reconstruction(self, given_run):
        data, _, base = given_run
        log = (base / "logs" / "inventory.log").read_text()
        assert "SfM, MVS and mesh reconstruction skipped" in log
        proc = run_snakemake(base.parents[1], "-n", "--config", f"scene={data / 'given.yaml'}")
        jobs = planned_jobs(proc)
        assert jobs["visibility"] == 1 and jobs["relight"] == 1  # the back half is planned
        assert not {"sfm", "mvs", "mesh", "geometry_given"} & set(jobs)

    def test_diffuse_scene_with_auto_resolution(self, given_run, tmp_path):
        """Lambert only, visibility.resolution auto: a 16 x 16 map and one-lobe transport."""
        from relight.model import RelightModel
        from relight.transport import Transport

        data, _, base = given_run
        extra = tiny_config({"visibility": {"resolution": "auto"}}, tmp_path / "auto.yaml")
        run_snakemake(
            base.parents[1],
            "results/given/relight/model.npz",
            "--configfile",
            str(extra),
            "--config",
            f"scene={data / 'given.yaml'}",
        )
        summary = json.loads((base / "visibility" / "visibility.json").read_text())
        assert (summary["resolution"], summary["requested"]) == (16, "auto")
        assert "no specular lobe" in (base / "logs" / "visibility.log").read_text()
        assert Visibility.load(base / "visibility" / "visibility.npz").resolution == 16
        transport = Transport.load(base / "transport" / "transport.npz")
        assert (transport.resolution, transport.n_lobes) == (16, 1)
        model = RelightModel.load(base / "relight" / "model.npz")
        assert model.light.shape[1:] == (16, 16, 3) and model.basis.names == ("lambert",)
        assert np.all(np.isfinite(model.weights)) and model.observed.mean() > 0.8

    def test_same_samples_as_the_synthetic_path(self, given_run, tiny_run):
        _, _, base = given_run
        ours = load_samples(base / "samples" / "samples.npz")
        ref = load_samples(tiny_run / "results" / "tiny" / "samples" / "samples.npz")
        assert list(ours["photo_names"]) == list(ref["photo_names"])
        for key in ("vertex", "photo", "rgb", "confidence", "view_local"):
            np.testing.assert_array_equal(ours[key], ref[key], err_msg=key)

    def test_fail_policy_stops_the_run(self, given_run, tmp_path):
        data, _, _ = given_run
        proc = run_snakemake(
            tmp_path,
            "--config",
            f"scene={data / 'given.yaml'}",
            "on_unreadable_photo=fail",
            check=False,
        )
        assert proc.returncode != 0
        assert "broken.png" in proc.stdout + proc.stderr
