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


# Exit statuses of the ``fluidbed`` command (``run``, ``resume``, ``sweep``, ...).  A
# scheduler script or a campaign runner tells from them how a run ended; every status but 0
# leaves a readable trajectory and, for 3-5 and EXIT_INTERRUPTED, a checkpoint of the last
# good state, so ``fluidbed resume FILE`` can continue.
EXIT_OK = 0            #: finished
EXIT_FAILURE = 1       #: an unexpected error (a bug): traceback printed
EXIT_INPUT = 2         #: bad input (scene, options, files): message names the field
EXIT_SOLVER = 3        #: a terminal-velocity solve failed (SolverError) after every recovery
EXIT_COLLISION = 4     #: the collision pass could not resolve a step (CollisionError)
EXIT_NONFINITE = 5     #: the state became non-finite (NaN/inf): the run blew up
EXIT_INTERRUPTED = 75  #: stopped on SIGTERM/SIGUSR1/SIGINT after checkpointing (EX_TEMPFAIL):
#:                        resume to continue; a scheduler may requeue


class NonFiniteStateError(RuntimeError):
    """The dynamics produced a non-finite position or velocity (the run blew up)."""
