#!/usr/bin/env python3
"""Time per step of the default scene (thesis cell) in a moving, colliding bed. Prints; asserts nothing.

    .venv/bin/python bench/bench_thesis_step.py [--steps 50] [--spin-up 10] [--set KEY=VALUE ...]
    mpirun -n 2 .venv/bin/python bench/bench_thesis_step.py

Scene thesis_cell (256 mobile + 10 fixed, (34, 2, 100), quasi-2D, St 10, u_inf 0.3, dt 0.1,
tol 1e-4, lub_cutoff 10, max_displacement 0.25, scheme exp2ab unless --set changes it) with
``particles.init = random`` (skips the ~1 min settling), run untimed for ``--spin-up`` time units
so that the spheres have fallen onto the distributor and collide (the first steps from rest are
cheaper: smooth motion, good warm starts), then ``--steps`` timed steps.  "1000 t.u." projects
the time for 1000 a/U0 at this rate (the issue's target: 600 s on 2 cores).

Then the timed steps' breakdown by PETSc log event (`fluidbed_mpi.profiling`: ours and some of
PETSc's; stage "FB Step", the spin-up subtracted): calls and milliseconds per step, the slowest
rank's time.  Times are inclusive (an event contains the events nested in it; the "in" column
says where each sits).  Other arguments are PETSc options (``-log_view`` prints PETSc's full table
at the end; ``-fb_sub_pc_type ilu`` ...).
"""
import argparse
import sys
import time

from mpi4py import MPI

ap = argparse.ArgumentParser()
ap.add_argument("--steps", type=int, default=50)
ap.add_argument("--spin-up", type=float, default=10.0)
ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
args, petsc_args = ap.parse_known_args()
import petsc4py  # noqa: E402  (the PETSc options must reach petsc4py.init before PETSc starts)
petsc4py.init([sys.argv[0]] + petsc_args)
from petsc4py import PETSc  # noqa: E402

import fluidbed_mpi as fb  # noqa: E402
from fluidbed_mpi.config import apply_overrides  # noqa: E402
from fluidbed_mpi.profiling import event_info  # noqa: E402

PETSc.Log.begin()   # the per-event table reads PETSc's log (also without -log_view)
comm = MPI.COMM_WORLD
# (event, where it sits) in the order of the table; the PETSc events are those of the solve
BREAKDOWN = [
    ("FBStep", "the step"), ("FBSolverSetUp", "FBStep"), ("FBPairSearch", "SolverSetUp, Collide"),
    ("FBFarRealAsm", "SolverSetUp"), ("FBFarRecipSetUp", "SolverSetUp"),
    ("FBLubAsm", "SolverSetUp"), ("FBNearPCSetUp", "SolverSetUp (K), Solve (factor)"),
    ("MatLUFactorNum", "FBNearPCSetUp"), ("FBSolve", "FBStep"), ("KSPSolve", "FBSolve"),
    ("MatMult", "FBSolve (A, M_inf, R_lub)"), ("FBFarRealMult", "MatMult of M_inf"),
    ("FBFarPlanarApply", "MatMult of M_inf"), ("FBFarRecipApply", "MatMult of M_inf"),
    ("PCApply", "KSPSolve"), ("FBLongWaveSetUp", "FBSolve"), ("FBLongWaveApply", "PCApply"),
    ("FBRecovery", "FBSolve"), ("FBCollide", "FBStep"), ("FBOverlapProj", "FBCollide"),
    ("FBOutput", "FBStep"), ("FBCheckpoint", "FBStep"),
]
sc = apply_overrides(fb.load_scene("thesis_cell"),
                     ["particles.init=random", "time.t_end=100000"] + list(args.set))
sim = fb.Simulation(sc, log_steps=False)
sim.run(max(1, int(round(args.spin_up / sc.time.dt))))
rec = []
names = [n for n, _ in BREAKDOWN]
comm.Barrier()
ev0 = event_info(names, stage="FB Step")
t0 = time.perf_counter()
c0 = time.process_time()
sim.run(args.steps, callback=lambda s, x: rec.append(x))
wall = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
ev1 = event_info(names, stage="FB Step")
# CPU seconds of this process: on a loaded machine a better measure of the work than the wall
# time (1 rank; with several ranks MPI's busy waiting counts as CPU time too)
cpu = comm.allreduce(time.process_time() - c0, op=MPI.MAX)
sim.close()
solves = sum(x.solves for x in rec)
its = sum(x.iterations for x in rec)
per_step = wall / args.steps
if comm.rank == 0:
    print(f"thesis_cell {sc.time.scheme}, {comm.size} rank(s), steps {args.steps} after "
          f"t = {args.spin_up}, collisions {sum(x.collisions for x in rec)}, "
          f"CPU s/step (max over ranks) {cpu / args.steps:.3f}")
    print("| ranks | scheme | s/step | solves/step | GMRES its/solve | s/solve | 1000 t.u. (s) |")
    print("|---|---|---|---|---|---|---|")
    print(f"| {comm.size} | {sc.time.scheme} | {per_step:.3f} | {solves / args.steps:.2f} | "
          f"{its / solves:.1f} | {wall / solves:.3f} | {per_step * 1000.0 / sc.time.dt:.0f} |")
# the slowest rank's time of each event over the timed steps (a collective: every rank)
dt_ev = {n: comm.allreduce(ev1[n]["time"] - ev0[n]["time"], op=MPI.MAX) for n in names}
dc_ev = {n: comm.allreduce(ev1[n]["count"] - ev0[n]["count"], op=MPI.MAX) for n in names}
if comm.rank == 0:
    step_t = dt_ev["FBStep"] or float("nan")
    print(f"\nper event, {args.steps} timed steps (stage FB Step, max over ranks; inclusive times)")
    print("| event | in | calls/step | ms/step | % of FBStep |")
    print("|---|---|---|---|---|")
    for n, where in BREAKDOWN:
        if dc_ev[n] == 0:
            continue
        print(f"| {n} | {where} | {dc_ev[n] / args.steps:.2f} | "
              f"{1e3 * dt_ev[n] / args.steps:.2f} | {100.0 * dt_ev[n] / step_t:.1f} |")
