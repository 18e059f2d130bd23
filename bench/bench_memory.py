#!/usr/bin/env python3
"""Memory of one terminal-velocity solve, per rank and per part (issue 13 target 4).  Prints a
markdown table; asserts nothing.

The configuration is bench_solve.py's table 1: N spheres at phi = 0.3 in a cubic box, 30 % of
them moved to near contact (gaps 1e-4..1e-1), tol 1e-4, lubrication on, the default solver
choice.  After the first solve, what the solver holds is counted from its attributes
(`held_bytes`: NumPy arrays by their buffers, PETSc matrices by their allocated nonzeros
(MatGetInfo), vectors by their local length, the factor matrices of the preconditioners' PCs),
grouped into the parts of `HELD`; the Krylov vectors are estimated from the iterations (PETSc
allocates GMRES directions in chunks of 10).  The resident growth of the process (from before the
build to after the first solve, /proc/self/statm) and the peak (ru_maxrss) check the accounting:
what they show beyond the parts is Python objects and memory the allocator kept.  The last
column scales each part per sphere linearly to N = 1e6 on the same number of ranks (the peaks:
their growth above the base, plus the base).

    for n in 10000 30000 100000; do
        OMP_NUM_THREADS=1 mpirun -n 2 .venv/bin/python bench/bench_memory.py --n $n; done
"""
from __future__ import annotations

import argparse
import os
import resource
import sys
import time

import numpy as np
import petsc4py

petsc4py.init(sys.argv)
from mpi4py import MPI           # noqa: E402
from petsc4py import PETSc       # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_solve import cubic_box, near_contact_configuration   # noqa: E402

import fluidbed_mpi.farfield.mobility as mobility                # noqa: E402
import fluidbed_mpi.solver.preconditioners.two_level as two_level   # noqa: E402
import fluidbed_mpi.solver.terminal as terminal                  # noqa: E402

PAGE = os.sysconf("SC_PAGE_SIZE")


def rss() -> float:
    """Resident memory of this process now (bytes)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE


def maxrss() -> float:
    """Peak resident memory of this process so far (bytes)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024.0


def krylov_bytes(ksp, n_local3: int, restart: int, its: int) -> float:
    """Work vectors a (F)GMRES KSP of local size n_local3 has allocated after ``its``
    iterations (bytes; 0 for other types).  PETSc's GMRES allocates its directions in chunks
    of 10 as the iterations need them (GMRES_DELTA_DIRECTIONS), up to the restart, plus a few
    work vectors (taken as 3); FGMRES keeps the preconditioned directions too.  The restart is
    the library's unless the options database changes it (petsc4py has no getter)."""
    t = ksp.getType()
    if t not in ("gmres", "fgmres"):
        return 0.0
    m = PETSc.Options(ksp.getOptionsPrefix() or "").getInt("ksp_gmres_restart", restart)
    k = min(m, 10 * int(np.ceil((its + 1) / 10.0)))
    return ((2 * k if t == "fgmres" else k) + 3) * n_local3 * 8.0


def mat_bytes(m) -> float:
    """Bytes a PETSc matrix holds on this rank: allocated nonzeros x (8 + a block column index
    per bs^2 of them) (MatGetInfo; a shell (Python) matrix: 0, its context is walked)."""
    try:
        if m.getType() == "python":
            return 0.0
        info = m.getInfo(PETSc.Mat.InfoType.LOCAL)
        bs = max(1, m.getBlockSize())
        nz = float(info["nz_allocated"])
        return nz * 8.0 + nz / bs ** 2 * 4.0 + m.getLocalSize()[0] / bs * 8.0
    except PETSc.Error:
        return 0.0


def pc_factor_bytes(pc) -> float:
    """The factor matrices a PC holds (ILU/ICC/LU directly, or in the blocks of bjacobi/asm)."""
    t = pc.getType()
    total = 0.0
    if t == "asm":
        try:
            for sub in pc.getASMSubKSP():
                total += pc_factor_bytes(sub.getPC())
        except PETSc.Error:
            pass
    elif t in ("ilu", "icc", "lu", "cholesky"):
        try:
            total += mat_bytes(pc.getFactorMatrix())
        except PETSc.Error:
            pass
    return total


def held_bytes(obj, seen: set, depth: int = 0) -> float:
    """NumPy arrays (their base buffers), PETSc matrices and vectors reachable from ``obj``'s
    attributes (depth <= 4, each object counted once)."""
    if id(obj) in seen or depth > 4:
        return 0.0
    seen.add(id(obj))
    if isinstance(obj, np.ndarray):
        base = obj
        while isinstance(base.base, np.ndarray):
            base = base.base
        if id(base) in seen and base is not obj:
            return 0.0
        seen.add(id(base))
        return float(base.nbytes)
    if isinstance(obj, PETSc.Mat):
        if obj.getType() == "python":
            # a matrix-free operator (the pair-list M_real, a spatially ordered wrapper): what
            # its context holds
            return held_bytes(obj.getPythonContext(), seen, depth + 1)
        return mat_bytes(obj)
    if isinstance(obj, PETSc.Vec):
        return obj.getLocalSize() * 8.0
    if isinstance(obj, PETSc.KSP):
        return held_bytes(obj.getPC(), seen, depth + 1)
    if isinstance(obj, PETSc.PC):
        if obj.getType() == "python":
            return held_bytes(obj.getPythonContext(), seen, depth + 1)
        return pc_factor_bytes(obj)
    if isinstance(obj, (list, tuple)):
        return sum(held_bytes(v, seen, depth + 1) for v in obj)
    if isinstance(obj, dict):
        return sum(held_bytes(v, seen, depth + 1) for v in obj.values())
    d = getattr(obj, "__dict__", None)
    if d is None:
        # pyfftw builders keep their arrays as attributes without a __dict__
        out = 0.0
        for name in ("input_array", "output_array"):
            a = getattr(obj, name, None)
            if isinstance(a, np.ndarray):
                out += held_bytes(a, seen, depth + 1)
        return out
    return sum(held_bytes(v, seen, depth + 1) for k, v in d.items() if k != "layout")


#: the solver's attributes, grouped into the parts of the table (`held_bytes` of each)
HELD = {"far field: real-space Ewald matrix": ("far.m_real",),
        "far field: reciprocal grids, FFT plans, sphere order": ("far.recip", "far"),
        "rough far field of the two-level inner solve: real space": ("far_inner.m_real",),
        "rough far field: reciprocal": ("far_inner.recip", "far_inner"),
        "R_lub": ("rlub",),
        "K (near-field preconditioner matrix)": ("pcmat",),
        "preconditioner factors (ILU/ASM blocks of K), two-level state": (
            "near_pcs", "ksp", "two_level_pc"),
        "long-wave correction (its modes and their products)": ("long_wave", "_rlub_rows"),
        "Krylov vectors (est.)": ()}


def _attr(obj, dotted: str):
    for name in dotted.split("."):
        obj = getattr(obj, name, None)
    return obj


def configuration(N: int, box, path: str | None, mpi) -> np.ndarray:
    """bench_solve's table-1 configuration (seed 11), read from ``path`` (.npy) if it holds one
    of N spheres, else made (on every rank: it is deterministic) and written there by rank 0.
    At N = 1e6 making it takes minutes (random_hard_spheres, the near-contact moves)."""
    if path and os.path.exists(path):
        x = np.load(path)
        if x.shape == (N, 3):
            return x
    x, _ = near_contact_configuration(N, box, seed=11, fraction=0.3)
    if path and mpi.Get_rank() == 0:
        np.save(path, x)
    return x


def measure(N: int, args, comm) -> dict:
    mpi = comm.tompi4py()
    box = cubic_box(N, args.phi)
    x = configuration(N, box, args.positions, mpi)
    F = np.tile([0.0, 0.0, -1.0], (N, 1))
    mpi.Barrier()
    base = rss()
    peak_config = maxrss()
    t0 = time.perf_counter()
    kw = dict(tol=args.tol)
    if args.xi:
        kw["ewald_overrides"] = {"xi": args.xi}
    if args.lub_cutoff:
        kw["lub_cutoff"] = args.lub_cutoff
    s = terminal.TerminalVelocitySolver(comm, x, box, None, **kw)
    p = s.params
    ewald = (f"xi {p.xi:.3g}, real cut-off {p.real_cutoff:.2f} a, grid {p.grid}, "
             f"lub_cutoff {s.lub_cutoff:g}")
    setup = time.perf_counter() - t0
    peak_build = maxrss()
    t0 = time.perf_counter()
    V, info = s.solve(F, np.zeros(3))
    first = time.perf_counter() - t0
    n3 = 3 * s.layout.n_local
    row = {}
    seen: set = {id(s.layout)}
    for part, names in HELD.items():
        row[part] = float(sum(held_bytes(_attr(s, n), seen) for n in names))
    kry = krylov_bytes(s.ksp, n3, terminal.GMRES_RESTART, info["iterations"])
    if s.two_level_pc is not None and getattr(s.two_level_pc, "ksp", None) is not None:
        inner_max = PETSc.Options(s.two_level_pc.ksp.getOptionsPrefix() or "").getInt(
            "ksp_max_it", two_level.INNER_MAX_IT)
        kry += krylov_bytes(s.two_level_pc.ksp, n3, two_level.INNER_RESTART, inner_max)
    row["Krylov vectors (est.)"] = float(kry)
    row["resident growth"] = float(rss() - base)
    row["peak"] = maxrss()
    row["peak after the configuration"] = peak_config
    row["peak after the build"] = peak_build
    row["base"] = float(base)
    s.destroy()
    out = {k: mpi.allreduce(v, op=MPI.MAX) for k, v in row.items()}
    out.update({k + " (sum)": mpi.allreduce(v, op=MPI.SUM) for k, v in row.items()})
    out.update(N=N, its=info["iterations"], inner=info.get("inner_iterations", ""),
               pc=info["preconditioner"], setup=mpi.allreduce(setup, op=MPI.MAX),
               first=mpi.allreduce(first, op=MPI.MAX), ewald=ewald)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=10000, help="spheres (one size per process: a "
                    "second solver in the same process would reuse the pages the first freed)")
    ap.add_argument("--phi", type=float, default=0.3)
    ap.add_argument("--tol", type=float, default=1e-4)
    ap.add_argument("--xi", type=float, default=0.0, help="Ewald splitting (1/a) by hand "
                    "(0: derived from tol); larger: shorter real space, larger grids")
    ap.add_argument("--lub-cutoff", type=float, default=0.0, help="R_lub cut-off (a; 0: the "
                    "library default)")
    ap.add_argument("--positions", help="a .npy file: the configuration is read from it if it "
                    "holds N spheres, else made and written there")
    a, _ = ap.parse_known_args()
    comm = PETSc.COMM_WORLD
    # warm-up (numba kernels loaded, FFTW and PETSc initialised): a small solve, not measured
    box0 = cubic_box(300, a.phi)
    s = terminal.TerminalVelocitySolver(comm, near_contact_configuration(
        300, box0, seed=3, fraction=0.3)[0], box0, None, tol=a.tol)
    s.solve(np.tile([0.0, 0.0, -1.0], (300, 1)), np.zeros(3))
    s.destroy()
    r = measure(a.n, a, comm)
    if comm.getRank() != 0:
        return
    size = comm.getSize()
    mb = 1024.0 ** 2
    N = r["N"]
    print(f"## One solve of N = {N} (phi {a.phi}, tol {a.tol:g}, lubrication on, {size} "
          f"rank(s)): {r['pc']}, {r['its']} iterations ({r['inner']} inner), set-up "
          f"{r['setup']:.1f} s, first solve {r['first']:.1f} s; {r['ewald']}\n")
    print("| part | MB, largest rank | MB, all ranks | bytes per sphere | scaled to 1e6: GB |")
    print("|---|---|---|---|---|")
    base = r["base (sum)"]
    parts = list(HELD) + ["resident growth", "peak after the configuration", "peak after the build",
                          "peak", "base"]
    for k in parts:
        tot = r[k + " (sum)"]
        per = tot / N
        name = {"resident growth": "resident growth over the build and first solve (all of "
                "the above and the rest: Python objects, temporaries kept by the allocator)",
                "peak": "peak resident (ru_maxrss)",
                "peak after the configuration": "... peak before the solver is built (the "
                "configuration, the warm-up solve)",
                "peak after the build": "... peak after the solver's build, before its first solve",
                "base": "resident before the solver (Python, NumPy, PETSc, MPI, the positions)"
                }.get(k, k)
        if k in ("base", "peak after the configuration"):
            scaled = ""
        elif k.startswith("peak"):
            # the peak holds the process's base (Python, PETSc, MPI), which does not grow with N
            scaled = f"{((tot - base) / N * 1e6 + base) / 1024 ** 3:.1f}"
        else:
            scaled = f"{per * 1e6 / 1024 ** 3:.1f}"
        print(f"| {name} | {r[k] / mb:.0f} | {tot / mb:.0f} | {per:.0f} | {scaled} |")


if __name__ == "__main__":
    main()
