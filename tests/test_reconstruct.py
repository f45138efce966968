"""Reconstructed geometry through the workflow: planning, bad input, a small synthetic set."""

import json

import numpy as np
import pytest
import yaml

from relight.cameras import read_colmap_model
from relight.imageio import write_mask, write_png
from relight.mesh import load_mesh
from relight.meshclean import signed_volume
from relight.samples import load_samples

from .conftest import SHARED_DATA, planned_jobs, run_snakemake, tiny_config

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("reconstruct")]

FRONT_HALF = ("results/{name}/visibility/visibility.npz", "results/{name}/samples/samples.npz")


def _user_scene(folder, n_photos, *, size=96, seed=0):
    """A reconstruct scene of ``n_photos`` noise photos (nothing SfM can match) with masks."""
    rng = np.random.default_rng(seed)
    (folder / "photos").mkdir(parents=True)
    (folder / "masks").mkdir()
    for k in range(n_photos):
        write_png(folder / "photos" / f"p{k}.png", rng.integers(0, 256, (size, size, 3), np.uint8))
        write_mask(folder / "masks" / f"p{k}.png", np.ones((size, size), bool))
    scene = folder / "mine.yaml"
    scene.write_text(
        yaml.safe_dump(
            {"photos": "photos", "masks": "masks", "geometry": {"source": "reconstruct"}}
        )
    )
    return scene


class TestPlanning:
    def test_front_half_runs_sfm_mvs_mesh_before_visibility(self, tmp_path):
        scene = _user_scene(tmp_path / "data", 4)
        targets = [t.format(name="mine") for t in FRONT_HALF]
        proc = run_snakemake(tmp_path, "-n", *targets, "--config", f"scene={scene}")
        assert planned_jobs(proc) == {
            "inventory": 1,
            "sfm": 1,
            "mvs": 1,
            "mesh": 1,
            "visibility": 1,
            "samples": 1,
        }
        # the given-geometry rule is not part of a reconstructed scene
        assert "geometry_given" not in proc.stdout + proc.stderr

    def test_per_photo_stages_wait_for_the_checkpoints(self, tmp_path):
        scene = _user_scene(tmp_path / "data", 4)
        proc = run_snakemake(tmp_path, "-n", "--config", f"scene={scene}")
        assert planned_jobs(proc) == {"inventory": 1, "all": 1}

    @pytest.mark.skipif(not (SHARED_DATA / "liberty").is_dir(), reason="no shared liberty data")
    def test_liberty_scene_finds_its_photos(self, tmp_path):
        targets = [t.format(name="liberty") for t in FRONT_HALF]
        proc = run_snakemake(tmp_path, "-n", *targets, "--config", "scene=liberty")
        assert planned_jobs(proc)["sfm"] == 1
        assert "liberty/images/video4_0032.jpg" in proc.stdout


class TestBadInput:
    def test_two_photos_are_refused_with_the_count(self, tmp_path):
        scene = _user_scene(tmp_path / "data", 2)
        proc = run_snakemake(tmp_path, "-n", "--config", f"scene={scene}", check=False)
        out = proc.stdout + proc.stderr
        assert proc.returncode != 0
        assert "at least 3 photos" in out and "has 2" in out

    def test_photos_that_do_not_register_end_the_run_with_what_to_try(self, tmp_path):
        scene = _user_scene(tmp_path / "data", 3, size=128)
        proc = run_snakemake(
            tmp_path, "results/mine/sfm/report.json", "--config", f"scene={scene}", check=False
        )
        out = proc.stdout + proc.stderr
        assert proc.returncode != 0
        assert "registered 0 of 3 photos" in out and "try" in out
        assert not (tmp_path / "results" / "mine" / "sfm" / "report.json").exists()


class TestDenseViewSelection:
    """Which registered photos dense matching uses (relight.reconstruct)."""

    @staticmethod
    def _model():
        import pycolmap

        pycolmap.set_random_seed(0)
        options = pycolmap.SyntheticDatasetOptions(
            num_rigs=1, num_cameras_per_rig=1, num_frames_per_rig=6, num_points3D=100
        )
        rec = pycolmap.synthesize_dataset(options)
        # fewer tracked keypoints the earlier the image: the ranking must reverse name order
        ids = sorted(rec.reg_image_ids())
        for k, image_id in enumerate(ids):
            tracked = [j for j, p in enumerate(rec.image(image_id).points2D) if p.has_point3D()]
            for j in tracked[: 10 * (len(ids) - 1 - k)]:
                rec.delete_observation(image_id, j)
        return rec

    def test_ranks_by_tracked_keypoints(self):
        from relight.reconstruct import dense_view_ranking

        ranking = dense_view_ranking(self._model())
        counts = [c for _, c in ranking]
        assert counts == sorted(counts, reverse=True) and counts[0] > counts[-1]
        names = [n for n, _ in ranking]
        assert names == sorted(names, reverse=True)

    def test_subset_keeps_the_best_views_only(self, tmp_path):
        from relight.reconstruct import _dense_subset, dense_view_ranking

        rec = self._model()
        (tmp_path / "in").mkdir()
        rec.write_text(str(tmp_path / "in"))
        chosen, n_registered = _dense_subset(tmp_path / "in", tmp_path / "out", 3)
        best = sorted(n for n, _ in dense_view_ranking(rec)[:3])
        assert n_registered == 6 and chosen == best
        assert [v.name for v in read_colmap_model(tmp_path / "out")] == best
        everything, _ = _dense_subset(tmp_path / "in", tmp_path / "all", 0)
        assert len(everything) == 6


# A textured object SIFT can match across the changing lights (tests/test_sfm.py), small.
SYNTHETIC = dict(
    n_photos=20,
    width=320,
    height=320,
    spp=16,
    subdivisions=6,
    texture_wavelength=0.05,
    texture_contrast=0.9,
    seed=3,
)
SETTINGS = {
    "sfm": {"camera_mode": "single", "matcher": "exhaustive", "max_image_size": 640},
    "mvs": {"max_views": 12, "image_scale": 1.0, "num_depths": 48},
    "mesh": {"vertex_budget": 20000},
}


@pytest.fixture(scope="module")
def reconstructed(tmp_path_factory):
    from relight.synthetic import SyntheticOptions, generate_scene

    data = tmp_path_factory.mktemp("recon_data")
    generate_scene(SyntheticOptions(**SYNTHETIC), data / "truth")
    scene = data / "shot.yaml"
    scene.write_text(
        yaml.safe_dump(
            {
                "photos": "truth/photos",
                "masks": "truth/masks",
                "geometry": {"source": "reconstruct"},
            }
        )
    )
    workdir = tmp_path_factory.mktemp("recon_run")
    config = tiny_config(SETTINGS, workdir / "config.yaml")
    run_snakemake(
        workdir,
        "results/shot/samples/samples.npz",
        "--configfile",
        str(config),
        "--config",
        f"scene={scene}",
    )
    return data / "truth", workdir / "results" / "shot"


class TestSyntheticReconstruction:
    """20 rendered photos handed in as a user's scene with geometry: {source: reconstruct}."""

    def test_photos_register_with_subpixel_error(self, reconstructed):
        _, base = reconstructed
        report = json.loads((base / "sfm" / "report.json").read_text())
        assert report["n_photos_given"] == 20
        assert report["n_registered"] >= 10  # 13 at seed 3: the changing sun costs a few
        assert report["mean_reprojection_error"] < 1.0

    def test_only_registered_photos_are_sampled(self, reconstructed):
        _, base = reconstructed
        registered = json.loads((base / "sfm" / "report.json").read_text())["registered"]
        cameras = [v.name for v in read_colmap_model(base / "sfm" / "cameras")]
        assert cameras == sorted(registered)
        samples = load_samples(base / "samples" / "samples.npz")
        assert list(samples["photo_names"]) == sorted(registered)
        per_photo = sorted(p.stem for p in (base / "samples" / "per_photo").glob("*.npz"))
        assert per_photo == sorted(n.rsplit(".", 1)[0] for n in registered)
        assert (samples["confidence"] > 0).mean() > 0.3

    def test_mesh_is_clean_within_budget_and_faces_outward(self, reconstructed):
        _, base = reconstructed
        mesh = load_mesh(base / "mesh" / "mesh.ply")
        assert 1000 < mesh.n_vertices <= 20000
        assert signed_volume(mesh.vertices, mesh.faces) > 0
        outward = np.einsum("ij,ij->i", mesh.normals, mesh.vertices - mesh.vertices.mean(0))
        assert (outward[mesh.valid] > 0).mean() > 0.8
        summary = json.loads((base / "mesh" / "report.json").read_text())["summary"]
        assert summary["mesh_vertices_after"] == mesh.n_vertices
        assert summary["photos_given"] == 20

    def test_mesh_matches_the_true_surface(self, reconstructed):
        from scipy.spatial import cKDTree

        from relight.mvs import sample_surface
        from relight.sfm import similarity_align

        truth, base = reconstructed
        ours = {v.name: v.centre for v in read_colmap_model(base / "sfm" / "cameras")}
        true = {v.name: v.centre for v in read_colmap_model(truth / "sparse")}
        names = sorted(ours)
        world_from_sfm = similarity_align([ours[n] for n in names], [true[n] for n in names])
        mesh = load_mesh(base / "mesh" / "mesh.ply")
        true_mesh = load_mesh(truth / "mesh.ply")
        surface = sample_surface(
            true_mesh.vertices, true_mesh.faces, 400_000, np.random.default_rng(0)
        )
        distance, _ = cKDTree(surface).query(world_from_sfm.apply(mesh.vertices))
        radius = np.linalg.norm(true_mesh.vertices, axis=1).max()
        # precision: the reconstructed surface lies on the true one (the unseen parts are
        # missing or closed over, so recall is not asserted)
        assert np.median(distance) < 0.02 * radius  # 0.009 measured (seed 3)
        assert np.percentile(distance, 90) < 0.04 * radius  # 0.014
