"""The emitted Slurm scripts on a real one-node Slurm (scripts/slurm_local.sh).

Skipped unless Slurm and munge are installed (Debian: ``apt-get install --no-install-recommends
slurm-wlm munge``) and the tests run as root (slurmd runs the jobs). The cluster is started in a
temporary folder for this module and stopped after it; nothing under /etc is used.

What is checked: ``submit.sh`` submits a 3-task array and its dependent aggregation job; every
task runs its point through ``srun`` and records its attempt (with the Slurm job id); the
aggregation job rebuilds summary.csv with every point done; a campaign on 2 ranks runs as a
2-task srun step (the trajectory says mpi_size 2). Numbers are compared exactly (none is a
tolerance): statuses, step counts, the MPI size.
"""
from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from test_campaign import TINY_SCENE, env

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "scripts" / "slurm_local.sh"

_missing = [exe for exe in ("munged", "slurmctld", "slurmd", "sbatch", "squeue")
            if shutil.which(exe) is None]
pytestmark = pytest.mark.skipif(
    bool(_missing) or os.geteuid() != 0,
    reason=("Slurm is not installed (missing " + ", ".join(_missing) + "; apt-get install "
            "--no-install-recommends slurm-wlm munge)") if _missing else
    "needs root (slurmd runs the jobs of a one-node test cluster)")


@pytest.fixture(scope="module")
def slurm(tmp_path_factory):
    state = tmp_path_factory.mktemp("slurm")
    r = subprocess.run(["bash", str(SCRIPT), "start", str(state)], capture_output=True,
                       text=True, timeout=120)
    if r.returncode != 0:
        logs = "".join(p.read_text(errors="replace")[-2000:] for p in (state / "log").glob("*"))
        subprocess.run(["bash", str(SCRIPT), "stop", str(state)], timeout=60)
        pytest.fail(f"scripts/slurm_local.sh start failed: {r.stdout}{r.stderr}{logs}")
    e = dict(env(), SLURM_CONF=str(state / "slurm.conf"), FLUIDBED_PYTHON=sys.executable)
    for var in [k for k in e if k.startswith("SLURM_") and k != "SLURM_CONF"]:
        del e[var]  # not from an enclosing allocation
    try:
        yield e
    finally:
        subprocess.run(["scancel", "--user=root"], env=e, timeout=60)
        subprocess.run(["bash", str(SCRIPT), "stop", str(state)], timeout=60)


def _emit_and_submit(tmp_path: Path, e: dict, body: str, ranks: int) -> Path:
    (tmp_path / "tiny.toml").write_text(TINY_SCENE)
    camp = tmp_path / "c.toml"
    camp.write_text(body)
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "fluidbed_mpi.cli", "sweep", str(camp), "--out",
                        str(out), "--emit", "slurm", "--ranks", str(ranks), "--walltime",
                        "00:30:00"], env=e, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    submit = r.stdout.strip().splitlines()[-1]
    assert submit == f"bash {out / 'slurm' / 'submit.sh'}"
    s = subprocess.run(submit.split(), env=e, capture_output=True, text=True, timeout=60)
    assert s.returncode == 0, s.stdout + s.stderr
    assert "submitted array job" in s.stdout
    return out


def _wait_until_idle(e: dict, out: Path, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while True:
        q = subprocess.run(["squeue", "-h", "-o", "%i %T %R"], env=e, capture_output=True,
                           text=True, timeout=30)
        if q.returncode == 0 and not q.stdout.strip():
            return
        if time.monotonic() > deadline:
            logs = "\n".join(p.read_text(errors="replace")[-1500:]
                             for p in (out / "slurm" / "logs").glob("*"))
            node = subprocess.run(["scontrol", "show", "node"], env=e, capture_output=True,
                                  text=True, timeout=30).stdout
            raise AssertionError(f"jobs still queued after {timeout} s:\n{q.stdout}\n{node}\n"
                                 f"{logs}")
        time.sleep(0.5)


def _summary(out: Path) -> list[dict]:
    with open(out / "summary.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_array_and_aggregation_job(slurm, tmp_path):
    body = ('[campaign]\nscene = "tiny.toml"\n[campaign.grid]\n'
            '"physics.u_inf" = [0.1, 0.2, 0.3]\n')
    out = _emit_and_submit(tmp_path, slurm, body, ranks=1)
    _wait_until_idle(slurm, out)
    rows = _summary(out)        # written by the aggregation job, after the array
    assert [(r["physics.u_inf"], r["status"], r["step"]) for r in rows] == [
        ("0.1", "done", "100"), ("0.2", "done", "100"), ("0.3", "done", "100")]
    jobs = set()
    for r in rows:
        a = [json.loads(x) for x in
             (out / "points" / r["point"] / "attempts.jsonl").read_text().splitlines()]
        assert [x["event"] for x in a] == ["start", "end"] and a[1]["exit_status"] == 0
        jobs.add(a[0]["job"].split("_")[0])
    assert len(jobs) == 1                                   # one array job
    logs = sorted(p.name for p in (out / "slurm" / "logs").iterdir())
    assert len([n for n in logs if not n.startswith("collect_")]) == 3
    assert len([n for n in logs if n.startswith("collect_")]) == 1


def test_two_rank_job(slurm, tmp_path):
    out = _emit_and_submit(tmp_path, slurm, '[campaign]\nscene = "tiny.toml"\nseeds = [5]\n',
                           ranks=2)
    _wait_until_idle(slurm, out)
    rows = _summary(out)
    assert [(r["point"], r["status"]) for r in rows] == [("seed5", "done")]
    from fluidbed_mpi.io import open_trajectory
    with open_trajectory(out / "points" / "seed5" / "run.h5") as tr:
        assert tr.solver_info["mpi_size"] == 2
        assert int(tr.step[-1]) == 100


def test_exit_75_requeues_the_task(slurm, tmp_path):
    """A task whose run exits 75 (interrupted after its checkpoint) requeues itself and runs
    again under the same array task id. The first "run" is a stand-in that only exits 75 (the
    checkpoint-on-signal contract is `fluidbed run`'s and tested with it); the requeued task
    then does the real run. slurm_local.sh sets cred_expire=10 and sched_interval=2 so the
    requeued task starts ~10 s later (Slurm's defaults: ~2-3 minutes)."""
    wrapper = tmp_path / "python_first_75.sh"
    marker = tmp_path / "first_call_done"
    wrapper.write_text(f"#!/bin/bash\nif [ ! -f {marker} ]; then touch {marker}; exit 75; fi\n"
                       f'exec {sys.executable} "$@"\n')
    wrapper.chmod(0o755)
    out = _emit_and_submit(tmp_path, dict(slurm, FLUIDBED_PYTHON=str(wrapper)),
                           '[campaign]\nscene = "tiny.toml"\n', ranks=1)
    _wait_until_idle(slurm, out)
    a = [json.loads(x) for x in (out / "points" / "seed1" / "attempts.jsonl").read_text()
         .splitlines()]
    assert [(x["event"], x.get("exit_status")) for x in a] == [
        ("start", None), ("end", 75), ("start", None), ("end", 0)]
    assert a[0]["job"] == a[2]["job"] and a[0]["job"].endswith("_0")   # the same task, requeued
    rows = _summary(out)
    assert [(r["status"], r["step"], r["attempts"]) for r in rows] == [("done", "100", "2")]
