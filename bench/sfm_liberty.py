"""Benchmark: structure from motion on the Statue of Liberty Internet collection.

Runs :func:`relight.sfm.run_sfm` on ``../shared/data/liberty`` (135 photos with masks) with the
settings given on the command line, writes everything under ``--out`` (default
``/tmp/relight_bench_sfm``; never into the repository) and prints one JSON line per run:
registered / given, reprojection error, points, track length and seconds per sub-step.

Examples
--------
    .venv/bin/python bench/sfm_liberty.py --max-image-size 1024 --features 2048 --matcher retrieval
    .venv/bin/python bench/sfm_liberty.py --subset 40 --matcher exhaustive
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import time
from datetime import date
from pathlib import Path

from relight.sfm import SfmError, SfmOptions, run_sfm

ROOT = Path(__file__).resolve().parents[1]
LIBERTY = ROOT.parent / "shared" / "data" / "liberty"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=LIBERTY)
    parser.add_argument("--out", type=Path, default=Path("/tmp/relight_bench_sfm"))
    parser.add_argument("--max-image-size", type=int, default=1600)
    parser.add_argument("--features", type=int, default=4096)
    parser.add_argument("--matcher", default="auto")
    parser.add_argument("--neighbours", type=int, default=40)
    parser.add_argument("--abs-pose-inliers", type=int, default=15)
    parser.add_argument("--subset", type=int, default=0, help="first N photos by name; 0: all")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--no-undistort", action="store_true")
    parser.add_argument("--tag", default="")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")

    names = sorted(p.name for p in (args.data / "images").iterdir() if p.suffix == ".jpg")
    if args.subset:
        names = names[: args.subset]
    options = SfmOptions(
        max_image_size=args.max_image_size,
        max_num_features=args.features,
        matcher=args.matcher,
        retrieval_neighbours=args.neighbours,
        abs_pose_min_num_inliers=args.abs_pose_inliers,
        num_threads=args.threads,
        undistort=not args.no_undistort,
    )
    tag = args.tag or (
        f"s{args.max_image_size}_f{args.features}_{args.matcher}{args.neighbours}"
        f"_a{args.abs_pose_inliers}_n{len(names)}"
    )
    start = time.perf_counter()
    record: dict[str, object] = {
        "tag": tag,
        "date": date.today().isoformat(),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
    }
    try:
        report = run_sfm(
            args.data / "images",
            names,
            args.data / "masks",
            args.out / f"work_{tag}",
            args.out / f"out_{tag}",
            options,
        )
        record.update(
            registered=report.n_registered,
            given=report.n_photos,
            reprojection_px=round(report.mean_reprojection_error, 3),
            points=report.n_points,
            track_length=round(report.mean_track_length, 2),
            models=report.n_models,
            pairs=report.n_pairs,
            verified_pairs=report.n_verified_pairs,
            matcher=report.matcher,
            seconds=report.seconds,
        )
    except SfmError as err:
        record["error"] = str(err)
    record["total_s"] = round(time.perf_counter() - start, 1)
    print(json.dumps(record))
    with open(args.out / "results.jsonl", "a") as f:
        f.write(json.dumps(record) + "\n")


if __name__ == "__main__":
    main()
