"""Exception types shared by every module.

`InputError` is raised for bad user input (positions, boxes, forces, options);
its message always names the offending field and the allowed range.  It is
raised *before* any collective operation, from data that is identical on every
rank, so all ranks raise it together and nothing hangs.

`SolverError` is raised when a Krylov solve does not converge; it carries the
PETSc converged reason and the iteration count so they can be reported.
"""


class InputError(ValueError):
    """Bad user input; the message names the field and the allowed range."""


class SolverError(RuntimeError):
    """A linear solve failed.

    Attributes
    ----------
    reason : str
        PETSc KSPConvergedReason name (e.g. ``"DIVERGED_MAX_IT"``).
    iterations : int
        Iterations performed before the solver stopped.
    residual : float
        Final (preconditioned or true, as reported by KSP) residual norm.
    """

    def __init__(self, message: str, reason: str = "", iterations: int = -1,
                 residual: float = float("nan")):
        super().__init__(message)
        self.reason = reason
        self.iterations = iterations
        self.residual = residual
