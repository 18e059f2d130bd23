"""Pairwise lubrication resistance R_lub as a distributed sparse matrix.

For every image pair closer than ``lub_cutoff`` (centre distance, a), the
exact two-sphere resistance minus its far-field two-body part already in
M_inf (physics.md §3, eq. 3.75):

    R_lub[i, i] += X11 e e + Y11 (I - e e)      (X11 = X11A - X11inf, etc.)
    R_lub[i, j] += X12 e e + Y12 (I - e e)

with the functions of `two_sphere.lubrication_functions`
(translation only, the thesis's "F version").  Units: force per velocity in
6 pi mu a.

Pairs whose two members always move together enter only through the sum
R11 + R12, which stays finite at contact (the singular 1/xi and log parts
cancel):

* a sphere and its own periodic image (the thesis cell has Ly = 2, so each
  sphere touches its images at +-Ly: two image pairs, each counted once);
* two fixed spheres (both move at the same velocity, zero, so only
  (R11 + R12) W_f ever multiplies them; a fixed layer on a lattice of spacing
  2 touches exactly).

For such pairs the sum is put on the diagonal block and nothing off the
diagonal, which gives the identical product with any common velocity.

Near contact the resistance is evaluated at a gap of at least ``GAP_FLOOR``
(a): exact contact is not a state the dynamics reaches (collisions keep
spheres apart), but a configuration given with touching spheres must not
give inf/NaN.
"""
from __future__ import annotations

import numpy as np

from ..block_sparse import build_block_csr, petsc_block_matrix
from ..geometry import Box, image_pairs, pairs_within
from ..profiling import profiled
from .two_sphere import lubrication_functions, lubrication_pair_sum_functions
# the default cut-off is one of the solver's settings (stated there, with why)
from ..solver.settings import DEFAULT_LUB_CUTOFF  # noqa: F401  (re-exported)

#: smallest surface gap used in the resistance functions (a)
GAP_FLOOR = 1e-12



@profiled("FBLubAsm")
def assemble_lubrication(layout, positions: np.ndarray, box: Box, lub_cutoff: float,
                         fixed: np.ndarray | None = None, prefix: str = "fb_rlub_", pairs=None,
                         return_csr: bool = False):
    """Assemble R_lub for the owned rows (MATMPIBAIJ, bs 3, symmetric), assembled.

    Parameters
    ----------
    layout : ParticleLayout
    positions : (N, 3) float64 global centres (a)
    box : Box
    lub_cutoff : centre-distance cut-off (a), > 2
    fixed : optional (N,) bool mask of fixed spheres
    pairs : optional ``image_pairs(positions, box, c, rows=layout.owned)`` result for some
        cut-off ``c >= lub_cutoff`` (shared with the real-space Ewald assembly)
    return_csr : also return the owned rows' block CSR (indptr (n_local+1,), global PETSc
        block columns (nnz,), blocks (nnz, 3, 3)), as `block_sparse.build_block_csr` gives it

    Returns the Mat, or (Mat, csr) with ``return_csr``.
    """
    if pairs is None:
        pi, pj, r = image_pairs(positions, box, lub_cutoff, rows=layout.owned)
    else:
        pi, pj, r = pairs_within(pairs, lub_cutoff)
    d = np.sqrt(np.einsum("ij,ij->i", r, r))
    s = np.maximum(d, 2.0 + GAP_FLOOR)
    together = pi == pj
    if fixed is not None and np.any(fixed):
        together |= fixed[pi] & fixed[pj]
    a_off = np.zeros_like(s)
    b_off = np.zeros_like(s)
    a_diag = np.zeros_like(s)
    b_diag = np.zeros_like(s)
    apart = ~together
    if apart.any():
        X11, X12, Y11, Y12 = lubrication_functions(s[apart])
        # block = Y I + (X - Y) e e
        a_off[apart] = Y12
        b_off[apart] = X12 - Y12
        a_diag[apart] = Y11
        b_diag[apart] = X11 - Y11
    if together.any():
        Xs, Ys = lubrication_pair_sum_functions(s[together])
        a_diag[together] = Ys
        b_diag[together] = Xs - Ys
    csr = build_block_csr(layout, pi, pj, r, a_off, b_off, a_diag, b_diag, diag_shift=0.0)
    A = petsc_block_matrix(layout, csr, prefix)
    return (A, csr) if return_csr else A


def dense_lubrication(positions: np.ndarray, box: Box, lub_cutoff: float,
                      fixed: np.ndarray | None = None) -> np.ndarray:
    """Dense (3N, 3N) R_lub by plain loops over the pair list (test oracle, small N)."""
    N = positions.shape[0]
    R = np.zeros((N, 3, N, 3))
    pi, pj, r = image_pairs(positions, box, lub_cutoff)
    d = np.sqrt(np.einsum("ij,ij->i", r, r))
    for i, j, rv, dist in zip(pi, pj, r, d):
        e = rv / dist
        ee = np.outer(e, e)
        s = max(dist, 2.0 + GAP_FLOOR)
        if i == j or (fixed is not None and fixed[i] and fixed[j]):
            Xs, Ys = lubrication_pair_sum_functions(np.array([s]))
            R[i, :, i, :] += Xs[0] * ee + Ys[0] * (np.eye(3) - ee)
        else:
            X11, X12, Y11, Y12 = lubrication_functions(np.array([s]))
            R[i, :, i, :] += X11[0] * ee + Y11[0] * (np.eye(3) - ee)
            R[i, :, j, :] += X12[0] * ee + Y12[0] * (np.eye(3) - ee)
    return R.reshape(3 * N, 3 * N)
