"""Reference outputs of the terminal-velocity solver, for bit-identity checks of a refactoring.

    python scripts/solver_reference.py save OUT.pkl       (serial or under mpirun -n 2)
    python scripts/solver_reference.py compare A.pkl B.pkl

``save`` runs a fixed set of solves and records, per case, V (and F of the fixed spheres), the
iteration counts (outer, inner, every recovery attempt), the info dict and the solver's
`describe()`; ``compare`` says, case by case, whether every array is bit-identical
(np.array_equal) and every other entry equal, wall-clock times excepted.  Cases: the settled
thesis cell (tests/data/settled_thesis_cell.npz) and two later states of it through `update`; a
3-D random suspension of 1200 spheres (phi 0.3) with the default ("auto": two-level), the
two-level + long-wave, near-field + long-wave and near-field paths, each solved, updated and
solved again from the guess; the nested formulation; far field only; free draining; the stored
breakdown states of tests/test_solver_recovery.py through the recovery ladder (the options of
those tests); the dense rung; the public terminal_velocity (fast and direct); 10 steps of the
thesis cell's Simulation from the settled bed.
"""
from __future__ import annotations

import os
import pickle
import sys

import numpy as np
from petsc4py import PETSc

import fluidbed_mpi as fb
from fluidbed_mpi.geometry import Box
from fluidbed_mpi.solver.terminal import (TerminalVelocitySolver, dense_terminal_velocity,
                                          terminal_velocity)

DATA = os.path.join(os.path.dirname(__file__), "..", "tests", "data")
THESIS_BOX = Box((34.0, 2.0, 100.0))
TIMING_KEYS = ("setup_time", "solve_time", "setup_times")


def _options(pairs):
    opts = PETSc.Options()
    for k, v in pairs:
        opts.setValue(k, v)
    return opts


def _unset(opts, pairs):
    for k, _ in pairs:
        opts.delValue(k)


def _run(x, box, fixed, steps, options=(), **kw):
    """A solver at x, then `update` to each further configuration of ``steps`` (list of
    (positions or None, forces, u_inf, guess-from-previous?)); one record per solve."""
    opts = _options(options)
    out = []
    try:
        s = TerminalVelocitySolver(PETSc.COMM_WORLD, x, box, fixed, **kw)
        try:
            guess = None
            for xs, F, u, use_guess in steps:
                if xs is not None:
                    s.update(xs)
                try:
                    V, info = s.solve(F, u, guess=guess if use_guess else None)
                except fb.SolverError as e:
                    out.append(dict(error=str(e), reason=e.reason, iterations=e.iterations,
                                    residual=getattr(e, "residual", None), describe=s.describe()))
                    continue
                guess = info.get("solution")
                out.append(dict(V=V, info=info, describe=s.describe()))
        finally:
            s.destroy()
    finally:
        _unset(opts, options)
    return out


def _gravity(fixed):
    return np.tile([0.0, 0.0, -1.0], (int((~fixed).sum()), 1))


def cases():
    res = {}
    d = np.load(os.path.join(DATA, "settled_thesis_cell.npz"))
    x, fixed = d["x"], d["fixed"]
    bd = np.load(os.path.join(DATA, "breakdown_thesis_cell.npz"))
    u3 = np.array([0.0, 0.0, 0.3])
    F = _gravity(fixed)
    res["thesis_settled"] = _run(x, THESIS_BOX, fixed,
                                 [(None, F, u3, False), (bd["st03_x"], F, u3, True),
                                  (bd["st1_x"], F, u3, True)], lub_cutoff=10.0, tol=1e-4)

    N = 1200
    L = (4.0 / 3.0 * np.pi * N / 0.3) ** (1.0 / 3.0)
    xs = fb.random_hard_spheres(N, (L, L, L), seed=7, min_gap=0.05)
    rng = np.random.default_rng(11)
    xs2 = (xs + rng.uniform(-0.01, 0.01, xs.shape)) % L
    fx = np.zeros(N, bool)
    Fs = rng.normal(size=(N, 3))
    u0 = np.zeros(3)
    for name, kw in [("susp_auto", {}), ("susp_two_level_lw", dict(long_wave_modes=3.0)),
                     ("susp_near_lw", dict(preconditioner="near_field", long_wave_modes=3.0)),
                     ("susp_near", dict(preconditioner="near_field"))]:
        res[name] = _run(xs, Box((L, L, L)), fx, [(None, Fs, u0, False), (xs2, Fs, u0, True)],
                         tol=1e-4, **kw)

    xn = fb.random_hard_spheres(150, (14.0, 14.0, 14.0), seed=3, min_gap=0.02)
    Fn = rng.normal(size=(150, 3))
    res["nested"] = _run(xn, Box((14.0, 14.0, 14.0)), None, [(None, Fn, u0, False)], tol=1e-5,
                         formulation="nested")
    fxn = np.zeros(150, bool)
    fxn[::10] = True
    Fm = Fn[~fxn]
    ui = np.array([0.0, 0.0, 0.2])
    res["farfield"] = _run(xn, Box((14.0, 14.0, 14.0)), fxn, [(None, Fm, ui, False)], tol=1e-5,
                           hydrodynamics="farfield")
    res["full_fixed"] = _run(xn, Box((14.0, 14.0, 14.0)), fxn, [(None, Fm, ui, False)], tol=1e-5)
    res["stokes_drag"] = _run(xn, Box((14.0, 14.0, 14.0)), fxn, [(None, Fm, ui, False)],
                              hydrodynamics="stokes_drag")

    def stored(name, options=(), guess=True, **kw):
        if guess:
            return _run_guess(name, options, **kw)
        fxd = bd["fixed"]
        return _run(bd[f"{name}_x"], THESIS_BOX, fxd,
                    [(None, _gravity(fxd), bd[f"{name}_u_inf"], False)], options,
                    lub_cutoff=10.0, tol=1e-4, **kw)

    def _run_guess(name, options, **kw):
        fxd = bd["fixed"]
        opts = _options(options)
        try:
            s = TerminalVelocitySolver(PETSc.COMM_WORLD, bd[f"{name}_x"], THESIS_BOX, fxd,
                                       lub_cutoff=10.0, tol=1e-4, **kw)
            try:
                V, info = s.solve(_gravity(fxd), bd[f"{name}_u_inf"], guess=bd[f"{name}_guess"])
                return [dict(V=V, info=info, describe=s.describe())]
            except fb.SolverError as e:
                return [dict(error=str(e), reason=e.reason, iterations=e.iterations,
                             residual=getattr(e, "residual", None), describe=s.describe())]
            finally:
                s.destroy()
        finally:
            _unset(opts, options)

    res["rec_st03"] = stored("st03")
    res["rec_st1"] = stored("st1")
    res["rec_st03_ilu0"] = stored("st03", [("fb_pc_type", "asm"), ("fb_pc_asm_overlap", "2"),
                                           ("fb_sub_pc_type", "ilu")])
    res["rec_st03_maxit1"] = stored("st03", [("fb_ksp_max_it", "1")])
    res["rec_st1_maxit1_noguess"] = stored("st1", [("fb_ksp_max_it", "1")], guess=False)
    res["rec_st1_maxit1"] = stored("st1", [("fb_ksp_max_it", "1")])
    res["rec_all_fail"] = stored("st03", [("fb_ksp_max_it", "1"), ("fb_recovery_ksp_max_it", "1")],
                                 dense_recovery_max_n=0)
    res["rec_off"] = stored("st1", [("fb_ksp_max_it", "1"), ("fb_recovery", "0")])
    res["rec_drift"] = stored("drift")
    res["rec_drift2"] = stored("drift2")

    L20 = (12.0, 12.0, 12.0)
    x20 = fb.random_hard_spheres(20, L20, seed=4, min_gap=0.05)
    f20 = np.zeros(20, bool)
    f20[:3] = True
    F20 = np.random.default_rng(3).normal(size=(17, 3))
    res["rec_dense"] = _run(x20, Box(L20), f20, [(None, F20, ui, False)],
                            [("fb_ksp_max_it", "1"), ("fb_recovery_ksp_max_it", "1")],
                            lub_cutoff=4.0, tol=1e-4)
    Vd, Fd, rel = dense_terminal_velocity(x20, Box(L20), F20, f20, ui, lub_cutoff=4.0,
                                          return_residual=True)
    res["dense_oracle"] = [dict(V=Vd, F=Fd, rel=rel)]
    for method in ("fast", "direct"):
        V, info = terminal_velocity(x20, L20, forces=F20, fixed=f20, u_inf=ui, tol=1e-5,
                                    method=method, return_info=True, comm=PETSc.COMM_WORLD)
        res[f"terminal_velocity_{method}"] = [dict(V=V, info=info)]

    from fluidbed_mpi.config import load_scene
    from fluidbed_mpi.dynamics.simulation import Simulation, State
    scene = load_scene("thesis_cell")
    sim = Simulation(scene, state=State(0, 0.0, x, np.zeros((int((~fixed).sum()), 3)), None,
                                        fixed), log_steps=False)
    traj = []

    def record(st, stats):
        traj.append(dict(positions=st.positions.copy(), U=st.U.copy(), V=st.V.copy(), t=st.t,
                         iterations=stats.iterations, solves=stats.solves,
                         substeps=stats.substeps, collisions=stats.collisions))

    try:
        sim.run(10, callback=record)
        traj.append(dict(describe=sim.solver_record(), recoveries=dict(sim.recoveries)))
    finally:
        sim.close()
    res["thesis_trajectory"] = traj
    return res


def _strip(obj):
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if k not in TIMING_KEYS}
    if isinstance(obj, (list, tuple)):
        return [_strip(v) for v in obj]
    return obj


def _diff(a, b, path=""):
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        if not (isinstance(a, np.ndarray) and isinstance(b, np.ndarray)) or \
                a.shape != b.shape or not np.array_equal(a, b):
            return [f"{path}: arrays differ"]
        return []
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b), key=str):
            if k not in a or k not in b:
                out.append(f"{path}.{k}: only in {'B' if k not in a else 'A'}")
            else:
                out += _diff(a[k], b[k], f"{path}.{k}")
        return out
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{path}: lengths {len(a)} / {len(b)}"]
        return sum((_diff(x, y, f"{path}[{i}]") for i, (x, y) in enumerate(zip(a, b))), [])
    return [] if a == b or (a != a and b != b) else [f"{path}: {a!r} != {b!r}"]


def main(argv):
    if argv[0] == "save":
        res = _strip(cases())
        if PETSc.COMM_WORLD.getRank() == 0:
            with open(argv[1], "wb") as f:
                pickle.dump(res, f)
        return 0
    with open(argv[1], "rb") as f:
        A = pickle.load(f)
    with open(argv[2], "rb") as f:
        B = pickle.load(f)
    bad = 0
    for name in sorted(set(A) | set(B)):
        d = _diff(A.get(name), B.get(name), name)
        print(f"{name:28s} {'bit-identical' if not d else 'DIFFERS'}")
        for line in d[:10]:
            print("    " + line)
        bad += bool(d)
    print(f"{len(set(A) | set(B)) - bad} of {len(set(A) | set(B))} cases bit-identical")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
