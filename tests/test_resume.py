"""Interrupted runs resume exactly, inputs are never modified, the same seed gives the same fit.

The scene is :func:`tests.badinputs.given_scene` (2 photos of 32 x 32 px, an icosphere, given
cameras) with :data:`tests.badinputs.FAST_CONFIG`, so that a whole run is a few seconds per job.
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import time
from collections import Counter
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import OpenEXR
import pytest
import yaml

from . import badinputs
from .conftest import ROOT, SNAKEMAKE, job_stats

# one xdist worker runs the module, so that the clean run happens once
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("resume")]

# One core: one job at a time, so that each kill interrupts exactly one job. The clean run uses
# the same, since a rule's thread count may reach its numerics.
CORES = "1"
# Folders whose files describe the run rather than its results (timings, dates, messages).
NOT_RESULTS = ("logs", "benchmarks", "report")
_JOB = re.compile(r"^(?:local)?(?:rule|checkpoint) (\w+):\n((?:    .*\n?)*)", re.MULTILINE)
_FINISHED = re.compile(r"^Finished jobid: (\d+) ", re.MULTILINE)

Job = tuple[str, str]  # (rule, wildcards)


def _command(workdir: Path, args: tuple[str, ...], *extra: str) -> list[str]:
    base = [str(SNAKEMAKE), "-s", str(ROOT / "Snakefile"), "-d", str(workdir), "--cores", CORES]
    return [*base, *extra, *args]


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT)}


def _jobs(text: str) -> tuple[dict[str, Job], set[str], list[int]]:
    """Jobs a run's log started ({jobid: (rule, wildcards)}), the jobids that finished, and the
    offsets in ``text`` where each job block starts."""
    started, offsets = {}, []
    for m in _JOB.finditer(text):
        body = m.group(2)
        jobid = re.search(r"^    jobid: (\d+)$", body, re.MULTILINE)
        if jobid is None:
            continue
        wildcards = re.search(r"^    wildcards: (.*)$", body, re.MULTILINE)
        started[jobid.group(1)] = (m.group(1), wildcards.group(1) if wildcards else "")
        offsets.append(m.start())
    return started, set(_FINISHED.findall(text)), offsets


def _durations(benchmarks: Path) -> dict[str, float]:
    """Shortest wall time of each rule in a run's Snakemake benchmark files (seconds)."""
    out: dict[str, float] = {}
    for tsv in benchmarks.rglob("*.tsv"):
        rule = tsv.stem if tsv.parent == benchmarks else tsv.parent.name
        lines = tsv.read_text().splitlines()
        if len(lines) > 1:
            out[rule] = min(out.get(rule, float("inf")), float(lines[1].split("\t")[0]))
    return out


def _planned(text: str) -> Counter[str]:
    """The run's own 'Job stats' table (its plan) as {rule: count}; empty if it printed none."""
    return Counter(job_stats(text)) if "Job stats:" in text else Counter()


def _digest(*paths: Path) -> dict[str, str]:
    files = [q for p in paths for q in ([p] if p.is_file() else sorted(p.rglob("*")))]
    return {str(f): hashlib.sha256(f.read_bytes()).hexdigest() for f in files if f.is_file()}


def _result_files(base: Path) -> dict[str, Path]:
    return {
        p.relative_to(base).as_posix(): p
        for p in sorted(base.rglob("*"))
        if p.is_file() and p.relative_to(base).parts[0] not in NOT_RESULTS
    }


def _exr(path: Path) -> dict[str, np.ndarray]:
    with OpenEXR.File(str(path), separate_channels=True) as f:
        return {name: np.array(c.pixels) for name, c in f.channels().items()}


_TIMING = re.compile(r"second|time|elapsed|duration", re.IGNORECASE)


def _without_timings(value):
    if isinstance(value, dict):
        return {k: _without_timings(v) for k, v in value.items() if not _TIMING.search(k)}
    if isinstance(value, list):
        return [_without_timings(v) for v in value]
    return value


def _assert_same_file(a: Path, b: Path) -> None:
    suffix = a.suffix.lower()
    if suffix == ".npz":
        with np.load(a, allow_pickle=False) as x, np.load(b, allow_pickle=False) as y:
            assert sorted(x.files) == sorted(y.files), a
            for key in x.files:
                np.testing.assert_array_equal(x[key], y[key], err_msg=f"{a} [{key}]")
    elif suffix == ".exr":
        x, y = _exr(a), _exr(b)
        assert sorted(x) == sorted(y), a
        for key in x:
            np.testing.assert_array_equal(x[key], y[key], err_msg=f"{a} [{key}]")
    elif suffix == ".png":
        x = cv2.imread(str(a), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(x, cv2.imread(str(b), cv2.IMREAD_UNCHANGED), err_msg=str(a))
    elif suffix == ".json":
        x, y = (_without_timings(json.loads(p.read_text())) for p in (a, b))
        assert x == y, a
    else:
        assert a.read_bytes() == b.read_bytes(), a


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """The scene run once, uninterrupted; the digests of its inputs before and after."""
    root = tmp_path_factory.mktemp("resume")
    scene = badinputs.given_scene(root / "data", n_photos=2, seed=7)
    config = badinputs.write_fast_config(root / "fast.yaml")
    args = ("--configfile", str(config), "--config", f"scene={scene}")
    before = _digest(root / "data", config)
    workdir = root / "clean"
    workdir.mkdir()
    proc = subprocess.run(
        _command(workdir, args), capture_output=True, text=True, env=_env(), timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-6000:]
    started, finished, _ = _jobs(proc.stderr)
    assert set(started) == finished
    return SimpleNamespace(
        root=root,
        args=args,
        inputs=(root / "data", config),
        before=before,
        after=_digest(root / "data", config),
        base=workdir / "results" / "given",
        jobs=Counter(started.values()),
        scene=scene,
    )


class TestInputs:
    def test_inputs_never_modified(self, clean):
        assert len(clean.before) >= 10  # photos, masks, cameras, mesh, scene and config files
        assert clean.after == clean.before

    def test_a_whole_run_happened(self, clean):
        assert clean.jobs[("relight", "scene=given")] == 1
        assert sum(1 for rule, _ in clean.jobs if rule == "rerender") == 2


class TestKillAndResume:
    def test_each_interrupted_job_alone_is_redone(self, clean):
        """SIGKILL shortly after each new job starts, rerun, until the run finishes."""
        workdir = clean.root / "resumed"
        workdir.mkdir()
        rng = np.random.default_rng(0)
        durations = _durations(clean.base / "benchmarks")
        done: set[Job] = set()
        cut: set[Job] = set()  # the jobs the previous attempt's kill interrupted
        interrupted_total = 0
        t_start = time.monotonic()
        for attempt in range(3 * sum(clean.jobs.values())):
            # what `snakemake --unlock` does: a killed Snakemake cannot release its lock
            shutil.rmtree(workdir / ".snakemake" / "locks", ignore_errors=True)
            log = workdir / f"attempt_{attempt}.log"
            with open(log, "w") as fh:
                proc = subprocess.Popen(
                    _command(workdir, clean.args, "--rerun-incomplete"),
                    stdout=fh,
                    stderr=subprocess.STDOUT,
                    env=_env(),
                    start_new_session=True,
                )
            killed = False
            draw = float(rng.uniform(0.1, 1.0))
            inventory_done = ("inventory", "scene=given") in done
            while proc.poll() is None:
                text = log.read_text()
                running, _, offsets = _jobs(text)
                first_done = _FINISHED.search(text)
                if first_done and any(o > first_done.start() for o in offsets):
                    # A new job is running: kill it mid-way, well before its end (at most a
                    # quarter of its clean duration): a kill while Snakemake records a job
                    # that has just finished is a race in Snakemake's bookkeeping, not ours.
                    rule = list(running.values())[-1][0]
                    time.sleep(min(draw, 0.25 * durations.get(rule, 0.0)))
                    if proc.poll() is None:
                        os.killpg(proc.pid, signal.SIGKILL)
                        killed = True
                    break
                time.sleep(0.05)
            proc.wait(timeout=60)
            text = log.read_text()
            started, finished, _ = _jobs(text)
            ran = {started[j] for j in finished}
            interrupted = {started[j] for j in set(started) - finished}
            remaining = clean.jobs - Counter(done)
            # the rerun's plan: exactly the jobs not yet done, the interrupted ones among them
            # (until the inventory checkpoint has run, only the jobs before it can be planned)
            planned, expected = _planned(text), Counter(r for r, _ in remaining.elements())
            # A job killed just as it finished is complete (Snakemake recorded it) though its
            # "Finished" line never reached the log: it may be missing from the plan, and then
            # counts as done. Nothing else may be missing.
            if inventory_done:
                missing = expected - planned
                assert missing <= Counter(r for r, _ in cut), (missing, cut, text[-3000:])
                completed = {job for job in cut if missing[job[0]] > 0}
                assert Counter(r for r, _ in completed) == missing, (missing, cut)
                done |= completed
                expected -= missing
                assert planned == expected, text[-3000:]
            else:
                assert planned <= expected and planned["inventory"] == 1, text[-3000:]
            assert not set(started.values()) & done, f"attempt {attempt} redid finished jobs"
            done |= ran
            cut = interrupted
            if not killed:
                assert proc.returncode == 0, text[-4000:]
                break
            interrupted_total += len(interrupted)
            assert not done & interrupted
        else:
            pytest.fail("the run never finished")
        assert Counter(done) == clean.jobs
        # most jobs were cut once (a short one may finish within the delay)
        assert interrupted_total >= len(clean.jobs) // 2
        print(
            f"{attempt + 1} attempts, {interrupted_total} jobs interrupted, "
            f"{time.monotonic() - t_start:.0f} s"
        )

        base = workdir / "results" / "given"
        ours, ref = _result_files(base), _result_files(clean.base)
        assert sorted(ours) == sorted(ref)  # nothing missing, nothing left over
        stray = [p for p in base.rglob("*") if ".tmp" in p.name]
        assert stray == [], stray
        for name, path in ref.items():
            _assert_same_file(ours[name], path)
        # Snakemake's incomplete markers: none, except (rarely, on a loaded machine) one left by
        # a kill in the instant between a short job writing its output and Snakemake clearing
        # the marker (seen once, for samples.npz). Its output is then the clean run's bit for
        # bit (checked above), and a rerun with --rerun-incomplete redoes the job and clears it.
        markers = list((workdir / ".snakemake" / "incomplete").glob("*"))
        if markers:
            names = [base64.b64decode(m.name).decode() for m in markers]
            assert all((workdir / n).is_file() for n in names), names
            shutil.rmtree(workdir / ".snakemake" / "locks", ignore_errors=True)
            rerun = subprocess.run(
                _command(workdir, clean.args, "--rerun-incomplete"),
                capture_output=True,
                text=True,
                env=_env(),
            )
            assert rerun.returncode == 0, rerun.stdout[-3000:] + rerun.stderr[-3000:]
            assert not any((workdir / ".snakemake" / "incomplete").glob("*")), names
            for name, path in ref.items():
                _assert_same_file(ours[name], path)
        assert _digest(*clean.inputs) == clean.before


class TestSameSeed:
    def test_relight_stage_twice_gives_identical_arrays(self, clean, tmp_path):
        """The seeded inverse (random row subsets, k-means initialisation) run twice."""
        from relight.inverse import options_from_config, run_relight
        from relight.model import basis_from_config
        from relight.scene import load_scene

        schema = yaml.safe_load((ROOT / "workflow/schemas/scene.schema.yaml").read_text())
        reflectance = load_scene(clean.scene, schema).data["reflectance"]
        inverse = yaml.safe_load((ROOT / "config" / "config.yaml").read_text())["inverse"]
        inverse.update(badinputs.FAST_CONFIG["inverse"])
        models = []
        for k in range(2):
            out = tmp_path / str(k)
            run_relight(
                mesh=clean.base / "geometry" / "mesh.ply",
                samples=clean.base / "samples" / "samples.npz",
                transport=clean.base / "transport" / "transport.npz",
                basis=basis_from_config(reflectance, clean.scene.parent),
                options=options_from_config(inverse, reflectance["n_materials"]),
                model_out=out / "model.npz",
                materials_out=out / "materials.ply",
                metrics_out=out / "metrics.json",
            )
            models.append(out)
        for name in ("model.npz", "materials.ply", "metrics.json"):
            _assert_same_file(models[0] / name, models[1] / name)
        # and the workflow's own run of the stage agrees
        _assert_same_file(models[0] / "model.npz", clean.base / "relight" / "model.npz")
