#!/usr/bin/env python3
"""Thesis phenomenology check of the ideal fluidized bed (physics.md §6; a report, not an assertion).

Two runs of the thesis cell (256 mobile + 10 fixed, box (34, 2, 100), quasi-2D, St = 10) from
the same settled bed:

* ``rest``  (scene ``thesis_cell_rest``, u_inf = 0.05 < u_c ~ 0.1): the bed should stay dead,
  E ~ 0 and H constant;
* ``fluid`` (scene ``thesis_cell``, u_inf = 0.3, St = 10): the bed should fluidize, E(t) and H(t)
  rise and then oscillate (bubbling; thesis T_bub = 5.33 St + 30.9 ~ 84 a/U0 at St = 10).

The settled bed is made once (``particles.init = "settled"``: random placement, settled by the
model at u_inf = 0, St = 0) and saved as ``<outdir>/settled_positions.npy`` (N_total x 3, a);
both runs start from it at rest (``particles.init = "file"``), and a later call reuses it
(``--resettle`` makes it again).  Each run goes through ``fluidbed_mpi.cli.main(["run", ...])``,
which writes ``<outdir>/<case>.h5`` (+ XDMF, + ``<case>_series.png`` and
``<case>_snapshots.png``).  The driver then prints, for E and H, mean / std / min / max over the
second half of the run, plus the first-half mean, so "rising" and "oscillating" can be read off.

Durations: the defaults (``--t-rest 5 --t-fluid 10``) are a smoke test that fits in a few minutes
per case on the 2-core VM; they show the onset only.  The full check needs the steady state and
several bubble periods: the thesis's steady state starts after the first E peak and T_bub ~ 84
a/U0 at St = 10, so ``--t-fluid 1000`` (>= 5 periods after a transient of ~ 100-200) and
``--t-rest 200``; see docs/dynamics_benchmarks.md for the measured cost per time unit.

Run:  OMP_NUM_THREADS=1 mpirun -n 2 .venv/bin/python drivers/phenomenology.py [--t-fluid 10]
      [--t-rest 5] [--scheme exp2ab] [--every 2] [--outdir out/phenomenology] [--cases rest fluid]
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from fluidbed_mpi import cli
from fluidbed_mpi.config import apply_overrides, load_scene
from fluidbed_mpi.dynamics.initial_conditions import initial_positions
from fluidbed_mpi.io import open_trajectory

CASES = {
    "rest": ("thesis_cell_rest", "u_inf = 0.05, St = 10: expect a dead bed, E ~ 0"),
    "fluid": ("thesis_cell", "u_inf = 0.3, St = 10: expect fluidization, E and H rise, oscillate"),
}


def summary(a: np.ndarray) -> dict:
    a = np.asarray(a, float)
    return dict(mean=float(a.mean()), std=float(a.std()), min=float(a.min()), max=float(a.max()))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", nargs="+", default=["rest", "fluid"], choices=list(CASES))
    ap.add_argument("--t-rest", type=float, default=5.0, help="duration of the rest case (a/U0)")
    ap.add_argument("--t-fluid", type=float, default=10.0,
                    help="duration of the fluidized case (a/U0); full check: 1000")
    ap.add_argument("--scheme", default="exp2ab", choices=["exp1", "exp2", "exp2ab", "rk4"])
    ap.add_argument("--dt", type=float, default=0.1)
    ap.add_argument("--every", type=int, default=2, help="steps between trajectory frames")
    ap.add_argument("--seed", type=int, default=1, help="particles.seed of the settled bed")
    ap.add_argument("--outdir", default="out/phenomenology")
    ap.add_argument("--resettle", action="store_true", help="redo the settled bed")
    ap.add_argument("--no-plots", action="store_true")
    args = ap.parse_args(argv)

    comm = PETSc.COMM_WORLD
    mpi = comm.tompi4py()
    rank = mpi.Get_rank()

    def say(*a):
        if rank == 0:
            print(*a, flush=True)

    if rank == 0:
        os.makedirs(args.outdir, exist_ok=True)
    mpi.Barrier()
    npy = os.path.join(args.outdir, "settled_positions.npy")

    # 1. the settled bed, once
    if args.resettle or not os.path.exists(npy):
        t0 = time.perf_counter()
        scene = apply_overrides(load_scene("thesis_cell"), [f"particles.seed={args.seed}"])
        x, fixed = initial_positions(scene, comm)      # "settled": random + settling run
        if rank == 0:
            np.save(npy, x)
        mpi.Barrier()
        say(f"settled bed: {int((~fixed).sum())} mobile, mean height "
            f"{x[~fixed, 2].mean():.3f} a, max height {x[~fixed, 2].max():.3f} a, "
            f"{time.perf_counter() - t0:.1f} s -> {npy}")
    else:
        say(f"settled bed: reusing {npy}")

    # 2. the runs
    results = {}
    for case in args.cases:
        name, expect = CASES[case]
        T = args.t_rest if case == "rest" else args.t_fluid
        path = os.path.join(args.outdir, f"{case}.h5")
        sets = ["particles.init=file", f"particles.file={npy}", f"time.dt={args.dt!r}",
                f"time.t_end={T!r}", f"time.scheme={args.scheme}", f"output.every={args.every}",
                f"output.checkpoint_every={max(args.every, 100)}",
                f"output.plots={'false' if args.no_plots else 'true'}"]
        say(f"\n## case {case}: scene {name}, {expect}; t = 0 .. {T:g}, dt = {args.dt:g}, "
            f"{args.scheme}")
        say(f"fluidbed run {name} --set {' '.join(sets)} --output {path} --overwrite")
        t0 = time.perf_counter()
        rc = cli.main(["run", name, "--set", *sets, "--output", path, "--overwrite"])
        wall = mpi.allreduce(time.perf_counter() - t0, op=MPI.MAX)
        if rc != 0:
            say(f"case {case}: fluidbed run failed with status {rc}")
            results[case] = dict(rc=rc)
            continue
        if rank == 0:
            with open_trajectory(path) as tr:
                s = tr.series()
            t, E, H = s["time"], s["E"], s["H"]
            solves, sub = s.get("solves"), None
            n = len(t)
            half = t >= 0.5 * t[-1]
            first = (t > 0) & ~half
            r = dict(scene=name, t_end=float(t[-1]), frames=n, wall_s=wall,
                     s_per_time_unit=wall / float(t[-1]),
                     E_second_half=summary(E[half]), H_second_half=summary(H[half]),
                     E_first_half_mean=float(E[first].mean()) if first.any() else float("nan"),
                     H_initial=float(H[0]), E_final=float(E[-1]), H_final=float(H[-1]),
                     solves_per_step=float(np.mean(solves[solves >= 0])) if solves is not None
                     else float("nan"))
            results[case] = r
            print(f"\ncase {case}: {n} frames to t = {t[-1]:g}, wall {wall:.1f} s "
                  f"({r['s_per_time_unit']:.3g} s per time unit, {r['solves_per_step']:.3g} "
                  f"solves/step)")
            print("| quantity | first-half mean | 2nd-half mean | 2nd-half std | 2nd-half min "
                  "| 2nd-half max | final |")
            print("|---|---|---|---|---|---|---|")
            for q, v, fm, fin in (("E (U0^2)", r["E_second_half"], r["E_first_half_mean"],
                                   r["E_final"]),
                                  ("H (a)", r["H_second_half"],
                                   float(H[first].mean()) if first.any() else float("nan"),
                                   r["H_final"])):
                print(f"| {q} | {fm:.4g} | {v['mean']:.4g} | {v['std']:.3g} | {v['min']:.4g} "
                      f"| {v['max']:.4g} | {fin:.4g} |")
            print(f"H(0) = {r['H_initial']:.4g} a")
    if rank == 0:
        with open(os.path.join(args.outdir, "summary.json"), "w") as f:
            json.dump(results, f, indent=2)
        if "rest" in results and "fluid" in results and "E_second_half" in results["rest"] \
                and "E_second_half" in results["fluid"]:
            er, ef = results["rest"]["E_second_half"]["mean"], results["fluid"]["E_second_half"]["mean"]
            print(f"\nE ratio fluid / rest (2nd-half means): {ef / max(er, 1e-300):.3g} "
                  f"(rest {er:.3g}, fluid {ef:.3g} U0^2)")
        print(f"\nsummary: {os.path.join(args.outdir, 'summary.json')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
