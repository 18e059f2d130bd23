#!/usr/bin/env python3
"""Where the time of one terminal-velocity solve goes (prints a table; asserts nothing).

Builds the bench_solve.py table-1 configuration (phi 0.3, near-contact gaps) at N spheres,
a TerminalVelocitySolver with the default choices, solves once, then times each operator
of the solve on its own (best of --repeat applies, max over ranks):
accurate far field (real + reciprocal), cheap inner far field, R_lub, the near-field
preconditioner (K^-1, with the long-wave correction where it is on), and the solve's count of
the far-field applies.

    mpirun -n 2 .venv/bin/python bench/profile_solve.py --n 100000
PETSc options pass through (-fb_two_level 0, -fb_inner_far_tol 0.3, ...).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
import petsc4py

petsc4py.init(sys.argv)
from mpi4py import MPI          # noqa: E402
from petsc4py import PETSc      # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
from bench_solve import cubic_box, near_contact_configuration   # noqa: E402
from fluidbed_mpi.solver.preconditioners.near_field import describe_pc  # noqa: E402
from fluidbed_mpi.solver.terminal import TerminalVelocitySolver  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=100000)
    ap.add_argument("--phi", type=float, default=0.3)
    ap.add_argument("--tol", type=float, default=1e-4)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--cache", default="/tmp/fb_profile_config_{n}.npy")
    args, _ = ap.parse_known_args()
    comm = PETSc.COMM_WORLD
    mpi = comm.tompi4py()
    say = (lambda s: print(s, flush=True)) if mpi.rank == 0 else (lambda s: None)
    mx = lambda t: mpi.allreduce(t, op=MPI.MAX)
    N = args.n
    box = cubic_box(N, args.phi)
    path = args.cache.format(n=N)
    if os.path.exists(path):
        x = np.load(path)
    else:
        x, _ = near_contact_configuration(N, box, seed=11, fraction=0.3)
        if mpi.rank == 0:
            np.save(path, x)
    F = np.tile([0.0, 0.0, -1.0], (N, 1))
    mpi.Barrier()
    s = TerminalVelocitySolver(comm, x, box, None, tol=args.tol)
    setup = mx(s.setup_time)
    mpi.Barrier()
    t0 = time.perf_counter()
    V, info = s.solve(F, np.zeros(3))
    t_solve = mx(time.perf_counter() - t0)
    n_acc = s.far.n_applies
    n_in = s.far_inner.n_applies if s.far_inner is not None else 0
    say(f"N = {N}, {mpi.size} rank(s): setup {setup:.2f} s, solve {t_solve:.2f} s, "
        f"{info['preconditioner']}, iterations {info['iterations']} ({info['inner_iterations']})")
    say(f"accurate far field {s.params.to_dict()}")
    if s.inner_params is not None:
        say(f"inner far field {s.inner_params.to_dict()}")
    x1 = s.layout.create_vec()
    x1.setRandom()
    y1 = x1.duplicate()

    def best(fn):
        ts = []
        for _ in range(args.repeat):
            mpi.Barrier()
            t = time.perf_counter()
            fn()
            ts.append(mx(time.perf_counter() - t))
        return min(ts)

    rows = []
    for name, far in (("accurate", s.far), ("inner", s.far_inner)):
        if far is None:
            continue
        f = x1.getArray(readonly=True).reshape(-1, 3)
        rows.append((f"M_inf {name}: real-space sparse", best(lambda: far.m_real.mult(x1, y1))))
        rows.append((f"M_inf {name}: reciprocal", best(lambda: far.recip.apply(f))))
        n = n_acc if far is s.far else n_in
        rows.append((f"M_inf {name}: total apply (x{n} in the solve)", best(lambda: far.mat.mult(x1, y1))))
    if s.rlub is not None:
        rows.append(("R_lub mult", best(lambda: s.rlub.mult(x1, y1))))
    ksp = s.two_level_pc.ksp if s.two_level else s.ksp
    pc = ksp.getPC()
    rows.append((f"near-field PC apply ({describe_pc(pc)})", best(lambda: pc.apply(x1, y1))))
    if s.long_wave is not None:
        lw = s.long_wave
        rows.append(("  of which K^-1 alone", best(lambda: lw.near_pc.apply(x1, y1))))
        rows.append((f"long-wave set-up, {lw.n_modes} modes (once per solver; " +
                     ", ".join(f"{k} {v:.2f}" for k, v in lw.setup_times.items()) + ")", lw.setup_time))
    if s.two_level:
        rows.append(("inner operator A_c mult", best(lambda: s.op_inner.mult(x1, y1))))
    rows.append(("outer operator A mult", best(lambda: s.op.mult(x1, y1))))
    say("| part | s per apply |")
    say("|---|---|")
    for name, t in rows:
        say(f"| {name} | {t:.4f} |")
    x1.destroy()
    y1.destroy()
    s.destroy()


if __name__ == "__main__":
    main()
