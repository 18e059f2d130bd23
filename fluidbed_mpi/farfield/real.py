"""Real-space part of the Ewald-summed periodic RPY mobility, as a sparse matrix.

    M_real[a, b] = delta_ab (1 - (6 xi - 40/3 xi^3)/sqrt(pi)) I
                 + sum_{images n, |x_b + n - x_a| < real_cutoff, not (a == b, n == 0)} Mreal(x_b + n - x_a)
    Mreal(r) = F(r) I + G(r) rr/r^2        (physics.md §3.2, Beenakker 1986)

The self term of the Ewald split is included here, so that
``M_inf = M_real + M_recip`` with M_recip the k != 0 reciprocal sum
(`farfield.reciprocal`).  Each rank assembles the rows of the spheres it owns
(image-pair cell-list search, compiled assembly, in chunks of rows) into a
MATMPISBAIJ of block size 3 (upper block triangle: the matrix is symmetric);
nothing is communicated during assembly.

Units: lengths in a; mobility scaled by 6 pi mu a.
"""
from __future__ import annotations

import copy
import math

import numba
import numpy as np
from petsc4py import PETSc

from ..block_sparse import (build_block_csr, insert_block_rows, petsc_block_matrix,
                           preallocated_block_matrix)
from ..distribution import spatial_order
from ..errors import InputError
from .parameters import EwaldParameters, self_term
from ..geometry import Box, image_pair_counts, image_pairs, pairs_within
from ..profiling import profiled


_SQRT_PI_INV = 1.0 / math.sqrt(math.pi)


@numba.njit(cache=True, inline="always")
def real_space_FG(r, xi, x3, x5, x7):
    """F(r), G(r) of physics.md §3.2 at one separation r (a); x3, x5, x7 = xi^3, xi^5, xi^7.
    The one compiled copy of the formulas (`real_space_FG_pairs`, `real_pairs`)."""
    r2 = r * r
    e = math.exp(-xi * xi * r2) * _SQRT_PI_INV
    c = math.erfc(xi * r)
    F = c * (0.75 / r + 0.5 / (r2 * r)) + e * (
        4 * x7 * r2 * r2 + 3 * x3 * r2 - 20 * x5 * r2 - 4.5 * xi + 14 * x3 + xi / r2)
    G = c * (0.75 / r - 1.5 / (r2 * r)) + e * (
        -4 * x7 * r2 * r2 - 3 * x3 * r2 + 16 * x5 * r2 + 1.5 * xi - 2 * x3 - 3 * xi / r2)
    return F, G


@numba.njit(cache=True)
def real_space_FG_pairs(d, xi):
    """Compiled F(r), G(r) of physics.md §3.2 for an array of separations d (P,).

    Same formulas as `farfield.parameters.real_space_FG` (tested equal), in one
    pass without NumPy temporaries: at N = 1e5 there are ~1e7 pairs.
    """
    n = d.shape[0]
    F = np.empty(n)
    G = np.empty(n)
    x3 = xi**3
    x5 = xi**5
    x7 = xi**7
    for p in range(n):
        F[p], G[p] = real_space_FG(d[p], xi, x3, x5, x7)
    return F, G


#: pairs per assembly chunk: the chunk's pair list, F, G and block CSR take
#: ~160 bytes a pair, so 5e5 pairs keep the temporaries near 80 MB a rank whatever N
CHUNK_PAIRS = 500_000


def spatial_layout(layout, positions: np.ndarray, box: Box):
    """Copy of ``layout`` with each rank's spheres in spatial order (same owners and offsets).

    Order: `distribution.spatial_order` (cells of side ~SORT_CELL, lexicographic in (x, y)
    cells, then by z), the order `ParticleLayout.from_positions` already gives (then this
    is a plain copy).  In the order of the caller's sphere numbering (random for
    `random_hard_spheres`), the real-space SpMV at N = 1e5 took 1.7x and its
    assembly 2.3x as long (docs/farfield_benchmarks.md).
    """
    sl = copy.copy(layout)
    perm = layout.perm.copy()
    for r in range(layout.size):
        a, b = int(layout.offsets[r]), int(layout.offsets[r + 1])
        idx = perm[a:b]
        perm[a:b] = idx[spatial_order(positions[idx], box.L)]
    sl.perm = perm
    sl.owned = perm[sl.start:sl.end]
    sl.iperm = np.empty_like(perm)
    sl.iperm[perm] = np.arange(layout.n_global, dtype=np.int64)
    return sl


class PermutedMat:
    """MatPython context: y = A x for a matrix A assembled in another (spatial) sphere numbering.

    ``inner`` is numbered by `spatial_layout`; both layouts own the same spheres
    on every rank, so the renumbering is a local gather / scatter of 3-blocks
    (``loc[k]``: position in the caller's local block order of the sphere at
    inner position k).  The inner matrix is kept (``inner``) and destroyed with
    the wrapper's `destroy`.
    """

    def __init__(self, inner, loc: np.ndarray):
        self.inner = inner
        self.loc = np.ascontiguousarray(loc, dtype=np.int64)
        self._xs, self._ys = inner.createVecs()

    def mult(self, A, x, y):
        xa = x.getArray(readonly=True).reshape(-1, 3)
        with self._xs as xs:
            xs.reshape(-1, 3)[...] = xa[self.loc]
        self.inner.mult(self._xs, self._ys)
        ys = self._ys.getArray(readonly=True).reshape(-1, 3)
        with y as ya:
            ya.reshape(-1, 3)[self.loc] = ys

    def multTranspose(self, A, x, y):   # symmetric
        self.mult(A, x, y)

    def destroy(self, A):
        # also called when the wrapper is garbage-collected at interpreter exit, possibly
        # after PETSc was finalized: then there is nothing left to free
        if self.inner is not None and not PETSc.Sys.isFinalized():
            self._xs.destroy()
            self._ys.destroy()
            self.inner.destroy()
            self.inner = None


def assemble_real_space_spatial(layout, positions: np.ndarray, box: Box, params: EwaldParameters,
                                prefix: str = "fb_mreal_"):
    """M_real as `assemble_real_space`, assembled in `spatial_layout` order, applied in ``layout``'s.

    Returns a PETSc Mat of type python (`PermutedMat`, the assembled
    MATMPISBAIJ in ``getPythonContext().inner``), global size 3N x 3N in
    ``layout``'s vector layout; same values, only the summation order of the
    SpMV differs.
    """
    sl = spatial_layout(layout, positions, box)
    if np.array_equal(sl.perm, layout.perm):
        # the layout is in spatial order already (`ParticleLayout.from_positions`).  Decided
        # on the global order, which every rank holds, so all ranks take the same branch (a
        # rank whose own spheres happen to be in order, e.g. one sphere, must still wrap)
        return assemble_real_space(layout, positions, box, params, prefix=prefix)
    loc = layout.iperm[sl.owned] - layout.start
    inner = assemble_real_space(sl, positions, box, params, prefix=prefix)
    n = 3 * layout.n_global
    nl = 3 * layout.n_local
    ctx = PermutedMat(inner, loc)
    A = PETSc.Mat().createPython(((nl, n), (nl, n)), context=ctx, comm=layout.comm)
    A.setBlockSize(3)
    A.setUp()
    return A


#: how `assemble_real_operator` stores M_real: "matrix" (MATMPISBAIJ), "pairs" (the compact
#: pair list of `farfield.real_pairs`: ~1/3.7 of the memory, applies ~1.1-1.5x as long), or
#: "auto" (the default: pairs where they fit, i.e. every cut-off below L/2; measured in
#: docs/solver_benchmarks.md §21); the PETSc option ``-<prefix>storage`` (prefix of M_real,
#: e.g. ``-fb_minf_real_storage``) chooses
REAL_STORAGE = ("auto", "matrix", "pairs")


def pair_list_fits(box: Box, params: EwaldParameters) -> bool:
    """Whether the pair list (`farfield.real_pairs.RealSpacePairs`) applies: 2 x real cut-off <
    every box length (one image a pair)."""
    return bool(2.0 * float(params.real_cutoff) < float(np.min(box.L)))


def real_storage(prefix: str, box: Box, params: EwaldParameters) -> str:
    """"matrix" or "pairs": the storage M_real under options ``prefix`` gets (`REAL_STORAGE`)."""
    choice = PETSc.Options(prefix).getString("storage", "auto") if prefix else "auto"
    if choice not in REAL_STORAGE:
        raise InputError(f"-{prefix}storage {choice}: allowed values are {REAL_STORAGE}")
    fits = pair_list_fits(box, params)
    if choice == "pairs" and not fits:
        raise InputError(f"-{prefix}storage pairs: the real-space cut-off {params.real_cutoff:.3g} a "
                         f"must be below half of every box length {box.L.tolist()} (one image a "
                         "pair); use matrix")
    if choice == "auto":
        return "pairs" if fits else "matrix"
    return choice


def assemble_real_operator(layout, positions: np.ndarray, box: Box, params: EwaldParameters,
                           prefix: str = "fb_mreal_", pairs=None):
    """M_real for `FarFieldMobility`: with a shared ``pairs`` list the MATMPIBAIJ of
    `assemble_real_space` (small systems); otherwise as `real_storage` chooses, the compact
    pair list (`farfield.real_pairs.real_space_pair_operator`) or
    `assemble_real_space_spatial` (python-type wrapper of a MATMPISBAIJ in spatial order)."""
    if pairs is not None:
        return assemble_real_space(layout, positions, box, params, prefix=prefix, pairs=pairs)
    if real_storage(prefix, box, params) == "pairs":
        from .real_pairs import real_space_pair_operator   # (real_pairs imports this module)
        return real_space_pair_operator(layout, positions, box, params, prefix=prefix)
    return assemble_real_space_spatial(layout, positions, box, params, prefix=prefix)


@profiled("FBFarRealAsm")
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
    PETSc Mat (MATMPISBAIJ, bs 3, global size 3N x 3N: the upper block
    triangle of the symmetric matrix), assembled; with ``pairs`` given, the full
    rows as MATMPIBAIJ (built in one pass from the shared list).

    Memory: the symmetric storage halves the matrix; counting passes of the pair search preallocates the matrix,
    then the owned rows are filled in chunks of about CHUNK_PAIRS pairs.  The
    peak is PETSc's storage (76 bytes a block) plus one chunk, instead of the
    full pair list and a full block CSR copy next to PETSc's (at N = 1e5 on
    one rank 2.7 GB before, docs/farfield_benchmarks.md).
    """
    if pairs is not None:
        # a pair list shared with the lubrication assembly (small systems, where the list
        # is small): one pass, full block rows (MATMPIBAIJ)
        pi, pj, r = pairs_within(pairs, params.real_cutoff)
        pairs = None
        F, G = real_space_FG_pairs(np.sqrt(np.einsum("ij,ij->i", r, r)), float(params.xi))
        csr = build_block_csr(layout, pi, pj, r, F, G, diag_shift=self_term(params.xi))
        del pi, pj, r, F, G
        return petsc_block_matrix(layout, csr, prefix=prefix)
    rc = float(params.real_cutoff)
    owned = layout.owned
    is_local = np.zeros(layout.n_global, np.int64)
    is_local[owned] = 1
    # only the upper block triangle is stored (M_real is symmetric): count the
    # partners whose PETSc index is not below the row's, by owner; all pairs
    # of a row set the chunk sizes.  Group 1 = partner owned here (always, for
    # a rank that owns spheres), so counts has 4 columns: lower remote/local,
    # upper remote/local.
    counts = image_pair_counts(positions, box, rc, owned, is_local, upper_by=layout.iperm)
    if counts.shape[1] == 2:                                             # this rank owns nothing
        counts = np.zeros((0, 4), np.int64)
    per_row = counts.sum(axis=1)
    # +1: the diagonal block is always stored (the self term lives there)
    A = preallocated_block_matrix(layout, 1 + counts[:, 3], counts[:, 2], prefix=prefix, symmetric=True)
    bounds = _chunk_bounds(per_row, CHUNK_PAIRS)
    shift = self_term(params.xi)
    for a, b in zip(bounds[:-1], bounds[1:]):
        # only the upper triangle (partner's matrix index >= the row's) is stored, so only its
        # pairs are searched for and evaluated (the owner of the partner stores the others);
        # the counts give their number (no counting pass)
        pi, pj, r = image_pairs(positions, box, rc, rows=owned[a:b],
                                n_pairs=int(counts[a:b, 2:].sum()), upper_by=layout.iperm)
        F, G = real_space_FG_pairs(np.sqrt(np.einsum("ij,ij->i", r, r)), float(params.xi))
        csr = build_block_csr(layout, pi, pj, r, F, G, diag_shift=shift, rows=(a, b))
        del pi, pj, r, F, G
        insert_block_rows(A, layout, (a, b), csr)
        del csr
    A.assemble()
    return A


def _chunk_bounds(per_row: np.ndarray, max_pairs: int) -> list:
    """Row boundaries [0, ..., n] of consecutive chunks holding <= max_pairs pairs (>= 1 row each)."""
    n = per_row.size
    if n == 0:
        return [0, 0]
    cum = np.cumsum(per_row)
    bounds = [0]
    while bounds[-1] < n:
        a = bounds[-1]
        base = cum[a - 1] if a > 0 else 0
        b = int(np.searchsorted(cum, base + max_pairs, side="right"))
        bounds.append(max(b, a + 1) if b < n else n)
    return bounds
