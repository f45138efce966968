"""The SLURM profile (profiles/slurm): its keys, the rules' resources, and what reaches sbatch.

No cluster is needed: the SLURM commands are small fakes on PATH that record their calls. The
fake ``sbatch`` runs the job it is handed right away, on this machine, and ``sacct`` reports
it finished, so one job goes through snakemake-executor-plugin-slurm for real.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from .conftest import ROOT, SNAKEMAKE, TINY_CONFIG, planned_jobs

PROFILE = ROOT / "profiles" / "slurm"
RULES_DIR = ROOT / "workflow" / "rules"
PARTITION = "testpart"
PER_PHOTO = ("linearise", "samples_photo", "envmap", "rerender")
ONCE = ("geometry_given", "visibility", "samples", "transport", "relight", "rerender_summary")

# One script behind every SLURM command name; it dispatches on the name it was called by.
FAKE_SLURM = """\
#!{python}
import json, os, subprocess, sys
from pathlib import Path

state = Path(os.environ["FAKE_SLURM_DIR"])
tool = Path(sys.argv[0]).name
args = sys.argv[1:]
with open(state / "calls.jsonl", "a") as fh:
    fh.write(json.dumps({{"tool": tool, "args": args}}) + "\\n")
if tool == "sbatch":
    jobid = str(1000 + len(list(state.glob("*.state"))))
    wrap = next((a[len("--wrap="):] for a in args if a.startswith("--wrap=")), None)
    if wrap is None:
        wrap = sys.stdin.read()
    out = args[args.index("--output") + 1].replace("%j", jobid)
    env = {{**os.environ, "SLURM_JOB_ID": jobid}}
    with open(out, "w") as log:
        rc = subprocess.call(["/bin/sh", "-c", wrap], stdout=log, stderr=subprocess.STDOUT, env=env)
    (state / f"{{jobid}}.state").write_text("COMPLETED" if rc == 0 else "FAILED")
    print(jobid)
elif tool == "srun":
    i = 0
    while i < len(args) and args[i].startswith("-"):
        i += 1
    sys.exit(subprocess.call(args[i:]) if args[i:] else subprocess.call(["/bin/sh", "-s"]))
elif tool in ("sacct", "squeue"):
    if any("JobIdRaw" in a or "%i" in a for a in args):  # job states; nothing for accounts
        for f in sorted(state.glob("*.state")):
            print(f"{{f.stem}}|{{f.read_text()}}")
elif tool == "scontrol":
    print("MinJobAge = 300 sec")
elif tool == "sinfo":
    print("{partition}*")
"""
SLURM_TOOLS = ("sbatch", "srun", "sacct", "squeue", "scontrol", "sinfo")


def rule_names() -> set[str]:
    names = set()
    for path in RULES_DIR.glob("*.smk"):
        names |= set(re.findall(r"^(?:rule|checkpoint) (\w+):", path.read_text(), re.M))
    return names


def rule_block(name: str) -> str:
    """The text of rule ``name`` in workflow/rules/."""
    for path in RULES_DIR.glob("*.smk"):
        text = path.read_text()
        m = re.search(rf"^(?:rule|checkpoint) {name}:\n(.*?)(?=^\S|\Z)", text, re.M | re.S)
        if m:
            return m.group(1)
    raise KeyError(name)


def profile() -> dict:
    return yaml.safe_load((PROFILE / "config.yaml").read_text())


class TestProfileFile:
    def test_executor_and_limits(self):
        data = profile()
        assert data["executor"] == "slurm"
        assert data["jobs"] >= 1 and data["latency-wait"] >= 5 and data["retries"] >= 1
        assert data["default-resources"]["slurm_partition"] == "$RELIGHT_SLURM_PARTITION"
        assert {"mem_mb", "runtime"} <= set(data["default-resources"])

    def test_named_rules_exist(self):
        """A typo in set-resources/set-threads would silently leave a stage at the defaults."""
        data = profile()
        names = rule_names()
        assert set(data["set-resources"]) <= names
        assert set(data["set-threads"]) <= names

    def test_memory_grows_with_the_attempt(self):
        for rule, res in profile()["set-resources"].items():
            mem = str(res["mem_mb"])
            assert "attempt" in mem, rule
            assert eval(mem, {"attempt": 2}) == 2 * eval(mem, {"attempt": 1})

    def test_plugin_is_installed(self):
        from snakemake_executor_plugin_slurm import ExecutorSettings

        assert ExecutorSettings.__dataclass_fields__["jobname_prefix"]


class TestRuleResources:
    @pytest.mark.parametrize(
        "rule", [*PER_PHOTO, *ONCE, "synthesize", "inventory", "sfm", "mvs", "mesh", "evaluate"]
    )
    def test_every_stage_states_threads_memory_runtime(self, rule):
        block = rule_block(rule)
        assert re.search(r"^    threads: \d+$", block, re.M), block
        mem = re.search(r"^        mem_mb=(\d+),$", block, re.M)
        runtime = re.search(r"^        runtime=(\d+),$", block, re.M)
        assert mem and runtime, block
        assert 500 <= int(mem.group(1)) <= 64000 and 1 <= int(runtime.group(1)) <= 24 * 60


def fake_slurm(tmp_path: Path) -> dict[str, str]:
    """Fake SLURM commands in ``tmp_path/bin``; returns the environment that puts them first."""
    bin_dir, state = tmp_path / "bin", tmp_path / "slurm_state"
    bin_dir.mkdir()
    state.mkdir()
    script = bin_dir / "fake_slurm"
    script.write_text(FAKE_SLURM.format(python=sys.executable, partition=PARTITION))
    script.chmod(0o755)
    for tool in SLURM_TOOLS:
        (bin_dir / tool).symlink_to(script)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "SBATCH_"))}
    env.update(
        PATH=f"{bin_dir}{os.pathsep}{env['PATH']}",
        PYTHONPATH=str(ROOT),
        FAKE_SLURM_DIR=str(state),
        RELIGHT_SLURM_PARTITION=PARTITION,
        OPENBLAS_NUM_THREADS="1",
    )
    return env


def calls(env: dict[str, str]) -> list[dict]:
    path = Path(env["FAKE_SLURM_DIR"]) / "calls.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines()]


def run_profile(workdir: Path, env: dict[str, str], *args: str) -> subprocess.CompletedProcess:
    cmd = [str(SNAKEMAKE), "-s", str(ROOT / "Snakefile"), "-d", str(workdir)]
    cmd += ["--profile", str(PROFILE), *args]
    cmd += ["--configfile", str(TINY_CONFIG), "--config", "scene=tiny"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    if proc.returncode != 0:
        raise AssertionError(
            f"{' '.join(cmd)} failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-6000:]}"
        )
    return proc


def dry_run_jobs(text: str) -> list[dict]:
    """The jobs of a dry run's listing: rule, threads and resources of each."""
    jobs: list[dict] = []
    for line in text.splitlines():
        m = re.match(r"^(?:local)?(?:rule|checkpoint) (\w+):$", line)
        if m:
            jobs.append({"rule": m.group(1), "threads": 1, "resources": {}})
        elif jobs and (m := re.match(r"^    threads: (\d+)$", line)):
            jobs[-1]["threads"] = int(m.group(1))
        elif jobs and line.startswith("    resources: "):
            pairs = line[len("    resources: ") :].split(", ")
            jobs[-1]["resources"] = dict(p.split("=", 1) for p in pairs)
    return jobs


@pytest.fixture(scope="module")
def dry_run(tiny_run, tmp_path_factory):
    """A dry run of the finished tiny scene with the profile: (process, env, photo count)."""
    env = fake_slurm(tmp_path_factory.mktemp("slurm_dry"))
    # The checkpoints (synthesize, inventory) have run, so the whole DAG is known; forcing
    # the stages after them plans every job again. --cores caps the threads in a dry run.
    proc = run_profile(
        tiny_run,
        env,
        "-n",
        "--cores",
        "64",
        "--forcerun",
        "geometry_given",
        "linearise",
        "visibility",
    )
    photos = json.loads((tiny_run / "results/tiny/inventory.json").read_text())["photos"]
    return proc, env, len(photos)


@pytest.fixture(scope="module")
def submitted(tiny_run, tmp_path_factory):
    """Visibility rerun through the plugin in a copy of the tiny run: (process, env, workdir,
    the output's mtime before)."""
    base = tmp_path_factory.mktemp("slurm_submit")
    workdir = base / "work"
    shutil.copytree(
        tiny_run, workdir, symlinks=True, ignore=shutil.ignore_patterns("locks", "incomplete")
    )
    out = workdir / "results/tiny/visibility/visibility.npz"
    before = out.stat().st_mtime_ns
    env = fake_slurm(base)
    proc = run_profile(
        workdir,
        env,
        "--slurm-init-seconds-before-status-checks",
        "1",
        str(out.relative_to(workdir)),
        "--forcerun",
        "visibility",
    )
    return proc, env, workdir, before


@pytest.mark.slow
@pytest.mark.xdist_group("tiny")
class TestSlurmDryRun:
    def test_fans_out_per_photo(self, dry_run):
        proc, _, n_photos = dry_run
        jobs = planned_jobs(proc)
        assert n_photos == 12
        for rule in PER_PHOTO:
            assert jobs[rule] == n_photos, jobs
        for rule in ONCE:
            assert jobs[rule] == 1, jobs

    def test_every_job_gets_the_partition(self, dry_run):
        proc, _, _ = dry_run
        jobs = dry_run_jobs(proc.stdout + proc.stderr)
        assert len(jobs) >= 4 * 12 + len(ONCE)
        assert {j["resources"].get("slurm_partition") for j in jobs} == {PARTITION}

    @pytest.mark.parametrize(
        ("rule", "threads", "mem_mb", "runtime"),
        [
            ("linearise", 1, 2000, 10),  # the rule's own resources
            ("envmap", 1, 1000, 10),
            ("visibility", 8, 4000, 30),  # the profile's threads, the rule's memory
            ("transport", 8, 16000, 240),  # the profile's set-threads and set-resources
            ("relight", 8, 32000, 480),
        ],
    )
    def test_resources_reach_the_jobs(self, dry_run, rule, threads, mem_mb, runtime):
        proc, _, _ = dry_run
        jobs = [j for j in dry_run_jobs(proc.stdout + proc.stderr) if j["rule"] == rule]
        assert jobs
        for job in jobs:
            assert job["threads"] == threads
            assert job["resources"]["mem_mb"] == str(mem_mb)
            assert job["resources"]["runtime"] == str(runtime)

    def test_dry_run_submits_nothing(self, dry_run):
        _, env, _ = dry_run
        tools = {c["tool"] for c in calls(env)}
        assert not tools & {"sbatch", "srun"}


@pytest.mark.slow
@pytest.mark.xdist_group("tiny")
class TestSlurmSubmission:
    """One job (visibility) through the plugin for real: sbatch, the job step's srun, sacct."""

    def test_one_sbatch_with_the_resources(self, submitted):
        _, env, workdir, _ = submitted
        sbatch = [c["args"] for c in calls(env) if c["tool"] == "sbatch"]
        assert len(sbatch) == 1
        args = sbatch[0]
        pairs = set(itertools.pairwise(args))
        assert ("-p", PARTITION) in pairs
        assert ("--mem", "4000") in pairs
        assert ("-t", "30") in pairs
        assert "--cpus-per-task=8" in args
        assert ("-D", str(workdir)) in pairs
        assert any(a.startswith("--job-name") or a.startswith("relight_") for a in args)

    def test_the_job_step_ran_and_wrote_its_output(self, submitted):
        _, env, workdir, before = submitted
        srun = [c["args"] for c in calls(env) if c["tool"] == "srun"]
        assert len(srun) == 1
        # The step asks for the threads that the job's Snakemake (`--cores all`) grants: the
        # 8 of the allocation on a cluster node, at most the cores of this machine here.
        cpus = [int(a.split("=")[1]) for a in srun[0] if a.startswith("--cpus-per-task=")]
        assert len(cpus) == 1 and 1 <= cpus[0] <= 8
        out = workdir / "results/tiny/visibility/visibility.npz"
        assert out.stat().st_mtime_ns > before
        log = (workdir / "results/tiny/logs/visibility.log").read_text()
        assert re.search(r"visibility: (\d+)/\1 vertices \(100\.0 %\) done in", log), log

    def test_status_came_from_sacct(self, submitted):
        proc, env, _, _ = submitted
        queries = [c["args"] for c in calls(env) if c["tool"] == "sacct" and "--name" in c["args"]]
        assert queries and all(q[q.index("--name") + 1].startswith("relight_") for q in queries)
        assert "1 of 1 steps (100%) done" in proc.stdout + proc.stderr
