#!/usr/bin/env python3
"""Time per step of the default scene (thesis cell) from a random start. Prints; asserts nothing.

    .venv/bin/python bench/bench_thesis_step.py [STEPS]
    mpirun -n 2 .venv/bin/python bench/bench_thesis_step.py [STEPS]

Scene thesis_cell (256 mobile + 10 fixed, (34, 2, 100), quasi-2D, St 10, u_inf 0.3, exp2,
dt 0.1, tol 1e-4, lub_cutoff 10) with particles.init = random (skips the ~1 min settling);
one warm-up step (JIT, first cold solve), then STEPS timed steps (default 5).
"""
import sys
import time

from mpi4py import MPI

import fluidbed_mpi as fb
from fluidbed_mpi.config import apply_overrides

steps = int(sys.argv[1]) if len(sys.argv) > 1 else 5
sc = apply_overrides(fb.load_scene("thesis_cell"), ["particles.init=random", "time.t_end=1000.0"])
sim = fb.Simulation(sc, log_steps=False)
sim.run(1)
rec = []
MPI.COMM_WORLD.Barrier()
t0 = time.perf_counter()
sim.run(steps, callback=lambda s, x: rec.append((x.iterations, x.solves)))
dt = time.perf_counter() - t0
solves = sum(b for _, b in rec)
if MPI.COMM_WORLD.rank == 0:
    print("| ranks | s/step | solves/step | GMRES its/solve | s/solve |")
    print("|---|---|---|---|---|")
    print(f"| {MPI.COMM_WORLD.size} | {dt / steps:.3f} | {solves / steps:.1f} | "
          f"{sum(a for a, _ in rec) / solves:.1f} | {dt / solves:.3f} |")
