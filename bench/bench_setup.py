#!/usr/bin/env python3
"""Per-configuration set-up of the solver (`TerminalVelocitySolver.update`). Prints; asserts nothing.

    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_setup.py [--reps 40] [--cases thesis 3d600 3d1500]
    mpirun -n 2 .venv/bin/python bench/bench_setup.py

What `update(x)` costs at a fixed configuration x (the pair search, M_real, the reciprocal
operator's positions, R_lub, K): the solver is made once, then moved ``--reps`` times to the same
positions; minimum and median milliseconds (slowest rank).  Cases:

* ``thesis``: scene thesis_cell (256 mobile + 10 fixed, box (34, 2, 100), quasi-2D, lub_cutoff 10,
  tol 1e-4) at its random initial placement (``particles.init = random``; the colliding bed of
  bench_thesis_step.py costs about the same);
* ``3d600`` / ``3d1500``: random hard-sphere suspensions at volume fraction 0.3 in a cube,
  lub_cutoff 6 (scene bed3d's), tol 1e-4 (1500: the two-level preconditioner, two far fields).

Only the public API is used, so the script also times an older tree (``PYTHONPATH=old``).
"""
import argparse
import time

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

import fluidbed_mpi as fb
from fluidbed_mpi.config import apply_overrides
from fluidbed_mpi.geometry import Box
from fluidbed_mpi.dynamics.initial_conditions import initial_positions
from fluidbed_mpi.solver.terminal import TerminalVelocitySolver

ap = argparse.ArgumentParser()
ap.add_argument("--reps", type=int, default=40)
ap.add_argument("--cases", nargs="*", default=["thesis", "3d600", "3d1500"])
args = ap.parse_args()
comm = MPI.COMM_WORLD


def case(name):
    """(positions, box, fixed, lub_cutoff, tol)"""
    if name == "thesis":
        sc = apply_overrides(fb.load_scene("thesis_cell"), ["particles.init=random"])
        x, fixed = initial_positions(sc)
        return x, Box(sc.box.size), fixed, sc.accuracy.lub_cutoff, sc.accuracy.tol
    n = int(name[2:])
    L = (n * 4.0 / 3.0 * np.pi / 0.3) ** (1.0 / 3.0)
    x = fb.random_hard_spheres(n, (L, L, L), seed=4)
    return x, Box((L, L, L)), np.zeros(n, bool), 6.0, 1e-4


if comm.rank == 0:
    print(f"TerminalVelocitySolver.update at a fixed configuration, {comm.size} rank(s), "
          f"{args.reps} repetitions (ms, slowest rank)")
    print("| case | N | min | median |")
    print("|---|---|---|---|")
for name in args.cases:
    x, box, fixed, lub_cutoff, tol = case(name)
    s = TerminalVelocitySolver(PETSc.COMM_WORLD, x, box, fixed, lub_cutoff=lub_cutoff, tol=tol)
    s.update(x)
    ts = []
    for _ in range(args.reps):
        comm.Barrier()
        t0 = time.perf_counter()
        s.update(x)
        ts.append(comm.allreduce(time.perf_counter() - t0, op=MPI.MAX))
    s.destroy()
    ts = 1e3 * np.array(ts)
    if comm.rank == 0:
        print(f"| {name} | {x.shape[0]} | {ts.min():.2f} | {np.median(ts):.2f} |")
