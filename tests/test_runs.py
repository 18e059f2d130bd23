"""The `fluidbed` command as a user runs it: every shipped scene, a stop signal, a failure.

These tests start `fluidbed` (or one MPI job running the CLI) as subprocesses, so they run in
the serial pass of scripts/test.sh only (not marked mpi); the scene smoke test itself runs on
2 MPI ranks.  The settled-bed cache is switched off (FLUIDBED_CACHE_DIR=off) except where a
test says otherwise.
"""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from fluidbed_mpi.dynamics.collisions import min_gap
from fluidbed_mpi.config import list_scenes, load_scene
from fluidbed_mpi.errors import EXIT_INTERRUPTED, EXIT_SOLVER
from fluidbed_mpi.geometry import Box
from fluidbed_mpi.io import checkpoint_path, open_trajectory, read_checkpoint

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def env(**extra):
    e = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1",
             FLUIDBED_CACHE_DIR="off", PYTHONPATH=str(ROOT))
    e.update(extra)
    return e


def mpirun(n):
    cmd = ["mpirun", "--oversubscribe", "-n", str(n)]
    if os.geteuid() == 0:
        cmd.insert(1, "--allow-run-as-root")
    return cmd


def fluidbed(*args):
    return [PY, "-m", "fluidbed_mpi.cli", *map(str, args)]


def test_every_shipped_scene_runs_on_two_ranks(tmp_path):
    # each shipped scene, as `fluidbed run NAME` would run it (settling shortened to 2 steps):
    # exit 0, status "finished", 3 frames (0, 1, 2), finite, no overlap in any frame
    r = subprocess.run(mpirun(2) + [PY, str(ROOT / "tests" / "scene_smoke.py"), str(tmp_path)],
                       env=env(), capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    status = json.loads((tmp_path / "status.json").read_text())
    assert sorted(status) == sorted(list_scenes())
    for name, code in status.items():
        assert code == 0, (name, r.stderr[-3000:])
        with open_trajectory(tmp_path / f"{name}.h5") as tr:
            assert tr.run_status.startswith("finished"), (name, tr.run_status)
            assert tr.n_frames == 3
            x = tr.read("positions")
            fixed = tr.fixed
            box = Box(tr.scene.box.size)
            q2 = tr.scene.physics.motion == "quasi2d"
            assert np.all(np.isfinite(x)) and np.all(np.isfinite(tr.read("U")))
            for frame in x:
                # no overlap beyond round-off (the input checks' 2 (1 - 1e-12))
                assert min_gap(frame, box, fixed, q2) >= -2.5e-12, name
            info = json.loads(tr.attrs.get("run_info_json", "{}"))
            if tr.scene.particles.init == "settled":
                assert info["settle"]["steps"] <= 2 and "status" in info["settle"]
                # the preparation the scene asks for (bed3d: the model; bed3d_1e4/1e5: free
                # draining), recorded
                assert (info["settle"]["hydrodynamics"]
                        == tr.scene.particles.settle_hydrodynamics), name
    # the shrunk scenes ran shrunk, with their own settling path (tests/scene_smoke.py)
    with open_trajectory(tmp_path / "bed3d_1e5.h5") as tr:
        assert tr.scene.particles.n_mobile == 2500 and tr.scene.box.size == (40.0, 40.0, 60.0)
        assert tr.scene.particles.settle_hydrodynamics == "stokes_drag"


def _small_scene_args(steps):
    # the thesis cell from a random start (no settling), one frame per step
    return ["--set", "particles.init=random", "--set", "output.every=1",
            "--set", "output.checkpoint_every=1000", "--set", "output.plots=false",
            "--set", "output.xdmf=false", "--steps", str(steps)]


def _final_state(path):
    _, st = read_checkpoint(path)
    return st


def test_stop_signal_checkpoints_and_resume_continues_bit_identically(tmp_path):
    # SIGTERM in the middle of a run: it ends the current step, checkpoints, exits 75 with one
    # message; `fluidbed resume` then reaches the end with the same bytes as a run that was
    # never interrupted (the checkpoint holds the whole state).  400 steps: long enough that the
    # signal, sent once 4 frames exist (polled every 0.3 s), lands inside the run loop (40
    # steps of the thesis cell take ~0.25 s since session 13, and the signal came after them)
    steps = 400
    a = tmp_path / "a.h5"
    p = subprocess.Popen(fluidbed("run", "thesis_cell", "--output", a, *_small_scene_args(steps)),
                         env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    n = 0
    while time.time() < deadline and p.poll() is None:
        time.sleep(0.3)
        try:
            with h5py.File(a, "r", libver="latest", swmr=True) as f:
                n = f["step"].shape[0]
        except (OSError, KeyError):
            continue
        if n >= 4:
            break
    assert p.poll() is None, "the run ended before it could be signalled"
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=120)
    assert p.returncode == EXIT_INTERRUPTED, err[-2000:]
    assert "Traceback" not in err and err.count("stopped by SIGTERM") == 1, err
    ck = _final_state(a)
    assert 0 < ck.step < steps
    with open_trajectory(a) as tr:
        assert tr.run_status.startswith("stopped: stopped by SIGTERM")
        assert int(tr.step[-1]) == ck.step
    r = subprocess.run(fluidbed("resume", a, "--steps", steps - ck.step), env=env(),
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    b = tmp_path / "b.h5"
    r = subprocess.run(fluidbed("run", "thesis_cell", "--output", b, *_small_scene_args(steps)),
                       env=env(), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    sa, sb = _final_state(a), _final_state(b)
    assert sa.step == sb.step == steps
    assert np.array_equal(sa.positions, sb.positions) and np.array_equal(sa.U, sb.U)
    with open_trajectory(a) as ta, open_trajectory(b) as tb:
        assert np.array_equal(ta.read("positions"), tb.read("positions"))
        assert ta.run_status.startswith("finished")


def test_solver_failure_is_one_message_a_status_and_a_checkpoint(tmp_path):
    # a solve that cannot converge (at most 1 Krylov iteration, every recovery off) after a
    # resume: exit 3, one line on stderr naming the KSP reason, no traceback, the trajectory's
    # status says so, and the checkpoint still holds the last good state
    a = tmp_path / "a.h5"
    r = subprocess.run(fluidbed("run", "thesis_cell", "--output", a, *_small_scene_args(2)),
                       env=env(), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    r = subprocess.run(mpirun(2) + fluidbed("resume", a, "--steps", "3", "-fb_ksp_max_it", "1",
                                            "-fb_recovery", "0"),
                       env=env(), capture_output=True, text=True, timeout=600)
    assert r.returncode == EXIT_SOLVER, r.stdout[-2000:] + r.stderr[-2000:]
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("fluidbed:")]
    assert len(lines) == 1 and "SolverError" in lines[0] and "DIVERGED" in lines[0], r.stderr
    assert "Traceback" not in r.stderr
    assert _final_state(a).step == 2
    with open_trajectory(a) as tr:
        assert tr.run_status.startswith("failed: run failed in step 3")
    # --verbose adds the traceback
    r = subprocess.run(fluidbed("resume", a, "--steps", "1", "--verbose", "-fb_ksp_max_it", "1",
                                "-fb_recovery", "0"),
                       env=env(), capture_output=True, text=True, timeout=600)
    assert r.returncode == EXIT_SOLVER and "Traceback" in r.stderr


def test_settled_bed_is_cached(tmp_path):
    # the settling stage runs once per scene: a second run reads the bed from the cache (same
    # bytes) and says so in the file
    args = ["--set", "particles.settle_steps=3", "--set", "output.plots=false",
            "--set", "output.xdmf=false", "--steps", "1"]
    cache = tmp_path / "cache"
    for name in ("a.h5", "b.h5"):
        r = subprocess.run(fluidbed("run", "thesis_cell", "--output", tmp_path / name, *args),
                           env=env(FLUIDBED_CACHE_DIR=str(cache)), capture_output=True,
                           text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-2000:]
    with open_trajectory(tmp_path / "a.h5") as ta, open_trajectory(tmp_path / "b.h5") as tb:
        ia, ib = (json.loads(t.attrs["run_info_json"])["settle"] for t in (ta, tb))
        assert not ia["from_cache"] and ib["from_cache"] and ia["steps"] == 3
        assert np.array_equal(ta.read("positions", 0), tb.read("positions", 0))
    assert len(list((cache / "settled").glob("*.npz"))) == 1


def test_info_tells_a_killed_run_from_a_finished_one(tmp_path):
    # SIGKILL leaves run_status "running" and HDF5's write flags set: `fluidbed info` must say
    # the writer was killed (it once said "closed cleanly"), and `fluidbed resume` recovers it
    a = tmp_path / "a.h5"
    p = subprocess.Popen(fluidbed("run", "thesis_cell", "--output", a, *_small_scene_args(400),
                                  "--set", "output.checkpoint_every=2"),
                         env=env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while time.time() < deadline and p.poll() is None:
        time.sleep(0.3)
        if checkpoint_path(a).exists():
            break
    assert p.poll() is None
    p.kill()
    p.wait(timeout=60)
    r = subprocess.run(fluidbed("info", a), env=env(), capture_output=True, text=True, timeout=120)
    assert r.returncode == 0
    status = next(ln for ln in r.stdout.splitlines() if ln.startswith("status:"))
    assert "writer killed" in status and "closed cleanly" not in status, status
    with open_trajectory(a) as tr:  # ... and says up to which step and time frames are complete
        step, t, ck = int(tr.step[-1]), float(tr.time[-1]), tr.checkpoint_info()
    assert f"frames complete up to step {step}, t = {t:.6g} a/U0" in status, status
    assert f"continues from the checkpoint at step {ck['step']}," in status, status
    r = subprocess.run(fluidbed("resume", a, "--steps", "1"), env=env(), capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    with open_trajectory(a) as tr:
        assert tr.closed_cleanly and tr.run_status.startswith("finished")


def test_info_reports_what_the_solver_used(tmp_path):
    # the trajectory records the solver's own description after its first solve, so a PETSc
    # option given on the command line shows in `fluidbed info` (it once printed a fixed
    # "gmres ... ILU(0)" whatever the run used)
    lines = {}
    for name, extra in (("default", []), ("ilu", ["-fb_sub_pc_type", "ilu"])):
        out = tmp_path / f"{name}.h5"
        r = subprocess.run(fluidbed("run", "thesis_cell", "--output", out, *_small_scene_args(1),
                                    *extra), env=env(), capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
        r = subprocess.run(fluidbed("info", out), env=env(), capture_output=True, text=True,
                           timeout=120)
        assert r.returncode == 0
        lines[name] = next(ln for ln in r.stdout.splitlines() if ln.startswith("solver:"))
        with open_trajectory(out) as tr:
            rec = tr.solver_info["solver"]
            assert rec["n_spheres"] == 266 and rec["pc_lub_cutoff"] == 4.0
    assert "gmres + redundant" in lines["default"], lines["default"]
    assert "gmres + asm(sub ilu)" in lines["ilu"], lines["ilu"]
