"""The terminal-velocity solve: far-field mobility plus lubrication, by Krylov iteration.

``terminal``    TerminalVelocitySolver, the facade: reads SolverSettings, builds the operator,
                preconditioner and KSP under its prefix; solve / update / describe / destroy;
                terminal_velocity (one call)
``operators``   the mobility form A = P_m + M B and the nested M^-1 + R_lub (MatPython contexts)
``preconditioners/near_field``  K^-1 (PC python context): K's matrix, REDUNDANT / ASM / LU
``preconditioners/two_level``   the inner GMRES (``fb_inner_``) on the cheap operator
``long_wave``   the long-wave (coarse-space) correction of K (PC python context)
``recovery``    the true-residual check and the recovery ladder
``dense``       dense_terminal_velocity: the dense oracle the tests compare with, the last rung
``settings``    SolverSettings: every knob of the solve typed and validated in one object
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
    "dense_terminal_velocity": "dense",
    "SolverSettings": "settings",
    "LongWaveCorrection": "long_wave",
    "assemble_short_range": "short_range",
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
