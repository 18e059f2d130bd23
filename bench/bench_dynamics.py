#!/usr/bin/env python3
"""Benchmark of the bed dynamics (`fluidbed_mpi.dynamics.simulation`). Prints markdown tables;
asserts nothing.

Table A (speed, thesis cell): steps/s, solves/s, s/solve, Krylov iterations per solve,
    sub-steps per step and collisions per step of scene ``thesis_cell`` (256 mobile + 10 fixed,
    box (34, 2, 100), quasi-2D, u_inf = 0.3, St = 10, dt = 0.1, max_displacement = 0.05) for the
    schemes exp1 / exp2 / rk4.  The initial state skips the settling run: ``particles.init =
    "random"`` in ``region_z`` (or ``--state-file X.npy``: positions saved by
    drivers/phenomenology.py, a settled bed), at rest; the same state for every scheme.
    ``--warmup`` steps are run first and not timed.  The projection for "1000 time units at
    dt = 0.1" (10^4 steps) is 10^4 / (steps/s) against the 600 s target.
Table B (speed, 3D bed): scene ``bed3d`` enlarged to ``--n3d`` mobile spheres in a box
    (L, L, Lz) above a touching L/2 x L/2 fixed lattice, ``particles.init = "random"`` at the
    placement volume fraction ``--phi3d``, the scene's scheme (exp2ab), ``--steps3d`` steps.  Reports the set-up (random
    placement + first solve), time per step and the extrapolation to 1000 time units.
Table C (error versus cost): the thesis cell (St = 10, u_inf = 0.3) from one collision-free state
    (random quasi-2D placement with surface gaps >= ``--min-gap`` in region z in ``--conv-region``,
    at rest), integrated over ``--T`` with dt in ``--dts`` by each scheme; error of the final
    mobile positions (max and rms over spheres, minimum image) against rk4 at ``--dt-ref``.
    ``time.max_displacement`` is raised to 1.9 so that every step is a single sub-step (otherwise
    the displacement limit makes h independent of dt and hides the order), and the KSP tolerance
    is ``--conv-solver-tol`` so that solver noise stays below the truncation error.  Collisions
    make trajectories non-smooth: the table reports the collisions counted in each run (0 for the
    default short T and gap).  The order is the least-squares slope of log(err) on log(dt).
    Even without collisions V(x) is only piecewise smooth: R_lub is cut off at
    ``lub_cutoff`` = 4 a, where it jumps by X11 ~ 15/(4 s^4) ~ 0.015 (and the real-space Ewald
    sum at its cutoff by ~tol), so exp2/rk4 reach an error floor; ``--conv-set
    physics.lubrication=false accuracy.tol=1e-8`` measures the orders on a smooth V(x).

Run (2-core VM: one at a time):
    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_dynamics.py
    OMP_NUM_THREADS=1 mpirun -n 2 .venv/bin/python bench/bench_dynamics.py --parts A B
Options: --parts A B C  --steps 5  --schemes exp1 exp2 rk4  --n3d 10000  --T 2
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from fluidbed_mpi.config import apply_overrides, load_scene
from fluidbed_mpi.geometry import Box
from fluidbed_mpi.dynamics.initial_conditions import fixed_layer_positions, initial_positions
from fluidbed_mpi.dynamics.packing import random_hard_spheres
from fluidbed_mpi.dynamics.simulation import Simulation, State

TARGET_S = 600.0          # the 10-minute target
TARGET_T = 1000.0         # time units (a/U0)


def tmax(comm, t):
    return comm.allreduce(t, op=MPI.MAX)


def rest_state(scene, x):
    fixed = np.r_[np.zeros(scene.particles.n_mobile, bool), np.ones(scene.n_fixed, bool)]
    return State(0, 0.0, np.array(x, float), np.zeros((scene.particles.n_mobile, 3)), None, fixed)


def run_steps(scene, state, n, warmup, comm):
    """Build a Simulation from ``state``, run ``warmup`` + ``n`` steps; totals over the n steps."""
    comm.Barrier()
    t0 = time.perf_counter()
    sim = Simulation(scene, comm, state=state, log_steps=False)
    t_init = tmax(comm, time.perf_counter() - t0)
    for _ in range(warmup):
        sim.step()
    tot = dict(solves=0, its=0, sub=0, coll=0, wall=0.0, gap=math.inf)
    comm.Barrier()
    t0 = time.perf_counter()
    for _ in range(n):
        s = sim.step()
        tot["solves"] += s.solves
        tot["its"] += s.iterations
        tot["sub"] += s.substeps
        tot["coll"] += s.collisions
        tot["gap"] = min(tot["gap"], s.min_gap)
    tot["wall"] = tmax(comm, time.perf_counter() - t0)
    tot["init"] = t_init
    tot["E"], tot["H"] = sim.energy(), sim.height()
    return tot, sim


# --------------------------------------------------------------------------- Table A
def table_a(args, comm, say):
    size = comm.Get_size()
    base = load_scene("thesis_cell")
    if args.state_file:
        x = np.load(args.state_file)
        src = f"positions from {args.state_file}"
        scene0 = base
    else:
        scene0 = apply_overrides(base, ["particles.init=random"])
        x, _ = initial_positions(scene0, comm)
        src = f'particles.init = "random", region_z = {list(scene0.particles.region_z)}, seed 1'
    state = rest_state(scene0, x)
    say(f"\n### Table A: thesis cell dynamics speed, {size} rank(s)\n")
    say(f"256 mobile + 10 fixed, box (34, 2, 100), quasi-2D, u_inf = 0.3, St = 10, dt = 0.1, "
        f"max_displacement = 0.05, tol = 1e-4; start: {src}, at rest; {args.warmup} warm-up "
        f"step(s), then {args.steps} timed steps.\n")
    say("| scheme | ranks | steps/s | s/step | solves/step | solves/s | s/solve | its/solve "
        "| sub-steps/step | collisions/step | min gap | 1000 t.u. at dt 0.1 (s) | x target |")
    say("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    out = {}
    for scheme in args.schemes:
        sc = apply_overrides(scene0, [f"time.scheme={scheme}"])
        tot, _ = run_steps(sc, state, args.steps, args.warmup, comm)
        n = args.steps
        sps = n / tot["wall"]
        proj = (TARGET_T / sc.time.dt) / sps
        out[scheme] = sps
        say(f"| {scheme} | {size} | {sps:.3g} | {tot['wall'] / n:.3g} | {tot['solves'] / n:.3g} "
            f"| {tot['solves'] / tot['wall']:.3g} | {tot['wall'] / tot['solves']:.3g} "
            f"| {tot['its'] / tot['solves']:.3g} | {tot['sub'] / n:.3g} | {tot['coll'] / n:.3g} "
            f"| {tot['gap']:.2g} | {proj:.3g} | {proj / TARGET_S:.3g} |")
    say(f"\nProjection: 1000 time units at dt = 0.1 = 10^4 steps; 'x target' = projected time "
        f"/ {TARGET_S:.0f} s (the speed-up still needed on {size} rank(s)).")
    return out


# --------------------------------------------------------------------------- Table B
def table_b(args, comm, say):
    size = comm.Get_size()
    n = args.n3d
    L = args.L3d
    nf = int(round(L / 2))
    zmin = 2.0
    height = n * 4.0 / 3.0 * math.pi / (args.phi3d * L * L)
    zmax = zmin + height
    Lz = math.ceil(zmax + 6.0)
    ov = ["particles.init=random", f"particles.n_mobile={n}", f"box.size=[{L},{L},{Lz}]",
          f"particles.region_z=[{zmin},{zmax:.4f}]", f"fixed_layer.count=[{nf},{nf}]"]
    scene = apply_overrides(load_scene("bed3d"), ov)
    comm.Barrier()
    t0 = time.perf_counter()
    x, _ = initial_positions(scene, comm)
    t_place = tmax(comm, time.perf_counter() - t0)
    tot, _ = run_steps(scene, rest_state(scene, x), args.steps3d, 0, comm)
    k = args.steps3d
    tps = tot["wall"] / k
    say(f"\n### Table B: 3D bed, {n} mobile + {scene.n_fixed} fixed, {size} rank(s)\n")
    say(f"scene bed3d with `--set {' '.join(ov)}` (placement volume fraction {args.phi3d:g}, "
        f"overall {scene.volume_fraction:.3f}), u_inf = 0.3, St = 10, dt = 0.1, tol = 1e-4, "
        f"{k} timed steps from rest.\n")
    say("| N total | ranks | placement s | init (1st solve) s | s/step | solves/step | s/solve "
        "| its/solve | sub-steps/step | collisions/step | 1 t.u. (s) | 1000 t.u. (h) |")
    say("|---|---|---|---|---|---|---|---|---|---|---|---|")
    per_tu = tps / scene.time.dt
    say(f"| {scene.n_total} | {size} | {t_place:.3g} | {tot['init']:.3g} | {tps:.3g} "
        f"| {tot['solves'] / k:.3g} | {tot['wall'] / tot['solves']:.3g} "
        f"| {tot['its'] / tot['solves']:.3g} | {tot['sub'] / k:.3g} | {tot['coll'] / k:.3g} "
        f"| {per_tu:.3g} | {per_tu * TARGET_T / 3600:.3g} |")
    say("\nExtrapolation assumes the measured sub-steps/step and its/solve persist; from rest the "
        "velocities are small, so a fluidized bed (|U| ~ 1, more near contacts, colder Krylov "
        "starts) will be slower, not faster.")


# --------------------------------------------------------------------------- Table C
def periodic_diff(a, b, L):
    d = a - b
    return d - L * np.round(d / L)


def table_c(args, comm, say):
    size = comm.Get_size()
    base = load_scene("thesis_cell")
    ov = ["time.max_displacement=1.9", f"accuracy.solver_tol={args.conv_solver_tol:g}",
          f"time.t_end={args.T:g}"] + list(args.conv_set)
    scene = apply_overrides(base, ov)
    box = Box(scene.box.size)
    xm = random_hard_spheres(scene.particles.n_mobile, box, seed=args.conv_seed,
                             min_gap=args.min_gap, quasi2d=True, z_range=tuple(args.conv_region))
    x = np.vstack([xm, fixed_layer_positions(scene)])
    state = rest_state(scene, x)

    def integrate(scheme, dt):
        sc = apply_overrides(scene, [f"time.scheme={scheme}", f"time.dt={dt!r}"])
        n = int(round(args.T / dt))
        tot, sim = run_steps(sc, state, n, 0, comm)
        return sim.state.positions[:scene.particles.n_mobile], tot, n

    say(f"\n### Table C: error versus cost, thesis cell, T = {args.T:g}, {size} rank(s)\n")
    say(f"256 mobile + 10 fixed, u_inf = 0.3, St = 10, from rest; random quasi-2D placement "
        f"(seed {args.conv_seed}) with surface gaps >= {args.min_gap:g} a, z in "
        f"{list(args.conv_region)}; overrides `{' '.join(ov)}` (one sub-step per step, tight KSP "
        f"tolerance); reference rk4 at dt = {args.dt_ref:g}. Errors of the final mobile "
        f"positions in a (minimum image).\n")
    xref, tref, nref = integrate("rk4", args.dt_ref)
    say(f"reference: {nref} steps, {tref['solves']} solves, {tref['wall']:.3g} s, "
        f"{tref['coll']} collisions, max sub-steps/step {tref['sub'] / nref:.3g}, "
        f"min gap {tref['gap']:.3g} a, mean |x(T) - x(0)| = "
        f"{np.linalg.norm(periodic_diff(xref, xm, box.L), axis=1).mean():.3g} a\n")
    say("| scheme | dt | steps | sub-steps | solves | its/solve | seconds | collisions "
        "| max err (a) | rms err (a) | local order |")
    say("|---|---|---|---|---|---|---|---|---|---|---|")
    fits = {}
    for scheme in args.schemes:
        errs, dts = [], []
        for dt in args.dts:
            xs, tot, n = integrate(scheme, dt)
            d = np.linalg.norm(periodic_diff(xs, xref, box.L), axis=1)
            emax, erms = float(d.max()), float(np.sqrt(np.mean(d * d)))
            local = ""
            if errs and erms > 0 and errs[-1] > 0:
                local = f"{math.log(errs[-1] / erms) / math.log(dts[-1] / dt):.2f}"
            errs.append(erms)
            dts.append(dt)
            say(f"| {scheme} | {dt:g} | {n} | {tot['sub']} | {tot['solves']} "
                f"| {tot['its'] / max(1, tot['solves']):.3g} | {tot['wall']:.3g} | {tot['coll']} "
                f"| {emax:.3g} | {erms:.3g} | {local} |")
        e = np.array(errs)
        ok = e > 0
        if ok.sum() >= 2:
            fits[scheme] = float(np.polyfit(np.log(np.array(dts)[ok]), np.log(e[ok]), 1)[0])
    say("\nLeast-squares order (rms error vs dt): "
        + ", ".join(f"{k} {v:.2f}" for k, v in fits.items()))
    return fits


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--parts", nargs="+", default=["A", "B", "C"], choices=["A", "B", "C"])
    ap.add_argument("--schemes", nargs="+", default=["exp1", "exp2", "rk4"],
                    choices=["exp1", "exp2", "rk4"])
    ap.add_argument("--steps", type=int, default=5, help="timed steps per scheme (table A)")
    ap.add_argument("--warmup", type=int, default=1, help="untimed steps first (table A)")
    ap.add_argument("--state-file", default="", help="(n_mobile+10, 3) .npy positions for table A")
    ap.add_argument("--n3d", type=int, default=10000, help="mobile spheres (table B)")
    ap.add_argument("--L3d", type=float, default=40.0, help="lateral box size (table B)")
    ap.add_argument("--phi3d", type=float, default=0.2, help="placement volume fraction (B)")
    ap.add_argument("--steps3d", type=int, default=2, help="timed steps (table B)")
    ap.add_argument("--T", type=float, default=2.0, help="integration interval (table C)")
    ap.add_argument("--dts", type=float, nargs="+", default=[0.4, 0.2, 0.1, 0.05])
    ap.add_argument("--dt-ref", type=float, default=0.025)
    ap.add_argument("--min-gap", type=float, default=0.2)
    ap.add_argument("--conv-region", type=float, nargs=2, default=[4.0, 90.0])
    ap.add_argument("--conv-seed", type=int, default=3)
    ap.add_argument("--conv-solver-tol", type=float, default=1e-10)
    ap.add_argument("--conv-set", nargs="+", default=[], metavar="KEY=VALUE",
                    help="extra scene overrides for table C, e.g. physics.lubrication=false "
                         "accuracy.tol=1e-8 (a smooth V(x): see the lubrication cut-off note)")
    args = ap.parse_args(argv)

    comm = PETSc.COMM_WORLD.tompi4py()
    rank = comm.Get_rank()

    def say(*a):
        if rank == 0:
            print(*a, flush=True)

    import os
    import platform
    say(f"# bench_dynamics: {comm.Get_size()} rank(s), parts {' '.join(args.parts)}, host "
        f"{platform.node()}, {os.cpu_count()} CPUs, load average at start "
        f"{' '.join(f'{v:.2f}' for v in os.getloadavg())}, {time.strftime('%Y-%m-%d %H:%M:%S')}")
    t0 = time.perf_counter()
    if "A" in args.parts:
        table_a(args, comm, say)
    if "B" in args.parts:
        table_b(args, comm, say)
    if "C" in args.parts:
        table_c(args, comm, say)
    say(f"\n(total {time.perf_counter() - t0:.0f} s; load average at end "
        f"{' '.join(f'{v:.2f}' for v in os.getloadavg())})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
