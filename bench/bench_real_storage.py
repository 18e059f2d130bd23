#!/usr/bin/env python3
"""M_real stored as a matrix (MATMPISBAIJ, spatial order) or as the compact pair list
(`farfield.real_pairs`), side by side: build time, apply time, memory.  Prints a markdown table;
asserts nothing (tests/test_real_pairs.py checks that both give the same product).

bench_solve.py's table-1 configuration (phi 0.3, 30 % of the spheres near contact) in a cubic
box; the Ewald parameters of the solver's accurate far field (tol 1e-4 -> far-field tolerance
1e-5) and of its rough inner one (INNER_FAR_TOL).  The two storages are built and applied in
turn, ``--repeat`` times each, in one process; memory: the matrix's allocated nonzeros
(MatGetInfo) or the pair list's arrays.

    OMP_NUM_THREADS=1 mpirun -n 2 .venv/bin/python bench/bench_real_storage.py --n 30000 100000
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
import petsc4py

petsc4py.init(sys.argv)
from mpi4py import MPI           # noqa: E402
from petsc4py import PETSc       # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_solve import cubic_box, near_contact_configuration   # noqa: E402
from bench_memory import mat_bytes                               # noqa: E402

from fluidbed_mpi.distribution import ParticleLayout              # noqa: E402
from fluidbed_mpi.farfield.parameters import choose_parameters    # noqa: E402
from fluidbed_mpi.farfield.real import assemble_real_space_spatial   # noqa: E402
from fluidbed_mpi.farfield.real_pairs import real_space_pair_operator   # noqa: E402
from fluidbed_mpi.solver.terminal import INNER_FAR_TOL, derived_tolerances   # noqa: E402


def held(A) -> float:
    if A.getType() == "python":
        ctx = A.getPythonContext()
        if hasattr(ctx, "nbytes"):
            return float(ctx.nbytes)
        return mat_bytes(ctx.inner)
    return mat_bytes(A)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, nargs="+", default=[30000])
    ap.add_argument("--tol", type=float, default=1e-4)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--applies", type=int, default=10)
    a, _ = ap.parse_known_args()
    comm = PETSc.COMM_WORLD
    mpi = comm.tompi4py()
    rows = []
    far_tol, _ = derived_tolerances(a.tol)
    for N in a.n:
        box = cubic_box(N, 0.3)
        x, _ = near_contact_configuration(N, box, seed=11, fraction=0.3)
        lay = ParticleLayout.from_positions(comm, x, box.L)
        for field, t in (("accurate", far_tol), ("rough (inner)", INNER_FAR_TOL)):
            p = choose_parameters(box.L, N, t)
            res = {}
            for rep in range(a.repeat):
                for name, build in (("matrix", assemble_real_space_spatial),
                                    ("pairs", real_space_pair_operator)):
                    mpi.Barrier()
                    t0 = time.perf_counter()
                    A = build(lay, x, box, p)
                    tb = time.perf_counter() - t0
                    v = lay.create_vec()
                    v.setRandom()
                    y = lay.create_vec()
                    A.mult(v, y)
                    mpi.Barrier()
                    t0 = time.perf_counter()
                    for _ in range(a.applies):
                        A.mult(v, y)
                    mpi.Barrier()
                    ta = (time.perf_counter() - t0) / a.applies
                    mem = mpi.allreduce(held(A), op=MPI.SUM)
                    tb = mpi.allreduce(tb, op=MPI.MAX)
                    r = res.setdefault(name, {"build": [], "apply": [], "mem": mem})
                    r["build"].append(tb)
                    r["apply"].append(ta)
                    for o in (v, y, A):
                        o.destroy()
            rows.append((N, field, p, res))
    if comm.getRank() == 0:
        print(f"## M_real storage, {comm.getSize()} rank(s), phi 0.3, tol {a.tol:g}: min (max) of "
              f"{a.repeat} builds and of {a.repeat} x {a.applies} applies\n")
        print("| N | far field | xi, cut-off | storage | build s | apply ms | MB, all ranks | bytes/sphere |")
        print("|---|---|---|---|---|---|---|---|")
        for N, field, p, res in rows:
            for name, r in res.items():
                print(f"| {N} | {field} | {p.xi:.3g}, {p.real_cutoff:.2f} a | {name} | "
                      f"{min(r['build']):.2f} ({max(r['build']):.2f}) | "
                      f"{1e3 * min(r['apply']):.1f} ({1e3 * max(r['apply']):.1f}) | "
                      f"{r['mem'] / 1024 ** 2:.0f} | {r['mem'] / N:.0f} |")


if __name__ == "__main__":
    main()
