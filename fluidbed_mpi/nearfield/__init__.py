"""The near field: the lubrication resistance of close sphere pairs.

``two_sphere``   the exact two-sphere resistance functions (Jeffrey & Onishi 1984; X11A, X12A,
                 Y11A, Y12A), their lubrication (near-contact) parts and the two-body RPY
                 resistance that is subtracted so the far field is not counted twice
``lubrication``  the pairwise lubrication resistance R_lub of a configuration, assembled as a
                 block-sparse PETSc matrix (and a dense version for tests)

The names below are imported on first use (PEP 562, `fluidbed_mpi.lazy_exports`), so
importing one module of this subpackage does not import the others (and no import cycle runs
through here).
"""
from ..lazy_exports import lazy_exports

_EXPORTS = {
    "resistance_functions": "two_sphere",
    "two_sphere_mobility": "two_sphere",
    "lubrication_functions": "two_sphere",
    "rpy_two_body_resistance": "two_sphere",
    "assemble_lubrication": "lubrication",
    "dense_lubrication": "lubrication",
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
