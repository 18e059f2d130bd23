"""Campaigns: `fluidbed sweep` runs, survives SIGKILL and SIGTERM, records failures, refuses
bad or changed campaigns, and emits Slurm/PBS job arrays that work.

The runs are real `fluidbed run` / `fluidbed resume` subprocesses of a tiny scene (6 mobile + 2
fixed spheres, free-draining hydrodynamics `stokes_drag`: no solver set-up, ~1-2 s of start-up
per run), so what is tested is the runner and the checkpoint contract, not the physics. The
subprocesses import this checkout (PYTHONPATH), the same interpreter as the tests.

Tolerances: none. Resumed runs must equal uninterrupted ones byte for byte (the checkpoint
holds the full state, README "Time stepping"), finished points must keep every byte of every
file, and the files' numbers are compared exactly.
"""
from __future__ import annotations

import csv
import hashlib
import inspect
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fluidbed_mpi import cli
from fluidbed_mpi.campaign.runner import other_fluidbed_runs, oversubscription_warning
from fluidbed_mpi.campaign.spec import (ATTEMPTS_FILE, campaign_from_dict, list_campaigns,
                                   load_campaign, load_resolved_campaign, point_id)
from fluidbed_mpi.config import apply_overrides
from fluidbed_mpi.io import open_trajectory, read_checkpoint

REPO = Path(__file__).resolve().parents[1]

#: The run contract of `fluidbed run` on SIGTERM (checkpoint, exit 75) is implemented in
#: cli.py by the lead; assertions about the run's own exit status need it.
HAS_SIGNAL_CONTRACT = "EXIT_INTERRUPTED" in inspect.getsource(cli)

TINY_SCENE = """
[box]
size = [10.0, 2.0, 20.0]
[particles]
n_mobile = 6
init = "random"
region_z = [2.0, 18.0]
[fixed_layer]
count = [2, 1]
[physics]
hydrodynamics = "stokes_drag"   # V = u_inf + F: no solver, runs are cheap
lubrication = false
[time]
dt = 0.1
t_end = 10.0
[output]
every = 5
checkpoint_every = 20
xdmf = false
plots = false
"""

#: Frame and checkpoint fields compared between a resumed and an uninterrupted run.
FRAME_FIELDS = ("positions", "U", "V", "time", "step", "E", "H", "collisions", "min_gap")


def env() -> dict[str, str]:
    e = dict(os.environ)
    e["PYTHONPATH"] = str(REPO) + (os.pathsep + e["PYTHONPATH"] if e.get("PYTHONPATH") else "")
    e.setdefault("OMP_NUM_THREADS", "1")
    e.setdefault("OPENBLAS_NUM_THREADS", "1")
    e["OMPI_MCA_rmaps_base_oversubscribe"] = "1"
    return e


def fluidbed(*args: str) -> list[str]:
    return [sys.executable, "-m", "fluidbed_mpi.cli", *args]


def make_campaign(tmp_path: Path, body: str, name: str = "c.toml") -> Path:
    (tmp_path / "tiny.toml").write_text(TINY_SCENE)
    path = tmp_path / name
    path.write_text(body)
    return path


def attempts(point_dir: Path) -> list[dict]:
    p = point_dir / ATTEMPTS_FILE
    return [json.loads(x) for x in p.read_text().splitlines()] if p.exists() else []


def file_hashes(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def read_summary(out: Path) -> tuple[list[str], list[dict]]:
    with open(out / "summary.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    with open(out / "summary.csv", newline="") as f:
        header = next(csv.reader(f))
    return header, rows


def run_reference(point_dir: Path, where: Path) -> subprocess.Popen:
    """An uninterrupted `fluidbed run` of a point's resolved scene, in its own folder."""
    where.mkdir()
    shutil.copy(point_dir / "scene.toml", where / "scene.toml")
    return subprocess.Popen(fluidbed("run", "scene.toml", "--output", "run.h5"), cwd=where,
                            env=env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def assert_same_run(a: Path, b: Path) -> None:
    """Two trajectories (and their checkpoints) hold the same numbers, bit for bit."""
    with open_trajectory(a) as ta, open_trajectory(b) as tb:
        assert ta.n_frames == tb.n_frames
        for name in FRAME_FIELDS:
            x, y = ta.read(name), tb.read(name)
            assert x.dtype == y.dtype and x.shape == y.shape, name
            assert x.tobytes() == y.tobytes(), name
    _, sa = read_checkpoint(a, state_cls=dict)
    _, sb = read_checkpoint(b, state_cls=dict)
    assert sorted(sa) == sorted(sb)
    for k in sa:
        assert np.asarray(sa[k]).tobytes() == np.asarray(sb[k]).tobytes(), k


def wait_for(cond, timeout: float, proc: subprocess.Popen | None = None, what: str = "") -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"sweep ended (exit {proc.returncode}) before {what}")
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


# --------------------------------------------------------------------------------------------
# Running, killing, re-running

KILL_CAMPAIGN = """
[campaign]
scene = "tiny.toml"
seeds = [1]
[campaign.grid]
"time.t_end" = [4.0, 30.0]        # two short points (40 steps) run first, then two long (300)
"physics.u_inf" = [0.1, 0.2]
"""


def test_sweep_killed_then_rerun_completes_bit_identically(tmp_path):
    camp = make_campaign(tmp_path, KILL_CAMPAIGN)
    out = tmp_path / "out"
    log = open(tmp_path / "sweep1.log", "wb")
    proc = subprocess.Popen(fluidbed("sweep", str(camp), "--out", str(out), "--jobs", "2"),
                            env=env(), stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)   # its own process group, runs included
    points = out / "points"

    def state():
        done, mid_run = [], []
        for d in sorted(points.glob("*")) if points.exists() else []:
            a = attempts(d)
            if a and a[-1]["event"] == "end" and a[-1]["exit_status"] == 0:
                done.append(d)
            elif a and a[-1]["event"] == "start" and (d / "run.ckpt.h5").exists():
                mid_run.append(d)
        return done, mid_run

    try:
        wait_for(lambda: all(state()), 90, proc, "a done point and a checkpointed running one")
        os.killpg(proc.pid, signal.SIGKILL)   # the sweep and every run, wherever they are
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        log.close()
    assert proc.returncode == -signal.SIGKILL
    done, _ = state()
    interrupted = [d for d in sorted(points.glob("*")) if d not in done
                   and attempts(d) and attempts(d)[-1]["event"] == "start"]
    assert done and interrupted, (done, interrupted)
    assert all("t_end=4_" in d.name for d in done)  # the short points ran first
    header, rows = read_summary(out)   # written atomically: readable after the kill
    assert len(rows) == 4
    before = {d.name: file_hashes(d) for d in done}
    # (a run killed before its first checkpoint starts again from scratch)
    ck_before = {d.name: read_checkpoint(d / "run.ckpt.h5", state_cls=dict)[1]["step"]
                 for d in interrupted if (d / "run.ckpt.h5").exists()}
    assert ck_before

    again = subprocess.run(fluidbed("sweep", str(camp), "--out", str(out), "--jobs", "2"),
                           env=env(), capture_output=True, text=True, timeout=120)
    assert again.returncode == 0, again.stdout + again.stderr
    refs = {d.name: run_reference(d, tmp_path / f"ref_{i}") for i, d in enumerate(interrupted)}

    # Finished points were not touched: same files, same bytes (the only file a re-run may add
    # is the point's cached analysis summary, when the kill came between the run and it)
    for d in done:
        after = file_hashes(d)
        assert {k: after.get(k) for k in before[d.name]} == before[d.name], d.name
        assert set(after) - set(before[d.name]) <= {"analysis.json"}, d.name
    # Every point is done; the columns are the grid keys as written, then seed, status, ...
    header, rows = read_summary(out)
    assert header[:7] == ["time.t_end", "physics.u_inf", "seed", "status", "wall_time_s",
                          "exit_status", "error"]
    assert [r["status"] for r in rows] == ["done"] * 4
    assert [(r["time.t_end"], r["physics.u_inf"]) for r in rows] == [
        ("4.0", "0.1"), ("4.0", "0.2"), ("30.0", "0.1"), ("30.0", "0.2")]
    assert {r["n_steps"] for r in rows} == {"40", "300"} and all(
        r["step"] == r["n_steps"] for r in rows)
    # The interrupted points were resumed from their checkpoints, and end where an
    # uninterrupted run ends, bit for bit.
    for d in interrupted:
        a = attempts(d)
        actions = [x["action"] for x in a if x["event"] == "start"]
        with open_trajectory(d / "run.h5") as tr:
            resumes = json.loads(tr.attrs["resumes_json"])
        if d.name in ck_before:
            assert actions == ["run", "resume"]
            n_steps = read_checkpoint(d / "run.ckpt.h5", state_cls=dict)[0].time.n_steps
            # (a run killed after its last checkpoint, before it exited, is complete: its
            # resume has nothing to add)
            expected = [ck_before[d.name]] if ck_before[d.name] < n_steps else []
            assert [r["checkpoint_step"] for r in resumes] == expected
            assert ck_before[d.name] >= 20
        else:
            assert actions == ["run", "run"] and resumes == []
    for i, d in enumerate(interrupted):
        ref = refs[d.name]
        err = ref.communicate(timeout=120)[1]     # (reads stderr as it comes: no full pipe)
        assert ref.returncode == 0, err
        assert_same_run(d / "run.h5", tmp_path / f"ref_{i}" / "run.h5")
    # A third run has nothing to do and touches nothing.
    hashes = {d.name: file_hashes(d) for d in points.glob("*")}
    third = subprocess.run(fluidbed("sweep", str(camp), "--out", str(out)), env=env(),
                           capture_output=True, text=True, timeout=60)
    assert third.returncode == 0 and "4 done, 0 to run" in third.stdout
    assert {d.name: file_hashes(d) for d in points.glob("*")} == hashes


FAIL_CAMPAIGN = """
[campaign]
scene = "tiny.toml"
[[campaign.points]]
"physics.u_inf" = 0.1
[[campaign.points]]                       # valid scene, but the run cannot start: no such file
"physics.u_inf" = 0.2
"particles.init" = "file"
"particles.file" = "no_such_positions.npy"
[[campaign.points]]
"physics.u_inf" = 0.3
"""


def test_failing_point_is_recorded_and_the_others_finish(tmp_path):
    camp = make_campaign(tmp_path, FAIL_CAMPAIGN)
    out = tmp_path / "out"
    r = subprocess.run(fluidbed("sweep", str(camp), "--out", str(out), "--jobs", "2"),
                       env=env(), capture_output=True, text=True, timeout=120)
    assert r.returncode == 1, r.stdout + r.stderr   # some point failed
    header, rows = read_summary(out)
    assert header[:2] == ["physics.u_inf", "particles.init"]
    assert [(r["physics.u_inf"], r["status"]) for r in rows] == [
        ("0.1", "done"), ("0.2", "failed"), ("0.3", "done")]   # the one after it ran too
    bad = rows[1]
    assert bad["exit_status"] == "2"                          # EXIT_INPUT of fluidbed run
    assert "particles.file" in bad["error"] and "no_such_positions.npy" in bad["error"]
    assert "no such file" in bad["error"]
    assert "failed" in r.stdout and "no_such_positions.npy" in r.stdout
    assert "finished: 2/3 done, 1 failed, 0 pending" in r.stdout
    assert "ETA" in r.stdout


def test_two_ranks_per_run_through_mpirun(tmp_path):
    camp = make_campaign(tmp_path, '[campaign]\nscene = "tiny.toml"\nseeds = [3]\n')
    out = tmp_path / "out"
    r = subprocess.run(fluidbed("sweep", str(camp), "--out", str(out), "--ranks", "2"),
                       env=env(), capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "1 at a time on 2 rank(s)" in r.stdout    # default jobs: 2 cores // 2 ranks
    _, rows = read_summary(out)
    assert [(x["point"], x["seed"], x["status"]) for x in rows] == [("seed3", "3", "done")]
    with open_trajectory(out / "points" / "seed3" / "run.h5") as tr:
        assert tr.solver_info["mpi_size"] == 2 and tr.scene.particles.seed == 3


# long enough (2000 steps, seconds) that both runs are still stepping when the signal comes;
# with 200 steps a run could finish between its first checkpoint and the signal (seen in CI
# once the runs' start-up got faster)
SIGTERM_CAMPAIGN = """
[campaign]
scene = "tiny.toml"
duration = 200.0
[campaign.grid]
"physics.u_inf" = [0.1, 0.2]
"""


def test_sigterm_is_forwarded_and_the_sweep_exits_75(tmp_path):
    """SIGTERM to the sweep alone: forwarded to the runs, exit 75, re-run completes exactly.

    With the run contract of cli.py (checkpoint on SIGTERM, exit 75) the runs' own exit
    status is 75 too; without it they die of the signal and continue from their periodic
    checkpoint, which the sweep handles the same way.
    """
    camp = make_campaign(tmp_path, SIGTERM_CAMPAIGN)
    out = tmp_path / "out"
    proc = subprocess.Popen(fluidbed("sweep", str(camp), "--out", str(out), "--jobs", "2"),
                            env=env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)
    dirs = [out / "points" / "physics.u_inf=0.1_seed1", out / "points" / "physics.u_inf=0.2_seed1"]
    try:
        wait_for(lambda: all((d / "run.ckpt.h5").exists() for d in dirs), 90, proc,
                 "both runs checkpointed")
        proc.send_signal(signal.SIGTERM)
        text, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 75, text
    assert "SIGTERM: forwarded to 2 run(s)" in text
    _, rows = read_summary(out)
    assert [r["status"] for r in rows] == ["pending", "pending"]
    assert all("interrupted" in r["error"] for r in rows)
    for d in dirs:
        end = attempts(d)[-1]
        assert end["event"] == "end" and end["interrupted"] is True
        if HAS_SIGNAL_CONTRACT:
            assert end["exit_status"] == 75
    again = subprocess.run(fluidbed("sweep", str(camp), "--out", str(out)), env=env(),
                           capture_output=True, text=True, timeout=120)
    assert again.returncode == 0, again.stdout + again.stderr
    ref = run_reference(dirs[0], tmp_path / "ref")
    err = ref.communicate(timeout=120)[1]         # (reads stderr as it comes: no full pipe)
    assert ref.returncode == 0, err
    assert_same_run(dirs[0] / "run.h5", tmp_path / "ref" / "run.h5")


# --------------------------------------------------------------------------------------------
# Bad input, changed campaigns


@pytest.mark.parametrize("body, message", [
    ('[campaign]\nscene = "thesis_cell"\n[campaign.grid]\n"physics.stoke" = [1.0]\n',
     'campaign.grid."physics.stoke": unknown key \'physics.stoke\' (did you mean physics.stokes?)'),
    ('[campaign]\nscene = "thesis_cell"\n[campaign.grid]\n"physics.u_inf" = []\n',
     'campaign.grid."physics.u_inf" = []: empty'),
    ('[campaign]\nscene = "thesis_cell"\n[campaign.grid]\n',
     "campaign.grid is empty"),
    ('[campaign]\nscene = "thesis_cell"\n[campaign.grid]\n"physics.stokes" = [1.0, -1.0]\n',
     "physics.stokes = -1.0: must be >= 0"),
    ('[campaign]\nscene = "thesis_cell"\n[campaign.set]\n"physics.u_inf" = 100.0\n',
     "physics.u_inf = 100.0: must be in [0, 100)"),
    ('[campaign]\nscene = "thesis_cell"\nseed = [1]\n',
     "unknown key campaign.seed (did you mean seeds?)"),
    ('[campaign]\nscene = "thesis_cell"\nseeds = [1, 1]\n', "campaign.seeds[1] = 1: repeated"),
    ('[campaign]\nscene = "thesis_cell"\nseeds = [-2]\n', "campaign.seeds[0] = -2: must be"),
    ('[campaign]\nseeds = [1]\n', "campaign.scene is missing"),
    ('[campaign]\nscene = "thesis_cel"\n', "campaign.scene = \"thesis_cel\""),
    ('[campaign]\nscene = "thesis_cell"\nduration = 50.0\n[campaign.set]\n"time.t_end" = 9.0\n',
     "campaign.duration and \"time.t_end\""),
    ('[campaign]\nscene = "thesis_cell"\n[campaign.set]\n"output.file" = "x.h5"\n',
     "output.file cannot be set in a campaign"),
    ('[campaign]\nscene = "thesis_cell"\n[campaign.set]\n"physics.u_inf" = 0.1\n'
     '[campaign.grid]\n"physics.u_inf" = [0.2]\n', "not both"),
    ('[campaign]\nscene = "thesis_cell"\n[campaign.grid]\n"time.dt" = [0.1, 200.0]\n',
     "time.t_end = 100.0 with time.dt = 200.0"),
    ('[campaign]\nscene = "thesis_cell"\n[[campaign.points]]\n"physics.u_inf" = 0.2\n'
     '[[campaign.points]]\n"physics.u_inf" = 0.2\n', "the same point as number 1"),
    ('[campaign]\nscene = "thesis_cell"\n[other]\n', "unknown top-level table or key 'other'"),
    ('[campaign]\nscene = "thesis_cell"\nseeds = [{a = 1}]\n',
     "campaign.seeds[0] = {...}: must be an integer >= 0"),
    ('[campaign]\nscene = "thesis_cell"\n[campaign.grid]\n"box.size" = [[34.0, {a = 1}, 9.0]]\n',
     'campaign.grid."box.size"[0][1]: expected a value'),
    ('[campaign]\nscene = "thesis_cell"\n[campaign.grid]\n"physics.u_inf" = 0.3\n',
     'campaign.grid."physics.u_inf" = 0.3: expected an array of values'),
    ('[campaign]\nscene = "thesis_cell"\n[campaign.grid]\n"box.size" = [[34.0, 2.0]]\n',
     "box.size = [34.0, 2.0]: expected an array of 3 numbers"),
])
def test_bad_campaign_is_refused_before_anything_runs(tmp_path, capsys, body, message):
    camp = tmp_path / "bad.toml"
    camp.write_text(body)
    out = tmp_path / "out"
    assert cli.main(["sweep", str(camp), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert str(camp) in err           # the file is named
    assert not out.exists()           # nothing was created, nothing ran


def test_unwritable_out_dir_and_bad_options(tmp_path, capsys):
    camp = tmp_path / "c.toml"
    camp.write_text('[campaign]\nscene = "thesis_cell"\n')
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    for argv, message in [
        (["--out", str(blocker / "out")], "--out"),                  # parent is a file
        (["--out", str(blocker)], "--out"),                          # DIR itself is a file
        (["--out", str(tmp_path / "o"), "--jobs", "0"], "--jobs 0: must be >= 1"),
        (["--out", str(tmp_path / "o"), "--ranks", "0"], "--ranks 0: must be >= 1"),
        (["--out", str(tmp_path / "o"), "--emit", "slurm", "--walltime", "00:05:00"],
         "--walltime '00:05:00': must be longer than 600 s"),
        ([], "--out DIR is required"),
    ]:
        assert cli.main(["sweep", str(camp), *argv]) == 2, argv
        assert message in capsys.readouterr().err, argv
    assert not (tmp_path / "o").exists()


def test_a_run_left_by_a_killed_sweep_is_not_started_twice(tmp_path, capsys, monkeypatch):
    camp = tmp_path / "c.toml"
    camp.write_text('[campaign]\nscene = "thesis_cell"\n')
    out = tmp_path / "out"
    assert cli.main(["sweep", str(camp), "--out", str(out), "--emit", "pbs"]) == 0
    d = out / "points" / "seed1"
    # A process working in the point's folder, recorded as the point's unfinished attempt.
    left = subprocess.Popen(["sleep", "60"], cwd=d)
    try:
        (d / ATTEMPTS_FILE).write_text(json.dumps(
            {"event": "start", "action": "run", "host": socket.gethostname(), "pid": left.pid})
            + "\n")
        capsys.readouterr()
        assert cli.main(["sweep", str(camp), "--out", str(out)]) == 2
        assert f"point seed1 is still being run by process {left.pid}" in capsys.readouterr().err
    finally:
        left.kill()
        left.wait()
    monkeypatch.setenv("FLUIDBED_MPIRUN", "no-such-mpirun")
    assert cli.main(["sweep", str(camp), "--out", str(out), "--ranks", "2"]) == 2
    assert "'no-such-mpirun' is not on PATH" in capsys.readouterr().err


def test_changed_campaign_refused_unless_forced(tmp_path, capsys):
    camp = tmp_path / "c.toml"
    text = '[campaign]\nscene = "thesis_cell"\n[campaign.grid]\n"physics.u_inf" = [0.1, 0.2]\n'
    camp.write_text(text)
    out = tmp_path / "out"
    assert cli.main(["sweep", str(camp), "--out", str(out), "--emit", "slurm"]) == 0
    marker = out / "points" / "physics.u_inf=0.2_seed1" / "log.txt"
    marker.write_text("a run's output\n")   # stands for data that must not be lost
    capsys.readouterr()

    camp.write_text(text.replace("0.2]", "0.3]"))
    assert cli.main(["sweep", str(camp), "--out", str(out), "--emit", "slurm"]) == 2
    err = capsys.readouterr().err
    assert 'campaign.grid."physics.u_inf": [0.1, 0.2] -> [0.1, 0.3]' in err
    assert "--force" in err
    assert cli.main(["sweep", str(camp), "--out", str(out)]) == 2   # running: refused as well

    assert cli.main(["sweep", str(camp), "--out", str(out), "--emit", "slurm", "--force"]) == 0
    assert sorted(p.name for p in (out / "points").iterdir()) == [
        "physics.u_inf=0.1_seed1", "physics.u_inf=0.3_seed1"]
    moved = list((out / "superseded").glob("physics.u_inf=0.2_seed1.*"))
    assert len(moved) == 1 and (moved[0] / "log.txt").read_text() == "a run's output\n"
    # A new grid key with two values renames the points; a point whose scene is unchanged
    # (thesis_cell has St = 10) keeps its folder under its new id.
    (out / "points" / "physics.u_inf=0.3_seed1" / "log.txt").write_text("kept\n")
    camp.write_text(text.replace("0.2]", "0.3]") + '"physics.stokes" = [10.0, 20.0]\n')
    assert cli.main(["sweep", str(camp), "--out", str(out), "--emit", "slurm", "--force"]) == 0
    assert sorted(p.name for p in (out / "points").iterdir()) == [
        "physics.u_inf=0.1_physics.stokes=10_seed1", "physics.u_inf=0.1_physics.stokes=20_seed1",
        "physics.u_inf=0.3_physics.stokes=10_seed1", "physics.u_inf=0.3_physics.stokes=20_seed1"]
    kept = out / "points" / "physics.u_inf=0.3_physics.stokes=10_seed1" / "log.txt"
    assert kept.read_text() == "kept\n"
    assert len(list((out / "superseded").iterdir())) == 1
    # A scene file edited by hand is a difference too.
    base = tmp_path / "base.toml"
    base.write_text(TINY_SCENE)
    camp.write_text('[campaign]\nscene = "base.toml"\n')
    out2 = tmp_path / "out2"
    assert cli.main(["sweep", str(camp), "--out", str(out2), "--emit", "pbs"]) == 0
    base.write_text(TINY_SCENE.replace("t_end = 10.0", "t_end = 20.0"))
    assert cli.main(["sweep", str(camp), "--out", str(out2), "--emit", "pbs"]) == 2
    assert 'resolved.scenes."base.toml".time.t_end: 10.0 -> 20.0' in capsys.readouterr().err


# --------------------------------------------------------------------------------------------
# Campaign files: points, ids, shipped campaigns


def test_grid_points_seeds_and_ids():
    c = campaign_from_dict({"campaign": {
        "scene": "thesis_cell", "seeds": [1, 2], "duration": 50.0, "output_every": 5,
        "set": {"accuracy.tol": 1e-3},
        "grid": {"physics.stokes": [1.0, 10.0], "physics.u_inf": [0.3]},
        "points": [{"physics.stokes": 100.0, "box.size": [34.0, 2.0, 75.0]}]}})
    assert c.columns == ("physics.stokes", "physics.u_inf", "box.size")
    ids = [p.id for p in c.points]
    # u_inf takes one value in the grid: it does not name the grid points
    assert ids == ["physics.stokes=1_seed1", "physics.stokes=1_seed2",
                   "physics.stokes=10_seed1", "physics.stokes=10_seed2",
                   "physics.stokes=100_box.size=34x2x75_seed1",
                   "physics.stokes=100_box.size=34x2x75_seed2"]
    p = c.points[5]
    s = p.scene
    assert (s.physics.stokes, s.physics.u_inf, s.box.size, s.particles.seed) == (
        100.0, 0.3, (34.0, 2.0, 75.0), 2)
    assert (s.time.t_end, s.output.every, s.accuracy.tol, s.output.file) == (
        50.0, 5, 1e-3, "run.h5")
    assert p.column("physics.u_inf") == 0.3     # from the base scene: not set by the point
    # The scene is exactly what apply_overrides makes of the base scene.
    from fluidbed_mpi.config import load_scene
    assert s == apply_overrides(load_scene("thesis_cell"), list(p.overrides))
    # ids: sanitised, deterministic, cut with a hash when too long
    assert point_id([("solver.options", "-fb_ksp_type gmres")], 1) == \
        "solver.options=-fb_ksp_type-gmres_seed1"
    long = point_id([("solver.options", "x" * 200)], 1)
    assert len(long) == 96 and long == point_id([("solver.options", "x" * 200)], 1)
    assert long != point_id([("solver.options", "x" * 199 + "y")], 1)


@pytest.mark.parametrize("body", [KILL_CAMPAIGN, FAIL_CAMPAIGN])
def test_resolved_campaign_file_round_trips(tmp_path, body):
    c = load_campaign(make_campaign(tmp_path, body))
    path = tmp_path / "campaign.toml"
    path.write_text(c.resolved_toml())
    back = load_resolved_campaign(path)
    assert [p.id for p in back.points] == [p.id for p in c.points]
    assert [p.scene for p in back.points] == [p.scene for p in c.points]
    assert back.columns == c.columns
    files = {p.scene.particles.file for p in c.points} - {""}
    # a relative particles.file is made absolute: each run starts in its own folder
    assert files == set() or files == {str(Path.cwd() / "no_such_positions.npy")}


def test_shipped_campaigns_validate():
    names = list_campaigns()
    assert {"fig4_1_map", "st_line_u0.3", "uinf_line_st10", "other_cells"} <= set(names)
    fig = load_campaign("fig4_1_map")
    assert len(fig.points) >= 60
    assert {p.scene.box.size for p in fig.points} == {(34.0, 2.0, 100.0)}
    st = load_campaign("st_line_u0.3")
    assert {p.scene.physics.u_inf for p in st.points} == {0.3}
    assert len({p.scene.physics.stokes for p in st.points}) >= 8
    ui = load_campaign("uinf_line_st10")
    assert {p.scene.physics.stokes for p in ui.points} == {10.0}
    assert len({p.scene.physics.u_inf for p in ui.points}) >= 8
    assert min(p.scene.time.t_end for p in ui.points) >= 1000.0
    cells = load_campaign("other_cells")
    sizes = {(p.scene.n_total, p.scene.box.size) for p in cells.points}
    assert {(260, (14.0, 2.0, 250.0)), (266, (34.0, 2.0, 75.0)), (266, (34.0, 2.0, 50.0)),
            (276, (70.0, 2.0, 70.0))} <= sizes


# --------------------------------------------------------------------------------------------
# Emitted cluster scripts


def _shim(folder: Path, name: str, body: str) -> None:
    p = folder / name
    p.write_text("#!/bin/bash\n" + body)
    p.chmod(0o755)


def test_emitted_slurm_and_pbs_scripts(tmp_path, capsys):
    camp = make_campaign(tmp_path, KILL_CAMPAIGN.replace("[4.0, 40.0]", "[2.0, 3.0]"))
    out = tmp_path / "out"
    assert cli.main(["sweep", str(camp), "--out", str(out), "--emit", "slurm", "--ranks", "2",
                     "--walltime", "2:00:00"]) == 0
    printed = capsys.readouterr().out
    assert printed.strip().splitlines()[-1] == f"bash {out / 'slurm' / 'submit.sh'}"
    assert cli.main(["sweep", str(camp), "--out", str(out), "--emit", "pbs", "--ranks", "2",
                     "--walltime", "2:00:00"]) == 0
    for script in ("slurm/array.sbatch", "slurm/collect.sbatch", "slurm/submit.sh",
                   "pbs/array.pbs", "pbs/collect.pbs", "pbs/submit.sh"):
        r = subprocess.run(["bash", "-n", str(out / script)], capture_output=True, text=True)
        assert r.returncode == 0, (script, r.stderr)
    sb = (out / "slurm" / "array.sbatch").read_text()
    directives = [ln for ln in sb.splitlines() if ln.startswith("#SBATCH")]
    assert directives == [
        "#SBATCH --job-name=c", "#SBATCH --array=0-3", "#SBATCH --ntasks=2",
        "#SBATCH --cpus-per-task=1", "#SBATCH --time=2:00:00", "#SBATCH --signal=USR1@300",
        "#SBATCH --requeue", "#SBATCH --open-mode=append",
        f"#SBATCH --output={out}/slurm/logs/%A_%a.out"]
    submit = (out / "slurm" / "submit.sh").read_text()
    assert "sbatch --parsable \"$@\" \"$HERE/array.sbatch\"" in submit
    assert "--dependency=afterany:$jid \"$HERE/collect.sbatch\"" in submit
    assert "sweep --collect --out" in (out / "slurm" / "collect.sbatch").read_text()
    pbs = (out / "pbs" / "array.pbs").read_text()
    assert [ln for ln in pbs.splitlines() if ln.startswith("#PBS")] == [
        "#PBS -N c", "#PBS -J 0-3", "#PBS -l select=1:ncpus=2:mpiprocs=2",
        "#PBS -l walltime=02:00:00", "#PBS -j oe", f"#PBS -o {out}/pbs/logs/", "#PBS -r y"]
    assert "timeout --preserve-status -s USR1 -k 150 6900 ${FLUIDBED_MPIRUN:-mpirun} -n 2" in pbs
    assert "-W depend=afterany:$jid" in (out / "pbs" / "submit.sh").read_text()

    # Run array tasks here, with stand-ins for srun (runs the command on 1 rank), scontrol
    # (records its arguments) and mpirun (drops -n R).
    bin_ = tmp_path / "bin"
    bin_.mkdir()
    _shim(bin_, "srun", 'exec "$@"\n')
    _shim(bin_, "srun75", "exit 75\n")
    _shim(bin_, "scontrol", f'echo "$@" >> {tmp_path}/scontrol.args\n')
    _shim(bin_, "mpirun", 'shift 2; exec "$@"\n')
    e = dict(env(), PATH=f"{bin_}{os.pathsep}{os.environ['PATH']}", SLURM_ARRAY_JOB_ID="99")

    def task(script: str, **extra: str) -> subprocess.CompletedProcess:
        return subprocess.run(["bash", str(out / script)], env=dict(e, **extra),
                              capture_output=True, text=True, timeout=120)

    r = task("slurm/array.sbatch", SLURM_ARRAY_TASK_ID="0")
    assert r.returncode == 0, r.stdout + r.stderr
    r = task("slurm/array.sbatch", SLURM_ARRAY_TASK_ID="0")
    assert r.returncode == 0 and "done already" in r.stdout
    r = task("slurm/array.sbatch", SLURM_ARRAY_TASK_ID="1", FLUIDBED_SRUN="srun75")
    assert r.returncode == 0, r.stdout + r.stderr             # requeued: the task ends well
    assert (tmp_path / "scontrol.args").read_text() == "requeue 99_1\n"
    r = task("pbs/array.pbs", PBS_ARRAY_INDEX="2")
    assert r.returncode == 0, r.stdout + r.stderr
    r = task("slurm/array.sbatch", SLURM_ARRAY_TASK_ID="4")
    assert r.returncode == 2 and "outside 0..3" in r.stderr

    r = subprocess.run(fluidbed("sweep", "--collect", "--out", str(out)), env=env(),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    _, rows = read_summary(out)
    assert [x["status"] for x in rows] == ["done", "pending", "done", "pending"]
    assert rows[1]["exit_status"] == "75" and "interrupted" in rows[1]["error"]


def test_cluster_templates_for_one_large_run():
    folder = REPO / "scripts" / "cluster"
    for name, directive in (("large_run.slurm", "#SBATCH"), ("large_run.pbs", "#PBS")):
        text = (folder / name).read_text()
        r = subprocess.run(["bash", "-n", str(folder / name)], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        assert any(ln.startswith(directive) for ln in text.splitlines())
        # The default overrides make a valid 1e6-sphere scene.
        line = next(ln for ln in text.splitlines() if ln.startswith("SET="))
        overrides = line.split('"')[1].split()
        from fluidbed_mpi.config import load_scene
        scene = apply_overrides(load_scene("bed3d"), overrides)
        assert scene.particles.n_mobile == 1_000_000


# --------------------------------------------------------------------------------------------
# Analysis columns (fluidbed_mpi.analysis.observables.summarize, when it exists)


def _fake_done_run(out: Path, point, n_steps: int) -> None:
    """A finished run in a point folder, written in-process by test_output's fake dynamics."""
    sys.path.insert(0, str(Path(__file__).parent))
    from test_output import FakeSimulation
    from fluidbed_mpi.io import TrajectoryWriter
    d = out / "points" / point.id
    with TrajectoryWriter(d / "run.h5", point.scene, None) as w:
        FakeSimulation(point.scene, None, w).run(n_steps)
    with open(d / ATTEMPTS_FILE, "w") as f:
        f.write(json.dumps({"event": "start", "action": "run"}) + "\n")
        f.write(json.dumps({"event": "end", "exit_status": 0, "wall_time_s": 1.5}) + "\n")


def test_summary_takes_the_analysis_numbers(tmp_path, monkeypatch):
    import types
    from fluidbed_mpi.campaign.directory import prepare_directory, write_summary
    camp = load_campaign(make_campaign(tmp_path, '[campaign]\nscene = "tiny.toml"\n'
                                       '[campaign.grid]\n"physics.u_inf" = [0.1, 0.2, 0.3]\n'))
    out = tmp_path / "out"
    prepare_directory(camp, out)
    calls = []

    def summarize(path):
        calls.append(Path(path).parent.name)
        if "0.2" in str(path):
            raise ValueError("no steady state")
        return {"E_bar": np.float64(0.125), "n_bubbles": 3, "regime": "bubbling",
                "E_series": np.zeros(4)}             # not a scalar: not a column

    monkeypatch.setitem(sys.modules, "fluidbed_mpi.analysis.observables",
                        types.SimpleNamespace(summarize=summarize))
    for p in camp.points[:2]:
        _fake_done_run(out, p, p.scene.time.n_steps)
    write_summary(camp, out)
    write_summary(camp, out)            # cached in analysis.json: summarize runs once per point
    assert sorted(calls) == ["physics.u_inf=0.1_seed1", "physics.u_inf=0.2_seed1"]
    header, rows = read_summary(out)
    assert header[-4:] == ["E_bar", "n_bubbles", "regime", "analysis_error"]
    assert [r["status"] for r in rows] == ["done", "done", "pending"]
    assert (rows[0]["E_bar"], rows[0]["n_bubbles"], rows[0]["regime"]) == ("0.125", "3",
                                                                          "bubbling")
    assert rows[1]["analysis_error"] == "ValueError: no steady state" and rows[1]["E_bar"] == ""
    assert rows[2]["E_bar"] == "" and rows[2]["wall_time_s"] == "0"
    assert rows[0]["wall_time_s"] == "1.5"


def test_eta_from_the_runs_progress_lines(tmp_path):
    """ETA = (points left, a running one counted by the fraction its log reports) x time per
    point / jobs. The time per point comes from finished points, else from the running ones'
    progress since they started (a resumed run from the fraction its checkpoint had)."""
    from fluidbed_mpi.campaign.directory import prepare_directory
    from fluidbed_mpi.campaign.runner import Sweep, _Running
    camp = load_campaign(make_campaign(tmp_path, '[campaign]\nscene = "tiny.toml"\n'
                                       '[campaign.grid]\n"physics.u_inf" = [0.1, 0.2, 0.3, 0.4]\n'))
    out = tmp_path / "out"
    prepare_directory(camp, out)
    sweep = Sweep(camp, out, jobs=2)
    now = time.monotonic()
    for p, start_fraction, text in (
            (camp.points[0], 0.0, "[fluidbed]  40.0%  step 40/100  t = 4\n"
                                  "[fluidbed]  50.0%  step 50/100  t = 5  elapsed 0:00:10\n"),
            (camp.points[1], 0.4, "\r[###.......]  45.0%  step 45/100  t = 4.5"       # a bar
                                  "\r[####......]  50.0%  step 50/100  t = 5  ETA 0:00:10")):
        log = out / "points" / p.id / "log.txt"
        log.write_text("=== attempt 1\n" + text)
        sweep.running[p.id] = _Running(p, None, now - 10.0, None, False, start_fraction)
    # rates: 10 s / 0.5 = 20 s per point, 10 s / (0.5 - 0.4) = 100 s per point: mean 60 s;
    # work left: 2 pending + 0.5 + 0.5 = 3 points; 2 jobs. (Tolerance: the clock moves on
    # by milliseconds between `now` and the call, against 10 s.)
    assert sweep.eta(4) == pytest.approx(3 * 60.0 / 2, rel=1e-3)
    sweep.durations = [12.0, 8.0]                 # finished points: 10 s per point
    assert sweep.eta(4) == pytest.approx(3 * 10.0 / 2, rel=1e-12)
    sweep.running.clear()
    sweep.durations = []
    assert sweep.eta(4) == float("inf")          # nothing to estimate from yet


def test_points_sharing_a_settled_bed_settle_it_once(tmp_path, monkeypatch):
    """Two points of one settled scene, 2 jobs: the second waits while the first settles the
    bed, then reads it from the cache (one settling, not two side by side)."""
    from fluidbed_mpi.campaign.runner import settle_cache_file
    scene = TINY_SCENE.replace('init = "random"', 'init = "settled"\nsettle_steps = 20')
    camp = make_campaign(tmp_path, '[campaign]\nscene = "tiny.toml"\n'
                         '[campaign.grid]\n"physics.u_inf" = [0.1, 0.2]\n')
    (tmp_path / "tiny.toml").write_text(scene)
    out = tmp_path / "out"
    e = env()
    e["FLUIDBED_CACHE_DIR"] = str(tmp_path / "cache")
    r = subprocess.run(fluidbed("sweep", str(camp), "--out", str(out), "--jobs", "2"),
                       env=e, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stdout + r.stderr
    first, second = load_campaign(camp).points
    assert f"hold {second.id}: {first.id} is settling the same bed" in r.stdout
    logs = [(out / "points" / p.id / "log.txt").read_text() for p in (first, second)]
    assert "read from the cache" not in logs[0] and "read from the cache" in logs[1]
    cached = list((tmp_path / "cache" / "settled").glob("*.npz"))
    assert len(cached) == 1
    # the file the sweep waited for is the one the run wrote
    monkeypatch.setenv("FLUIDBED_CACHE_DIR", e["FLUIDBED_CACHE_DIR"])
    assert settle_cache_file(first.scene) == cached[0]


def test_other_fluidbed_runs_are_seen_and_warned_about():
    # a process whose command line is that of a sweep's point (python -m fluidbed_mpi.cli run
    # ...) is found by its pid, and is gone from the list once it ends
    fake = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)",
                             "fluidbed_mpi.cli", "run", "scene.toml"])
    try:
        deadline = time.time() + 10
        while fake.pid not in other_fluidbed_runs() and time.time() < deadline:
            time.sleep(0.05)
        assert fake.pid in other_fluidbed_runs()
    finally:
        fake.kill()
        fake.wait()
    assert fake.pid not in other_fluidbed_runs()
    assert os.getpid() not in other_fluidbed_runs()
    # the warning: only when the others and this sweep's K x R exceed the cores
    assert oversubscription_warning([], 2, 1, 2) is None
    assert oversubscription_warning([11], 1, 1, 2) is None
    text = oversubscription_warning([11, 12], 1, 2, 2)
    assert text.startswith("warning: 2 other fluidbed run process(es)") and "pid 11, 12" in text
    assert "1 x 2" in text and "2 cores" in text and "docs/campaigns.md" in text
