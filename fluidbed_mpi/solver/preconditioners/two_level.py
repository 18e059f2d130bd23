"""The two-level preconditioner: y ~ A^-1 x by an inner Krylov solve of a cheap operator A_c.

A_c is the mobility form with the far field at a loose tolerance (``inner_far_tol``, default
INNER_FAR_TOL = 0.5: error ~4e-2), whose apply costs a fraction of the accurate one; the inner
KSP (prefix ``<solver prefix>inner_``: ``-fb_inner_ksp_rtol``, ``-fb_inner_ksp_max_it``,
``-fb_inner_pc_asm_overlap``, ...) is GMRES on A_c, right-preconditioned by the near-field K
(or the long-wave correction of K), and stops at a loose relative residual.  The outer KSP is
flexible GMRES on the accurate A (the preconditioner changes from apply to apply), so most
Krylov iterations use the cheap far field while the outer residual, and so the answer's
accuracy, is that of A.  Measured: docs/solver_benchmarks.md §7c, §7e, §7g.
"""
from __future__ import annotations

from petsc4py import PETSc

from ...errors import SolverError
from .near_field import describe_pc

#: inner far-field tolerance: hardly changes the counts between 0.003 and 0.5, while the inner
#: apply gets cheaper (docs/solver_benchmarks.md §7g)
INNER_FAR_TOL = 0.5
#: inner relative residual and iteration limit: looser costs outer iterations, tighter inner
#: ones (docs/solver_benchmarks.md §7c).  The limit was 100; 10 is measured (§15): random
#: suspensions need 5-6 inner iterations an outer one (unchanged, N = 1e3-1e4), but in a packed
#: bed (bed3d at u_inf 0.1, gaps 1e-6-1e-8) the inner solve ran to its limit, and the solve took
#: 8x longer than with 10 (24 outer x 80 inner a step against ~11 x 10).  Why more inner work
#: can make the preconditioner worse: A_c differs from A by its far-field error (~4e-2) times
#: R_lub (~1/gap), so in near-contact directions an accurate A_c^-1 is a poor A^-1, while the
#: first iterations, dominated by K^-1, are good there.
INNER_RTOL = 0.1
INNER_MAX_IT = 10
#: "auto" uses the two-level preconditioner from this many spheres on: it wins from N ~ 1e3 and
#: ties in the thesis cell (docs/solver_benchmarks.md §7e, §7g)
TWO_LEVEL_MIN_N = 1000
#: the inner GMRES restart
INNER_RESTART = 200


def reason_name(reason: int) -> str:
    """The name of a KSP converged reason (e.g. "DIVERGED_MAX_IT")."""
    for k, v in PETSc.KSP.ConvergedReason.__dict__.items():
        if isinstance(v, int) and v == reason and not k.startswith("_"):
            return k
    return str(reason)


class TwoLevelPreconditioner:
    """PC python context: y = (inner GMRES on A_c, from 0) x (collective).

    Parameters
    ----------
    comm : PETSc communicator (the solver's)
    op_inner : the cheap operator A_c (a Mat; not owned)
    K : the near-field matrix (not owned; `update` gives the next one)
    prefix : the inner KSP's options prefix (``fb_inner_``)
    attach_pc : callable(ksp): gives the inner KSP its preconditioner (K^-1 or its long-wave
        correction, built and owned by the solver)

    ``iterations`` sums the inner iterations since the last `reset_count` (the solver reports
    them per solve as ``inner_iterations``).
    """

    def __init__(self, comm, op_inner, K, prefix: str, attach_pc):
        self.prefix = prefix
        self.op_inner = op_inner
        self.iterations = 0
        inner = PETSc.KSP().create(comm=comm)
        inner.setOptionsPrefix(prefix)
        inner.setType(PETSc.KSP.Type.GMRES)
        inner.setGMRESRestart(INNER_RESTART)
        inner.setPCSide(PETSc.PC.Side.RIGHT)
        inner.setOperators(op_inner, K)
        attach_pc(inner)
        inner.setTolerances(rtol=INNER_RTOL, atol=1e-50, max_it=INNER_MAX_IT)
        inner.setFromOptions()
        self.ksp = inner

    def attach(self, ksp) -> None:
        """Make this context ``ksp``'s preconditioner (``ksp`` should be flexible GMRES)."""
        pc = ksp.getPC()
        pc.setType(PETSc.PC.Type.PYTHON)
        pc.setPythonContext(self)

    def update(self, K) -> None:
        """The next configuration's K (the caller has refreshed the inner PC's own K)."""
        self.ksp.getPC().reset()
        self.ksp.setOperators(self.op_inner, K)

    def reset_count(self) -> None:
        self.iterations = 0

    # -- the PC python protocol ------------------------------------------------------------

    def apply(self, pc, x, y) -> None:
        inner = self.ksp
        inner.solve(x, y)
        r = inner.getConvergedReason()
        # the inner solve is a preconditioner: stopping at max_it is fine, a breakdown is not
        if r < 0 and r != PETSc.KSP.ConvergedReason.DIVERGED_MAX_IT:
            raise SolverError(f"inner solve of the two-level preconditioner failed: "
                              f"{reason_name(r)} after {inner.getIterationNumber()} iterations",
                              reason_name(r), inner.getIterationNumber())
        self.iterations += inner.getIterationNumber()

    def view(self, pc, viewer) -> None:
        viewer.printfASCII(f"two-level preconditioner: inner {self.ksp.getType()} (prefix "
                           f"{self.prefix}) on A_c, the mobility form with a cheap far field:\n")
        self.ksp.view(viewer)

    def describe(self) -> str:
        """For the solver's describe(): the inner KSP and what preconditions it."""
        return f"two-level: inner {self.ksp.getType()} on A_c, {describe_pc(self.ksp.getPC())}"

    def destroy(self, pc=None) -> None:
        if self.ksp is not None:
            self.ksp.destroy()
            self.ksp = None
