"""The terminal-velocity solve: far-field mobility plus lubrication, by Krylov iteration.

``terminal``   TerminalVelocitySolver (the reusable MPI solver with its preconditioners and
               recovery ladder), terminal_velocity (one call), dense_terminal_velocity (the
               dense oracle the tests compare with)
``settings``   SolverSettings: every knob of the solve typed and validated in one object
``long_wave``  the long-wave (coarse-space) correction of the preconditioner
``short_range`` up to SHARED_PAIRS_MAX_N spheres: R_lub, K's R_lub and M_real from one compiled
               neighbour search (the solver's short-ranged operators of one configuration)

The names below are imported on first use (PEP 562, `fluidbed_mpi.lazy_exports`), so
importing one module of this subpackage does not import the others (and no import cycle runs
through here).
"""
from ..lazy_exports import lazy_exports

_EXPORTS = {
    "TerminalVelocitySolver": "terminal",
    "terminal_velocity": "terminal",
    "dense_terminal_velocity": "terminal",
    "SolverSettings": "settings",
    "LongWaveCorrection": "long_wave",
    "assemble_short_range": "short_range",
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
