"""Shared fixtures: running the workflow on the tiny synthetic scenes."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SNAKEMAKE = Path(sys.executable).with_name("snakemake")
SHARED_DATA = ROOT.parent / "shared" / "data"
TINY_CONFIG = ROOT / "tests" / "tiny_config.yaml"


def tiny_config(extra: dict | None, path: Path) -> Path:
    """A config file: the tiny scene's settings with ``extra`` blocks merged in."""
    import yaml

    data = yaml.safe_load(TINY_CONFIG.read_text())
    for key, block in (extra or {}).items():
        data.setdefault(key, {}).update(block)
    path.write_text(yaml.safe_dump(data))
    return path


def run_snakemake(workdir: Path, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    """Run the workflow with ``workdir`` as its working directory (results land there)."""
    cmd = [str(SNAKEMAKE), "-s", str(ROOT / "Snakefile"), "-d", str(workdir), "--cores", "2", *args]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=1200)
    if check and proc.returncode != 0:
        raise AssertionError(
            f"snakemake {' '.join(args)} failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-6000:]}"
        )
    return proc


def job_stats(text: str) -> dict[str, int]:
    """The first 'Job stats' table in a Snakemake log as {rule: count} (``total`` left out)."""
    table = text.split("Job stats:", 1)[1]
    jobs = {}
    for line in table.splitlines()[3:]:
        m = re.match(r"^(\S+)\s+(\d+)$", line.strip())
        if not m:
            break
        jobs[m.group(1)] = int(m.group(2))
    jobs.pop("total", None)
    return jobs


def planned_jobs(proc: subprocess.CompletedProcess) -> dict[str, int]:
    """The 'Job stats' table of a dry run as {rule: count}; empty when nothing is to be done."""
    text = proc.stdout + proc.stderr
    if "Nothing to be done" in text:
        return {}
    return job_stats(text)


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory) -> Path:
    """The tiny CI scene (8-bit sRGB photos) run end to end; returns the working directory."""
    workdir = tmp_path_factory.mktemp("tiny")
    run_snakemake(workdir, "--configfile", str(TINY_CONFIG), "--config", "scene=tiny")
    return workdir


@pytest.fixture(scope="session")
def snakemake_runner() -> Callable[..., subprocess.CompletedProcess]:
    return run_snakemake
