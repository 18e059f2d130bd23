#!/usr/bin/env python3
"""Benchmark of the far-field mobility M_inf (fast path). Prints tables; asserts nothing.

Table 1 (scaling): time and memory per apply versus N at volume fraction 0.3
and tol 1e-4 (cubic box), split into real-space SpMV and reciprocal FFT part,
plus the one-off set-up (parameter choice, neighbour search, assembly, FFT plans).

Table 2 (accuracy/cost): error versus time for tol = 1e-2 ... 1e-8 at fixed N,
the error measured against the dense direct Ewald sum (the oracle).

Run on 1 and 2 ranks:
    mpirun -n 1 .venv/bin/python bench/bench_farfield.py
    mpirun -n 2 .venv/bin/python bench/bench_farfield.py
Options: --sizes 1000 10000 100000  --error-n 400  --repeat 3  --window es|gaussian
(default: choose_parameters' default window)
"""
from __future__ import annotations

import argparse
import resource
import time

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

import fluidbed_mpi as fb
from fluidbed_mpi.distribution import ParticleLayout
from fluidbed_mpi.farfield.mobility import FarFieldMobility
from fluidbed_mpi.farfield.direct import ewald_mobility_matrix
from fluidbed_mpi.geometry import Box


def peak_memory_mb(mpi) -> float:
    """Sum over ranks of each rank's peak resident memory (MB)."""
    mine = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return mpi.allreduce(mine, op=MPI.SUM)


def timed_applies(op, f_local, repeat, mpi):
    x = op.layout.create_vec()
    y = op.layout.create_vec()
    x.getArray()[:] = f_local.reshape(-1)
    op.mat.mult(x, y)                       # warm-up (JIT, FFT plans)
    ts, tr, tk = [], [], []
    for _ in range(repeat):
        mpi.Barrier()
        t0 = time.perf_counter()
        op.mat.mult(x, y)
        mpi.Barrier()
        ts.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        op.m_real.mult(x, y)
        mpi.Barrier()
        tr.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        op.recip.apply(f_local)
        mpi.Barrier()
        tk.append(time.perf_counter() - t0)
    x.destroy()
    y.destroy()
    return float(np.median(ts)), float(np.median(tr)), float(np.median(tk))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 3000, 10000, 30000, 100000])
    ap.add_argument("--phi", type=float, default=0.3)
    ap.add_argument("--tol", type=float, default=1e-4)
    ap.add_argument("--error-n", type=int, default=400)
    ap.add_argument("--tols", type=float, nargs="+", default=[1e-2, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--window", default=None, help="spreading window (default: choose_parameters')")
    args = ap.parse_args()
    comm = PETSc.COMM_WORLD
    mpi = comm.tompi4py()
    size = comm.getSize()
    say = print if comm.getRank() == 0 else (lambda *a, **k: None)
    win = {} if args.window is None else {"window": args.window}

    wname = getattr(fb.choose_parameters((10.0, 10.0, 10.0), 10, args.tol, **win), "window", "gaussian")
    say(f"## Far-field apply versus N (phi = {args.phi}, tol = {args.tol:g}, cubic box, {size} rank(s), "
        f"window {wname})")
    say("| N | ranks | setup s | apply s | real s | recip s | blocks/row | grid | P | xi | rc | peak MB (all ranks) |")
    say("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for N in args.sizes:
        L = (N * 4 * np.pi / 3 / args.phi) ** (1 / 3)
        box = Box((L, L, L))
        x = fb.random_hard_spheres(N, box, seed=1)
        F = np.random.default_rng(0).standard_normal((N, 3))
        mpi.Barrier()
        t0 = time.perf_counter()
        params = fb.choose_parameters(box.L, N, args.tol, **win)
        layout = ParticleLayout.from_positions(comm, x, box.L)
        op = FarFieldMobility(layout, x, box, params)
        mpi.Barrier()
        setup = time.perf_counter() - t0
        t_all, t_real, t_rec = timed_applies(op, layout.local_from_global(F), args.repeat, mpi)
        A = op.m_real
        ctx = A.getPythonContext() if A.getType() == "python" else None
        if ctx is not None and hasattr(ctx, "col"):
            # the pair list (farfield.real_pairs): owned pairs stored once, ghost pairs by both
            # ranks; blocks of the full matrix = 2 x pairs + the diagonal
            n_ghost_pairs = int(np.count_nonzero(ctx.col >= ctx.n_local))
            pairs = mpi.allreduce(int(ctx.col.size) - n_ghost_pairs) + mpi.allreduce(n_ghost_pairs) / 2
            nnzb = 2 * pairs + N
        else:
            if ctx is not None:                          # spatially ordered wrapper (farfield.real)
                A = ctx.inner
            nnzb = A.getInfo()["nz_used"] / 9.0          # global sum over ranks
            if "sbaij" in A.getType():
                nnzb = 2 * nnzb - N                      # blocks of the full matrix (upper triangle stored)
        mem = peak_memory_mb(mpi)
        g = "x".join(map(str, params.grid))
        say(f"| {N} | {size} | {setup:.2f} | {t_all:.3f} | {t_real:.3f} | {t_rec:.3f} | "
            f"{nnzb / N:.1f} | {g} | {params.support} | {params.xi:.3f} | {params.real_cutoff:.2f} | {mem:.0f} |")
        op.destroy()

    N = args.error_n
    L = (N * 4 * np.pi / 3 / args.phi) ** (1 / 3)
    box = Box((L, L, L))
    x = fb.random_hard_spheres(N, box, seed=2)
    F = np.random.default_rng(3).standard_normal((N, 3))
    t0 = time.perf_counter()
    ref = (ewald_mobility_matrix(x, box) @ F.reshape(-1)).reshape(-1, 3)
    t_direct = time.perf_counter() - t0
    say("")
    say(f"## Error versus time at N = {N} (phi = {args.phi}, {size} rank(s)); direct Ewald oracle "
        f"took {t_direct:.2f} s (dense build + apply)")
    say("| tol | rel. 2-norm error | max error / max U | setup s | apply s | grid | P | xi | rc |")
    say("|---|---|---|---|---|---|---|---|---|")
    for tol in args.tols:
        params = fb.choose_parameters(box.L, N, tol, **win)
        layout = ParticleLayout.from_positions(comm, x, box.L)
        t0 = time.perf_counter()
        op = FarFieldMobility(layout, x, box, params)
        setup = time.perf_counter() - t0
        t_all, _, _ = timed_applies(op, layout.local_from_global(F), args.repeat, mpi)
        U = op.apply_global(F)
        err = np.linalg.norm(U - ref) / np.linalg.norm(ref)
        emax = np.abs(U - ref).max() / np.abs(ref).max()
        g = "x".join(map(str, params.grid))
        say(f"| {tol:.0e} | {err:.2e} | {emax:.2e} | {setup:.3f} | {t_all:.4f} | {g} | {params.support} | "
            f"{params.xi:.3f} | {params.real_cutoff:.2f} |")
        op.destroy()


if __name__ == "__main__":
    main()
