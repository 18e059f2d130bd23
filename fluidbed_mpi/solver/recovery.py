"""The Krylov solve of the mobility form with its true-residual check and recovery ladder.

An answer is accepted only if its *true* residual ||b - A z|| (one extra apply of A) meets the
target rtol ||b||.  Otherwise, in order, each rung counted in ``info["recoveries"]`` and logged
(warning, rank 0) with the reason:

  "refine"      the same KSP once more from its answer (only when the KSP reported convergence
                but the true residual missed the target: GMRES's recursive residual drifts from
                the true one by ~eps ||A|| ||z||, and R_lub ~ 1/gap makes ||A|| ~ 1e10 at gaps
                of 1e-11; docs/solver_benchmarks.md §10c); repeated while a round cuts the best
                true residual by REFINE_GAIN, at most REFINE_MAX_ROUNDS times
  "zero_guess"  the same KSP from z = 0 (only when a warm-start guess was used and the KSP failed)
  "exact_pc"    GMRES (prefix ``<prefix>recovery_``) from the best z so far, restart
                RECOVERY_RESTART, Gram-Schmidt refined where needed, ASM with exact subdomain LU
                of K (ILU(2) above EXACT_RECOVERY_MAX_N spheres; K whole on every rank where the
                default solve does that)
  "dense"       the dense direct solve (`solver.dense`) up to DENSE_RECOVERY_MAX_N spheres,
                accepted if Cholesky succeeds and R_mm V = rhs holds to rtol

If every rung fails, SolverError carries the last KSP reason, the iterations of all attempts and
the true residual.  ``-<prefix>recovery 0`` (SolverSettings.recovery) turns the ladder off.
"""
from __future__ import annotations

import logging

import numpy as np
from petsc4py import PETSc

from ..errors import SolverError
from ..profiling import event, profiled
from .options import option_defaults
from .preconditioners.near_field import ASM_OVERLAP, k_whole_on_every_rank
from .preconditioners.two_level import reason_name

log = logging.getLogger("fluidbed_mpi.solver.terminal")   # the name the warnings always had

#: the "exact_pc" rung's GMRES restart (vectors are allocated as needed)
RECOVERY_RESTART = 500
#: LU subdomains in the "exact_pc" rung up to this many spheres (ILU(2) above: the fill of an
#: exact factorisation beyond is not measured)
EXACT_RECOVERY_MAX_N = 20000
#: the dense rung up to this many spheres (the thesis cells, 260-276; the dense Ewald oracle
#: costs 26 s a solve at N = 266, ~N^2 beyond: a last resort)
DENSE_RECOVERY_MAX_N = 300
RECOVERY_RUNGS = ("refine", "zero_guess", "exact_pc", "dense")
#: iterative refinement goes on while a round cuts the best true residual by REFINE_GAIN
#: (measured 20-100x a round at gaps of 1e-14), at most REFINE_MAX_ROUNDS times a solve
REFINE_GAIN = 0.5
REFINE_MAX_ROUNDS = 4


class RecoveryLadder:
    """Solves A z = b with ``ksp`` to the true-residual target, climbing the ladder if needed.

    Parameters
    ----------
    comm : PETSc communicator
    op : the operator A (Mat; not owned)
    ksp : the solver's KSP on A (not owned); set up here on first use in each configuration
    K : the near-field matrix (not owned; `update` gives the next one)
    prefix : the solver's options prefix (the rung's KSP gets ``prefix + "recovery_"``)
    rtol : target relative to ||b||
    max_iterations : the rung's iteration limit
    n_global : number of spheres
    enabled : climb the ladder (else a missed target raises at once)
    dense_max_n : largest N of the dense rung (0: off)
    setup_defaults : {option: value} put into PETSc's options database while ``ksp`` sets up
        (the near-field PC's N-dependent subdomain defaults, `NearFieldPreconditioner`), each
        unless the user gave it
    """

    def __init__(self, comm, op, ksp, K, prefix: str, *, rtol: float, max_iterations: int,
                 n_global: int, enabled: bool, dense_max_n: int, setup_defaults=None):
        self.comm, self.op, self.ksp, self.K = comm, op, ksp, K
        self.prefix = prefix
        self.rtol = rtol
        self.max_iterations = max_iterations
        self.n_global = n_global
        self.enabled = enabled
        self.dense_max_n = dense_max_n
        self.setup_defaults = dict(setup_defaults or {})
        self._rksp = None
        self._ready = False          # ksp set up for this configuration

    def update(self, K) -> None:
        """The next configuration's K: the rung's KSP (if built) factors it afresh; ``ksp`` is
        set up again on its next solve."""
        self.K = K
        if self._rksp is not None:
            self._rksp.getPC().reset()
            self._rksp.setOperators(self.op, K)
        self._ready = False

    @profiled("FBNearPCSetUp")
    def _set_up(self, ksp) -> None:
        """``ksp.setUp()`` and the subdomain factorisation now (KSPSolve would do it), so that
        both count in FBNearPCSetUp, with ``setup_defaults`` for the set-up only (they depend
        on N, so they must not stay in the database for later solvers); an explicit
        ``-<prefix>sub_pc_factor_levels`` also keeps ILU."""
        with option_defaults(self.setup_defaults, factor_levels_keeps_ilu=True):
            ksp.setUp()
            ksp.setUpOnBlocks()

    def true_residual(self, b, z, r) -> float:
        """r = b - A z (work vector r); returns ||r|| (collective, the same on every rank)."""
        self.op.mult(z, r)
        r.aypx(-1.0, b)
        return r.norm()

    def krylov(self, ksp, b, z, target, r0=None):
        """Improve z in place by one KSP solve of the correction, A d = b - A z, to the absolute
        target ||b - A (z + d)|| <= target.  Returns (reason, iterations, true residual of the new
        z).  Solving for the correction keeps the target that of the full problem: near contact a
        guess a little off in V has a residual ~1e5 ||b|| (R_lub ~ 1/gap), and PETSc's divergence
        test would stop a solve from it at iteration 0 (DIVERGED_DTOL).  ``r0``: (vector b - A z,
        its norm) when the caller has it (saves an apply of A); the vector is taken over."""
        d = z.duplicate()
        if r0 is None:
            r = z.duplicate()
            rn = self.true_residual(b, z, r)
        else:
            r, rn = r0
        try:
            if rn <= target:
                return "CONVERGED_GUESS", 0, rn
            if not self._ready and ksp is self.ksp:
                self._set_up(ksp)
                self._ready = True
            ksp.setTolerances(rtol=target / rn)
            ksp.setInitialGuessNonzero(False)
            ksp.solve(r, d)
            reason, its = ksp.getConvergedReason(), ksp.getIterationNumber()
            z.axpy(1.0, d)
            # the answer's own residual: GMRES's recursive estimate drifts from it by ~eps ||A||
            # ||z|| (R_lub ~ 1/gap; PETSc's restart check calls a large drift a breakdown)
            rt = self.true_residual(b, z, r)
            return reason, its, rt
        finally:
            r.destroy()
            d.destroy()

    def recovery_ksp(self):
        """The "exact_pc" rung's KSP (prefix ``<prefix>recovery_``), built on first need."""
        if self._rksp is None:
            pre = self.prefix + "recovery_"
            ksp = PETSc.KSP().create(comm=self.comm)
            ksp.setOptionsPrefix(pre)
            ksp.setType(PETSc.KSP.Type.GMRES)
            ksp.setGMRESRestart(min(RECOVERY_RESTART, self.max_iterations))
            ksp.setPCSide(PETSc.PC.Side.RIGHT)
            ksp.setOperators(self.op, self.K)
            ksp.setTolerances(rtol=self.rtol, atol=1e-50, max_it=self.max_iterations)
            defaults = {pre + "ksp_gmres_cgs_refinement_type": "refine_ifneeded"}
            if k_whole_on_every_rank(self.n_global):
                # K whole on every rank (as the default solve there)
                ksp.getPC().setType(PETSc.PC.Type.REDUNDANT)
            else:
                ksp.getPC().setType(PETSc.PC.Type.ASM)
                defaults[pre + "pc_asm_overlap"] = ASM_OVERLAP
                if self.n_global <= EXACT_RECOVERY_MAX_N:
                    defaults[pre + "sub_pc_type"] = "lu"
                else:
                    defaults[pre + "sub_pc_factor_levels"] = 2
            with option_defaults(defaults):
                ksp.setFromOptions()
                ksp.setUp()
            self._rksp = ksp
        return self._rksp

    def solve(self, b, z, guess, dense):
        """z = A^-1 b to the true residual rtol ||b||, from ``guess`` (the local part of the
        unknown vector, (3 n_local,) float64) or zero, with the ladder.  ``dense``:
        callable(z) -> (reason, relative residual) putting the dense solve's answer into z
        ("DENSE" when it succeeded).  Returns (reason, iterations of all attempts, true
        residual, extra info: recoveries, attempts, guess_used, true_residual,
        residual_target)."""
        bn = b.norm()
        target = self.rtol * bn
        used_guess = False
        r0 = None
        if guess is not None:
            z.getArray()[:] = guess
            r = z.duplicate()
            rn = self.true_residual(b, z, r)
            if rn < bn:
                used_guess = True
                r0 = (r, rn)
            else:
                r.destroy()
                z.set(0.0)                  # a guess no better than zero is dropped
        if r0 is None:
            r = b.copy()                    # z = 0: the residual is b itself
            r0 = (r, bn)
        attempts = []

        def record(rung, reason, its, res):
            name = reason if isinstance(reason, str) else reason_name(reason)
            ok = (np.isfinite(res) and res <= target and
                  (isinstance(reason, str) or reason > 0))
            attempts.append(dict(rung=rung, reason=name, iterations=int(its), residual=float(res),
                                 accepted=bool(ok)))
            return ok

        reason, its, res = self.krylov(self.ksp, b, z, target, r0)
        ok = record("default", reason, its, res)
        total_its = its
        krylov_reason = reason
        recoveries = {}
        if not ok and self.enabled:
            event("FBRecovery").begin()   # ended after the ladder (not on an exception from it)
            best = z.copy() if np.isfinite(res) and res < bn else None
            best_res = res if best is not None else bn
            rungs = []                      # (rung, its KSP or None), in order
            converged = isinstance(reason, str) or reason > 0
            if converged and np.isfinite(res):
                # GMRES's recursive residual met the target, the true one did not: a correction
                # solve from the answer, with its true residual, closes it
                rungs.append(("refine", self.ksp))
            if used_guess and not converged:
                rungs.append(("zero_guess", self.ksp))
            rungs.append(("exact_pc", None))
            if 0 < self.n_global <= self.dense_max_n:
                rungs.append(("dense", None))
            while rungs:
                rung, rksp = rungs.pop(0)
                prev = attempts[-1]
                if self.comm.getRank() == 0:
                    log.warning("terminal-velocity solve: %s attempt failed (%s after %d iterations, "
                                "true residual %.3e, target %.3e); recovery: %s", prev["rung"],
                                prev["reason"], prev["iterations"], prev["residual"], target, rung)
                recoveries[rung] = recoveries.get(rung, 0) + 1
                if rung == "refine":
                    reason, its, res = self.krylov(rksp, b, z, target)
                elif rung == "zero_guess":
                    z.set(0.0)
                    reason, its, res = self.krylov(rksp, b, z, target)
                elif rung == "exact_pc":
                    if best is not None:
                        best.copy(z)
                    else:
                        z.set(0.0)
                    rksp = self.recovery_ksp()
                    reason, its, res = self.krylov(rksp, b, z, target)
                else:
                    reason, rel = dense(z)
                    its = 0
                    if reason == "DENSE":
                        # accepted on the dense system's own residual; the fast operator's
                        # residual of the exact answer is ~ its far-field error, recorded
                        r = z.duplicate()
                        res = self.true_residual(b, z, r)
                        r.destroy()
                        ok = rel <= self.rtol
                        attempts.append(dict(rung=rung, reason=reason, iterations=0,
                                             residual=float(res), dense_residual=float(rel),
                                             accepted=bool(ok)))
                        if ok:
                            reason = "CONVERGED_DENSE"
                            break
                    else:
                        attempts.append(dict(rung=rung, reason=reason, iterations=0,
                                             residual=float("inf"), accepted=False))
                    continue
                total_its += its
                krylov_reason = reason
                ok = record(rung, reason, its, res)
                if ok:
                    break
                gained = np.isfinite(res) and res < REFINE_GAIN * best_res
                if np.isfinite(res) and res < best_res:
                    if best is None:
                        best = z.copy()
                    else:
                        z.copy(best)
                    best_res = res
                if ((isinstance(reason, str) or reason > 0) and gained
                        and recoveries.get("refine", 0) < REFINE_MAX_ROUNDS):
                    # iterative refinement: go on with the same KSP while it pays, before a
                    # stronger (dearer) rung
                    rungs.insert(0, ("refine", rksp))
            if best is not None:
                best.destroy()
            event("FBRecovery").end()
        if not ok:
            tried = "; ".join(f"{a['rung']}: {a['reason']} after {a['iterations']} iterations, "
                              f"true residual {a['residual']:.3e}" for a in attempts)
            name = krylov_reason if isinstance(krylov_reason, str) else reason_name(krylov_reason)
            raise SolverError(
                f"terminal-velocity solve did not converge: reason {name} after {total_its} "
                f"iterations (true residual {attempts[-1]['residual']:.3e}, target {target:.3e} = "
                f"rtol {self.rtol:.1e} x ||b||); attempts: {tried}; try -{self.prefix}ksp_max_it, "
                f"-{self.prefix}pc_type lu, or a larger tol", name, int(total_its),
                attempts[-1]["residual"])
        return reason, total_its, res, dict(recoveries=recoveries, attempts=attempts,
                                            guess_used=used_guess,
                                            true_residual=float(res), residual_target=float(target))

    def destroy(self) -> None:
        if self._rksp is not None:
            self._rksp.destroy()
            self._rksp = None
