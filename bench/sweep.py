"""Time versus error: the workflow's settings swept on synthetic scenes with ground truth.

Usage::

    python bench/sweep.py [--workdir DIR] [--quick] [--scenes NAME ...] [--cores N]
                          [--liberty RESULTS_DIR] [--img-dir DIR] [--report-only]

Runs the workflow (synthesize, ..., relight, rerender, evaluate) on the scenes of
``bench/sweep_scenes/`` (objects: the procedural sphere, the Stanford bunny, the Demosthenes bust;
materials: diffuse, glossy, specular, mixed; light: a probe per photo or one map for all) once per
sweep point. Every point is a ``--configfile`` holding whole config blocks (the defaults of
``config/config.yaml`` with the point's settings changed) in one working directory, so each scene's
photos are rendered once and Snakemake reruns only the stages below the changed setting (its
params trigger). One factor at a time is swept around the defaults, plus a small grid of map
resolution x kept coefficients where the two interact:

- ``visibility.resolution`` (8, 16, 32, 64), ``transport.keep`` (32, 64, 128, 256),
- ``transport.method`` (direct, rotation), the vertex count (the procedural sphere's
  subdivisions: ``*_sub3`` and ``*_sub5`` scenes against the 4 of the centre scene),
- ``inverse.max_iterations`` (1, 2, 4, 6, 10), and the lighting solver: ``irls`` (l1, huber,
  none), ``lighting_rows_per_texel`` (2, 4, 8, 0 = all rows), ``qp_tol`` and ``smoothness``.

For every point the script keeps ``evaluation.json`` (DESIGN.md section 6), ``relight/metrics.json``
and ``relight/rerender.json`` and the Snakemake benchmark files of every stage (wall time ``s``,
``cpu_time`` and ``max_rss``) under ``DIR/points/SCENE/POINT.json``; a point whose record exists
is not run again (delete it to rerun), so an interrupted sweep resumes. It prints Markdown tables,
writes them to ``DIR/sweep.md`` and draws ``IMG_DIR/sweep_pareto.png`` (relit PSNR-H median of the
held-out photos against the wall time of the stages after the photos, the Pareto front drawn, the
default marked) and ``IMG_DIR/sweep_albedo.png`` (albedo PSNR against the same time).

``--quick`` is the reduced design (seven scenes: the one-factor sweeps on the centre scene, the
centre and n = 16 on the others, among them the diffuse-, glossy- and specular-only spheres; 27
points, about 90 minutes on 2 shared cores). Without it the full design
runs (every scene, every factor, the grid; 144 points, many hours).

``--liberty RESULTS_DIR`` (e.g. ``results/liberty`` of a finished run) sweeps only the inverse
side (``inverse.max_iterations``, ``lighting_rows_per_texel``) on the real photo collection,
reusing its samples and transport in process, writing under ``DIR/liberty/``. There is no ground
truth, so the error is the re-render RMSE (sRGB) of every ``--liberty-stride``-th photo. Nothing
is written under RESULTS_DIR.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import platform
import subprocess
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / "bench" / "sweep_scenes"
SNAKEMAKE = Path(sys.executable).with_name("snakemake")
DEFAULT_IMG_DIR = ROOT / "docs" / "img"

# Stages of the model, after the photos exist (the Pareto front's time); rerender and evaluate
# are measured on top, synthesize (the photos) never counts.
MODEL_STAGES = (
    "inventory",
    "geometry_given",
    "linearise",
    "visibility",
    "samples",
    "transport",
    "relight",
)
OUTPUT_STAGES = ("rerender", "evaluate")


@dataclass(kw_only=True)
class Point:
    """One sweep point: a scene and the config settings that differ from the defaults.

    Attributes
    ----------
    scene : str
        Stem of a scene file in ``bench/sweep_scenes/``.
    factor : str
        What the point varies (``"default"`` for the centre point).
    label : str
        Short name of the setting, e.g. ``"n=16"``.
    settings : dict of str to dict
        Config block name to the keys changed in it.
    family : str
        Scene the point is compared against (the vertex-count scenes belong to their centre
        scene's family).
    """

    scene: str
    factor: str
    label: str
    settings: dict[str, dict[str, Any]] = field(default_factory=dict)
    family: str = ""

    def __post_init__(self) -> None:
        self.family = self.family or self.scene

    @property
    def key(self) -> str:
        """File-name-safe identifier of the point within its scene."""
        if self.factor == "default":
            return "default"
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in self.label)
        return f"{self.factor}__{safe}"

    @property
    def is_default(self) -> bool:
        return self.factor == "default"


# --------------------------------------------------------------------------------------------
# The design
# --------------------------------------------------------------------------------------------

CENTRE = "sphere_mixed_probes"
VERTEX_SCENES = {"sphere_mixed_probes_sub3": 642, CENTRE: 2562, "sphere_mixed_probes_sub5": 10242}


def _settings(base: dict[str, dict[str, Any]], block: str, key: str, value: Any) -> dict:
    """``base`` with ``block.key`` set to ``value`` (a new dict)."""
    out = copy.deepcopy(base)
    out.setdefault(block, {})[key] = value
    return out


LEVELS: dict[str, tuple[str, str, list[Any], str]] = {
    # factor: (block, key, values, label format)
    "max_iterations": ("inverse", "max_iterations", [1, 2, 4, 6, 10], "iterations={}"),
    "irls": ("inverse", "irls", ["l1", "huber", "none"], "irls={}"),
    "rows_per_texel": ("inverse", "lighting_rows_per_texel", [2, 4, 8, 0], "rows/texel={}"),
    "qp_tol": ("inverse", "qp_tol", [1.0e-8, 1.0e-10, 1.0e-12], "qp_tol={:.0e}"),
    "smoothness": ("inverse", "smoothness", [1.0e-4, 1.0e-3, 1.0e-2], "smoothness={:.0e}"),
    "keep": ("transport", "keep", [32, 64, 128, 256], "K={}"),
    "method": ("transport", "method", ["direct", "rotation"], "transport={}"),
    "resolution": ("visibility", "resolution", [8, 16, 32, 64], "n={}"),
}


def _centre(defaults: dict[str, Any], base: dict[str, dict[str, Any]]) -> dict[str, Any]:
    out = copy.deepcopy(defaults)
    for block, values in base.items():
        out[block].update(values)
    return out


def _one_factor(
    scene: str,
    factors: Iterable[str],
    defaults: dict[str, Any],
    base: dict[str, dict[str, Any]],
    only: Sequence[str] | None = None,
) -> list[Point]:
    """One-factor-at-a-time points of ``scene`` around ``defaults`` changed by ``base``.

    The centre point (``defaults`` + ``base``) comes first; ``only`` keeps just the points of
    these labels (and the centre).
    """
    centre = _centre(defaults, base)
    points = [Point(scene=scene, factor="default", label="centre", settings=copy.deepcopy(base))]
    for factor in factors:
        block, key, values, fmt = LEVELS[factor]
        for value in values:
            settings = _settings(base, block, key, value)
            label = fmt.format(value)
            if factor == "resolution" and value * value < centre["transport"]["keep"]:
                # K cannot exceed the n^2 coefficients of a row: keep them all
                settings = _settings(settings, "transport", "keep", value * value)
                label += f",K={value * value}"
            if base and _centre(defaults, settings) == defaults:
                label += " (config defaults)"
            if centre[block][key] == value or (only is not None and label not in only):
                continue
            points.append(
                Point(
                    scene=scene,
                    factor=factor,
                    label=label,
                    settings=settings,
                )
            )
    return points


def _grid(
    scene: str,
    resolutions: Sequence[int],
    keeps: Sequence[int],
    defaults: dict[str, Any],
    base: dict[str, dict[str, Any]],
) -> list[Point]:
    """Resolution x K points off both axes (the axes are the one-factor sweeps)."""
    centre = _centre(defaults, base)
    n0, k0 = centre["visibility"]["resolution"], centre["transport"]["keep"]
    return [
        Point(
            scene=scene,
            factor="n x K",
            label=f"n={n},K={k}",
            settings=_settings(
                _settings(base, "visibility", "resolution", n), "transport", "keep", k
            ),
        )
        for n in resolutions
        for k in keeps
        if n != n0 and k != k0
    ]


def _vertex_points(scenes: Iterable[str], base: dict[str, dict[str, Any]]) -> list[Point]:
    return [
        Point(
            scene=s,
            factor="vertices",
            label=f"{VERTEX_SCENES[s]} vertices",
            settings=copy.deepcopy(base),
            family=CENTRE,
        )
        for s in scenes
        if s != CENTRE
    ]


# The quick design's centre: the config defaults with 4 outer iterations instead of 10 (the
# iteration sweep shows what the other 6 buy), so that it fits in about 70 minutes on 2 cores.
QUICK_BASE: dict[str, dict[str, Any]] = {"inverse": {"max_iterations": 4}}


def design(quick: bool, defaults: dict[str, Any]) -> list[Point]:
    """The sweep points, in run order: per scene the inverse side first, the visibility last.

    Ordering the points of a scene by the deepest stage they change keeps the reruns short:
    an inverse-only point reruns relight, rerender and evaluate; a transport point also the
    transport; a resolution point also the visibility (and what reads it). The full design's
    centre is the config defaults; the quick design's is :data:`QUICK_BASE`.
    """
    inverse_side = ["max_iterations", "irls", "rows_per_texel", "qp_tol", "smoothness"]
    transport_side = ["keep", "method"]
    if quick:
        base = QUICK_BASE
        points = _one_factor(
            CENTRE,
            ["max_iterations", "irls", "rows_per_texel", *transport_side, "resolution"],
            defaults,
            base,
            only=[
                "iterations=1",
                "iterations=2",
                "iterations=6",
                "iterations=10 (config defaults)",
                "irls=huber",
                "irls=none",
                "rows/texel=2",
                "K=32",
                "K=256",
                "transport=rotation",
                "n=8,K=64",
                "n=16",
            ],
        )
        # The config defaults first: a workdir that ran them already reruns nothing.
        points.sort(key=lambda p: "config defaults" not in p.label)
        # The two cheap winners together: the coarser map pays for the default iterations.
        points.append(
            Point(
                scene=CENTRE,
                factor="n x iterations",
                label="n=16,iterations=10",
                settings={"visibility": {"resolution": 16}, "inverse": {"max_iterations": 10}},
            )
        )
        points += _vertex_points(["sphere_mixed_probes_sub3"], base)
        for scene in (
            "sphere_mixed_same",
            "bust_mixed_probes",
            "bunny_mixed_probes",
            "sphere_diffuse_probes",
            "sphere_glossy_probes",
            "sphere_specular_probes",
        ):
            points += _one_factor(scene, ["resolution"], defaults, base, only=["n=16"])
        return points
    base = {}
    points = _one_factor(CENTRE, [*inverse_side, *transport_side, "resolution"], defaults, base)
    points += _grid(CENTRE, [8, 16, 32, 64], [32, 64, 128, 256], defaults, base)
    points += _vertex_points(VERTEX_SCENES, base)
    others = sorted(p.stem for p in SCENES.glob("*.yaml") if p.stem not in VERTEX_SCENES)
    for scene in others:
        points += _one_factor(
            scene, ["max_iterations", "irls", "keep", "method", "resolution"], defaults, base
        )
    return points


# --------------------------------------------------------------------------------------------
# Running a point
# --------------------------------------------------------------------------------------------


def _read_tsv(path: Path) -> dict[str, float]:
    lines = path.read_text().splitlines()
    if len(lines) < 2:
        return {}
    out = {}
    for name, value in zip(lines[0].split("\t"), lines[1].split("\t"), strict=False):
        try:
            out[name] = float(value)
        except ValueError:
            continue
    return out


def stage_costs(base: Path) -> dict[str, dict[str, float]]:
    """Wall time, CPU time and peak RSS per stage from ``base/benchmarks``.

    Per-photo stages (a folder of TSV files) sum their seconds and take the largest RSS.

    Returns
    -------
    dict
        Stage name to ``{"s", "cpu_s", "max_rss_mib", "jobs", "mtime"}``.
    """
    out: dict[str, dict[str, float]] = {}
    for tsv in sorted((base / "benchmarks").rglob("*.tsv")):
        rule = tsv.parent.name if tsv.parent.name != "benchmarks" else tsv.stem
        row = _read_tsv(tsv)
        if not row:
            continue
        entry = out.setdefault(
            rule, {"s": 0.0, "cpu_s": 0.0, "max_rss_mib": 0.0, "jobs": 0, "mtime": 0.0}
        )
        entry["s"] += row.get("s", math.nan)
        entry["cpu_s"] += row.get("cpu_time", math.nan)
        entry["max_rss_mib"] = max(entry["max_rss_mib"], row.get("max_rss", math.nan))
        entry["jobs"] += 1
        entry["mtime"] = max(entry["mtime"], tsv.stat().st_mtime)
    return out


def _merged_config(defaults: dict[str, Any], settings: dict[str, dict[str, Any]]) -> dict:
    """Whole config blocks for ``--configfile``: a nested key replaces its block's defaults."""
    out = {}
    for block, values in settings.items():
        merged = copy.deepcopy(defaults[block])
        merged.update(values)
        out[block] = merged
    # Every swept block is written whole, also at its default, so that going back to the
    # default is a params change Snakemake sees whatever was run before.
    for block in ("visibility", "transport", "inverse"):
        out.setdefault(block, copy.deepcopy(defaults[block]))
    return out


def run_point(
    point: Point, workdir: Path, defaults: dict[str, Any], cores: int, log_dir: Path
) -> dict[str, Any]:
    """Run the workflow for one point and gather its measures (see the module docstring)."""
    scene_file = SCENES / f"{point.scene}.yaml"
    if not scene_file.is_file():
        raise ValueError(f"{scene_file} does not exist; scenes are in {SCENES}")
    cfg = workdir / "configs" / point.scene / f"{point.key}.yaml"
    cfg.parent.mkdir(parents=True, exist_ok=True)
    cfg.write_text(yaml.safe_dump(_merged_config(defaults, point.settings), sort_keys=True))
    base = workdir / "results" / point.scene
    targets = [
        f"results/{point.scene}/evaluation/evaluation.json",
        f"results/{point.scene}/relight/rerender.json",
    ]
    cmd = [
        str(SNAKEMAKE),
        "-s",
        str(ROOT / "Snakefile"),
        "-d",
        str(workdir),
        "--cores",
        str(cores),
        "--rerun-incomplete",
        *targets,
        # Only the swept settings (and what they change) rerun stages: an edit to a stage
        # script elsewhere in the tree must not rerun the photos' stages between points.
        # (Both options take every word up to the next option: targets go before them.)
        "--rerun-triggers",
        "mtime",
        "params",
        "input",
        "--configfile",
        str(cfg),
        "--config",
        f"scene={scene_file}",
    ]
    log_file = log_dir / point.scene / f"{point.key}.log"
    log_file.parent.mkdir(parents=True, exist_ok=True)
    load_before = os.getloadavg()
    start = time.time()
    with log_file.open("w") as fh:
        proc = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, text=True, check=False)
    wall = time.time() - start
    if proc.returncode != 0:
        raise RuntimeError(f"{point.scene} {point.label}: snakemake failed, see {log_file}")
    stages = stage_costs(base)
    rerun = sorted(name for name, c in stages.items() if c["mtime"] >= start - 1)
    evaluation = json.loads((base / "evaluation" / "evaluation.json").read_text())
    metrics = json.loads((base / "relight" / "metrics.json").read_text())
    rerender = json.loads((base / "relight" / "rerender.json").read_text())
    return {
        "scene": point.scene,
        "family": point.family,
        "factor": point.factor,
        "label": point.label,
        "settings": point.settings,
        "is_default": point.is_default,
        "stages": stages,
        "rerun": rerun,
        "snakemake_wall_s": wall,
        "load_before": load_before,
        "load_after": os.getloadavg(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "config": yaml.safe_load(cfg.read_text()),
        "code": code_state(),
        "evaluation": {k: evaluation[k] for k in ("relit", "albedo", "light", "n_vertices")},
        "metrics": {
            k: metrics.get(k)
            for k in ("rmse_mean", "iterations", "converged", "n_samples", "n_vertices")
        },
        "rerender": {k: v for k, v in rerender.items() if k != "photos"},
    }


# --------------------------------------------------------------------------------------------
# Liberty: the inverse side on the real photo collection, in process
# --------------------------------------------------------------------------------------------


def _liberty_points(defaults: dict[str, Any]) -> list[Point]:
    points = [Point(scene="liberty", factor="default", label="default")]
    levels = (
        ("max_iterations", "max_iterations", "iterations={}", (1, 2, 4, 6)),
        ("rows_per_texel", "lighting_rows_per_texel", "rows/texel={}", (4, 2)),
    )
    for factor, key, label, values in levels:
        for value in values:
            if value != defaults["inverse"][key]:
                points.append(
                    Point(
                        scene="liberty",
                        factor=factor,
                        label=label.format(value),
                        settings={"inverse": {key: value}},
                    )
                )
    return points


def _liberty_worker(spec_path: Path) -> None:
    """Fit and re-render one Liberty point (run in a child process so its RSS is its own)."""
    from dataclasses import replace

    from relight.inverse import options_from_config, run_relight
    from relight.model import basis_from_config
    from relight.rerender import rerender_photo

    spec = json.loads(spec_path.read_text())
    res, out = Path(spec["results"]), Path(spec["out"])
    out.mkdir(parents=True, exist_ok=True)
    reflectance = spec["reflectance"]
    t0 = time.perf_counter()
    run_relight(
        mesh=spec["mesh"],
        samples=res / "samples" / "samples.npz",
        transport=res / "transport" / "transport.npz",
        basis=basis_from_config(reflectance, spec["base_dir"]),
        options=replace(
            options_from_config(spec["inverse"], reflectance["n_materials"]), threads=2
        ),
        model_out=out / "model.npz",
        materials_out=out / "materials.ply",
        metrics_out=out / "metrics.json",
    )
    relight_s = time.perf_counter() - t0
    rmse = []
    for stem in spec["photos"]:
        rerender_photo(
            model=out / "model.npz",
            mesh=spec["mesh"],
            cameras=spec["cameras"],
            visibility=res / "visibility" / "visibility.npz",
            image=res / "images" / f"{stem}.exr",
            mask=res / "images" / f"{stem}.mask.png",
            photo=stem,
            figure_out=out / "rerender" / f"{stem}.png",
            render_out=out / "rerender" / f"{stem}.exr",
            metrics_out=out / "rerender" / f"{stem}.json",
        )
        rmse.append(json.loads((out / "rerender" / f"{stem}.json").read_text()))
    (out / "worker.json").write_text(
        json.dumps({"relight_s": relight_s, "rerender": rmse}, indent=1) + "\n"
    )


def run_liberty_point(
    point: Point, results: Path, workdir: Path, defaults: dict[str, Any], stride: int
) -> dict[str, Any]:
    """One Liberty point: relight from RESULTS_DIR's samples and transport, re-render a subset."""
    from relight.scene import load_scene, resolve_scene

    with (ROOT / "workflow" / "schemas" / "scene.schema.yaml").open() as fh:
        schema = yaml.safe_load(fh)
    scene = load_scene(resolve_scene("liberty", ROOT / "config" / "scenes"), schema)
    reconstructed = (results / "mesh" / "mesh.ply").is_file()
    geometry = results / ("mesh" if reconstructed else "geometry")
    cameras = results / ("sfm" if reconstructed else "geometry") / "cameras"
    stems = sorted(p.name[: -len(".mask.png")] for p in (results / "images").glob("*.mask.png"))
    if not stems:
        raise ValueError(f"{results}/images holds no linearised photos; expected a finished run")
    out = workdir / "liberty" / point.key
    spec = {
        "results": str(results),
        "out": str(out),
        "mesh": str(geometry / "mesh.ply"),
        "cameras": str(cameras),
        "reflectance": dict(scene.data["reflectance"]),
        "base_dir": str(scene.path.parent),
        "inverse": _merged_config(defaults, point.settings)["inverse"],
        "photos": stems[::stride],
    }
    out.mkdir(parents=True, exist_ok=True)
    spec_path = out / "spec.json"
    spec_path.write_text(json.dumps(spec, indent=1) + "\n")
    load_before = os.getloadavg()
    start = time.time()
    proc = subprocess.Popen([sys.executable, __file__, "--liberty-worker", str(spec_path)])
    _, status, usage = os.wait4(proc.pid, 0)
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(f"liberty {point.label}: the worker failed ({status=})")
    wall = time.time() - start
    worker = json.loads((out / "worker.json").read_text())
    metrics = json.loads((out / "metrics.json").read_text())
    srgb = sorted(r["rmse_srgb"] for r in worker["rerender"])
    return {
        "scene": "liberty",
        "family": "liberty",
        "factor": point.factor,
        "label": point.label,
        "settings": point.settings,
        "is_default": point.is_default,
        "relight_s": worker["relight_s"],
        "wall_s": wall,
        "max_rss_mib": usage.ru_maxrss / 1024.0,
        "load_before": load_before,
        "load_after": os.getloadavg(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "n_rerendered": len(srgb),
        "rmse_srgb_mean": sum(srgb) / len(srgb),
        "rmse_srgb_median": srgb[len(srgb) // 2],
        "rmse_srgb_worst": srgb[-1],
        "metrics": {k: metrics.get(k) for k in ("rmse_mean", "iterations", "converged")},
    }


# --------------------------------------------------------------------------------------------
# Tables and plots
# --------------------------------------------------------------------------------------------


def model_seconds(record: dict[str, Any], key: str = "s") -> float:
    """Seconds (``key`` ``"s"`` wall, ``"cpu_s"`` CPU) of the stages after the photos."""
    return sum(record["stages"][s][key] for s in MODEL_STAGES if s in record["stages"])


def peak_rss_gib(record: dict[str, Any]) -> float:
    return max(c["max_rss_mib"] for c in record["stages"].values()) / 1024.0


def pareto(points: Sequence[tuple[float, float]]) -> list[int]:
    """Indices of the points no other point beats in both time (less) and error (higher y).

    Parameters
    ----------
    points : sequence of (time, score)
        Lower time and higher score are better.

    Returns
    -------
    list of int
        Indices on the front, by increasing time.
    """
    order = sorted(range(len(points)), key=lambda i: (points[i][0], -points[i][1]))
    front, best = [], -math.inf
    for i in order:
        if points[i][1] > best:
            front.append(i)
            best = points[i][1]
    return front


def _fmt(value: Any, digits: int = 2) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a"
    return f"{value:.{digits}f}"


def tables(records: list[dict[str, Any]]) -> str:
    """Markdown: one table per scene family, rows in design order, front members in bold."""
    lines = []
    families = list(dict.fromkeys(r["family"] for r in records))
    for family in families:
        rows = [r for r in records if r["family"] == family]
        front = set(pareto([(model_seconds(r), _relit(r)) for r in rows]))
        lines += [
            f"**{family}**" + (" (with the vertex-count scenes)" if family == CENTRE else ""),
            "",
            "| setting | model s (wall / CPU) | transport s | relight s | rerender + evaluate s "
            "| peak RSS GiB | relit PSNR-H median / worst | relit PSNR-L median / worst "
            "| truth ceiling PSNR-H | albedo PSNR | light direction median / worst deg "
            "| irradiance error median | re-render RMSE sRGB | fit RMSE | iterations |",
            "|" + "---|" * 15,
        ]
        for i, r in enumerate(rows):
            e, st = r["evaluation"], r["stages"]
            fit, truth = e["relit"]["model"], e["relit"]["truth"]
            label = r["label"] + ("" if r["scene"] == family else f" ({r['scene']})")
            if r["is_default"] and r["scene"] == family:
                label = f"{label} (the design's centre)"
            if i in front:
                label = f"**{label}**"
            out_s = sum(st[s]["s"] for s in OUTPUT_STAGES if s in st)
            lines.append(
                f"| {label} | {model_seconds(r):.0f} / {model_seconds(r, 'cpu_s'):.0f} "
                f"| {st.get('transport', {}).get('s', math.nan):.1f} "
                f"| {st.get('relight', {}).get('s', math.nan):.1f} | {out_s:.0f} "
                f"| {peak_rss_gib(r):.2f} "
                f"| {_fmt(fit['psnr_h']['median'])} / {_fmt(fit['psnr_h']['worst'])} "
                f"| {_fmt(fit['psnr_l']['median'])} / {_fmt(fit['psnr_l']['worst'])} "
                f"| {_fmt(truth['psnr_h']['median'])} | {_fmt(e['albedo']['psnr'])} "
                f"| {_fmt(e['light']['direction_error_deg']['median'], 1)} / "
                f"{_fmt(e['light']['direction_error_deg']['worst'], 1)} "
                f"| {_fmt(e['light']['irradiance_error']['median'], 3)} "
                f"| {_fmt(r['rerender'].get('rmse_srgb_mean'), 4)} "
                f"| {_fmt(r['metrics'].get('rmse_mean'), 4)} | {r['metrics'].get('iterations')} |"
            )
        xs = [model_seconds(r) for r in rows]
        for name, score in (("relit PSNR-H median", _relit), ("albedo PSNR", _albedo)):
            on = pareto([(x, score(r)) for x, r in zip(xs, rows, strict=True)])
            members = ", ".join(
                f"{rows[i]['label']} ({xs[i]:.0f} s, {score(rows[i]):.2f} dB)" for i in on
            )
            lines.append(f"- Pareto front, {name} against model wall time: {members}")
        lines.append("")
    return "\n".join(lines)


def liberty_table(records: list[dict[str, Any]]) -> str:
    lines = [
        "**liberty** (no ground truth: re-render error of every photo in the subset)",
        "",
        "| setting | relight s | peak RSS GiB | re-render RMSE sRGB mean / median / worst "
        "| photos | fit RMSE | iterations |",
        "|" + "---|" * 7,
    ]
    for r in records:
        lines.append(
            f"| {r['label']}{' (defaults)' if r['is_default'] else ''} | {r['relight_s']:.0f} "
            f"| {r['max_rss_mib'] / 1024:.2f} | {r['rmse_srgb_mean']:.4f} / "
            f"{r['rmse_srgb_median']:.4f} / {r['rmse_srgb_worst']:.4f} | {r['n_rerendered']} "
            f"| {_fmt(r['metrics'].get('rmse_mean'), 4)} | {r['metrics'].get('iterations')} |"
        )
    return "\n".join(lines) + "\n"


def _relit(record: dict[str, Any]) -> float:
    return float(record["evaluation"]["relit"]["model"]["psnr_h"]["median"])


def _albedo(record: dict[str, Any]) -> float:
    return float(record["evaluation"]["albedo"]["psnr"])


_PALETTE = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
]


def _nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    """About ``n`` round tick values covering [lo, hi]."""
    span = max(hi - lo, 1e-9)
    raw = span / n
    mag = 10 ** math.floor(math.log10(raw))
    step = min((m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw), default=10 * mag)
    first = math.ceil(lo / step) * step
    return [first + k * step for k in range(int((hi - first) / step + 1e-9) + 1)]


def _log_ticks(lo: float, hi: float) -> list[float]:
    """Round ticks of a log axis: 1, 2, 5 per decade, denser where the range is short."""
    for mantissas in ((1, 2, 5), (1, 1.5, 2, 3, 5, 7), (1, 1.2, 1.5, 2, 2.5, 3, 4, 5, 6, 7, 8, 9)):
        ticks = []
        for e in range(math.floor(math.log10(lo)), math.ceil(math.log10(hi)) + 1):
            ticks += [m * 10.0**e for m in mantissas if lo <= m * 10.0**e <= hi]
        if len(ticks) >= 4:
            break
    return ticks


def _panel(
    draw: Any,
    box: tuple[int, int, int, int],
    title: str,
    rows: list[dict[str, Any]],
    score: Any,
    ylabel: str,
    colours: dict[str, tuple[int, int, int]],
    fonts: tuple[Any, Any],
) -> None:
    """One scatter panel: log time against ``score``, the Pareto front as a grey step line."""
    font, small = fonts
    x0, y0, x1, y1 = box
    left, right, top, bottom = x0 + 62, x1 - 12, y0 + 28, y1 - 46
    xy = [(model_seconds(r), score(r)) for r in rows]
    finite = [(x, y) for x, y in xy if math.isfinite(x) and math.isfinite(y) and x > 0]
    if not finite:
        return
    xs, ys = [x for x, _ in finite], [y for _, y in finite]
    lx0, lx1 = math.log10(min(xs)) - 0.08, math.log10(max(xs)) + 0.08
    pad = max(0.05 * (max(ys) - min(ys)), 0.25)
    ylo, yhi = min(ys) - pad, max(ys) + pad

    def px(x: float) -> float:
        return left + (math.log10(x) - lx0) / (lx1 - lx0) * (right - left)

    def py(y: float) -> float:
        return bottom - (y - ylo) / (yhi - ylo) * (bottom - top)

    draw.rectangle([left, top, right, bottom], outline=(0, 0, 0))
    for t in _log_ticks(10**lx0, 10**lx1):
        draw.line([px(t), top, px(t), bottom], fill=(228, 228, 228))
        draw.text((px(t), bottom + 4), f"{t:g}", fill=(0, 0, 0), font=small, anchor="ma")
    for t in _nice_ticks(ylo, yhi):
        draw.line([left, py(t), right, py(t)], fill=(228, 228, 228))
        draw.text((left - 5, py(t)), f"{t:g}", fill=(0, 0, 0), font=small, anchor="rm")
    draw.rectangle([left, top, right, bottom], outline=(0, 0, 0))
    draw.text(((left + right) / 2, y0 + 6), title, fill=(0, 0, 0), font=font, anchor="ma")
    draw.text(
        ((left + right) / 2, bottom + 22),
        "wall time of the stages after the photos (s, log scale)",
        fill=(0, 0, 0),
        font=small,
        anchor="ma",
    )
    draw.text((x0 + 4, top - 16), ylabel, fill=(0, 0, 0), font=small)
    front = pareto(xy)
    step: list[tuple[float, float]] = []
    for a, b in zip(front, [*front[1:], None], strict=True):
        step.append((px(xy[a][0]), py(xy[a][1])))
        if b is not None:
            step.append((px(xy[b][0]), py(xy[a][1])))
    if len(step) > 1:
        draw.line(step, fill=(150, 150, 150), width=3)
    on_front = set(front)
    for i, (r, (x, y)) in enumerate(zip(rows, xy, strict=True)):
        if not (math.isfinite(x) and math.isfinite(y) and x > 0):
            continue
        cx, cy = px(x), py(y)
        if r["factor"] == "default":
            pts = []
            for k in range(10):
                rad = 11 if k % 2 == 0 else 4.5
                ang = math.pi / 2 + k * math.pi / 5
                pts.append((cx + rad * math.cos(ang), cy - rad * math.sin(ang)))
            draw.polygon(pts, fill=(0, 0, 0))
        else:
            rad = 6 if i in on_front else 4
            draw.ellipse(
                [cx - rad, cy - rad, cx + rad, cy + rad],
                fill=colours[r["factor"]],
                outline=(0, 0, 0) if i in on_front else None,
                width=2,
            )
        label = r["label"].replace(" (config defaults)", " (config)")
        if cx > right - 110:  # label to the left of points near the right edge
            draw.text((cx - 6, cy - 12), label, fill=(60, 60, 60), font=small, anchor="ra")
        else:
            draw.text((cx + 6, cy - 12), label, fill=(60, 60, 60), font=small)


def plot(records: list[dict[str, Any]], metric: str, path: Path, ylabel: str) -> None:
    """One panel per scene family: ``metric`` against the model's wall time (PNG, Pillow).

    The Pareto front (no other point both faster and better) is the grey step line, its members
    have a black rim, the star is the design's centre; colours are the factors.
    """
    from PIL import Image, ImageDraw, ImageFont

    score = _relit if metric == "relit" else _albedo
    families = list(dict.fromkeys(r["family"] for r in records))
    factors = list(dict.fromkeys(r["factor"] for r in records if r["factor"] != "default"))
    colours = {f: _PALETTE[k % len(_PALETTE)] for k, f in enumerate(factors)}
    ncol = min(2, len(families))
    nrow = math.ceil(len(families) / ncol)
    w, h, legend_h = 640, 430, 30
    image = Image.new("RGB", (w * ncol, h * nrow + legend_h), (255, 255, 255))
    draw = ImageDraw.Draw(image)
    fonts = (ImageFont.load_default(size=15), ImageFont.load_default(size=11))
    for k, family in enumerate(families):
        box = ((k % ncol) * w, (k // ncol) * h, (k % ncol + 1) * w, (k // ncol + 1) * h)
        rows = [r for r in records if r["family"] == family]
        _panel(draw, box, family, rows, score, ylabel, colours, fonts)
    x, y = 12, h * nrow + 8
    draw.text((x, y), "*  centre", fill=(0, 0, 0), font=fonts[0])
    x += 90
    for factor, colour in colours.items():
        draw.ellipse([x, y + 3, x + 10, y + 13], fill=colour)
        draw.text((x + 14, y), factor, fill=(0, 0, 0), font=fonts[0])
        x += 24 + int(draw.textlength(factor, font=fonts[0]))
    draw.line([x, y + 8, x + 24, y + 8], fill=(150, 150, 150), width=3)
    draw.text((x + 28, y), "Pareto front (black rim: on it)", fill=(0, 0, 0), font=fonts[0])
    path.parent.mkdir(parents=True, exist_ok=True)
    image.save(path)


def code_state() -> str:
    """``HEAD`` and a hash of the uncommitted changes under relight/ and config/ (the code run)."""
    import hashlib

    head = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    diff = subprocess.run(
        ["git", "-C", str(ROOT), "diff", "HEAD", "--", "relight", "config", "workflow"],
        capture_output=True,
    ).stdout
    return f"{head}+{hashlib.sha1(diff).hexdigest()[:8]}" if diff else head


def machine() -> str:
    """``uname -a``, core count, memory and the git state, as Markdown lines."""
    head = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    dirty = subprocess.run(
        ["git", "-C", str(ROOT), "status", "--short"], capture_output=True, text=True
    ).stdout.strip()
    mem = (
        Path("/proc/meminfo").read_text().split("\n")[0] if Path("/proc/meminfo").is_file() else ""
    )
    return "\n".join(
        [
            f"- machine: `{' '.join(platform.uname())}`, {os.cpu_count()} cores, {mem.strip()}",
            f"- commit {head}" + (", with uncommitted changes:" if dirty else ", clean tree"),
            *(f"  - `{line}`" for line in dirty.splitlines()),
        ]
    )


# --------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------


def _load_defaults() -> dict[str, Any]:
    with (ROOT / "config" / "config.yaml").open() as fh:
        return dict(yaml.safe_load(fh))


def _load_record(path: Path) -> dict[str, Any] | None:
    return json.loads(path.read_text()) if path.is_file() else None


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/relight-sweep"))
    parser.add_argument("--quick", action="store_true", help="the reduced design (about 1 h)")
    parser.add_argument("--scenes", nargs="*", default=None, help="run only these scenes")
    parser.add_argument("--cores", type=int, default=2)
    parser.add_argument("--img-dir", type=Path, default=DEFAULT_IMG_DIR)
    parser.add_argument("--liberty", type=Path, default=None, metavar="RESULTS_DIR")
    parser.add_argument(
        "--liberty-stride", type=int, default=8, help="re-render every N-th Liberty photo"
    )
    parser.add_argument("--liberty-only", action="store_true", help="run only the Liberty points")
    parser.add_argument(
        "--report-only", action="store_true", help="tabulate and plot the stored points only"
    )
    parser.add_argument("--liberty-worker", type=Path, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.liberty_worker is not None:
        _liberty_worker(args.liberty_worker)
        return
    defaults = _load_defaults()
    workdir = args.workdir.resolve()
    points = [] if args.liberty_only else design(args.quick, defaults)
    if args.scenes:
        points = [p for p in points if p.scene in args.scenes or p.family in args.scenes]
    records = []
    started = time.strftime("%Y-%m-%d %H:%M")
    for k, point in enumerate(points):
        record_path = workdir / "points" / point.scene / f"{point.key}.json"
        record = _load_record(record_path)
        if record is None and not args.report_only:
            print(f"[{k + 1}/{len(points)}] {point.scene} {point.label}", file=sys.stderr)
            try:
                record = run_point(point, workdir, defaults, args.cores, workdir / "logs")
            except RuntimeError as err:  # one failed point does not stop the sweep
                print(f"FAILED: {err}", file=sys.stderr)
                continue
            record_path.parent.mkdir(parents=True, exist_ok=True)
            record_path.write_text(json.dumps(record, indent=1) + "\n")
        if record is not None:
            if record.get("config") != _merged_config(defaults, point.settings):
                print(
                    f"warning: {record_path} was run with other config values than "
                    "config/config.yaml gives now",
                    file=sys.stderr,
                )
            records.append(record)
    liberty = []
    if args.liberty is not None:
        for point in _liberty_points(defaults):
            record_path = workdir / "points" / "liberty" / f"{point.key}.json"
            record = _load_record(record_path)
            if record is None and not args.report_only:
                print(f"liberty {point.label}", file=sys.stderr)
                record = run_liberty_point(
                    point, args.liberty.resolve(), workdir, defaults, args.liberty_stride
                )
                record_path.parent.mkdir(parents=True, exist_ok=True)
                record_path.write_text(json.dumps(record, indent=1) + "\n")
            if record is not None:
                liberty.append(record)
    loads = [r["load_before"][0] for r in records] + [r["load_after"][0] for r in records]
    text = [
        f"Sweep of {started} ({'quick' if args.quick else 'full'} design), workdir {workdir}",
        "",
        machine(),
        f"- 1-minute load average at the points' starts and ends: "
        f"{min(loads, default=math.nan):.1f} to {max(loads, default=math.nan):.1f}",
        "",
        tables(records) if records else "(no synthetic points)",
        liberty_table(liberty) if liberty else "",
    ]
    if records:
        plot(records, "relit", args.img_dir / "sweep_pareto.png", "relit PSNR-H median (dB)")
        plot(records, "albedo", args.img_dir / "sweep_albedo.png", "albedo PSNR (dB)")
    out = "\n".join(text)
    (workdir / "sweep.md").write_text(out + "\n")
    print(out)


if __name__ == "__main__":
    main()
