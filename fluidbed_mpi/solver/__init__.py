"""The terminal-velocity solve: far-field mobility plus lubrication, by Krylov iteration.

``terminal``   TerminalVelocitySolver (the reusable MPI solver with its preconditioners and
               recovery ladder), terminal_velocity (one call), dense_terminal_velocity (the
               dense oracle the tests compare with)
``settings``   SolverSettings: every knob of the solve typed and validated in one object
``long_wave``  the long-wave (coarse-space) correction of the preconditioner
``short_range`` up to SHARED_PAIRS_MAX_N spheres: R_lub, K's R_lub and M_real from one compiled
               neighbour search (the solver's short-ranged operators of one configuration)

The names below are imported on first use (PEP 562), so importing one module of this
subpackage does not import the others (and no import cycle runs through here).
"""
from importlib import import_module

_EXPORTS = {
    "TerminalVelocitySolver": "terminal",
    "terminal_velocity": "terminal",
    "dense_terminal_velocity": "terminal",
    "SolverSettings": "settings",
    "LongWaveCorrection": "long_wave",
    "assemble_short_range": "short_range",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name):
    try:
        module = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    value = getattr(import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
