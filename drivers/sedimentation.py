#!/usr/bin/env python3
"""Mean sedimentation velocity <U>/U0 of random hard-sphere suspensions (far field only).

The main job until the bed simulation lands (physics.md §7): for each volume
fraction phi, random non-overlapping configurations of N unit spheres in a
periodic cube, every sphere pulled by F = -e_z, velocities from the periodic
Ewald-summed RPY mobility M_inf (fast path, distributed over the MPI ranks):

    <U>/U0 = (1/N) sum_ab M_ab . F_b / |F|  (the z component, sign flipped)

printed beside the theory curves of the thesis:
    (3.83) Batchelor, dilute:          1 - 6.55 phi
    (3.84) Brady & Durlofsky:          (1 - phi)^3 / (1 + 2 phi)
    (3.101) Hayakawa & Ichiki:         (1 - phi)^3 / (1 + 2 phi + 1.49 phi (1 - phi)^3)
    Richardson-Zaki (experiment):      (1 - phi)^5.1
and beside the exact far-field mean over Percus-Yevick hard spheres ("PY mean"),
    1 - 5 phi + 3 phi int_2^inf r (g_PY(r) - 1) dr       ((3.79) without its fourth term)
(that is what (3.84) stands for, but it is not (3.84) exactly: its phi^2 coefficient is
13.2, (3.84)'s 13; 0.2324 against 0.2144 at phi = 0.3), and its finite-box value ("PY N"):
minus Hasimoto's 1/L term weighted by the P-Y structure factor S(0) = (1-phi)^4/(1+2phi)^2,
    - 2.837297 / L * S(0) = - 1.7601 (phi / N)^(1/3) S(0)
(S(0) -> 1 dilute: the single sphere's periodic correction; docs/sedimentation.md).

Run:  mpirun -n 2 .venv/bin/python drivers/sedimentation.py [--n 1000 --samples 3 --tol 1e-4]
Writes a JSON table (default out/sedimentation.json) on rank 0.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

import fluidbed_mpi as fb


def theory(phi: float) -> dict:
    return {
        "batchelor_3.83": 1 - 6.55 * phi,
        "brady_durlofsky_3.84": (1 - phi) ** 3 / (1 + 2 * phi),
        "hayakawa_ichiki_3.101": (1 - phi) ** 3 / (1 + 2 * phi + 1.49 * phi * (1 - phi) ** 3),
        "richardson_zaki_5.1": (1 - phi) ** 5.1,
    }


def hasimoto_correction(phi: float, n: int) -> float:
    """Finite-box lowering of <U>/U0: 2.837297 / L times the P-Y S(0) (see the module doc)."""
    L = (n * 4 * np.pi / 3 / phi) ** (1 / 3)
    return 2.837297 / L * (1 - phi) ** 4 / (1 + 2 * phi) ** 2


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=2000, help="spheres per configuration (default 2000)")
    ap.add_argument("--phi", type=float, nargs="+", default=[0.01, 0.05, 0.1, 0.2, 0.3, 0.4],
                    help="volume fractions")
    ap.add_argument("--samples", type=int, default=4, help="random configurations per phi")
    ap.add_argument("--tol", type=float, default=1e-4, help="far-field tolerance")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--mc-sweeps", type=int, default=None,
                    help="hard-sphere Monte Carlo sweeps of random_hard_spheres (default: its "
                         "default, equilibrium configurations; 0: the clustered push-apart placement)")
    ap.add_argument("--start", default="lattice", choices=["lattice", "random"],
                    help="random_hard_spheres start (random + --mc-sweeps 0: the old clustered placement)")
    ap.add_argument("--out", default="out/sedimentation.json")
    args = ap.parse_args(argv)
    if args.n < 1 or args.samples < 1:
        ap.error("--n and --samples must be >= 1")

    comm = PETSc.COMM_WORLD
    rank = comm.getRank()
    say = print if rank == 0 else (lambda *a, **k: None)
    say(f"# <U>/U0 of random hard-sphere suspensions, far field only (periodic RPY, Ewald), "
        f"N = {args.n}, {args.samples} configurations per phi, tol = {args.tol:g}, "
        f"{comm.getSize()} MPI rank(s), mc_sweeps = "
        f"{'default' if args.mc_sweeps is None else args.mc_sweeps}, start = {args.start}")
    say(f"{'phi':>6} {'<U>/U0':>9} {'+-':>7} {'(3.83)':>8} {'(3.84)':>8} {'(3.101)':>8} "
        f"{'RZ n=5.1':>8} {'PY mean':>8} {'PY N':>8} {'s/config':>8}")
    rows = []
    for phi in args.phi:
        L = (args.n * 4 * np.pi / 3 / phi) ** (1 / 3)
        vals = []
        t0 = time.perf_counter()
        for s in range(args.samples):
            x = fb.random_hard_spheres(args.n, L, seed=args.seed + 1000 * s + int(phi * 1e4),
                                       mc_sweeps=args.mc_sweeps, start=args.start)
            F = np.tile([0.0, 0.0, -1.0], (args.n, 1))
            U = fb.apply_mobility(x, L, F, tol=args.tol, method="fast", comm=comm)
            vals.append(-U[:, 2].mean())
        dt = (time.perf_counter() - t0) / args.samples
        mean = float(np.mean(vals))
        err = float(np.std(vals, ddof=1) / np.sqrt(len(vals))) if len(vals) > 1 else float("nan")
        th = theory(phi)
        th["py_far_field_mean"] = fb.dynamics.packing.percus_yevick_far_field_mean(phi)
        th["py_finite_box"] = th["py_far_field_mean"] - hasimoto_correction(phi, args.n)
        say(f"{phi:6.3f} {mean:9.4f} {err:7.4f} {th['batchelor_3.83']:8.4f} "
            f"{th['brady_durlofsky_3.84']:8.4f} {th['hayakawa_ichiki_3.101']:8.4f} "
            f"{th['richardson_zaki_5.1']:8.4f} {th['py_far_field_mean']:8.4f} "
            f"{th['py_finite_box']:8.4f} {dt:8.2f}")
        rows.append(dict(phi=phi, box=L, n=args.n, samples=vals, mean=mean, stderr=err, **th))
    if rank == 0:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        tmp = args.out + ".tmp"
        with open(tmp, "w") as f:
            json.dump(dict(tol=args.tol, ranks=comm.getSize(), mc_sweeps=args.mc_sweeps, start=args.start, rows=rows), f, indent=1)
        os.replace(tmp, args.out)       # atomic: a killed run never leaves a torn file
        say(f"# table written to {args.out}")
    say("# note: the box has zero mean fluid velocity (k = 0 excluded), as in the thesis")
    return 0


if __name__ == "__main__":
    sys.exit(main())
