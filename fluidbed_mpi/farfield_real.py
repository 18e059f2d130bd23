"""Real-space part of the Ewald-summed periodic RPY mobility, as a sparse matrix.

    M_real[a, b] = delta_ab (1 - (6 xi - 40/3 xi^3)/sqrt(pi)) I
                 + sum_{images n, |x_b + n - x_a| < real_cutoff, not (a == b, n == 0)} Mreal(x_b + n - x_a)
    Mreal(r) = F(r) I + G(r) rr/r^2        (physics.md §3.2, Beenakker 1986)

The self term of the Ewald split is included here, so that
``M_inf = M_real + M_recip`` with M_recip the k != 0 reciprocal sum
(`farfield_reciprocal`).  Each rank assembles the rows of the spheres it owns
(image-pair cell-list search, compiled assembly) into a MATMPIBAIJ of block
size 3; nothing is communicated during assembly.

Units: lengths in a; mobility scaled by 6 pi mu a.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from .block_sparse import build_block_csr, petsc_block_matrix
from .ewald_parameters import EwaldParameters, self_term
from .geometry import Box, image_pairs, pairs_within


@numba.njit(cache=True)
def real_space_FG_pairs(d, xi):
    """Compiled F(r), G(r) of physics.md §3.2 for an array of separations d (P,).

    Same formulas as `ewald_parameters.real_space_FG` (tested equal), in one
    pass without NumPy temporaries: at N = 1e5 there are ~1e7 pairs.
    """
    n = d.shape[0]
    F = np.empty(n)
    G = np.empty(n)
    sp = 1.0 / math.sqrt(math.pi)
    x3 = xi**3
    x5 = xi**5
    x7 = xi**7
    for p in range(n):
        r = d[p]
        r2 = r * r
        e = math.exp(-xi * xi * r2) * sp
        c = math.erfc(xi * r)
        F[p] = c * (0.75 / r + 0.5 / (r2 * r)) + e * (
            4 * x7 * r2 * r2 + 3 * x3 * r2 - 20 * x5 * r2 - 4.5 * xi + 14 * x3 + xi / r2)
        G[p] = c * (0.75 / r - 1.5 / (r2 * r)) + e * (
            -4 * x7 * r2 * r2 - 3 * x3 * r2 + 16 * x5 * r2 + 1.5 * xi - 2 * x3 - 3 * xi / r2)
    return F, G


def assemble_real_space(layout, positions: np.ndarray, box: Box, params: EwaldParameters,
                        prefix: str = "fb_mreal_", pairs=None):
    """Assemble M_real (including the Ewald self term) for the owned rows.

    Parameters
    ----------
    layout : ParticleLayout
    positions : (N, 3) float64 global centres (a)
    box : Box
    params : EwaldParameters (uses ``xi`` and ``real_cutoff``)
    pairs : optional ``image_pairs(positions, box, c, rows=layout.owned)`` result for some
        cut-off ``c >= params.real_cutoff`` (one search shared with the lubrication assembly)

    Returns
    -------
    PETSc Mat (MATMPIBAIJ, bs 3, global size 3N x 3N, symmetric), assembled.
    """
    if pairs is None:
        pi, pj, r = image_pairs(positions, box, params.real_cutoff, rows=layout.owned)
    else:
        pi, pj, r = pairs_within(pairs, params.real_cutoff)
        pairs = None
    F, G = real_space_FG_pairs(np.sqrt(np.einsum("ij,ij->i", r, r)), float(params.xi))
    csr = build_block_csr(layout, pi, pj, r, F, G, diag_shift=self_term(params.xi))
    # the pair list is as large as the matrix: free it before PETSc copies the CSR
    del pi, pj, r, F, G
    return petsc_block_matrix(layout, csr, prefix=prefix)
