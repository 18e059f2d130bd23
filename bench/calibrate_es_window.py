#!/usr/bin/env python3
"""Calibration of the ES window error estimate against the dense direct Ewald sum. Asserts nothing.

For the test boxes (N = 40 in 12^3, 34x2x100, 8x30x12; N = 60 and 400 at
phi 0.3) and tol = 1e-2 ... 1e-8 it takes the parameters `choose_parameters`
picks and measures

* the total error against the direct sum (`farfield.direct`), and
* the window error alone: the difference to the same xi, cut-off and k_max
  evaluated with a far more accurate window (P = 16, sigma = 2),

and prints the ratio of the window error to the estimate without its
prefactor (est_window / ES_PREFACTOR).  ES_PREFACTOR must exceed the largest
ratio with margin.  One rank; about 3 minutes.

    python bench/calibrate_es_window.py [--window es]
"""
from __future__ import annotations

import argparse
import dataclasses

import numpy as np
from petsc4py import PETSc

import fluidbed_mpi as fb
from fluidbed_mpi.farfield import parameters as ep
from fluidbed_mpi.distribution import ParticleLayout
from fluidbed_mpi.farfield.mobility import FarFieldMobility
from fluidbed_mpi.farfield.direct import ewald_mobility_matrix
from fluidbed_mpi.geometry import Box
from fluidbed_mpi.farfield.windows import es_beta


def fast_apply(x, L, params, F):
    lay = ParticleLayout.from_positions(PETSc.COMM_SELF, x, L)
    op = FarFieldMobility(lay, x, Box(L), params)
    try:
        return op.apply_global(F)
    finally:
        op.destroy()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--window", default="es")
    ap.add_argument("--tols", type=float, nargs="+", default=[1e-2, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8])
    args = ap.parse_args()
    cases = []
    for name, L, N in [("cube", (12.0, 12.0, 12.0), 40), ("thesis", (34.0, 2.0, 100.0), 40),
                       ("slab", (8.0, 30.0, 12.0), 40), ("n60", None, 60), ("n400", None, 400)]:
        if L is None:
            side = (N * 4 * np.pi / 3 / 0.3) ** (1 / 3)
            L = (side, side, side)
        for seed in (5, 14):
            cases.append((name, L, N, seed))
    C = ep.ES_PREFACTOR
    worst_total, ratios = 0.0, []
    print("| box | seed | tol | forces | P | sigma | beta/P | grid | total err / tol | window err | "
          "window est / C | ratio |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, L, N, seed in cases:
        x = fb.random_hard_spheres(N, L, seed=seed)
        M = ewald_mobility_matrix(x, Box(L))
        rng = np.random.default_rng(7)
        forces = {"random": rng.standard_normal(x.shape), "equal": np.tile([0.0, 0.0, -1.0], (N, 1))}
        for tol in args.tols:
            p = fb.choose_parameters(L, N, tol, window=args.window)
            fine_grid = tuple(ep.nice_fft_size(int(np.ceil(2.0 * p.k_max * Li / np.pi))) for Li in L)
            better = dataclasses.replace(p, support=16, beta=float(es_beta(16, 2.0)), grid=fine_grid)
            for fname, F in forces.items():
                ref = (M @ F.reshape(-1)).reshape(-1, 3)
                U = fast_apply(x, L, p, F)
                nref = np.linalg.norm(ref)
                total = np.linalg.norm(U - ref) / nref
                worst_total = max(worst_total, total / tol)
                if p.window == "es":
                    ew = np.linalg.norm(U - fast_apply(x, L, better, F)) / nref
                    ratio = ew / (p.est_window / C)
                    ratios.append(ratio)
                else:
                    ew = ratio = float("nan")
                g = "x".join(map(str, p.grid))
                print(f"| {name} | {seed} | {tol:.0e} | {fname} | {p.support} | {p.upsampling:.2f} | "
                      f"{p.beta / p.support if p.support else 0:.2f} | {g} | {total / tol:.3f} | {ew:.2e} | "
                      f"{p.est_window / C:.2e} | {ratio:.2f} |", flush=True)
    print(f"\nworst total error / tol: {worst_total:.3f}")
    if ratios:
        print(f"window error / (estimate / C): max {np.max(ratios):.2f}, median {np.median(ratios):.2f} "
              f"(C = ES_PREFACTOR = {C})")


if __name__ == "__main__":
    main()
