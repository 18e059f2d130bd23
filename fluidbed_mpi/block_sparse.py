"""Assembly of distributed 3x3-block sparse matrices from pair lists.

Both short-ranged operators of the model (real-space Ewald, lubrication) are
sums over image pairs of tensors of the form ``alpha I + beta e e`` (e the unit
vector along the pair).  This module turns such a pair list into the local
rows of a PETSc MATMPIBAIJ matrix (block size 3) in one compiled pass: image
pairs with the same (i, j) are summed, the diagonal block is always present
(preconditioners and shifts need it), and columns are sorted.

Rows are local (the spheres this rank owns, in PETSc order); columns are
global PETSc block indices (``layout.iperm`` of the global sphere index).
"""
from __future__ import annotations

import numba
import numpy as np
from petsc4py import PETSc


@numba.njit(cache=True)
def _block_csr(n_rows, row_start, pcol, rvec, a_off, b_off, a_diag, b_diag,
               diag_col, diag_shift, n_cols):
    # pass 1: unique columns per row (a stamp array avoids clearing per row)
    stamp = -np.ones(n_cols, np.int64)
    indptr = np.zeros(n_rows + 1, np.int64)
    for r in range(n_rows):
        stamp[diag_col[r]] = r
        cnt = 1
        for p in range(row_start[r], row_start[r + 1]):
            c = pcol[p]
            if stamp[c] != r:
                stamp[c] = r
                cnt += 1
        indptr[r + 1] = indptr[r] + cnt
    nnz = indptr[n_rows]
    indices = np.empty(nnz, np.int64)
    values = np.zeros((nnz, 3, 3))
    slot = np.empty(n_cols, np.int64)
    stamp[:] = -1
    for r in range(n_rows):
        base = indptr[r]
        # collect the distinct columns, sort them, then remember their slots
        cols = np.empty(indptr[r + 1] - base, np.int64)
        cols[0] = diag_col[r]
        stamp[diag_col[r]] = r
        k = 1
        for p in range(row_start[r], row_start[r + 1]):
            c = pcol[p]
            if stamp[c] != r:
                stamp[c] = r
                cols[k] = c
                k += 1
        cols.sort()
        for q in range(cols.shape[0]):
            indices[base + q] = cols[q]
            slot[cols[q]] = base + q
        dslot = slot[diag_col[r]]
        for a in range(3):
            values[dslot, a, a] += diag_shift
        for p in range(row_start[r], row_start[r + 1]):
            e0 = rvec[p, 0]
            e1 = rvec[p, 1]
            e2 = rvec[p, 2]
            nr = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
            e0 /= nr
            e1 /= nr
            e2 /= nr
            s = slot[pcol[p]]
            ao = a_off[p]
            bo = b_off[p]
            ad = a_diag[p]
            bd = b_diag[p]
            ee = ((e0 * e0, e0 * e1, e0 * e2), (e1 * e0, e1 * e1, e1 * e2), (e2 * e0, e2 * e1, e2 * e2))
            for a in range(3):
                values[s, a, a] += ao
                values[dslot, a, a] += ad
            for a in range(3):
                row = ee[a]
                for b in range(3):
                    values[s, a, b] += bo * row[b]
                    values[dslot, a, b] += bd * row[b]
    return indptr, indices, values


def pair_row_starts(prow_local: np.ndarray, n_rows: int) -> np.ndarray:
    """Offsets of each local row's pairs; pairs must be grouped by row in row order."""
    counts = np.bincount(prow_local, minlength=n_rows)
    return np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)


def build_block_csr(layout, pair_i, pair_j, rvec, a_off, b_off=None, a_diag=None,
                    b_diag=None, diag_shift: float = 0.0, rows: tuple | None = None):
    """Local rows as block CSR (indptr, indices, values (nnzb, 3, 3)); see `assemble_block_matrix`.

    ``rows = (a, b)`` builds only local rows a..b-1 (the pairs must then all
    belong to them); indptr then has b - a + 1 entries.
    """
    a, b = (0, layout.n_local) if rows is None else (int(rows[0]), int(rows[1]))
    n_rows = b - a
    P = pair_i.size
    z = np.zeros(P) if (b_off is None or a_diag is None or b_diag is None) else None
    b_off = z if b_off is None else b_off
    a_diag = z if a_diag is None else a_diag
    b_diag = z if b_diag is None else b_diag
    prow = layout.iperm[pair_i] - (layout.start + a)
    row_start = pair_row_starts(prow, n_rows)
    del prow
    pcol = layout.iperm[pair_j]
    diag_col = layout.iperm[layout.owned[a:b]]
    return _block_csr(
        n_rows, row_start, np.ascontiguousarray(pcol), np.ascontiguousarray(rvec),
        np.ascontiguousarray(a_off, dtype=float), np.ascontiguousarray(b_off, dtype=float),
        np.ascontiguousarray(a_diag, dtype=float), np.ascontiguousarray(b_diag, dtype=float),
        np.ascontiguousarray(diag_col), float(diag_shift), layout.n_global)


def petsc_block_matrix(layout, csr, prefix: str | None = None):
    """PETSc MATMPIBAIJ (bs 3) from local block CSR rows, assembled; caller destroys it."""
    indptr, indices, values = csr
    n = 3 * layout.n_global
    nl = 3 * layout.n_local
    A = PETSc.Mat().createBAIJ(((nl, n), (nl, n)), 3,
                               csr=(indptr.astype(PETSc.IntType), indices.astype(PETSc.IntType),
                                    values.reshape(-1)), comm=layout.comm)
    if prefix:
        A.setOptionsPrefix(prefix)
    A.assemble()
    return A


def assemble_block_matrix(layout, pair_i, pair_j, rvec, a_off, b_off=None, a_diag=None,
                          b_diag=None, diag_shift: float = 0.0, prefix: str | None = None):
    """Local rows -> PETSc MATMPIBAIJ (block size 3), assembled; caller destroys it.

    Parameters
    ----------
    layout : ParticleLayout
    pair_i, pair_j : (P,) global sphere indices; every pair_i owned here, grouped
        in the order of ``layout.owned``.
    rvec : (P, 3) separation vectors (only their direction is used).
    a_off, b_off : (P,) block ``a I + b e e`` added at (i, j).
    a_diag, b_diag : (P,) block added at (i, i) (e.g. the R11 part of a pair).
    diag_shift : constant added to every diagonal entry (e.g. the Ewald self term).
    """
    csr = build_block_csr(layout, pair_i, pair_j, rvec, a_off, b_off, a_diag, b_diag, diag_shift)
    return petsc_block_matrix(layout, csr, prefix)


def preallocated_block_matrix(layout, d_nnz: np.ndarray, o_nnz: np.ndarray, prefix: str | None = None,
                              symmetric: bool = False):
    """Empty MATMPIBAIJ (bs 3) with room for d_nnz / o_nnz blocks per local block row.

    d_nnz counts blocks in columns this rank owns (including the diagonal),
    o_nnz the others; upper bounds are fine (clipped to the row lengths).
    symmetric: a MATMPISBAIJ storing only the upper block triangle (half the
    memory of a symmetric operator; counts then of the upper part only, and
    inserted lower-triangle blocks are ignored).
    Filled with `insert_block_rows`, then ``assemble()``; caller destroys it.
    """
    n = 3 * layout.n_global
    nl = 3 * layout.n_local
    d = np.minimum(np.asarray(d_nnz), layout.n_local).astype(PETSc.IntType)
    o = np.minimum(np.asarray(o_nnz), layout.n_global - layout.n_local).astype(PETSc.IntType)
    # a rank without rows passes scalars: petsc4py's per-row arrays of length 0
    # are not accepted there, and the other ranks would then wait in assembly
    nnz = (d, o) if layout.n_local else (0, 0)
    if symmetric:
        A = PETSc.Mat().createSBAIJ(((nl, n), (nl, n)), 3, nnz=nnz, comm=layout.comm)
        A.setOption(PETSc.Mat.Option.IGNORE_LOWER_TRIANGULAR, True)
    else:
        A = PETSc.Mat().createBAIJ(((nl, n), (nl, n)), 3, nnz=nnz, comm=layout.comm)
    if prefix:
        A.setOptionsPrefix(prefix)
    return A


def insert_block_rows(A, layout, rows: tuple, csr):
    """Insert the block CSR of local rows a..b-1 (from ``build_block_csr(..., rows=(a, b))``) into A.

    Lets a matrix be filled chunk by chunk, so that neither the full pair list
    nor a full copy of the values exists next to PETSc's own storage.
    """
    indptr, indices, values = csr
    a, b = rows
    rowmap = (layout.start + np.arange(a, b)).astype(PETSc.IntType)
    A.setValuesBlockedIJV(indptr.astype(PETSc.IntType), indices.astype(PETSc.IntType),
                          values.reshape(-1), addv=PETSc.InsertMode.INSERT_VALUES, rowmap=rowmap)
