#!/usr/bin/env python3
"""Every point of the thesis's (St, u_inf) map from the settled bed: solver failures, recoveries,
iterations and time per step.  Prints a table; asserts nothing.

    .venv/bin/python bench/bench_thesis_map.py                       # all 60 points, t_end 300
    .venv/bin/python bench/bench_thesis_map.py --points 8 --t-end 50 # a short version
    .venv/bin/python bench/bench_thesis_map.py --st 1 0.3 --u 0.3    # chosen values only
    mpirun -n 2 .venv/bin/python bench/bench_thesis_map.py ...

The map (Ichiki 1996, Fig. 4.1; physics.md §1): the thesis cell, N = 266 (256 mobile + 10
fixed), box (34, 2, 100), St 0.1-100 (log axis), u_inf 0.05-0.5.  Here St in {0.1, 0.2, 0.5, 1, 2,
5, 10, 20, 50, 100} x u_inf in {0.05, 0.1, 0.15, 0.2, 0.3, 0.5}: 60 points.  ``--points n`` takes
n of them spread over the grid (every 60/n-th point in St-major order, so both axes are
covered).  Each point starts from the settled bed of tests/data/settled_thesis_cell.npz (spheres
at rest, U = 0) and runs the thesis_cell scene (exp2ab, dt 0.1, tol 1e-4, lub_cutoff 10) to
``--t-end`` a/U0.  A point "fails" when the run raises (SolverError after every recovery, or any
other error); the table then says where and why.  Recoveries: the rungs of the solver's
recovery ladder (solver/terminal.py) summed over the run (`Simulation.recoveries`).
"""
import argparse
import os
import time

import numpy as np
from mpi4py import MPI

import fluidbed_mpi as fb
from fluidbed_mpi.config import apply_overrides
from fluidbed_mpi.dynamics.simulation import Simulation, State

ST = [0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0]
U_INF = [0.05, 0.1, 0.15, 0.2, 0.3, 0.5]

ap = argparse.ArgumentParser()
ap.add_argument("--points", type=int, default=0, help="n points spread over the map (0: all)")
ap.add_argument("--t-end", type=float, default=300.0, help="a/U0 per point")
ap.add_argument("--st", type=float, nargs="*", default=None, help="St values instead of the map's")
ap.add_argument("--u", type=float, nargs="*", default=None, help="u_inf values instead of the map's")
ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="scene overrides")
args = ap.parse_args()
comm = MPI.COMM_WORLD
points = [(s, u) for s in (args.st or ST) for u in (args.u or U_INF)]
if args.points and args.points < len(points):
    # evenly spaced in the St-major list; the stride is coprime-ish with the 6 u values, so the
    # chosen points cover both axes
    idx = np.unique(np.linspace(0, len(points) - 1, args.points).round().astype(int))
    points = [points[i] for i in idx]
d = np.load(os.path.join(os.path.dirname(__file__), "..", "tests", "data",
                         "settled_thesis_cell.npz"))
x0, fixed = d["x"], d["fixed"]
nm = int((~fixed).sum())
if comm.rank == 0:
    print(f"thesis map: {len(points)} points x {args.t_end:g} a/U0, {comm.size} rank(s), "
          f"from tests/data/settled_thesis_cell.npz", flush=True)
    print("| St | u_inf | steps | failed | recoveries | GMRES its/solve (max) | s/step | E end | "
          "min gap (min) | note |")
    print("|---|---|---|---|---|---|---|---|---|---|", flush=True)
totals = dict(points=0, failed=0, steps=0, recoveries={})
for st, u in points:
    sc = apply_overrides(fb.load_scene("thesis_cell"),
                         [f"physics.stokes={st}", f"physics.u_inf={u}", f"time.t_end={args.t_end}"]
                         + list(args.set))
    sim = Simulation(sc, state=State(0, 0.0, x0, np.zeros((nm, 3)), None, fixed), log_steps=False)
    its, solves, max_its, gaps = [], 0, 0, []
    note, failed = "", False
    comm.Barrier()
    t0 = time.perf_counter()
    try:
        while sim.state.step < sc.time.n_steps:
            s = sim.step()
            its.append(s.iterations)
            solves += s.solves
            max_its = max(max_its, s.iterations // max(1, s.solves))
            gaps.append(s.min_gap)
    except Exception as e:  # the benchmark reports a failure and goes on with the next point
        failed = True
        note = f"t = {sim.state.t:.1f}: {type(e).__name__}: {str(e)[:120]}"
    wall = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
    sim.close()
    n = max(1, len(its))
    rec = sim.recoveries
    totals["points"] += 1
    totals["failed"] += int(failed)
    totals["steps"] += len(its)
    for k, v in rec.items():
        totals["recoveries"][k] = totals["recoveries"].get(k, 0) + v
    if comm.rank == 0:
        rs = ", ".join(f"{k} {v}" for k, v in sorted(rec.items())) or "none"
        print(f"| {st:g} | {u:g} | {len(its)} | {'yes' if failed else 'no'} | {rs} | "
              f"{sum(its) / max(1, solves):.1f} ({max_its}) | {wall / n:.3f} | {sim.energy():.3g} | "
              f"{min(gaps) if gaps else float('nan'):.2e} | {note} |", flush=True)
if comm.rank == 0:
    rs = ", ".join(f"{k} {v}" for k, v in sorted(totals["recoveries"].items())) or "none"
    print(f"\n{totals['points']} points, {totals['failed']} failed, {totals['steps']} steps, "
          f"recoveries: {rs}", flush=True)
