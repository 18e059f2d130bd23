"""The terminal-velocity solve at the thesis cell's worst states, and its recovery ladder.

tests/data/breakdown_thesis_cell.npz holds two solves that broke down (issue 16, part 4), each
as positions, the warm-start guess the simulation passed, u_inf and the dense direct answer
(`dense_terminal_velocity`, lub_cutoff 10; stored because the dense Ewald oracle takes ~26 s
per solve at N = 266):

* ``st03``: St = 0.3, u_inf = 0.3, t = 19.8 from tests/data/settled_thesis_cell.npz, min gap
  1.06e-10: GMRES with ASM/ILU(0) broke down (DIVERGED_BREAKDOWN after 600 iterations);
* ``st1``: the issue's run (St = 1, u_inf = 0.3, settled start, t = 36.1, min gap 5.6e-8),
  reproduced with the code of commit 5fed70a (DIVERGED_BREAKDOWN after 400 iterations);
* ``drift``: St = 0.1, u_inf = 0.05, min gap 1.4e-11: GMRES reports convergence but the
  answer's true residual misses the target (docs/solver_benchmarks.md §10); ``drift2``: a later
  solve of that run, 640x off.

The fixed mask is shared (256 mobile first, then 10 fixed).
"""
import os

import numpy as np
import pytest
from petsc4py import PETSc

import fluidbed_mpi as fb
from fluidbed_mpi.geometry import Box
from fluidbed_mpi.solver.terminal import TerminalVelocitySolver, dense_terminal_velocity

from conftest import rel_err

DATA = os.path.join(os.path.dirname(__file__), "data", "breakdown_thesis_cell.npz")
BOX = Box((34.0, 2.0, 100.0))
TOL = 1e-4          # the thesis scene's accuracy.tol: far field 1e-5, GMRES rtol 1e-5
#: measured V error / tol of the fast solve against the dense one in the thesis cell is <= 0.67
#: (solver/terminal.py, "the velocity error is ~ ..."); these two states give 0.19 and 0.32.
#: 1.0 tol leaves room for the machine's round-off, and any breakdown or wrong answer (errors
#: of O(1)) fails it.
V_TOL = 1.0 * TOL


def _load(name):
    d = np.load(DATA)
    return (d[f"{name}_x"], d["fixed"], d[f"{name}_guess"], d[f"{name}_u_inf"],
            d[f"{name}_V_dense"])


def _forces(fixed):
    return np.tile([0.0, 0.0, -1.0], (int((~fixed).sum()), 1))


def _solve(name, options=(), guess=True, **kw):
    """One solve of a stored state with PETSc ``options`` set for its duration."""
    x, fixed, g, u, Vd = _load(name)
    opts = PETSc.Options()
    for k, v in options:
        opts.setValue(k, v)
    try:
        s = TerminalVelocitySolver(PETSc.COMM_WORLD, x, BOX, fixed, lub_cutoff=10.0, tol=TOL, **kw)
        try:
            V, info = s.solve(_forces(fixed), u, guess=g if guess else None)
        finally:
            s.destroy()
    finally:
        for k, _ in options:
            opts.delValue(k)
    return V, info, Vd


@pytest.mark.mpi
@pytest.mark.parametrize("name", ["st03", "st1"])
def test_breakdown_states_solve_without_recovery(name):
    # the fix of the cause: K's subdomains factored exactly below EXACT_PC_MAX_N spheres.  The
    # default solve converges with no rung of the ladder, in far fewer iterations than the 200-600
    # of the breakdown (measured 57 and 60 on 1 and 2 ranks; 150 flags a regression towards
    # the ILU(0) behaviour), and matches the dense direct solve
    V, info, Vd = _solve(name)
    assert info["recoveries"] == {}
    assert info["reason"].startswith("CONVERGED")
    assert info["iterations"] < 150
    assert info["true_residual"] <= info["residual_target"]
    assert rel_err(V, Vd) < V_TOL


@pytest.mark.mpi
def test_ilu0_breakdown_is_recovered():
    # the old default (ASM with ILU(0) subdomains) still fails on st03; the ladder
    # retries from zero (fails again) and then solves with exact factors from the best
    # iterate; the answer meets the true-residual target and matches the dense solve.  (ASM
    # named: on several ranks the default for this size is PCREDUNDANT, see
    # `_attach_near_field_preconditioner`)
    V, info, Vd = _solve("st03", [("fb_pc_type", "asm"), ("fb_pc_asm_overlap", "2"),
                                  ("fb_sub_pc_type", "ilu")])
    # how ILU(0)'s GMRES fails depends on the machine's round-off: a breakdown (measured on the
    # CI machine of session 9) or no progress until the iteration limit (1000; measured on the
    # machine of session 10: true residual 1.8e-3 against the target 7.7e-5); either is a
    # failure that the ladder must recover from the same way
    assert info["attempts"][0]["reason"] in ("DIVERGED_BREAKDOWN", "DIVERGED_MAX_IT")
    assert not info["attempts"][0]["accepted"]
    assert info["recoveries"] == {"zero_guess": 1, "exact_pc": 1}
    assert info["attempts"][-1]["rung"] == "exact_pc" and info["attempts"][-1]["accepted"]
    assert info["true_residual"] <= info["residual_target"]
    assert rel_err(V, Vd) < V_TOL


@pytest.mark.mpi
def test_forced_failure_climbs_the_ladder():
    # -fb_ksp_max_it 1: the default attempt and the zero-guess retry stop after 1 iteration
    # (DIVERGED_MAX_IT); the exact_pc rung (its own prefix, fb_recovery_) solves it
    V, info, Vd = _solve("st03", [("fb_ksp_max_it", "1")])
    assert info["guess_used"]
    assert [a["rung"] for a in info["attempts"]] == ["default", "zero_guess", "exact_pc"]
    assert [a["reason"] for a in info["attempts"][:2]] == ["DIVERGED_MAX_IT"] * 2
    assert info["recoveries"] == {"zero_guess": 1, "exact_pc": 1}
    # iterations count every attempt: 1 + 1 + the rung's own
    assert info["iterations"] == 2 + info["attempts"][2]["iterations"]
    assert info["true_residual"] <= info["residual_target"]
    assert rel_err(V, Vd) < V_TOL


@pytest.mark.mpi
def test_without_a_usable_guess_the_zero_guess_rung_is_skipped():
    # no guess, and st1's stored guess, which is worse than none (its residual exceeds ||b||:
    # the linear extrapolation in time across collisions) and is dropped: no zero-guess retry
    V, info, Vd = _solve("st1", [("fb_ksp_max_it", "1")], guess=False)
    assert info["recoveries"] == {"exact_pc": 1} and not info["guess_used"]
    assert rel_err(V, Vd) < V_TOL
    V, info, Vd = _solve("st1", [("fb_ksp_max_it", "1")])
    assert info["recoveries"] == {"exact_pc": 1} and not info["guess_used"]
    assert rel_err(V, Vd) < V_TOL


@pytest.mark.mpi
def test_every_rung_fails_raises_with_reason_and_iterations():
    # both Krylov rungs limited to 1 iteration, the dense rung off: SolverError with the KSP
    # reason, the iterations of all three attempts (1 each) and the attempts in the message
    with pytest.raises(fb.SolverError) as e:
        _solve("st03", [("fb_ksp_max_it", "1"), ("fb_recovery_ksp_max_it", "1")],
               dense_recovery_max_n=0)
    assert e.value.reason == "DIVERGED_MAX_IT"
    assert e.value.iterations == 3
    msg = str(e.value)
    assert "zero_guess" in msg and "exact_pc" in msg and "true residual" in msg
    # the reported residual is the true one of the last attempt, far above the target 7.7e-5
    # (rtol 1e-5 x ||b|| = 7.74)
    assert e.value.residual > 1e-3


@pytest.mark.mpi
def test_recovery_off_raises_at_once():
    with pytest.raises(fb.SolverError) as e:
        _solve("st1", [("fb_ksp_max_it", "1"), ("fb_recovery", "0")])
    assert e.value.reason == "DIVERGED_MAX_IT" and e.value.iterations == 1


@pytest.mark.mpi
def test_dense_rung_small_system():
    # the last rung on a small system (the dense oracle is cheap there): both Krylov rungs
    # limited to 1 iteration, so the dense solve gives the answer -- the oracle's own, to
    # round-off (1e-10: Cholesky of a matrix of condition ~1e6 at gap 1e-3), on every rank
    rng = np.random.default_rng(3)
    L = (12.0, 12.0, 12.0)
    x = fb.random_hard_spheres(20, L, seed=4, min_gap=0.05)
    fixed = np.zeros(20, bool)
    fixed[:3] = True
    u = np.array([0.0, 0.0, 0.2])
    F = rng.normal(size=(17, 3))
    opts = PETSc.Options()
    opts.setValue("fb_ksp_max_it", "1")
    opts.setValue("fb_recovery_ksp_max_it", "1")
    try:
        s = TerminalVelocitySolver(PETSc.COMM_WORLD, x, Box(L), fixed, lub_cutoff=4.0, tol=TOL)
        try:
            V, info = s.solve(F, u)
        finally:
            s.destroy()
    finally:
        opts.delValue("fb_ksp_max_it")
        opts.delValue("fb_recovery_ksp_max_it")
    Vd, Fd = dense_terminal_velocity(x, Box(L), F, fixed, u, lub_cutoff=4.0)
    assert info["recoveries"] == {"exact_pc": 1, "dense": 1}
    assert info["reason"] == "CONVERGED_DENSE"
    assert info["attempts"][-1]["dense_residual"] < 1e-10
    assert rel_err(V, Vd) < 1e-10
    assert rel_err(info["fixed_forces"], Fd) < 1e-10


def test_true_residual_drift_is_refined():
    # ``drift``: St = 0.1, u_inf = 0.05 from the settled bed, min gap 1.4e-11.  GMRES reports
    # CONVERGED_RTOL after 69 iterations, but the answer's true residual is 2.2e-3 against the
    # target 2.0e-4 (rtol 1e-5 x ||b||): the recursive residual drifts by ~eps ||A|| ||z|| with
    # ||A|| ~ 1e10 (R_lub ~ 1/gap).  The true-residual check catches it, the "refine" rung (the
    # same KSP from the answer) meets the target.  Serial only: on 2 ranks the round-off, and so
    # whether the drift crosses the target, differs.
    V, info, Vd = _solve("drift")
    first = info["attempts"][0]
    assert first["reason"] == "CONVERGED_RTOL" and not first["accepted"]
    assert first["residual"] > info["residual_target"]
    assert info["recoveries"] == {"refine": 1}
    assert info["true_residual"] <= info["residual_target"]
    assert rel_err(V, Vd) < V_TOL


def test_large_drift_is_refined_in_rounds():
    # ``drift2``: St = 0.1, u_inf = 0.05, a later solve of the same run.  GMRES reports
    # convergence with a true residual 0.14, 640x the target 2.3e-4; one refine round brings it
    # to 2.4e-4 (still above), a second meets it: the refine rung repeats while it pays, and no
    # dearer rung is needed.  Serial only, as test_true_residual_drift_is_refined.
    V, info, Vd = _solve("drift2")
    assert info["attempts"][0]["residual"] > 100 * info["residual_target"]
    assert set(info["recoveries"]) == {"refine"} and info["recoveries"]["refine"] >= 2
    assert info["true_residual"] <= info["residual_target"]
    assert rel_err(V, Vd) < V_TOL
