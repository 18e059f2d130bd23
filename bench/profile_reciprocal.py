#!/usr/bin/env python3
"""Time the stages of one reciprocal-space apply (spread, fold, FFT, scale, iFFT, unfold, gather).

    mpirun -n 1|2 python bench/profile_reciprocal.py --n 100000 --tol 1e-4 [--window es|gaussian]

Prints the median over --repeat applies of each stage's time on rank 0 (with a
barrier before each stage, so a stage's time includes waiting for the slowest
rank) and each rank's particle / plane counts (load balance).  Asserts nothing.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
from petsc4py import PETSc

import fluidbed_mpi as fb
from fluidbed_mpi.farfield import reciprocal as fr
from fluidbed_mpi.distribution import ParticleLayout


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=100000)
    ap.add_argument("--phi", type=float, default=0.3)
    ap.add_argument("--tol", type=float, default=1e-4)
    ap.add_argument("--window", default=None)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    comm = PETSc.COMM_WORLD
    mpi = comm.tompi4py()
    N = args.n
    L = (N * 4 * np.pi / 3 / args.phi) ** (1 / 3)
    x = fb.random_hard_spheres(N, (L, L, L), seed=1)
    kw = {} if args.window is None else {"window": args.window}
    params = fb.choose_parameters((L, L, L), N, args.tol, **kw)
    layout = ParticleLayout.from_positions(comm, x, (L, L, L))
    rec = fr.ReciprocalEwald(comm, (L, L, L), params)
    xl = layout.local_from_global(x)
    rec.set_positions(xl)
    f = np.random.default_rng(0).standard_normal(xl.shape)
    rec.apply(f)                                    # JIT warm-up
    stages = {}

    def mark(name, t0):
        mpi.Barrier()
        t = time.perf_counter()
        if name != "start":
            stages.setdefault(name, []).append(t - t0)
        return t

    rec._stage_hook = mark
    for _ in range(args.repeat):
        mpi.Barrier()
        rec.apply(f)
    rec._stage_hook = None
    if mpi.Get_rank() == 0:
        print(f"N={N} ranks={mpi.Get_size()} {params.describe()}")
        tot = 0.0
        for k, v in stages.items():
            tot += np.median(v)
            print(f"  {k:10s} {np.median(v):.4f} s")
        print(f"  {'total':10s} {tot:.4f} s")
    counts = mpi.gather((xl.shape[0], rec.plane_end - rec.plane_start, rec._n_ext))
    if mpi.Get_rank() == 0:
        print("  per rank (particles, owned planes, extended planes):", counts)
    rec.destroy()


if __name__ == "__main__":
    main()
