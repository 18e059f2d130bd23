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

The names below are imported on first use (PEP 562, `fluidbed_mpi.lazy_exports`), so
importing one module of this subpackage does not import the others (and no import cycle runs
through here).
"""
from ..lazy_exports import lazy_exports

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
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
