"""Screenshot of a scene's HTML report, as in the README (docs/img/report.png).

    python bench/figure_report.py RESULTS/SCENE docs/img/report.png [--rebuild]

Renders ``RESULTS/SCENE/report/report.html`` (the ``report`` rule's output; with ``--rebuild``,
or when it is missing, it is built first from the run's outputs by relight.report) with
headless Chromium at 1200 x 3000 pixels, the top of the page: title, contents, photos and
masks, geometry, the first estimated lights and re-renders. For the README the tiny CI scene:

    snakemake --cores 2 --configfile tests/tiny_config.yaml --config scene=tiny
    python bench/figure_report.py results/tiny docs/img/report.png
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2

from relight.report import inputs_from_results, screenshot, write_report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scene_results", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--rebuild", action="store_true", help="build the report again first")
    parser.add_argument("--width", type=int, default=1200)
    parser.add_argument("--height", type=int, default=3000)
    args = parser.parse_args()
    page = args.scene_results / "report" / "report.html"
    if args.rebuild or not page.is_file():
        t0 = time.perf_counter()
        write_report(inputs_from_results(args.scene_results), page)
        print(f"{page}: built in {time.perf_counter() - t0:.1f} s")
    t0 = time.perf_counter()
    screenshot(page, args.out, width=args.width, height=args.height)
    shot = cv2.imread(str(args.out))
    if shot is None:
        raise SystemExit(f"{args.out}: the screenshot was not written or cannot be read")
    print(
        f"{args.out}: {shot.shape[1]} x {shot.shape[0]} screenshot of {page} "
        f"({page.stat().st_size / 1e6:.1f} MB) in {time.perf_counter() - t0:.1f} s"
    )


if __name__ == "__main__":
    main()
