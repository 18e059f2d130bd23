#!/usr/bin/env python3
"""Benchmark of the terminal-velocity solve R (V - u_inf) = F. Prints markdown tables; asserts nothing.

R = M_inf^-1 + R_lub (fluidbed_mpi.solver.terminal).  Every table uses a
"realistic" near-contact configuration: random_hard_spheres, then a fraction
of the spheres is moved along the line of centres to a surface gap drawn
log-uniformly in [gap_lo, gap_hi] from its nearest neighbour; every move that
creates an overlap (or a gap below gap_lo to a third sphere) is undone.

Table 1 (scaling): iterations, setup s, first solve s, re-solve s, peak memory
    (sum over ranks of ru_maxrss) versus N at phi = 0.3, tol = 1e-4, lubrication on.
Table 2 (gaps): iterations and time versus the minimum gap (1e-1 ... 1e-8) at N ~ 1000.
Table 3a (tol): error (against method="direct") versus time for tol = 1e-2 ... 1e-8 at N ~ 300.
Table 3b (lub_cutoff): truncation error (dense oracle) against the largest requested cut-off
    (6) and against extra cut-offs 8, 10, 12 plus a 1/c extrapolation, and the cost of the
    fast solve, for the cubic configuration and the thesis cell.
Table 4 (formulations): "mobility" (GMRES on the mobility form) versus "nested"
    (CG on M^-1 + R_lub with an inner CG for M^-1) at N ~ 300 and in the thesis cell
    (nested refuses fixed spheres: also the thesis cell with its fixed layer removed).
Table 5 (thesis cell): 256 mobile + 10 fixed spheres in (34, 2, 100), quasi-2D, u_inf = 0.3,
    at the default lub_cutoff and at 10.  Table 5b (--tables 6): the next time step
    (x + dt V) with a new solver, zero initial guess versus guess = previous solution.
Table 2b: accuracy versus minimum gap at N = 300 against a dense LU solve and method="direct".

"setup s" is TerminalVelocitySolver.__init__ (Ewald parameters, far-field operator,
R_lub assembly, preconditioner matrix; max over ranks).  "1st solve s" is the first
solve() on a new solver: it includes the PETSc preconditioner set-up (ILU factorisation
of the near-field matrix).  "re-solve s" is the best of further solve() calls on the same
solver and configuration (only the Krylov iterations).  A dynamics step with new positions
needs setup + 1st solve: a solver cannot be re-used for a new configuration yet.

Run on 1 and 2 ranks (all tables take ~12 min on one core; split with --tables to stay < 10 min):
    mpirun -n 1 .venv/bin/python bench/bench_solve.py --tables 5 6 1
    mpirun -n 2 .venv/bin/python bench/bench_solve.py --tables 2 3
Options: --sizes 1000 3000 10000  --large (adds N = 100000)  --tables 1 2 5  --repeat 3;
PETSc options pass through (e.g. -fb_sub_pc_factor_levels 2, -fb_pc_type lu).
Results: docs/solver_benchmarks.md.
"""
from __future__ import annotations

import argparse
import hashlib
import os
import resource
import sys
import time

import numpy as np
import petsc4py

petsc4py.init(sys.argv)          # PETSc options on the command line (-fb_sub_pc_factor_levels 2, ...)
from mpi4py import MPI           # noqa: E402
from petsc4py import PETSc       # noqa: E402

import fluidbed_mpi as fb                                        # noqa: E402
from fluidbed_mpi.farfield.direct import ewald_mobility_matrix
from fluidbed_mpi.geometry import Box, image_pairs, wrap
from fluidbed_mpi.nearfield.lubrication import DEFAULT_LUB_CUTOFF, dense_lubrication
from fluidbed_mpi.solver.long_wave import LONG_WAVE_MODES        # noqa: E402
from fluidbed_mpi.solver.terminal import TerminalVelocitySolver, terminal_velocity


# --------------------------------------------------------------------------- helpers
def peak_memory_mb(mpi) -> float:
    """Sum over ranks of each rank's peak resident memory (MB; ru_maxrss is in kB on Linux)."""
    mine = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return mpi.allreduce(mine, op=MPI.SUM)


def cubic_box(n, phi):
    return Box(((n * 4 * np.pi / 3 / phi) ** (1 / 3),) * 3)


def surface_gaps(x, box, cutoff=2.5, fixed=None):
    """Surface gaps of all distinct-sphere pairs closer than `cutoff` (each pair once).

    Pairs of a sphere with its own image, and fixed-fixed pairs, are left out
    (they move together: no lubrication singularity).
    """
    pi, pj, r = image_pairs(x, box, cutoff)
    keep = pi < pj
    if fixed is not None:
        keep &= ~(fixed[pi] & fixed[pj])
    d = np.sqrt(np.einsum("ij,ij->i", r[keep], r[keep]))
    return d - 2.0


def near_contact_configuration(n, box, seed, *, fraction=0.3, gap_lo=1e-4, gap_hi=1e-1,
                               exact_min=False, quasi2d=False, z_range=None, base_min_gap=0.0,
                               max_rounds=50):
    """random_hard_spheres + near-contact pairs with gaps log-uniform in [gap_lo, gap_hi].

    A fraction of the spheres (the "movers") is moved along the line of centres
    to a drawn gap from its nearest neighbour (the "partner"; partners never
    move).  A move that creates an overlap, or a gap < gap_lo to any other
    sphere, is undone (repeated until none is left).  With ``exact_min`` the
    first accepted mover sits at exactly gap_lo.  ``base_min_gap`` is passed to
    random_hard_spheres as min_gap (its packing alone has gaps down to ~0 and an
    excess near 4e-3).  Same result on every rank.
    """
    x0 = fb.random_hard_spheres(n, box, seed=seed, quasi2d=quasi2d, z_range=z_range,
                                min_gap=base_min_gap)
    rng = np.random.default_rng(seed + 7919)
    pi, pj, r = image_pairs(x0, box, 4.0)
    keep = pi != pj
    if quasi2d:
        keep &= np.abs(r[:, 1]) < 1e-12
    pi, pj, r = pi[keep], pj[keep], r[keep]
    d = np.sqrt(np.einsum("ij,ij->i", r, r))
    # nearest neighbour of each sphere
    order = np.lexsort((d, pi))
    first = np.ones(order.size, bool)
    first[1:] = pi[order][1:] != pi[order][:-1]
    nn = order[first]
    has = np.zeros(n, bool)
    has[pi[nn]] = True
    partner = np.full(n, -1)
    partner[pi[nn]] = pj[nn]
    rvec = np.zeros((n, 3))
    rvec[pi[nn]] = r[nn]
    # choose movers: random order, a mover's partner must not be a mover
    cand = rng.permutation(np.flatnonzero(has))
    want = int(round(fraction * n))
    is_mover = np.zeros(n, bool)
    is_partner = np.zeros(n, bool)
    movers = []
    for i in cand:
        if len(movers) >= want:
            break
        j = partner[i]
        if is_mover[j] or is_partner[i] or is_mover[i]:
            continue
        is_mover[i] = True
        is_partner[j] = True
        movers.append(i)
    movers = np.array(movers, dtype=np.int64)
    gaps = np.exp(rng.uniform(np.log(gap_lo), np.log(gap_hi), movers.size))
    if exact_min and movers.size:
        gaps[0] = gap_lo
    x = x0.copy()
    dist = np.linalg.norm(rvec[movers], axis=1)
    e = rvec[movers] / dist[:, None]
    x[movers] = x0[movers] + e * (dist - 2.0 - gaps)[:, None]
    if quasi2d:
        x[movers, 1] = x0[movers, 1]
    x = wrap(x, box)
    if z_range is not None:
        # stay inside z_range; undo the move otherwise
        bad = movers[(x[movers, 2] < z_range[0]) | (x[movers, 2] > z_range[1])]
        x[bad] = x0[bad]
    active = np.zeros(n, bool)
    active[movers] = True
    active &= np.any(x != x0, axis=1)
    intended = dict(zip(movers.tolist(), partner[movers].tolist()))
    for _ in range(max_rounds):
        pi, pj, r = image_pairs(x, box, 2.0 + gap_lo * (1 - 1e-9))
        keep = pi != pj
        if quasi2d:
            keep &= np.abs(r[:, 1]) < 1e-12
        pi, pj = pi[keep], pj[keep]
        # the intended pair may sit at exactly gap_lo: not a violation
        viol = np.array([not (intended.get(int(a)) == int(b) or intended.get(int(b)) == int(a))
                         for a, b in zip(pi, pj)], dtype=bool) if pi.size else np.zeros(0, bool)
        bad = np.unique(np.concatenate([pi[viol], pj[viol]]))
        bad = bad[active[bad]]
        if bad.size == 0:
            break
        x[bad] = x0[bad]
        active[bad] = False
    return x, int(active.sum())


def gap_summary(x, box, fixed=None):
    g = surface_gaps(x, box, 2.5, fixed)
    return (float(g.min()) if g.size else float("inf"), int((g < 1e-2).sum()))


def timed_solver(comm, x, box, fixed, F, u, repeat, warm=False, **kw):
    """Build a TerminalVelocitySolver, solve once, re-solve `repeat` times.

    Returns (V, info, setup_s, first_s, resolve_s); times are max over ranks,
    resolve_s the best of the `repeat` re-solves (the cores are shared: the
    minimum is the reproducible number).
    """
    mpi = comm.tompi4py()
    mx = lambda t: mpi.allreduce(t, op=MPI.MAX)
    if warm:   # throw-away build + solve: JIT of a new code path, FFT plans
        s = TerminalVelocitySolver(comm, x, box, fixed, **kw)
        s.solve(F, u)
        s.destroy()
    mpi.Barrier()
    s = TerminalVelocitySolver(comm, x, box, fixed, **kw)
    setup = mx(s.setup_time)
    mpi.Barrier()
    t0 = time.perf_counter()
    V, info = s.solve(F, u)
    first = mx(time.perf_counter() - t0)
    ts = []
    for _ in range(repeat):
        mpi.Barrier()
        t0 = time.perf_counter()
        s.solve(F, u)
        ts.append(mx(time.perf_counter() - t0))
    s.destroy()
    return V, info, setup, first, (float(np.min(ts)) if ts else float("nan"))


def rel_err(a, b):
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def max_err(a, b):
    return float(np.abs(a - b).max() / np.abs(b).max())


def thesis_cell(seed):
    """256 mobile + 10 fixed spheres, box (34, 2, 100), all y = 1 (fixed first)."""
    box = Box((34.0, 2.0, 100.0))
    xf = np.array([[1.7 + 3.4 * k, 1.0, 1.0] for k in range(10)])
    xm = fb.random_hard_spheres(256, box, seed=seed, quasi2d=True, z_range=(3.0, 60.0))
    x = np.vstack([xf, xm])
    fixed = np.zeros(x.shape[0], bool)
    fixed[:10] = True
    return x, box, fixed


def dense_R_parts(x, box):
    """(M_inf^-1 symmetrised) once, for the cut-off table."""
    M = ewald_mobility_matrix(x, box)
    R = np.linalg.inv(M)
    return 0.5 * (R + R.T)


# --------------------------------------------------------------------------- tables
def table_scaling(args, comm, say):
    mpi = comm.tompi4py()
    size = comm.getSize()
    sizes = list(args.sizes) + ([100000] if args.large else [])
    say(f"## 1. Solve versus N (phi = {args.phi}, tol = {args.tol:g}, lubrication on, "
        f"lub_cutoff = {DEFAULT_LUB_CUTOFF}, near-contact fraction {args.fraction}, gaps "
        f"log-uniform 1e-4..1e-1, {size} rank(s))")
    say("preconditioners (--pcs): near = K only; near+lw = K with the long-wave correction "
        f"(n2 = {LONG_WAVE_MODES}); two-level = FGMRES over an inner GMRES with the far field at "
        f"inner_far_tol (with the long-wave correction, n2 = {LONG_WAVE_MODES}; two-level-lwK: "
        "n2 = K, 0 = off); auto = the default choice.  iterations: outer "
        "(inner in brackets); dV: relative difference of V to the first row of the same N.")
    say("| N | ranks | moved | min gap | pairs gap<1e-2 | preconditioner | iterations | setup s | "
        "1st solve s | re-solve s | dV | peak MB (sum of ranks) |")
    say("|---|---|---|---|---|---|---|---|---|---|---|---|")
    choices = {"near": dict(preconditioner="near_field", long_wave_modes=0),
               "near+lw": dict(preconditioner="near_field", long_wave_modes=LONG_WAVE_MODES),
               "two-level": dict(preconditioner="two_level", long_wave_modes=LONG_WAVE_MODES),
               "auto": {}}
    for n2 in range(5):
        choices[f"two-level-lw{n2}"] = dict(preconditioner="two_level", long_wave_modes=n2)
    for N in sizes:
        box = cubic_box(N, args.phi)
        x, moved = near_contact_configuration(N, box, seed=11, fraction=args.fraction)
        gmin, nclose = gap_summary(x, box)
        F = np.tile([0.0, 0.0, -1.0], (N, 1))
        rep = args.repeat if N < 10000 else min(args.repeat, args.repeat_large)
        V0 = None
        for name in args.pcs:
            V, info, setup, first, again = timed_solver(comm, x, box, None, F, np.zeros(3),
                                                        rep, tol=args.tol, **choices[name])
            V0 = V if V0 is None else V0
            mem = peak_memory_mb(mpi)
            its = str(info["iterations"]) + (f" ({info['inner_iterations']})"
                                             if info["preconditioner"] == "two_level" else "")
            desc = name + (f" ({info['preconditioner']}, lw {info['long_wave_columns']})"
                           if name == "auto" else "")
            say(f"| {N} | {size} | {moved} | {gmin:.1e} | {nclose} | {desc} | {its} | {setup:.2f} | "
                f"{first:.2f} | {again:.2f} | {rel_err(V, V0):.1e} | {mem:.0f} |")


def table_gaps(args, comm, say):
    size = comm.getSize()
    N = args.gap_n
    box = cubic_box(N, args.phi)
    say("")
    say(f"## 2. Solve versus minimum gap (N = {N}, phi = {args.phi}, tol = {args.tol:g}, "
        f"{size} rank(s)); base packing min_gap = 0.1, then {args.fraction:.0%} of the spheres moved to "
        "gaps log-uniform in [min gap, 1e-1], one pair at exactly the min gap")
    say("| min gap (requested) | min gap (measured) | pairs gap<1e-2 | iterations | setup s | "
        "1st solve s | re-solve s | reason |")
    say("|---|---|---|---|---|---|---|---|")
    F = np.tile([0.0, 0.0, -1.0], (N, 1))
    for g in args.gaps:
        x, moved = near_contact_configuration(N, box, seed=21, fraction=args.fraction, gap_lo=g,
                                              gap_hi=max(g, 1e-1), exact_min=True, base_min_gap=0.1)
        gmin, nclose = gap_summary(x, box)
        try:
            V, info, setup, first, again = timed_solver(comm, x, box, None, F, np.zeros(3),
                                                        args.repeat, tol=args.tol)
            say(f"| {g:.0e} | {gmin:.1e} | {nclose} | {info['iterations']} | {setup:.2f} | {first:.3f} | "
                f"{again:.3f} | {info['reason']} |")
        except fb.SolverError as exc:
            say(f"| {g:.0e} | {gmin:.1e} | {nclose} | failed | | | | {exc} |")
    if args.gap_error_n <= 0:
        return
    N = args.gap_error_n
    box = cubic_box(N, args.phi)
    F = np.tile([0.0, 0.0, -1.0], (N, 1))
    say("")
    say(f"## 2b. Accuracy versus minimum gap (N = {N}, same construction, tol = {args.tol:g}, "
        f"{size} rank(s)); error against a dense LU solve of R = M^-1 + R_lub (dense_lubrication, "
        "both triangles) and against method=\"direct\" (Cholesky of R_mm, one triangle)")
    say("| min gap | iterations | 1st solve s | rel. 2-norm err vs dense LU | max err / max V vs dense LU | "
        "rel. 2-norm err vs method=direct | asymmetry max abs(R_lub - R_lub^T) |")
    say("|---|---|---|---|---|---|---|")
    for g in args.gaps:
        x, moved = near_contact_configuration(N, box, seed=22, fraction=args.fraction, gap_lo=g,
                                              gap_hi=max(g, 1e-1), exact_min=True, base_min_gap=0.1)
        gmin, _ = gap_summary(x, box)
        Rl = dense_lubrication(x, box, DEFAULT_LUB_CUTOFF, None)
        Vlu = np.linalg.solve(dense_R_parts(x, box) + Rl, F.reshape(-1)).reshape(-1, 3)
        V, info, setup, first, again = timed_solver(comm, x, box, None, F, np.zeros(3), 0, tol=args.tol)
        try:
            Vd = terminal_velocity(x, box, method="direct")
            ed = f"{rel_err(V, Vd):.2e}"
        except Exception as exc:      # noqa: BLE001 -- report, do not stop
            ed = f"failed: {type(exc).__name__}: {exc}"
        say(f"| {gmin:.1e} | {info['iterations']} | {first:.3f} | {rel_err(V, Vlu):.2e} | "
            f"{max_err(V, Vlu):.2e} | {ed} | {np.abs(Rl - Rl.T).max():.1e} |")


def dense_cutoff_velocities(x, box, fixed, u, cutoffs):
    """Dense-oracle V for every cut-off (M_inf^-1 built once), as dense_terminal_velocity."""
    N = x.shape[0]
    fx = np.zeros(N, bool) if fixed is None else fixed
    Rinf = dense_R_parts(x, box)
    m = np.repeat(~fx, 3)
    Fm = np.tile([0.0, 0.0, -1.0], int((~fx).sum()))
    out = {}
    for c in cutoffs:
        R = Rinf + dense_lubrication(x, box, c, fixed)
        RU = R @ np.tile(u, N)
        out[c] = np.linalg.solve(R[np.ix_(m, m)], Fm + RU[m]).reshape(-1, 3)
    return out


def cutoff_table(args, comm, say, name, x, box, fixed, u):
    size = comm.getSize()
    N = x.shape[0]
    Fm = np.tile([0.0, 0.0, -1.0], (int(N if fixed is None else (~fixed).sum()), 1))
    asked = sorted(args.cutoffs)
    allc = sorted(set(asked) | set(args.cutoffs_extra))
    t0 = time.perf_counter()
    Vc = dense_cutoff_velocities(x, box, fixed, u, allc)
    t_dense = time.perf_counter() - t0
    c_ask, c_max = asked[-1], allc[-1]
    # V(c) ~ V_inf + a / c (the F-only pair correction R_2B - M_2B^-1 ~ s^-4 summed over a
    # 3D suspension): extrapolate from the two largest cut-offs
    c1, c2 = allc[-2], allc[-1]
    Vinf = (c2 * Vc[c2] - c1 * Vc[c1]) / (c2 - c1)
    say("")
    say(f"## 3b. lub_cutoff: {name} (N = {N}, {size} rank(s)); truncation error = dense oracle at "
        f"cut-off c against the dense oracle at c = {c_ask:g} (and at c = {c_max:g}); fast solve at "
        f"tol = {args.tol:g} (dense oracles {t_dense:.0f} s); V_inf = 1/c extrapolation from c = "
        f"{c1:g}, {c2:g}")
    say(f"| lub_cutoff | err vs c={c_ask:g} (rel. 2-norm) | max err / max V vs c={c_ask:g} | "
        f"err vs c={c_max:g} (rel. 2-norm) | err vs V_inf | mean V_z (dense) | fast: err vs dense same c | "
        "R_lub blocks/row | iterations | setup s | 1st solve s | re-solve s |")
    say("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for c in allc:
        pi, pj, _ = image_pairs(x, box, c)
        fast = c <= args.fast_cutoff_max
        if fast:
            V, info, setup, first, again = timed_solver(comm, x, box, fixed, Fm, u, args.repeat,
                                                        tol=args.tol, lub_cutoff=c)
            tail = (f"{rel_err(V, Vc[c]):.1e} | {1 + pi.size / N:.1f} | {info['iterations']} | "
                    f"{setup:.3f} | {first:.3f} | {again:.3f}")
        else:
            tail = f"(not run) | {1 + pi.size / N:.1f} | | | |"
        say(f"| {c:g} | {rel_err(Vc[c], Vc[c_ask]):.2e} | {max_err(Vc[c], Vc[c_ask]):.2e} | "
            f"{rel_err(Vc[c], Vc[c_max]):.2e} | {rel_err(Vc[c], Vinf):.2e} | {Vc[c][:, 2].mean():.4f} | {tail} |")
    say(f"| inf (extrapolated) | | | | 0 | {Vinf[:, 2].mean():.4f} | | | | | | |")


def table_tol_and_cutoff(args, comm, say):
    size = comm.getSize()
    N = args.error_n
    box = cubic_box(N, args.phi)
    x, moved = near_contact_configuration(N, box, seed=31, fraction=args.fraction)
    gmin, nclose = gap_summary(x, box)
    F = np.tile([0.0, 0.0, -1.0], (N, 1))
    t0 = time.perf_counter()
    Vd = terminal_velocity(x, box, method="direct")
    t_direct = time.perf_counter() - t0
    say("")
    say(f"## 3a. Error versus time for tol (N = {N}, phi = {args.phi}, min gap {gmin:.1e}, "
        f"{nclose} pairs with gap < 1e-2, {size} rank(s)); error against method=\"direct\" "
        f"(dense Ewald + Cholesky, {t_direct:.1f} s)")
    say("| tol | rel. 2-norm error | max error / max V | iterations | setup s | 1st solve s | "
        "re-solve s | setup + 1st solve s |")
    say("|---|---|---|---|---|---|---|---|")
    for tol in args.tols:
        V, info, setup, first, again = timed_solver(comm, x, box, None, F, np.zeros(3),
                                                    args.repeat, tol=tol)
        say(f"| {tol:.0e} | {rel_err(V, Vd):.2e} | {max_err(V, Vd):.2e} | {info['iterations']} | "
            f"{setup:.3f} | {first:.3f} | {again:.3f} | {setup + first:.3f} |")
    cutoff_table(args, comm, say, f"cubic phi = {args.phi}, near-contact", x, box, None, np.zeros(3))
    if args.cutoff_thesis:
        xt, bt, ft = thesis_cell(args.seed)
        cutoff_table(args, comm, say, f"thesis cell (u_inf = {args.u_inf})", xt, bt, ft,
                     np.array([0.0, 0.0, args.u_inf]))


def table_formulations(args, comm, say):
    size = comm.getSize()
    say("")
    say(f"## 4. Formulations (tol = {args.tol:g}, {size} rank(s)); error against method=\"direct\"")
    say("| case | N | formulation | outer its | inner its (total) | setup s | 1st solve s | "
        "re-solve s | rel. 2-norm error | max err / max V |")
    say("|---|---|---|---|---|---|---|---|---|---|")
    cases = []
    N = args.form_n
    box = cubic_box(N, args.phi)
    x, _ = near_contact_configuration(N, box, seed=41, fraction=args.fraction)
    cases.append((f"cubic phi={args.phi}, near-contact", x, box, None, np.zeros(3)))
    xt, bt, ft = thesis_cell(args.seed)
    cases.append(("thesis cell, 10 fixed", xt, bt, ft, np.array([0, 0, args.u_inf])))
    # nested supports mobile spheres only: the thesis cell with the fixed layer removed
    cases.append(("thesis cell, fixed layer removed", xt[~ft], bt, None, np.array([0, 0, args.u_inf])))
    for name, x, box, fixed, u in cases:
        n = x.shape[0]
        nm = n if fixed is None else int((~fixed).sum())
        F = np.tile([0.0, 0.0, -1.0], (nm, 1))
        Vd = terminal_velocity(x, box, fixed=fixed, u_inf=u, method="direct")
        for form in ("mobility", "nested"):
            if form == "nested" and name.startswith("thesis") and not args.nested_thesis:
                say(f"| {name} | {n} | nested | skipped (--no-nested-thesis) | | | | | | |")
                continue
            # nested takes seconds to minutes per solve: no re-solve
            rep = args.repeat if form == "mobility" else 0
            try:
                V, info, setup, first, again = timed_solver(comm, x, box, fixed, F, u, rep,
                                                            warm=(form == "mobility"),
                                                            tol=args.tol, formulation=form)
            except (fb.InputError, fb.SolverError) as exc:
                say(f"| {name} | {n} | {form} | not available: {type(exc).__name__}: {exc} | | | | | | |")
                continue
            say(f"| {name} | {n} | {form} | {info['iterations']} | {info.get('inner_iterations', 0)} | "
                f"{setup:.3f} | {first:.3f} | {'-' if rep == 0 else f'{again:.3f}'} | {rel_err(V, Vd):.2e} | {max_err(V, Vd):.2e} |")


def table_thesis(args, comm, say):
    size = comm.getSize()
    u = np.array([0.0, 0.0, args.u_inf])
    F = np.tile([0.0, 0.0, -1.0], (256, 1))
    say("")
    say(f"## 5. Thesis cell: 256 mobile + 10 fixed, box (34, 2, 100), quasi-2D, u_inf = {args.u_inf}, "
        f"tol = {args.tol:g}, {size} rank(s); a new TerminalVelocitySolver per configuration "
        "(no re-use across steps yet), so a step costs setup + 1st solve")
    say("| seed | lub_cutoff | min gap | pairs gap<1e-2 | iterations | setup ms | 1st solve ms | "
        "re-solve ms | ms / iteration | setup + 1st solve ms | < 50 ms per step? |")
    say("|---|---|---|---|---|---|---|---|---|---|---|")
    for k in range(args.thesis_configs):
        x, box, fixed = thesis_cell(args.seed + k)
        gmin, nclose = gap_summary(x, box, fixed)
        for c in args.thesis_cutoffs:
            try:
                V, info, setup, first, again = timed_solver(comm, x, box, fixed, F, u, max(args.repeat, 5),
                                                            warm=(k == 0), tol=args.tol, lub_cutoff=c)
            except fb.SolverError as exc:
                say(f"| {args.seed + k} | {c:g} | {gmin:.1e} | {nclose} | failed: {exc} | | | | | | |")
                continue
            tot = 1e3 * (setup + first)
            its = info['iterations']
            say(f"| {args.seed + k} | {c:g} | {gmin:.1e} | {nclose} | {its} | {1e3 * setup:.1f} | "
                f"{1e3 * first:.1f} | {1e3 * again:.1f} | {1e3 * again / max(its, 1):.2f} | {tot:.1f} | "
                f"{'yes' if tot < 50 else 'no'} |")


def table_next_step(args, comm, say):
    """5b: the next time step: new positions x + dt V, a new solver, with/without the previous solution as guess."""
    from fluidbed_mpi.geometry import validate_positions
    size = comm.getSize()
    u = np.array([0.0, 0.0, args.u_inf])
    F = np.tile([0.0, 0.0, -1.0], (256, 1))
    say("")
    say(f"## 5b. Thesis cell, next time step (x + dt V, dt = {args.dt:g} a/U0 halved until no overlap), "
        f"new TerminalVelocitySolver, zero initial guess versus solve(..., guess=previous solution); "
        f"lub_cutoff = {DEFAULT_LUB_CUTOFF}, tol = {args.tol:g}, {size} rank(s)")
    say("| seed | dt used | its (zero guess) | solve ms (zero guess) | its (guess) | solve ms (guess) | "
        "setup ms | setup + solve ms (guess) | max abs(V_guess - V_zero) |")
    say("|---|---|---|---|---|---|---|---|---|")
    mpi = comm.tompi4py()
    for k in range(args.thesis_configs):
        x, box, fixed = thesis_cell(args.seed + k)
        s0 = TerminalVelocitySolver(comm, x, box, fixed, tol=args.tol)
        V, info = s0.solve(F, u)
        s0.destroy()
        if "solution" not in info:
            say(f"| {args.seed + k} | solve() returns no info['solution'] in this library version | | | | | | | |")
            return
        dt = args.dt
        for _ in range(12):
            x1 = x.copy()
            x1[~fixed] = wrap(x[~fixed] + dt * V, box)
            try:
                validate_positions(x1, box)
                break
            except fb.InputError:
                dt *= 0.5
        s1 = TerminalVelocitySolver(comm, x1, box, fixed, tol=args.tol)
        res = []
        for guess in (None, info["solution"]):
            best = None
            for _ in range(max(args.repeat, 3)):
                mpi.Barrier()
                t0 = time.perf_counter()
                V1, info1 = s1.solve(F, u) if guess is None else s1.solve(F, u, guess=guess)
                t = mpi.allreduce(time.perf_counter() - t0, op=MPI.MAX)
                best = t if best is None else min(best, t)
            res.append((V1, info1["iterations"], best))
        setup = mpi.allreduce(s1.setup_time, op=MPI.MAX)
        s1.destroy()
        (Va, ia, ta), (Vb, ib, tb) = res
        say(f"| {args.seed + k} | {dt:g} | {ia} | {1e3 * ta:.1f} | {ib} | {1e3 * tb:.1f} | {1e3 * setup:.1f} | "
            f"{1e3 * (setup + tb):.1f} | {np.abs(Va - Vb).max():.1e} |")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tables", type=int, nargs="+", default=[1, 2, 3, 4, 5, 6],
                    help="6 = table 5b (next time step with an initial guess)")
    ap.add_argument("--dt", type=float, default=0.1, help="time step of table 5b (a/U0)")
    ap.add_argument("--sizes", type=int, nargs="*", default=[1000, 3000, 10000, 30000])
    ap.add_argument("--large", action="store_true", help="add N = 100000 to table 1")
    ap.add_argument("--pcs", nargs="+", default=["near", "near+lw", "two-level", "auto"],
                    choices=["near", "near+lw", "two-level", "auto"]
                    + [f"two-level-lw{n2}" for n2 in range(5)],
                    help="preconditioners compared in table 1")
    ap.add_argument("--phi", type=float, default=0.3)
    ap.add_argument("--tol", type=float, default=1e-4)
    ap.add_argument("--fraction", type=float, default=0.3,
                    help="fraction of spheres moved to a near-contact gap")
    ap.add_argument("--gap-n", type=int, default=1000)
    ap.add_argument("--gaps", type=float, nargs="+",
                    default=[1e-1, 1e-2, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8])
    ap.add_argument("--error-n", type=int, default=300)
    ap.add_argument("--tols", type=float, nargs="+", default=[1e-2, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8])
    ap.add_argument("--cutoffs", type=float, nargs="+", default=[2.5, 3.0, 3.5, 4.0, 5.0, 6.0])
    ap.add_argument("--gap-error-n", type=int, default=300,
                    help="N of table 2b (accuracy vs gap against direct); 0 skips it")
    ap.add_argument("--cutoffs-extra", type=float, nargs="*", default=[8.0, 10.0, 12.0],
                    help="extra cut-offs of table 3b (dense oracle; fast solve up to --fast-cutoff-max)")
    ap.add_argument("--fast-cutoff-max", type=float, default=12.0)
    ap.add_argument("--no-cutoff-thesis", dest="cutoff_thesis", action="store_false",
                    help="skip the thesis-cell block of table 3b")
    ap.add_argument("--form-n", type=int, default=300)
    ap.add_argument("--no-nested-thesis", dest="nested_thesis", action="store_false",
                    help="table 4: skip the nested formulation on the thesis cell (minutes on 2 "
                         "oversubscribed ranks)")
    ap.add_argument("--u-inf", type=float, default=0.3)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--thesis-configs", type=int, default=3)
    ap.add_argument("--thesis-cutoffs", type=float, nargs="+", default=[DEFAULT_LUB_CUTOFF, 10.0],
                    help="lub_cutoff values of table 5")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--repeat-large", type=int, default=1, help="re-solves in table 1 for N >= 10000")
    args, petsc_args = ap.parse_known_args()   # PETSc options (-fb_...) pass through
    comm = PETSc.COMM_WORLD
    say = (lambda *a, **k: print(*a, **k, flush=True)) if comm.getRank() == 0 else (lambda *a, **k: None)

    # warm-up: numba JIT and FFT plans out of the timings
    bw = cubic_box(60, args.phi)
    xw = fb.random_hard_spheres(60, bw, seed=0)
    for form in ("mobility", "nested"):
        terminal_velocity(xw, bw, method="fast", tol=args.tol, formulation=form)
    xt, bt, ft = thesis_cell(args.seed)
    terminal_velocity(xt, bt, fixed=ft, u_inf=(0, 0, args.u_inf), method="fast", tol=args.tol)

    # which library state produced the numbers (the package is edited concurrently)
    pkg = os.path.dirname(fb.__file__)
    tags = []
    for f in ("solver/terminal.py", "nearfield/lubrication.py", "farfield/mobility.py",
              "farfield/parameters.py", "nearfield/two_sphere.py", "block_sparse.py"):
        with open(os.path.join(pkg, f), "rb") as fh:
            tags.append(f"{f}:{hashlib.md5(fh.read()).hexdigest()[:8]}")
    s = TerminalVelocitySolver(comm, xt, bt, ft, tol=args.tol)
    ksp_type = s.ksp.getType()
    pc_desc = s.ksp.getPC().getType()
    if pc_desc in ("asm", "bjacobi"):
        opts = PETSc.Options()
        pc_desc += (f" (overlap {opts.getString('fb_pc_asm_overlap', '?')})" if pc_desc == "asm" else "")
        pc_desc += f", sub ILU({opts.getString('fb_sub_pc_factor_levels', '0')})"
    s.destroy()
    say(f"Library: {' '.join(tags)}; mobility form: KSP {ksp_type} restart 200, PC {pc_desc}; "
        f"{comm.getSize()} rank(s); PETSc {'.'.join(map(str, PETSc.Sys.getVersion()))}")
    say("")

    t_start = time.perf_counter()
    tables = {1: table_scaling, 2: table_gaps, 3: table_tol_and_cutoff, 4: table_formulations,
              5: table_thesis, 6: table_next_step}
    for t in args.tables:
        t0 = time.perf_counter()
        tables[t](args, comm, say)
        say(f"\n(table {t}: {time.perf_counter() - t0:.0f} s wall)\n")
    say(f"total {time.perf_counter() - t_start:.0f} s, {comm.getSize()} rank(s)")


if __name__ == "__main__":
    main()
