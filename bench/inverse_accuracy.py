"""Accuracy of the inverse renderer on synthetic scenes rendered by Mitsuba 3.

Usage: python bench/inverse_accuracy.py [--workdir DIR] [--scenes NAME ...] [--configfile F]

Runs the workflow end to end (synthesize, ..., relight, rerender, evaluate) on the scenes of
bench/scenes/ (light probes from ../shared/data/envmaps; each scene's comment says what it
holds) and prints one Markdown table of the error measures of DESIGN.md section 6 from each
scene's evaluation/evaluation.json, relight/metrics.json and relight/rerender.json, with the
wall time of every stage from the Snakemake benchmark files.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / "bench" / "scenes"
SNAKEMAKE = Path(sys.executable).with_name("snakemake")


def _stage_seconds(base: Path) -> dict[str, float]:
    out: dict[str, float] = {}
    for tsv in (base / "benchmarks").rglob("*.tsv"):
        rule = tsv.parent.name if tsv.parent.name != "benchmarks" else tsv.stem
        lines = tsv.read_text().splitlines()
        if len(lines) > 1:
            out[rule] = out.get(rule, 0.0) + float(lines[1].split("\t")[0])
    return out


def _albedo_well_observed(base: Path, min_samples: int = 4) -> tuple[float, int]:
    """Albedo PSNR (per-channel scale) over vertices with >= min_samples fitted samples."""
    import numpy as np

    from relight.metrics import psnr_hdr
    from relight.model import RelightModel
    from relight.samples import load_samples

    model = RelightModel.load(base / "relight" / "model.npz")
    truth = np.load(base / "synthetic" / "truth.npz")
    samples = load_samples(base / "samples" / "samples.npz")
    used = samples["confidence"] > 0
    counts = np.bincount(samples["vertex"][used], minlength=len(model.observed))
    sel = model.observed & (counts >= min_samples)
    value = psnr_hdr(model.weights[sel, 0], truth["albedo"][sel], scale=True)
    return value, int(sel.sum())


def run(scene: Path, workdir: Path, configfile: Path | None) -> dict:
    cmd = [str(SNAKEMAKE), "-s", str(ROOT / "Snakefile"), "-d", str(workdir), "--cores", "2"]
    if configfile:
        cmd += ["--configfile", str(configfile)]
    cmd += ["--config", f"scene={scene}"]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    base = workdir / "results" / scene.stem
    return {
        "evaluation": json.loads((base / "evaluation" / "evaluation.json").read_text()),
        "metrics": json.loads((base / "relight" / "metrics.json").read_text()),
        "rerender": json.loads((base / "relight" / "rerender.json").read_text()),
        "stages": _stage_seconds(base),
        "albedo_4": _albedo_well_observed(base),
        "wall": wall,
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/relight-bench-accuracy"))
    parser.add_argument("--scenes", nargs="*", default=None)
    parser.add_argument("--configfile", type=Path, default=None)
    args = parser.parse_args()
    names = args.scenes or sorted(p.stem for p in SCENES.glob("*.yaml"))
    print(f"{time.strftime('%Y-%m-%d')}; workdir {args.workdir}\n")
    header = (
        "| scene | relit PSNR-H fit / truth (median, worst) | relit PSNR-L fit / truth | "
        "albedo PSNR (all observed; >= 4 samples; in the held-out images) | "
        "light direction error (median, worst) | "
        "irradiance error (median) | re-render RMSE sRGB | iterations | relight s | total s |"
    )
    print(header + "\n|" + "---|" * 10)
    for name in names:
        r = run(SCENES / f"{name}.yaml", args.workdir, args.configfile)
        e, m = r["evaluation"], r["metrics"]
        fit, truth = e["relit"]["model"], e["relit"]["truth"]
        light = e["light"]
        print(
            f"| {name} "
            f"| {fit['psnr_h']['median']:.2f}, {fit['psnr_h']['worst']:.2f} / "
            f"{truth['psnr_h']['median']:.2f}, {truth['psnr_h']['worst']:.2f} "
            f"| {fit['psnr_l']['median']:.2f} / {truth['psnr_l']['median']:.2f} "
            f"| {e['albedo']['psnr']:.2f}; {r['albedo_4'][0]:.2f} ({r['albedo_4'][1]} vertices); "
            f"{e['albedo'].get('images', {}).get('psnr', float('nan')):.2f} "
            f"| {light['direction_error_deg']['median']:.2f}, "
            f"{light['direction_error_deg']['worst']:.2f} "
            f"| {light['irradiance_error']['median']:.3f} "
            f"| {r['rerender']['rmse_srgb_mean']:.4f} "
            f"| {m['iterations']} "
            f"| {r['stages'].get('relight', float('nan')):.1f} | {r['wall']:.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
