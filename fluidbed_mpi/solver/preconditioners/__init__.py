"""The preconditioners of the terminal-velocity solve, each a petsc4py PC python context with
setUp / apply / view / setFromOptions under the solver's options prefix.

``near_field``  NearFieldPreconditioner: K^-1 (K = (I + c R_lub) P_m - c_f P_f, its matrix, the
                REDUNDANT / ASM / exact-LU choice)
``two_level``   TwoLevelPreconditioner: an inner GMRES (prefix ``fb_inner_``) on the mobility
                form with a cheap far field, preconditioned by K^-1
(the long-wave correction of K, `solver.long_wave.LongWaveCorrection`, is the third)
"""
from ...lazy_exports import lazy_exports

_EXPORTS = {
    "NearFieldPreconditioner": "near_field",
    "TwoLevelPreconditioner": "two_level",
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
