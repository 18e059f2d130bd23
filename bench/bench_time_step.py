#!/usr/bin/env python3
"""Error versus cost of the displacement limit ``time.max_displacement`` in a moving bed.
Prints a markdown table; asserts nothing.

The time step of a run is ``dt`` split into sub-steps so that no sphere moves more than
``max_displacement`` (a) per sub-step (`fluidbed_mpi.dynamics.integrator.substeps`).  This benchmark
measures what that limit buys in a bed that is moving and colliding, the regime where it binds:

1. scene ``thesis_cell`` (256 mobile + 10 fixed, (34, 2, 100), quasi-2D, St 10, u_inf 0.3,
   exp2, dt 0.1, tol 1e-4) from ``particles.init = "random"`` (seed 1), run for ``--spin-up``
   time units with the reference limit, so that spheres fall, hit the distributor and each
   other, and speeds reach ~1 U0;
2. from that one state, integrate ``--T`` time units once per scheme in ``--schemes`` and
   limit in ``--limits``; the first scheme at the smallest limit is the reference;
3. report solves, wall time, sub-steps, collisions and the error of the final state against the
   reference: rms / median / max over spheres of |x - x_ref| (minimum image, a), and the
   relative errors of the observables E = <|U|^2> and H = <z> that the thesis analyses.

Collisions make trajectories non-smooth in the initial data (a grazing collision that happens in
one run and not in another moves a pair by O(gap)); the rms and the max show that, the median
the typical sphere.

    .venv/bin/python bench/bench_time_step.py
    .venv/bin/python bench/bench_time_step.py --schemes exp2 exp2ab --limits 0.0125 0.05 0.25
"""
from __future__ import annotations

import argparse
import time

import numpy as np
from mpi4py import MPI

from fluidbed_mpi.config import apply_overrides, load_scene
from fluidbed_mpi.dynamics.simulation import Simulation


def run(scene, state, n_steps, comm):
    sim = Simulation(scene, state=state, log_steps=False)
    stats = []
    comm.Barrier()
    t0 = time.perf_counter()
    sim.run(n_steps, callback=lambda s, x: stats.append(x))
    wall = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
    return sim, stats, wall


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--limits", type=float, nargs="+", default=[0.0125, 0.025, 0.05, 0.1, 0.2, 1.0])
    ap.add_argument("--spin-up", type=float, default=10.0, help="time units before the test (a/U0)")
    ap.add_argument("--T", type=float, default=2.0, help="integration interval (a/U0)")
    ap.add_argument("--schemes", nargs="+", default=["exp2", "exp2ab"])
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    args = ap.parse_args(argv)
    comm = MPI.COMM_WORLD
    limits = sorted(args.limits)
    base = apply_overrides(load_scene("thesis_cell"),
                           ["particles.init=random", f"time.scheme={args.schemes[0]}",
                            "time.t_end=100000"] + list(args.set))
    dt = base.time.dt
    ref_scene = apply_overrides(base, [f"time.max_displacement={limits[0]}"])
    sim, stats, wall = run(ref_scene, None, int(round(args.spin_up / dt)), comm)
    start = sim.state
    n_steps = int(round(args.T / dt))
    L = np.asarray(base.box.size)
    rows = []
    ref = None
    cases = [(args.schemes[0], limits[0])] + [(s, lim) for s in args.schemes for lim in limits
                                              if (s, lim) != (args.schemes[0], limits[0])]
    for scheme, lim in cases:
        sc = apply_overrides(base, [f"time.max_displacement={lim}", f"time.scheme={scheme}"])
        sim, stats, wall = run(sc, start, n_steps, comm)
        st = sim.state
        m = ~st.fixed
        if ref is None:
            ref = st
        d = st.positions[m] - ref.positions[m]
        d -= L * np.round(d / L)
        err = np.sqrt(np.einsum("ij,ij->i", d, d))
        E, Eref = sim.energy(st.U), sim.energy(ref.U)
        H, Href = sim.height(st.positions[m]), sim.height(ref.positions[m])
        rows.append((scheme, lim, sum(s.solves for s in stats), wall,
                     np.mean([s.substeps for s in stats]), sum(s.collisions for s in stats),
                     float(np.sqrt(np.mean(err ** 2))), float(np.median(err)), float(err.max()),
                     abs(E - Eref) / Eref, abs(H - Href) / Href,
                     min(s.min_gap for s in stats), np.mean([s.iterations / max(1, s.solves)
                                                            for s in stats])))
    if comm.rank == 0:
        print(f"thesis_cell, dt {dt}, from t = {args.spin_up} (random start), T = {args.T}, "
              f"{comm.size} rank(s); reference {args.schemes[0]} at max_displacement = "
              f"{limits[0]}; E(T)_ref = {Eref:.4g}, H(T)_ref = {Href:.4g}")
        print("| scheme | max_displacement (a) | solves | wall (s) | sub-steps/step | collisions | "
              "its/solve | rms err (a) | median err (a) | max err (a) | rel err E | rel err H | "
              "min gap (a) |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        for k, (scheme, lim, solves, wall, sub, col, rms, med, mx, eE, eH, gap, its) in \
                enumerate(rows):
            f = (lambda v: "(ref)") if k == 0 else (lambda v: f"{v:.2e}")
            print(f"| {scheme} | {lim:g} | {solves} | {wall:.1f} | {sub:.2f} | {col} | {its:.1f} | "
                  f"{f(rms)} | {f(med)} | {f(mx)} | {f(eE)} | {f(eH)} | {gap:.2e} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
