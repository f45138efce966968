"""Wall time of every stage of the workflow on a scene, from Snakemake's benchmark files.

Usage: python bench/stages.py [SCENE] [--runs N]

Runs the whole workflow N times (default 1) in fresh temporary working directories and prints a
Markdown table: per rule, the number of jobs, the median wall time of one job and the sum over
jobs (medians over runs), and the end-to-end wall time.
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_once(scene: str) -> tuple[float, dict[str, list[float]]]:
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [
            str(Path(sys.executable).with_name("snakemake")),
            "-s",
            str(ROOT / "Snakefile"),
            "-d",
            tmp,
            "--cores",
            "2",
            "--quiet",
            "--config",
            f"scene={scene}",
        ]
        start = time.perf_counter()
        subprocess.run(cmd, check=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
        wall = time.perf_counter() - start
        per_rule: dict[str, list[float]] = defaultdict(list)
        for tsv in sorted(Path(tmp, "results").glob("*/benchmarks/**/*.tsv")):
            rel = tsv.relative_to(next(Path(tmp, "results").iterdir()) / "benchmarks")
            rule = rel.parts[0] if len(rel.parts) > 1 else rel.stem
            rule = {"samples": "samples_photo"}.get(rule, rule) if len(rel.parts) > 1 else rule
            with open(tsv) as fh:
                row = next(csv.DictReader(fh, delimiter="\t"))
            per_rule[rule].append(float(row["s"]))
        return wall, per_rule


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("scene", nargs="?", default="demo")
    parser.add_argument("--runs", type=int, default=1)
    args = parser.parse_args()
    walls, jobs, sums, counts = [], defaultdict(list), defaultdict(list), {}
    for _ in range(args.runs):
        wall, per_rule = run_once(args.scene)
        walls.append(wall)
        for rule, times in per_rule.items():
            jobs[rule].append(statistics.median(times))
            sums[rule].append(sum(times))
            counts[rule] = len(times)
    print(
        f"scene `{args.scene}`, {args.runs} run(s), {platform.node()}, "
        f"{os.cpu_count()} cores, {time.strftime('%Y-%m-%d')}\n"
    )
    print("| rule | jobs | median s per job | s, all jobs |")
    print("|---|---|---|---|")
    for rule in sorted(jobs, key=lambda r: -statistics.median(sums[r])):
        print(
            f"| {rule} | {counts[rule]} | {statistics.median(jobs[rule]):.2f} | "
            f"{statistics.median(sums[rule]):.2f} |"
        )
    print(
        f"| **end to end** (2 cores, Snakemake overhead included) | | | "
        f"{statistics.median(walls):.1f} |"
    )


if __name__ == "__main__":
    main()
