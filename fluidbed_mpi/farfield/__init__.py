"""The far field: the Ewald-summed Rotne-Prager-Yamakawa mobility of a periodic box.

``mobility``           FarFieldMobility (the matrix-free PETSc operator), mobility_matrix,
                       apply_mobility, far_field_parameters: the public entry points
``parameters``         EwaldParameters and choose_parameters: splitting, cut-offs, mesh, window
                       (every knob from one tolerance), with the error curves behind them
``real``               the real-space sum as a block-sparse PETSc matrix (spatially ordered)
``reciprocal``         the reciprocal-space sum by spreading / FFT / interpolation (3D boxes)
``reciprocal_planar``  the same for a quasi-2D box whose spheres share one plane
``windows``            the exponential-of-semicircle (ES) spreading window and its alias tables
``fft``                serial, slab and pencil distributed FFTs (mpi4py-fft / FFTW)
``direct``             the dense O(N^2) Ewald sum: the reference the fast paths are tested on

The names below are imported on first use (PEP 562), so importing one module of this
subpackage does not import the others (and no import cycle runs through here).
"""
from importlib import import_module

_EXPORTS = {
    "FarFieldMobility": "mobility",
    "mobility_matrix": "mobility",
    "apply_mobility": "mobility",
    "far_field_parameters": "mobility",
    "EwaldParameters": "parameters",
    "choose_parameters": "parameters",
    "ewald_mobility_matrix": "direct",
    "free_space_rpy_matrix": "direct",
    "ReciprocalEwald": "reciprocal",
    "PlanarReciprocalEwald": "reciprocal_planar",
    "make_fft": "fft",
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
