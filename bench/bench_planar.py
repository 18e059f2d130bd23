#!/usr/bin/env python3
"""Planar versus 3-D reciprocal far field in a monolayer (the thesis cell). Prints a table; asserts nothing.

    .venv/bin/python bench/bench_planar.py [--n 266] [--box 34 2 100] [--repeat 200]
    mpirun -n 2 .venv/bin/python bench/bench_planar.py

Random quasi-2D hard spheres (every centre at y = Ly/2).  For tol = 1e-2 ... 1e-8: the
relative 2-norm error of the full far field M_inf F (real space + reciprocal) against the
dense direct Ewald sum, and the time of one reciprocal apply, for the planar operator
(`farfield.reciprocal_planar`, chosen automatically for such configurations) and the 3-D
one (`-fb_minf_planar 0`).  Random forces with F_y = 0 (as in the quasi-2D runs).
"""
from __future__ import annotations

import argparse
import time

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

import fluidbed_mpi as fb
from fluidbed_mpi.distribution import ParticleLayout
from fluidbed_mpi.farfield.mobility import FarFieldMobility
from fluidbed_mpi.farfield.direct import ewald_mobility_matrix
from fluidbed_mpi.geometry import Box


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=266)
    ap.add_argument("--box", type=float, nargs=3, default=[34.0, 2.0, 100.0])
    ap.add_argument("--tols", type=float, nargs="+", default=[1e-2, 1e-3, 1e-4, 1e-5, 1e-6, 1e-8])
    ap.add_argument("--repeat", type=int, default=200)
    args = ap.parse_args()
    comm = PETSc.COMM_WORLD
    mpi = comm.tompi4py()
    box = Box(tuple(args.box))
    x = fb.random_hard_spheres(args.n, box.L, seed=3, quasi2d=True)
    F = np.random.default_rng(1).standard_normal(x.shape)
    F[:, 1] = 0.0
    ref = (ewald_mobility_matrix(x, box) @ F.reshape(-1)).reshape(-1, 3)
    layout = ParticleLayout.from_positions(comm, x, box.L)
    fl = layout.local_from_global(F)
    rows = []
    for tol in args.tols:
        params = fb.choose_parameters(box.L, x.shape[0], tol)
        row = [tol, "x".join(str(m) for m in params.grid), params.support]
        for planar in ("auto", "off"):
            op = FarFieldMobility(layout, x, box, params, planar=planar)
            err = float(np.linalg.norm(op.apply_global(F) - ref) / np.linalg.norm(ref))
            op.recip.apply(fl)
            mpi.Barrier()
            t0 = time.perf_counter()
            for _ in range(args.repeat):
                op.recip.apply(fl)
            t = mpi.allreduce(time.perf_counter() - t0, op=MPI.MAX) / args.repeat
            row += [err, t * 1e3]
            op.destroy()
        rows.append(row)
    if mpi.Get_rank() == 0:
        print(f"N = {x.shape[0]}, box {tuple(box.L)}, {mpi.Get_size()} rank(s); reciprocal apply time "
              f"(mean of {args.repeat}); error of M_inf F against the direct Ewald sum")
        print("| tol | grid | P | planar error | planar ms | 3-D error | 3-D ms | speed-up |")
        print("|---|---|---|---|---|---|---|---|")
        for tol, g, P, e2, t2, e3, t3 in rows:
            print(f"| {tol:.0e} | {g} | {P} | {e2:.2e} | {t2:.3f} | {e3:.2e} | {t3:.3f} | {t3 / t2:.1f} |")


if __name__ == "__main__":
    main()
