"""The PETSc log events and stages of fluidbed_mpi.profiling.

A short run with logging on hits the events of every part of a step (far field, lubrication,
preconditioner, collisions, output), and the events change no result: the same run with
logging off writes the identical trajectory, bit for bit.  Marked ``mpi``: under mpirun -n 2
every rank checks its own counts (every rank runs every instrumented piece) and the trajectories
are compared on every rank.
"""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mpi4py import MPI
from petsc4py import PETSc

from fluidbed_mpi import profiling
from fluidbed_mpi.config import scene_from_dict
from fluidbed_mpi.io import TrajectoryWriter, open_trajectory
from fluidbed_mpi.profiling import EVENTS, STAGES, event, event_info, profiled, stage
from fluidbed_mpi.dynamics.simulation import Simulation

# a small thesis-like cell (as tests/test_dynamics.py SMALL_CELL): quasi-2D, so the planar
# reciprocal part, a fixed line, lubrication, St = 1 (elastic collisions), a frame every step
# and a checkpoint every 2 steps
SCENE = dict(
    box={"size": [12.0, 2.0, 16.0]},
    particles={"n_mobile": 12, "init": "lattice"},
    fixed_layer={"count": [3, 1]},
    physics={"u_inf": 0.3, "stokes": 1.0},
    time={"dt": 0.1, "t_end": 1.0, "scheme": "exp2"},
    output={"every": 1, "checkpoint_every": 2},
)
STEPS = 4
ROOT = Path(__file__).resolve().parents[1]


def _run(path):
    """STEPS steps of SCENE written to ``path`` (collective); returns the final State."""
    scene = scene_from_dict(SCENE)
    with TrajectoryWriter(path, scene, MPI.COMM_WORLD, overwrite=True) as w:
        sim = Simulation(scene, writer=w, log_steps=False)
        try:
            state = sim.run(STEPS)
        finally:
            sim.close()
    return state


def _all_ranks(ok: bool) -> bool:
    return MPI.COMM_WORLD.allreduce(bool(ok), op=MPI.LAND)


@pytest.mark.mpi
def test_events_hit_and_results_unchanged(tmp_path):
    comm = MPI.COMM_WORLD
    base = comm.bcast(str(tmp_path), root=0)
    # logging off for the reference run; if an earlier test (or -log_view) turned it on in this
    # process, our events are deactivated instead (PETSc cannot switch logging off again)
    was_on = PETSc.Log.isActive()
    if was_on:
        for name in EVENTS:
            event(name).deactivate()
    try:
        ref = _run(f"{base}/off.h5")
    finally:
        if was_on:
            for name in EVENTS:
                event(name).activate()
    PETSc.Log.begin()
    before = event_info()
    before_step = event_info(["FBStep", "FBOutput"], stage="FB Step")
    state = _run(f"{base}/on.h5")
    after = event_info()
    after_step = event_info(["FBStep", "FBOutput"], stage="FB Step")
    # event_info() without a stage reads the current one (Main Stage): the set-up before the
    # first step (the first solve, frame 0); the steps themselves count in stage "FB Step"
    hits = {n: after[n]["count"] - before[n]["count"] for n in EVENTS}
    steps = {n: after_step[n]["count"] - before_step[n]["count"] for n in after_step}
    assert _all_ranks(steps["FBStep"] == STEPS)
    assert _all_ranks(steps["FBOutput"] == STEPS)          # output.every = 1
    main_stage_hit = ["FBSolverSetUp", "FBSolve", "FBPairSearch", "FBLubAsm", "FBFarRealAsm",
                      "FBFarRealMult", "FBFarRecipSetUp", "FBFarPlanarApply", "FBNearPCSetUp"]
    assert _all_ranks(all(hits[n] > 0 for n in main_stage_hit)), hits
    in_steps = event_info(["FBCollide", "FBCheckpoint", "FBLubAsm", "FBFarPlanarApply",
                           "FBFarRealAsm", "FBNearPCSetUp"], stage="FB Step")
    assert _all_ranks(all(v["count"] > 0 and v["time"] >= 0.0 for v in in_steps.values()))
    # the events time, nothing else: the same bits with logging on and off
    assert _all_ranks(np.array_equal(state.positions, ref.positions)
                      and np.array_equal(state.U, ref.U) and np.array_equal(state.V, ref.V))
    with open_trajectory(f"{base}/off.h5") as a, open_trajectory(f"{base}/on.h5") as b:
        same = all(np.array_equal(a.read(n), b.read(n)) for n in ("positions", "U", "V", "time"))
        assert _all_ranks(same and a.n_frames == b.n_frames == STEPS)


def test_stages_nest_outermost_wins():
    """Inside "FB Settle" a "FB Step" is not pushed: the settling's steps count there."""
    PETSc.Log.begin()
    before = {s: event_info(["FBCheckpoint"], stage=s)["FBCheckpoint"]["count"] for s in STAGES}
    with stage("FB Settle"):
        with stage("FB Step"):
            with event("FBCheckpoint"):
                pass
    with stage("FB Step"):
        with event("FBCheckpoint"):
            pass
    after = {s: event_info(["FBCheckpoint"], stage=s)["FBCheckpoint"]["count"] for s in STAGES}
    assert after["FB Settle"] - before["FB Settle"] == 1
    assert after["FB Step"] - before["FB Step"] == 1
    assert not profiling._active_stage                     # every push popped


def test_event_ends_when_the_code_raises():
    PETSc.Log.begin()

    @profiled("FBRecovery")
    def fails():
        raise RuntimeError("boom")

    c0 = event_info(["FBRecovery"])["FBRecovery"]["count"]
    for _ in range(2):
        with pytest.raises(RuntimeError):
            fails()
    # a begin without its end would leave the event open, and PETSc would count the second
    # call as nested in the first (not at all)
    assert event_info(["FBRecovery"])["FBRecovery"]["count"] - c0 == 2


def test_unknown_names_are_refused():
    with pytest.raises(KeyError, match="FBTypo"):
        event("FBTypo")
    with pytest.raises(KeyError, match="FBTypo"):
        profiled("FBTypo")
    with pytest.raises(KeyError, match="FB Nothing"):
        stage("FB Nothing")
    # PETSc prints event names in a 16-character column
    assert all(len(n) <= 16 for n in EVENTS)


def test_cli_log_view_lists_the_events(tmp_path):
    """``fluidbed run ... -log_view :FILE``: PETSc's table has our stage and events (the CLI
    passes the option on after PETSc was imported, and switches logging on)."""
    log = tmp_path / "log.txt"
    cmd = [sys.executable, "-m", "fluidbed_mpi.cli", "run", "thesis_cell",
           "--set", "particles.init=random", "--set", "output.plots=false",
           "--set", "output.xdmf=false", "--set", "output.every=1", "--steps", "2",
           "--output", str(tmp_path / "run.h5"), "-log_view", f":{log}"]
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1",
               FLUIDBED_CACHE_DIR="off", PYTHONPATH=str(ROOT))
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    text = log.read_text()
    step_stage = text[text.index(": FB Step\n"):]            # the stage's event block
    step_stage = step_stage[:step_stage.index("\n---------")]
    rows = {p[0]: int(p[1]) for p in map(str.split, step_stage.splitlines())
            if len(p) > 2 and p[1].isdigit()}
    assert rows["FBStep"] == 2 and rows["FBOutput"] == 2
    for name in ("FBSolverSetUp", "FBSolve", "FBLubAsm", "FBFarRealAsm", "FBFarPlanarApply",
                 "FBNearPCSetUp", "FBCollide", "MatLUFactorNum", "KSPSolve"):
        assert rows.get(name, 0) > 0, name
