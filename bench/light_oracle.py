"""The light the samples allow: each photo's lighting solved with the true reflectance.

Usage: python bench/light_oracle.py RESULTS/SCENE [RESULTS/SCENE ...] [--configfile F]
       [--photos K]

For a finished synthetic scene (samples, transport and synthetic/ ground truth), every
training photo's lighting is solved per channel by the inverse renderer's lighting step
(:func:`relight.lighting.solve_lighting`, with the options of the workflow's
``config/config.yaml`` ``inverse:`` block, then ``--configfile``'s), given the true
per-vertex reflectance instead of the fitted one. Its dominant-direction and irradiance errors
(:func:`relight.evaluation.light_errors`, as ``evaluate`` scores the fit) are the ceiling that
the samples, the forward model and the lighting prior set for the light; the script prints
them per photo beside the fit's (``evaluation/evaluation.json``), and their medians. A photo
with more samples than ``lighting_rows_per_texel * n^2`` is solved on a seeded random subset
of that many, as in the fit. Each photo's line gives the seconds of its three solves (cold
started: no previous lighting); ``--photos K`` solves the first K photos only.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))

from albedo_oracle import load

from relight.evaluation import light_errors
from relight.imageio import read_exr
from relight.inverse import _lighting_subset, options_from_config, photo_ranges
from relight.lighting import solve_lighting

ROOT = Path(__file__).resolve().parents[1]


def inverse_block(configfile: Path | None) -> dict:
    """The workflow's ``inverse:`` options, updated by a config file's (as Snakemake would)."""
    block = dict(yaml.safe_load((ROOT / "config" / "config.yaml").read_text())["inverse"])
    if configfile is not None:
        block.update((yaml.safe_load(configfile.read_text()) or {}).get("inverse", {}))
    return block


def oracle(base: Path, block: dict, photos: int | None = None) -> None:
    d = load(base)
    opts = options_from_config(block, n_materials=1)
    n = d.rows.resolution
    used = d.kappa > 0
    y = d.y / float(np.median(d.y[used]))  # O(1) targets, as the fit scales them
    limit = math.ceil(opts.lighting_rows_per_texel * n * n)
    rng = np.random.default_rng(opts.seed)
    fit_path = base / "evaluation" / "evaluation.json"
    fitted = {}
    if fit_path.is_file():
        fitted = {r["name"]: r for r in json.loads(fit_path.read_text())["lights"]}
    print(f"{base.name}: lights solved under the true reflectance (n = {n}); the fit's in ()")
    errors, irradiance = [], []
    for i, sl in enumerate(photo_ranges(d.photo, len(d.names))[:photos]):
        t0 = time.perf_counter()
        rows_i = _lighting_subset(d.kappa[sl], limit, rng)  # the fit's rule
        t = d.rows.subset(sl).subset(rows_i)
        w = d.w_true[d.vertex[sl][rows_i]].astype(np.float32)
        light = np.zeros((n, n, 3))
        for ch in range(3):
            res = solve_lighting(
                t.combined(w[:, :, ch]).toarray(),
                y[sl][rows_i, ch],
                d.kappa[sl][rows_i],
                n,
                opts.lighting,
                transform="haar",
                estimate_condition=False,
            )
            light[:, :, ch] = res.light
        seconds = time.perf_counter() - t0
        name = d.names[i]
        env = read_exr(base / "synthetic" / "envmaps" / f"{Path(name).stem}.exr")
        e = light_errors(light, env)
        errors.append(e["direction_error_deg"])
        irradiance.append(e["irradiance_error"])
        fit = fitted.get(name)
        shown = "" if fit is None else f" ({fit['direction_error_deg']:.2f})"
        shown_irr = "" if fit is None else f" ({fit['irradiance_error']:.3f})"
        print(
            f"  {name}: direction {e['direction_error_deg']:.2f}{shown} deg, "
            f"irradiance {e['irradiance_error']:.3f}{shown_irr}; "
            f"{len(rows_i)} rows, {seconds:.1f} s",
            flush=True,
        )
    print(
        f"  median direction {np.median(errors):.2f} deg (worst {np.max(errors):.2f}), "
        f"{int(np.sum(np.asarray(errors) <= 5.0))} of {len(errors)} within 5; "
        f"median irradiance error {np.median(irradiance):.3f}"
    )


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("scenes", type=Path, nargs="+")
    parser.add_argument("--configfile", type=Path, default=None)
    parser.add_argument("--photos", type=int, default=None)
    args = parser.parse_args()
    block = inverse_block(args.configfile)
    for base in args.scenes:
        oracle(base, block, args.photos)


if __name__ == "__main__":
    main()
