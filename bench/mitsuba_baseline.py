"""Our inverse renderer against a plain Mitsuba 3 differentiable-rendering baseline.

Usage: python bench/mitsuba_baseline.py [--workdir DIR] [--scene YAML] [--adam-budget S] ...

One run, on one machine, of both methods on the same synthetic scene (default
bench/scenes/baseline_diffuse.yaml: diffuse, two materials, 12 linear EXR photos of 256 px under
rotated light probes, 4 held-out photos under other lights; ``baseline_diffuse_512.yaml`` and
``_1024.yaml`` are the same scene with larger photos, where the baseline's per-pixel cost grows
and ours does not):

* **Ours.** The workflow (Snakemake) up to ``evaluate``, once per ``inverse.max_iterations`` in
  ``--iterations`` (only ``relight`` and ``evaluate`` rerun). A point of our curve is the wall
  time of Snakemake running the stages after the photos exist (inventory, linearise,
  geometry, visibility, samples, transport; 2 cores), plus that run's ``relight`` stage (its
  benchmark file), against the held-out relit PSNR-H of its ``evaluation/evaluation.json``.
* **The baseline.** A straightforward Mitsuba 3 inverse-rendering script (``llvm_ad_rgb``, the
  CPU variant): the same photos, masks, cameras (COLMAP model) and mesh the workflow reads, a
  ``diffuse`` BSDF whose reflectance is the per-vertex ``vertex_color`` (a ``mesh_attribute``
  texture), one ``envmap`` emitter whose lat-long texels (``--env-height`` x 2
  ``--env-height``, log-parametrised so they stay positive) are swapped per photo, the ``prb``
  integrator at ``max_depth`` 2 (direct light with shadows: what the photos hold), the L2 loss
  inside the object mask, and ``mi.ad.Adam``. Each step renders one photo at ``--spp`` and
  updates the albedo and that photo's map (``mask_updates``: the other maps, with no
  gradient, keep their value and moments); an epoch visits every photo in random order.
  Its clock (optimisation seconds: loading the photos, building the scene, JIT compilation
  and the steps) stops while it is scored.

Both are scored by the same code, :func:`relight.evaluation.relit_metrics`, on the same
held-out photos and masks, after its per-channel least-squares scale (the light/albedo scale
that no inverse renderer recovers, DESIGN.md section 6): ours renders its model with our
forward model (as the ``evaluate`` rule does), the baseline renders its albedo under the true
held-out light with Mitsuba (:func:`relight.synthetic.mitsuba_scene`, the generator's own
scene, fixed spp and seed). The true albedo scored through either renderer is each one's
ceiling. The baseline's albedo is also scored through our forward model at every scored
epoch (a second curve: the same renderer for both), and at the end the albedo of both by
:func:`relight.evaluation.albedo_psnr` over the vertices our model observed.

Defaults (Adam lr 0.4 on the log radiance, 0.05 on the albedo, 4 spp) come from a short tuning
on this scene with a 100 s budget each: light lr 0.05, 0.1, 0.2, 0.4, 0.8 and albedo lr 0.02,
0.05 at 4 spp, and 8 spp; 0.8 diverged, 8 spp was slower per dB. In the first full run 0.4
diverged too after about 15 epochs (45 s), hence the per-epoch decay of both rates.

Prints a Markdown report (machine, load, curves, time to reach each target level and the
ratio) and writes it to ``--notes``, and plots both curves (relit PSNR-H against seconds,
log x) to ``--figure`` with PIL.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SNAKEMAKE = Path(sys.executable).with_name("snakemake")
DEFAULT_SCENE = ROOT / "bench" / "scenes" / "baseline_diffuse.yaml"

# The rules between the photos and the fit (their benchmark files are reported; their time on
# the curve is the wall time of the Snakemake run that makes them); ``relight`` is added per
# run; ``synthesize`` and ``evaluate`` are not counted.
PRE_RELIGHT_RULES = (
    "inventory",
    "linearise",
    "geometry_given",
    "visibility",
    "samples_photo",
    "samples",
    "transport",
)


# --------------------------------------------------------------------------------------------
# Ours: the workflow
# --------------------------------------------------------------------------------------------


def stage_seconds(base: Path) -> dict[str, float]:
    """Wall seconds per rule, summed over its jobs, from ``base/benchmarks``.

    Per-photo rules write ``benchmarks/<rule dir>/<photo>.tsv``; the folder ``samples/`` holds
    the jobs of ``samples_photo`` (``samples.tsv`` is the gathering rule ``samples``).
    """
    out: dict[str, float] = {}
    for tsv in sorted((base / "benchmarks").rglob("*.tsv")):
        rel = tsv.relative_to(base / "benchmarks")
        if len(rel.parts) > 1:
            rule = {"samples": "samples_photo"}.get(rel.parts[0], rel.parts[0])
        else:
            rule = tsv.stem
        lines = tsv.read_text().splitlines()
        if len(lines) > 1:
            out[rule] = out.get(rule, 0.0) + float(lines[1].split("\t")[0])
    return out


def _snakemake(workdir: Path, scene: Path, target: str, configfile: Path | None = None) -> float:
    """Run the workflow on ``scene`` in ``workdir`` up to ``target``; return its wall seconds."""
    cmd = [str(SNAKEMAKE), "-s", str(ROOT / "Snakefile"), "-d", str(workdir), "--cores", "2"]
    if configfile is not None:
        cmd += ["--configfile", str(configfile)]
    cmd += ["--config", f"scene={scene}", "--", target]
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise RuntimeError(f"snakemake failed ({' '.join(cmd)}):\n{done.stderr[-4000:]}")
    return wall


def run_ours(workdir: Path, scene: Path, iterations: Sequence[int]) -> list[dict[str, Any]]:
    """Run the workflow to ``evaluate`` once per ``inverse.max_iterations`` in ``iterations``.

    Three kinds of Snakemake run: ``synthesize`` alone (not timed: it makes the photos), then
    the stages before the fit up to ``transport`` (timed: ``pre_wall``, Snakemake's wall time,
    2 cores, jobs side by side), then per ``max_iterations`` the fit and ``evaluate``.

    Returns
    -------
    list of dict
        Per run: ``max_iterations``, ``iterations`` (run, the stopping rule may end earlier),
        ``pre_s`` (wall seconds of the stages before the fit), ``pre_jobs_s`` (the same
        stages' benchmark seconds summed over their jobs), ``relight_s`` (the ``relight``
        rule's benchmark), ``seconds`` (``pre_s + relight_s``), ``psnr_h`` (median over the
        held-out photos) and ``psnr_h_mean``, ``albedo_psnr``, ``truth_psnr_h`` (the true
        reflectance through our forward model), ``stages``, ``wall`` (Snakemake's wall time
        for the fit and evaluate).
    """
    name = scene.stem
    base = workdir / "results" / name
    _snakemake(workdir, scene, f"results/{name}/synthetic/manifest.json")
    pre_wall = _snakemake(workdir, scene, f"results/{name}/transport/transport.npz")
    print(f"ours, stages before the fit: {pre_wall:.1f} s wall", flush=True)
    target = f"results/{name}/evaluation/evaluation.json"
    rows = []
    for k in iterations:
        configfile = workdir / f"inverse_{k}.yaml"
        configfile.write_text(f"inverse:\n  max_iterations: {k}\n")
        wall = _snakemake(workdir, scene, target, configfile)
        evaluation = json.loads((base / "evaluation" / "evaluation.json").read_text())
        metrics = json.loads((base / "relight" / "metrics.json").read_text())
        stages = stage_seconds(base)
        missing = [r for r in (*PRE_RELIGHT_RULES, "relight") if r not in stages]
        if missing:
            raise RuntimeError(f"{base}/benchmarks has no benchmark of {missing}")
        pre_jobs = sum(stages[r] for r in PRE_RELIGHT_RULES)
        relit = evaluation["relit"]
        row = {
            "max_iterations": k,
            "iterations": metrics["iterations"],
            "pre_s": pre_wall,
            "pre_jobs_s": pre_jobs,
            "relight_s": stages["relight"],
            "seconds": pre_wall + stages["relight"],
            "psnr_h": relit["model"]["psnr_h"]["median"],
            "psnr_h_mean": relit["model"]["psnr_h"]["mean"],
            "psnr_h_views": [t["model"]["psnr_h"] for t in evaluation["test_photos"]],
            "truth_psnr_h": relit["truth"]["psnr_h"]["median"],
            "albedo_psnr": evaluation["albedo"]["psnr"],
            "stages": stages,
            "wall": wall,
        }
        (workdir / f"evaluation_{k}.json").write_text(json.dumps(evaluation, indent=1))
        print(
            f"ours, max_iterations {k}: {row['iterations']} iterations, "
            f"{row['seconds']:.1f} s ({row['relight_s']:.1f} s relight), relit PSNR-H "
            f"{row['psnr_h']:.2f} dB, albedo PSNR {row['albedo_psnr']:.2f} dB",
            flush=True,
        )
        rows.append(row)
    return rows


# --------------------------------------------------------------------------------------------
# The baseline: Mitsuba 3 differentiable rendering with Adam
# --------------------------------------------------------------------------------------------


@dataclass(kw_only=True)
class AdamOptions:
    """Settings of the Mitsuba baseline (see the module docstring).

    Attributes
    ----------
    budget_s : float
        Optimisation wall-time budget (seconds on the baseline's clock).
    max_epochs : int
        Most epochs (passes over the photos).
    spp : int
        Samples per pixel of each optimisation render.
    env_height : int
        Rows of each estimated lat-long map (Mitsuba's grid, poles included); 2x as wide.
    lr_light : float
        Adam learning rate of the log radiance of the maps.
    lr_albedo : float
        Adam learning rate of the per-vertex albedo (kept in [1e-3, 1]).
    lr_decay : float
        Both learning rates are multiplied by this after every epoch (without it, 0.4 on the
        log radiance diverged after about 15 epochs on the default scene).
    eval_growth : float
        Scored after epochs 1, 2, ... growing by this factor (and after the last).
    eval_spp : int
        Samples per pixel of the held-out renders (fixed seed).
    seed : int
    """

    budget_s: float = 400.0
    max_epochs: int = 1000
    spp: int = 4
    env_height: int = 32
    lr_light: float = 0.4
    lr_albedo: float = 0.05
    lr_decay: float = 0.9
    eval_growth: float = 1.25
    eval_spp: int = 256
    seed: int = 0


@dataclass(kw_only=True)
class _Photo:
    view: Any
    pixels: np.ndarray
    mask: np.ndarray
    envmap: np.ndarray | None = None


@dataclass(kw_only=True)
class SceneData:
    """What the synthetic stage wrote: mesh, training and held-out photos, truth."""

    mesh: Any
    train: list[_Photo]
    test: list[_Photo]
    albedo: np.ndarray
    extra: dict[str, Any] = field(default_factory=dict)


def load_scene_data(synthetic: Path) -> SceneData:
    """Read ``synthetic/`` (photos, masks, COLMAP cameras, mesh, held-out set, truth)."""
    from relight.cameras import read_colmap_model
    from relight.imageio import read_exr, read_mask
    from relight.mesh import load_mesh

    manifest = json.loads((synthetic / "manifest.json").read_text())
    if manifest["options"]["format"] != "exr":
        raise ValueError(f"{synthetic}: the baseline reads linear EXR photos but the format is png")
    mesh = load_mesh(synthetic / "mesh.ply")
    train = []
    for view in read_colmap_model(synthetic / "sparse"):
        pixels = read_exr(synthetic / "photos" / view.name)
        mask = read_mask(
            synthetic / "masks" / f"{Path(view.name).stem}.png", shape=pixels.shape[:2]
        )
        train.append(_Photo(view=view, pixels=pixels, mask=mask))
    views = {v.name: v for v in read_colmap_model(synthetic / "test" / "sparse")}
    test = []
    for entry in manifest["test_photos"]:
        pixels = read_exr(synthetic / entry["photo"])
        test.append(
            _Photo(
                view=views[entry["name"]],
                pixels=pixels,
                mask=read_mask(synthetic / entry["mask"], shape=pixels.shape[:2]),
                envmap=read_exr(synthetic / entry["envmap"]),
            )
        )
    if not test:
        raise ValueError(f"{synthetic}: no held-out photos (synthetic.n_test_photos is 0)")
    albedo = np.load(synthetic / "truth.npz")["albedo"].astype(np.float64)
    return SceneData(mesh=mesh, train=train, test=test, albedo=albedo)


class HeldOut:
    """Scores an albedo by rendering the held-out views under their true lights with Mitsuba.

    The scenes are the generator's own (:func:`relight.synthetic.mitsuba_scene`, path
    integrator, the photos' ``max_depth``), built once; only ``vertex_albedo`` changes.
    """

    def __init__(self, data: SceneData, spp: int, max_depth: int, seed: int) -> None:
        import mitsuba as mi

        from relight.synthetic import mitsuba_scene

        self.mi = mi
        self.data = data
        self.seed = seed
        n = data.mesh.n_vertices
        self.scenes = []
        for photo in data.test:
            assert photo.envmap is not None
            scene = mitsuba_scene(
                data.mesh,
                np.full((n, 3), 0.5),
                np.zeros((n, 0)),
                [],
                photo.envmap,
                photo.view,
                spp=spp,
                max_depth=max_depth,
            )
            params = mi.traverse(scene)
            if "object.vertex_albedo" not in params:
                raise RuntimeError("Mitsuba does not expose object.vertex_albedo for updates")
            self.scenes.append((scene, params))

    def renders(self, albedo: np.ndarray) -> list[np.ndarray]:
        """Linear renders (h, w, 3) of every held-out view with this albedo (V, 3)."""
        mi = self.mi
        out = []
        flat = mi.Float(np.ascontiguousarray(albedo, dtype=np.float32).ravel())
        for k, (scene, params) in enumerate(self.scenes):
            params["object.vertex_albedo"] = flat
            params.update()
            image = mi.render(scene, seed=self.seed + k)
            out.append(np.asarray(image, dtype=np.float32)[..., :3])
        return out

    def score(self, albedo: np.ndarray) -> list[dict[str, Any]]:
        """:func:`relight.evaluation.relit_metrics` per held-out photo (coverage: its mask)."""
        from relight.evaluation import relit_metrics

        return [
            relit_metrics(image, photo.mask.astype(np.float32), photo.pixels, photo.mask)
            for image, photo in zip(self.renders(albedo), self.data.test, strict=True)
        ]


def _padded_index(height: int, width: int) -> np.ndarray:
    """Flat indices taking a (h, w, 3) map to Mitsuba's envmap ``data`` (h, w + 2, 3).

    Mitsuba's ``envmap`` stores its texels with one wrapped column on each side (column 0 is
    the last, column w + 1 the first); gathering keeps the padding a function of the texels.
    """
    cols = (np.arange(width + 2) - 1) % width
    texel = np.arange(height)[:, None] * width + cols[None, :]
    return np.asarray((texel[..., None] * 3 + np.arange(3)).ravel(), dtype=np.uint32)


def run_adam(
    data: SceneData,
    options: AdamOptions,
    held_out: HeldOut,
    forward_model: ForwardModelScorer | None = None,
    *,
    log_every: int = 1,
) -> dict[str, Any]:
    """Fit per-vertex albedo and one lat-long map per photo with Mitsuba's prb and Adam.

    Returns
    -------
    dict
        ``curve``: per scored epoch ``epoch``, ``seconds`` (the baseline's clock), ``loss``
        (mean masked MSE of the epoch's steps), ``psnr_h`` (median over the held-out photos),
        ``psnr_h_mean``, ``psnr_h_views``, ``psnr_h_fm`` (the median scored through our forward
        model, NaN without ``forward_model``); ``albedo`` (V, 3) at the end; ``setup_s``;
        ``epochs``; ``seconds_per_epoch``.
    """
    t_start = time.perf_counter()
    import cv2
    import drjit as dr
    import mitsuba as mi

    from relight.synthetic import mitsuba_envmap_to_world, mitsuba_mesh, mitsuba_scene

    mesh = data.mesh
    n = mesh.n_vertices
    h, w = options.env_height, 2 * options.env_height
    # The generator's cameras (fov, principal point, COLMAP -> Mitsuba frame), reused as is.
    sensors = []
    for photo in data.train:
        probe = mitsuba_scene(
            mesh,
            np.full((n, 3), 0.5),
            np.zeros((n, 0)),
            [],
            np.ones((4, 8, 3), np.float32),
            photo.view,
            spp=options.spp,
        )
        sensors.append(probe.sensors()[0])
    shape = mitsuba_mesh(
        mesh,
        {"type": "diffuse", "reflectance": {"type": "mesh_attribute", "name": "vertex_color"}},
    )
    shape.add_attribute("vertex_color", 3, [0.5] * (3 * n))
    scene_dict: dict[str, Any] = {
        "type": "scene",
        "integrator": {"type": "prb", "max_depth": 2, "hide_emitters": True},
        "object": shape,
        "light": {
            "type": "envmap",
            "bitmap": mi.Bitmap(np.ones((h, w, 3), dtype=np.float32)),
            "to_world": mi.ScalarTransform4f(mitsuba_envmap_to_world()),
        },
    }
    for k, sensor in enumerate(sensors):
        scene_dict[f"sensor{k}"] = sensor
    scene = mi.load_dict(scene_dict)
    params = mi.traverse(scene)
    index = mi.UInt32(_padded_index(h, w))
    targets = [mi.TensorXf(p.pixels.astype(np.float32)) for p in data.train]
    weights = []
    for p in data.train:
        # The mask less its border pixels, which mix in the background the render does not hold.
        inner = cv2.erode(p.mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        m = np.repeat(inner[..., None], 3, axis=2).astype(np.float32)
        weights.append(mi.TensorXf(m / max(float(inner.sum()), 1.0)))

    opt = mi.ad.Adam(lr=options.lr_light, mask_updates=True)
    opt["albedo"] = mi.Float(np.full(3 * n, 0.5, dtype=np.float32))
    for k, p in enumerate(data.train):
        # Constant map that makes albedo 0.5 match the photo's mean (unshadowed) radiance.
        level = np.maximum(p.pixels[p.mask].mean(axis=0) / 0.5, 1e-4)
        opt[f"env{k}"] = mi.Float(np.tile(np.log(level), h * w).astype(np.float32))
    opt.set_learning_rate(albedo=options.lr_albedo)
    rng = np.random.default_rng(options.seed)
    setup_s = time.perf_counter() - t_start
    clock = setup_s
    curve: list[dict[str, Any]] = []
    next_eval = 1.0
    step = 0
    epoch = 0
    losses: list[float] = []

    def score(epoch: int, loss: float) -> None:
        albedo = np.asarray(opt["albedo"], dtype=np.float64).reshape(n, 3)
        rows = held_out.score(albedo)
        values = [r["psnr_h"] for r in rows]
        curve.append(
            {
                "epoch": epoch,
                "seconds": clock,
                "loss": loss,
                "psnr_h": float(np.median(values)),
                "psnr_h_mean": float(np.mean(values)),
                "psnr_h_views": values,
                "psnr_h_fm": (
                    float(np.median(forward_model.score(albedo))) if forward_model else math.nan
                ),
            }
        )
        if len(curve) % log_every == 0:
            print(
                f"adam epoch {epoch}: {clock:.1f} s, loss {loss:.3g}, relit PSNR-H "
                f"{curve[-1]['psnr_h']:.2f} dB",
                flush=True,
            )

    while epoch < options.max_epochs and clock < options.budget_s:
        t0 = time.perf_counter()
        opt.set_learning_rate(options.lr_light * options.lr_decay**epoch)
        opt.set_learning_rate(albedo=options.lr_albedo * options.lr_decay**epoch)
        losses = []
        for k in rng.permutation(len(data.train)):
            params["object.vertex_color"] = opt["albedo"]
            radiance = dr.exp(opt[f"env{k}"])
            params["light.data"] = mi.TensorXf(dr.gather(mi.Float, radiance, index), (h, w + 2, 3))
            params.update()
            image = mi.render(scene, params, sensor=int(k), spp=options.spp, seed=mi.UInt32(step))
            loss = dr.sum(dr.square(image - targets[k]) * weights[k], axis=None)
            dr.backward(loss)
            opt.step()
            opt["albedo"] = dr.clip(opt["albedo"], 1e-3, 1.0)
            # exp(+-20): far beyond any texel of an exposure-normalised photo's light
            opt[f"env{k}"] = dr.clip(opt[f"env{k}"], -20.0, 20.0)
            losses.append(float(np.asarray(loss).ravel()[0]))
            step += 1
        epoch += 1
        clock += time.perf_counter() - t0
        if epoch >= next_eval or clock >= options.budget_s or epoch == options.max_epochs:
            score(epoch, float(np.mean(losses)))
            next_eval = max(next_eval * options.eval_growth, epoch + 1)
    if not curve or curve[-1]["epoch"] != epoch:
        score(epoch, float(np.mean(losses)) if losses else math.nan)
    return {
        "curve": curve,
        "albedo": np.asarray(opt["albedo"], dtype=np.float64).reshape(n, 3),
        "setup_s": setup_s,
        "epochs": epoch,
        "steps": step,
        "seconds_per_epoch": (clock - setup_s) / max(epoch, 1),
    }


class ForwardModelScorer:
    """Scores an albedo as the ``evaluate`` rule scores our model: our forward model
    (:func:`relight.render.render_image`, visibility at the workflow's resolution) renders the
    held-out views under their true lights, :func:`relight.evaluation.relit_metrics` compares."""

    def __init__(self, base: Path, data: SceneData) -> None:
        from relight.mesh import load_mesh
        from relight.model import RelightModel
        from relight.raycast import RayCaster
        from relight.visibility import Visibility

        self.basis = RelightModel.load(base / "relight" / "model.npz").basis
        self.mesh = load_mesh(base / "geometry" / "mesh.ply")
        self.vis = Visibility.load(base / "visibility" / "visibility.npz")
        if self.mesh.n_vertices != data.mesh.n_vertices:
            raise ValueError(
                f"geometry/mesh.ply has {self.mesh.n_vertices} vertices but the synthetic mesh "
                f"{data.mesh.n_vertices}"
            )
        self.caster = RayCaster(self.mesh.vertices, self.mesh.faces)
        self.data = data

    def score(self, albedo: np.ndarray) -> list[float]:
        """Held-out relit PSNR-H per test photo of a Lambertian albedo (V, 3)."""
        from relight.evaluation import relit_metrics
        from relight.render import render_image

        weights = np.zeros((self.mesh.n_vertices, len(self.basis.lobes), 3))
        weights[:, 0] = albedo
        out = []
        for photo in self.data.test:
            image, coverage, _ = render_image(
                self.mesh,
                photo.view,
                weights,
                self.basis,
                envmap=photo.envmap,
                visibility=self.vis,
                resolution=self.vis.resolution,
                caster=self.caster,
            )
            out.append(relit_metrics(image, coverage, photo.pixels, photo.mask)["psnr_h"])
        return out


# --------------------------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------------------------


def time_to_reach(
    curve: Sequence[tuple[float, float]], level: float, interpolate: bool = False
) -> float | None:
    """First time at which a (seconds, PSNR) curve, sampled as given, reaches ``level``.

    The curve is scored at a few epochs only, so the first scored point at or above ``level``
    is up to one scoring interval late. With ``interpolate`` the crossing is placed by linear
    interpolation between that point and the one before it (the estimate the report quotes
    beside the sampled time).
    """
    previous: tuple[float, float] | None = None
    for seconds, value in sorted(curve):
        if value >= level:
            if not interpolate or previous is None or value <= previous[1]:
                return seconds
            t0, v0 = previous
            return t0 + (seconds - t0) * (level - v0) / (value - v0)
        previous = (seconds, value)
    return None


def plot_curves(
    path: Path,
    series: Sequence[tuple[str, Sequence[tuple[float, float]], tuple[int, int, int]]],
    levels: Sequence[tuple[str, float, tuple[int, int, int]]],
    title: str,
) -> None:
    """Relit PSNR-H against seconds (log x) as a PNG, drawn with PIL.

    ``series``: (label, points, colour) drawn as lines with markers; ``levels``: (label,
    PSNR, colour) drawn as dashed horizontal lines (ceilings, targets).
    """
    from PIL import Image, ImageDraw, ImageFont

    width, height = 960, 600
    left, right, top, bottom = 80, 280, 70, 70
    img = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(img)
    try:
        font = ImageFont.load_default(size=14)
    except TypeError:  # Pillow < 10.1
        font = ImageFont.load_default()
    xs = [x for _, pts, _ in series for x, _ in pts if x > 0]
    ys = [y for _, pts, _ in series for _, y in pts if math.isfinite(y)]
    ys += [v for _, v, _ in levels if math.isfinite(v)]
    x0 = 10 ** math.floor(math.log10(min(xs)))
    x1 = 10 ** math.ceil(math.log10(max(xs)))
    y0, y1 = math.floor(min(ys) / 2) * 2, math.ceil(max(ys) / 2) * 2 + 1

    def to_px(x: float, y: float) -> tuple[float, float]:
        u = (math.log10(x) - math.log10(x0)) / (math.log10(x1) - math.log10(x0))
        v = (y - y0) / (y1 - y0)
        return left + u * (width - left - right), height - bottom - v * (height - top - bottom)

    # grid and axes
    decade = x0
    while decade <= x1 * 1.0001:
        for m in range(1, 10):
            x = decade * m
            if x > x1 * 1.0001:
                break
            px, _ = to_px(x, y0)
            draw.line([(px, top), (px, height - bottom)], fill=(225, 225, 225) if m > 1 else "grey")
            if m == 1:
                draw.text((px - 12, height - bottom + 6), f"{x:g}", fill="black", font=font)
        decade *= 10
    for y in range(int(y0), int(y1) + 1, 2):
        _, py = to_px(x0, y)
        draw.line([(left, py), (width - right, py)], fill=(225, 225, 225))
        draw.text((left - 30, py - 8), f"{y}", fill="black", font=font)
    draw.rectangle([left, top, width - right, height - bottom], outline="black")
    draw.text(
        ((width - right + left) / 2 - 120, height - 30),
        "wall seconds (log)",
        fill="black",
        font=font,
    )
    draw.text(
        (10, top - 30),
        "held-out relit PSNR-H (dB, median of the test views)",
        fill="black",
        font=font,
    )
    draw.text((10, 10), title, fill="black", font=font)
    legend_y = top
    for label, value, colour in levels:
        _, py = to_px(x0, value)
        for a in range(left, width - right, 12):
            draw.line([(a, py), (min(a + 6, width - right), py)], fill=colour, width=1)
        draw.line(
            [(width - right + 10, legend_y + 8), (width - right + 30, legend_y + 8)], fill=colour
        )
        draw.text((width - right + 36, legend_y), label, fill="black", font=font)
        legend_y += 22
    for label, pts, colour in series:
        pix = [to_px(x, y) for x, y in sorted(pts) if x > 0 and math.isfinite(y)]
        if len(pix) > 1:
            draw.line(pix, fill=colour, width=2)
        for px, py in pix:
            draw.ellipse([px - 3, py - 3, px + 3, py + 3], fill=colour)
        draw.line(
            [(width - right + 10, legend_y + 8), (width - right + 30, legend_y + 8)],
            fill=colour,
            width=3,
        )
        draw.text((width - right + 36, legend_y), label, fill="black", font=font)
        legend_y += 22
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path)


def _machine() -> str:
    uname = " ".join(platform.uname())
    load = os.getloadavg()
    return (
        f"`{uname}`, {os.cpu_count()} CPUs (nproc), load average "
        f"{load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} (1 / 5 / 15 min)"
    )


def _fmt_time(t: float | None, budget: float) -> str:
    return f"{t:.0f} s" if t is not None else f"not reached within {budget:.0f} s"


def report(
    scene: Path,
    ours: list[dict[str, Any]],
    adam: dict[str, Any],
    extras: dict[str, Any],
    options: AdamOptions,
    load_before: str,
    ours_reused: bool = False,
) -> str:
    """The Markdown report of one run."""
    ours_curve = [(r["seconds"], r["psnr_h"]) for r in ours]
    adam_curves = {
        "Mitsuba-scored": [(c["seconds"], c["psnr_h"]) for c in adam["curve"]],
        "scored by our forward model": [(c["seconds"], c["psnr_h_fm"]) for c in adam["curve"]],
    }
    final = max(ours, key=lambda r: r["max_iterations"])
    best_adam = max(c["psnr_h"] for c in adam["curve"])
    best_adam_fm = max(c["psnr_h_fm"] for c in adam["curve"])
    best_ours = max(r["psnr_h"] for r in ours)
    budget = adam["curve"][-1]["seconds"]
    targets = [
        ("ours at convergence", final["psnr_h"]),
        ("best level both reach", min(best_ours, max(best_adam, best_adam_fm))),
        ("ours after 1 iteration", min(ours, key=lambda r: r["max_iterations"])["psnr_h"]),
    ]
    lines = [
        f"## Ours vs a Mitsuba 3 differentiable-rendering baseline ({time.strftime('%Y-%m-%d')})",
        "",
        f"Scene `{scene.name}` ({extras['n_vertices']} vertices, {extras['n_photos']} photos "
        f"{extras['size']}, {extras['n_test']} held-out photos). Machine: {_machine()}; before "
        f"the run: {load_before}. "
        + (
            "Our runs were reused from an earlier run in the same workdir (--skip-ours): the "
            "two were not measured side by side."
            if ours_reused
            else "Both in one run of `bench/mitsuba_baseline.py`."
        ),
        "",
        "Baseline: Mitsuba "
        f"{extras['mitsuba']} `llvm_ad_rgb`, prb max_depth 2, diffuse BSDF on per-vertex "
        f"`vertex_color`, one {options.env_height}x{2 * options.env_height} log-radiance map per "
        f"photo, Adam (lr light {options.lr_light}, albedo {options.lr_albedo}, both x "
        f"{options.lr_decay} per epoch, mask_updates), "
        f"one photo per step at {options.spp} spp, {adam['epochs']} epochs "
        f"({adam['seconds_per_epoch']:.1f} s per epoch, setup {adam['setup_s']:.1f} s), "
        f"budget {options.budget_s:.0f} s; held-out renders at {options.eval_spp} spp, "
        "not timed. Its albedo is scored twice: rendered by Mitsuba (its own renderer) and by "
        "our forward model (as ours is).",
        "",
        "### Time to reach a held-out relit PSNR-H",
        "",
        "Adam's time is its first scored epoch at or above the level; in brackets, the crossing "
        "interpolated linearly between that epoch and the one scored before it.",
        "",
        "| target | level (dB) | ours | Adam, Mitsuba-scored | ratio | Adam, scored by our "
        "forward model | ratio |",
        "|---|---|---|---|---|---|---|",
    ]
    for label, level in targets:
        t_ours = time_to_reach(ours_curve, level - 1e-9)
        row = f"| {label} | {level:.2f} | {_fmt_time(t_ours, final['seconds'])} "
        for curve in adam_curves.values():
            t_adam = time_to_reach(curve, level - 1e-9)
            t_interp = time_to_reach(curve, level - 1e-9, interpolate=True)
            if t_ours is not None and t_adam is not None and t_interp is not None:
                ratio = f"{t_adam / t_ours:.1f}x ({t_interp / t_ours:.1f}x)"
            elif t_ours is not None:
                ratio = f"> {budget / t_ours:.1f}x"
            else:
                ratio = "-"
            cell = _fmt_time(t_adam, budget)
            if t_interp is not None and t_adam is not None:
                cell += f" ({t_interp:.0f} s)"
            row += f"| {cell} | {ratio} "
        lines.append(row + "|")
    lines += [
        "",
        "### At the end",
        "",
        "| | relit PSNR-H median (mean) | albedo PSNR | seconds | ceiling: true albedo, same "
        "renderer |",
        "|---|---|---|---|---|",
        f"| ours ({final['iterations']} iterations) | {final['psnr_h']:.2f} "
        f"({final['psnr_h_mean']:.2f}) | {final['albedo_psnr']:.2f} | {final['seconds']:.0f} "
        f"(relight {final['relight_s']:.0f}) | {final['truth_psnr_h']:.2f} (our forward model) |",
        f"| Mitsuba + Adam (best; through our forward model) | {best_adam:.2f}; "
        f"{best_adam_fm:.2f} | | | |",
        f"| Mitsuba + Adam (last, epoch {adam['epochs']}) | {adam['curve'][-1]['psnr_h']:.2f} "
        f"({adam['curve'][-1]['psnr_h_mean']:.2f}) | {extras['adam_albedo_psnr']:.2f} "
        f"| {budget:.0f} | {extras['mitsuba_ceiling']:.2f} (Mitsuba, {options.eval_spp} spp) |",
        f"| Mitsuba + Adam's albedo through our forward model | "
        f"{extras['adam_ours_renderer']:.2f} | | | {final['truth_psnr_h']:.2f} |",
        "",
        "Albedo PSNR: `relight.evaluation.albedo_psnr` (per-channel scale) over the "
        f"{extras['n_observed']} vertices our model observed.",
        "",
        "### Curves",
        "",
        "| ours: max_iterations | iterations | seconds (stages before the fit, wall + relight) | "
        "relit PSNR-H median | albedo PSNR |",
        "|---|---|---|---|---|",
    ]
    for r in ours:
        lines.append(
            f"| {r['max_iterations']} | {r['iterations']} | {r['seconds']:.1f} "
            f"({r['pre_s']:.1f} + {r['relight_s']:.1f}) | {r['psnr_h']:.2f} "
            f"| {r['albedo_psnr']:.2f} |"
        )
    lines += [
        "",
        "| Adam epoch | seconds | loss | relit PSNR-H median: Mitsuba; our forward model |",
        "|---|---|---|---|",
    ]
    for c in adam["curve"]:
        lines.append(
            f"| {c['epoch']} | {c['seconds']:.1f} | {c['loss']:.4g} | {c['psnr_h']:.2f}; "
            f"{c['psnr_h_fm']:.2f} |"
        )
    stages = final["stages"]
    lines += [
        "",
        f"Our stages before the fit: {final['pre_s']:.1f} s wall (Snakemake, 2 cores); "
        f"{final['pre_jobs_s']:.1f} s summed over their jobs. Per rule (s, summed over jobs): "
        + ", ".join(f"{r} {stages[r]:.1f}" for r in (*PRE_RELIGHT_RULES, "relight")),
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/baseline/run"))
    parser.add_argument("--scene", type=Path, default=DEFAULT_SCENE)
    parser.add_argument(
        "--iterations",
        type=int,
        nargs="+",
        default=[1, 2, 3, 5, 10],
        help="inverse.max_iterations of our runs (the largest is 'ours at convergence')",
    )
    parser.add_argument("--skip-ours", action="store_true", help="reuse the workdir's last runs")
    defaults = AdamOptions()
    parser.add_argument("--adam-budget", type=float, default=defaults.budget_s)
    parser.add_argument("--max-epochs", type=int, default=defaults.max_epochs)
    parser.add_argument("--spp", type=int, default=defaults.spp)
    parser.add_argument("--env-height", type=int, default=defaults.env_height)
    parser.add_argument("--lr-light", type=float, default=defaults.lr_light)
    parser.add_argument("--lr-albedo", type=float, default=defaults.lr_albedo)
    parser.add_argument("--lr-decay", type=float, default=defaults.lr_decay)
    parser.add_argument("--eval-spp", type=int, default=defaults.eval_spp)
    parser.add_argument("--notes", type=Path, default=Path("/tmp/notes/baseline.md"))
    parser.add_argument(
        "--figure", type=Path, default=ROOT / "docs" / "img" / "baseline_time_error.png"
    )
    args = parser.parse_args()
    options = AdamOptions(
        budget_s=args.adam_budget,
        max_epochs=args.max_epochs,
        spp=args.spp,
        env_height=args.env_height,
        lr_light=args.lr_light,
        lr_albedo=args.lr_albedo,
        lr_decay=args.lr_decay,
        eval_spp=args.eval_spp,
    )
    for name in ("spp", "env_height", "eval_spp", "max_epochs"):
        if getattr(options, name) < 1:
            raise ValueError(
                f"--{name.replace('_', '-')}={getattr(options, name)} but expected >= 1"
            )
    scene = args.scene.resolve()
    if not scene.is_file():
        raise ValueError(f"--scene {scene} is not a file")
    args.workdir.mkdir(parents=True, exist_ok=True)
    load_before = "load average {:.2f} / {:.2f} / {:.2f}".format(*os.getloadavg())
    base = args.workdir / "results" / scene.stem
    ours_json = args.workdir / "ours.json"
    iterations = sorted(set(args.iterations))
    if args.skip_ours:
        ours = json.loads(ours_json.read_text())
    else:
        ours = run_ours(args.workdir, scene, iterations)
        ours_json.write_text(json.dumps(ours, indent=1))

    import mitsuba as mi

    from relight.evaluation import albedo_psnr
    from relight.model import RelightModel

    data = load_scene_data(base / "synthetic")
    manifest = json.loads((base / "synthetic" / "manifest.json").read_text())
    held_out = HeldOut(data, options.eval_spp, manifest["options"]["max_depth"], seed=12345)
    ceiling = float(np.median([r["psnr_h"] for r in held_out.score(data.albedo)]))
    print(f"Mitsuba ceiling (true albedo, {options.eval_spp} spp): {ceiling:.2f} dB", flush=True)
    forward_model = ForwardModelScorer(base, data)
    adam = run_adam(data, options, held_out, forward_model)
    observed = RelightModel.load(base / "relight" / "model.npz").observed
    extras = {
        "mitsuba": mi.__version__,
        "n_vertices": data.mesh.n_vertices,
        "n_photos": len(data.train),
        "size": f"{data.train[0].pixels.shape[1]}x{data.train[0].pixels.shape[0]}",
        "n_test": len(data.test),
        "n_observed": int(observed.sum()),
        "mitsuba_ceiling": ceiling,
        "adam_albedo_psnr": albedo_psnr(adam["albedo"], data.albedo, observed)["psnr"],
        "adam_ours_renderer": adam["curve"][-1]["psnr_h_fm"],
    }
    text = report(scene, ours, adam, extras, options, load_before, args.skip_ours)
    print("\n" + text)
    args.notes.parent.mkdir(parents=True, exist_ok=True)
    args.notes.write_text(text)
    (args.workdir / "adam.json").write_text(
        json.dumps(
            {k: v for k, v in adam.items() if k != "albedo"} | {"options": asdict(options)},
            indent=1,
        )
    )
    np.save(args.workdir / "adam_albedo.npy", adam["albedo"])
    final = max(ours, key=lambda r: r["max_iterations"])
    plot_curves(
        args.figure,
        [
            ("ours (workflow)", [(r["seconds"], r["psnr_h"]) for r in ours], (200, 60, 30)),
            (
                "Mitsuba 3 + Adam",
                [(c["seconds"], c["psnr_h"]) for c in adam["curve"]],
                (30, 90, 200),
            ),
            (
                "Adam, our renderer",
                [(c["seconds"], c["psnr_h_fm"]) for c in adam["curve"]],
                (40, 160, 90),
            ),
        ],
        [
            ("ours, true albedo", final["truth_psnr_h"], (240, 150, 120)),
            ("Mitsuba, true albedo", ceiling, (120, 160, 240)),
        ],
        f"{scene.stem}: held-out relit PSNR-H vs time, 2 cores, one run, "
        f"{time.strftime('%Y-%m-%d')}",
    )
    print(f"\nwrote {args.notes} and {args.figure}")


if __name__ == "__main__":
    main()
