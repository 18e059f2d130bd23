#!/usr/bin/env python3
"""Achieved far-field error versus requested tol, against the dense direct Ewald sum. Asserts nothing.

For the boxes the tests use (N = 40 in 12^3, 34x2x100, 8x30x12; N = 60 in the
phi 0.3 cube) and some larger or more anisotropic ones (the thesis cell
34x2x100 with N = 266, 20x20x80 with N = 150, N = 400 at phi 0.3), both
windows, tol = 1e-2 ... 1e-8, random and equal (sedimentation) forces, it
prints the relative 2-norm error of the fast path divided by tol, and per
window and tol the worst ratio: the safety margin of the parameter choice
(`farfield.parameters`).  One rank; the direct sums take a minute.

    python bench/accuracy_scan.py [--windows es gaussian] [--tols ...] [--quick]
"""
from __future__ import annotations

import argparse
import time

import numpy as np
from petsc4py import PETSc

import fluidbed_mpi as fb
from fluidbed_mpi.farfield import parameters as ep
from fluidbed_mpi.distribution import ParticleLayout
from fluidbed_mpi.farfield.mobility import FarFieldMobility
from fluidbed_mpi.farfield.direct import ewald_mobility_matrix
from fluidbed_mpi.geometry import Box


def cube(N, phi=0.3):
    s = (N * 4 * np.pi / 3 / phi) ** (1 / 3)
    return (s, s, s)


#: (name, box, N, seeds)
CASES = [
    ("cube12", (12.0, 12.0, 12.0), 40, (5, 8)),
    ("thesis40", (34.0, 2.0, 100.0), 40, (5, 8)),
    ("slab", (8.0, 30.0, 12.0), 40, (5, 8)),
    ("n60", cube(60), 60, (2, 14)),
    ("thesis266", (34.0, 2.0, 100.0), 266, (1,)),
    ("20x20x80", (20.0, 20.0, 80.0), 150, (1,)),
    ("n400", cube(400), 400, (2,)),
]


def fast_apply(x, L, params, F):
    lay = ParticleLayout.from_positions(PETSc.COMM_SELF, x, L)
    op = FarFieldMobility(lay, x, Box(L), params)
    try:
        return op.apply_global(F)
    finally:
        op.destroy()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--windows", nargs="+", default=["es", "gaussian"])
    ap.add_argument("--tols", type=float, nargs="+", default=[1e-2, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8])
    ap.add_argument("--quick", action="store_true", help="only the N <= 60 test boxes")
    ap.add_argument("--verbose", action="store_true", help="one row per case")
    ap.add_argument("--cases", nargs="+", default=None, help="names of CASES to run (default all)")
    ap.add_argument("--shares", nargs=4, action="append", default=[], metavar=("WINDOW", "REAL", "RECIP", "WIN"),
                    help="override farfield.parameters.SHARES[WINDOW] (fractions of tol), to explore")
    args = ap.parse_args()
    for w, *v in args.shares:
        ep.SHARES[w] = tuple(float(a) for a in v)
    ep._choose_cached.cache_clear()
    print("SHARES", ep.SHARES)
    cases = [c for c in CASES if (not args.quick or c[2] <= 60) and (args.cases is None or c[0] in args.cases)]
    worst = {}
    t0 = time.perf_counter()
    if args.verbose:
        print("| box | N | seed | window | tol | forces | grid | P | xi | rc | error / tol |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, L, N, seeds in cases:
        for seed in seeds:
            x = fb.random_hard_spheres(N, L, seed=seed)
            M = ewald_mobility_matrix(x, Box(L))
            rng = np.random.default_rng(7)
            forces = {"random": rng.standard_normal(x.shape), "equal": np.tile([0.0, 0.0, -1.0], (N, 1))}
            refs = {k: (M @ F.reshape(-1)).reshape(-1, 3) for k, F in forces.items()}
            for window in args.windows:
                for tol in args.tols:
                    p = fb.choose_parameters(L, N, tol, window=window)
                    for fname, F in forces.items():
                        U = fast_apply(x, L, p, F)
                        r = float(np.linalg.norm(U - refs[fname]) / np.linalg.norm(refs[fname])) / tol
                        key = (window, tol)
                        if r > worst.get(key, (0.0, ""))[0]:
                            worst[key] = (r, f"{name} seed {seed} {fname}")
                        if args.verbose:
                            g = "x".join(map(str, p.grid))
                            print(f"| {name} | {N} | {seed} | {window} | {tol:.0e} | {fname} | {g} | "
                                  f"{p.support} | {p.xi:.3f} | {p.real_cutoff:.2f} | {r:.3f} |", flush=True)
    print(f"\nworst error / tol per window and tol ({time.perf_counter() - t0:.0f} s):")
    print("| window | tol | worst error / tol | case |")
    print("|---|---|---|---|")
    for (window, tol), (r, case) in sorted(worst.items(), key=lambda kv: (kv[0][0], -kv[0][1])):
        print(f"| {window} | {tol:.0e} | {r:.3f} | {case} |")
    print(f"overall worst: {max(v[0] for v in worst.values()):.3f}")


if __name__ == "__main__":
    main()
