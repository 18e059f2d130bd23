"""The short-ranged operators of one configuration from one neighbour search.

The solver builds R_lub and K's R_lub here at every N, and up to
`solver.terminal.SHARED_PAIRS_MAX_N` spheres the real-space far fields from the same search
(beyond, those get their own storage, `farfield.real.assemble_real_operator`).  The matrices,

* R_lub (pairs closer than ``lub_cutoff``, `lubrication.assemble_lubrication`),
* the near-field preconditioner's own R_lub (pairs closer than ``pc_lub_cutoff``), and
* M_real, one per set of Ewald parameters (pairs closer than each ``real_cutoff``,
  `farfield.real.assemble_real_space` with the self term),

are built here together, each as the MATMPIBAIJ (bs 3, full rows) that the per-operator
functions build from a shared `geometry.image_pairs` list, with the same blocks to round-off
(tests/test_short_range.py).  What is saved, per configuration:

* one search instead of a counting and a filling pass, and each unordered pair of owned spheres
  is visited from one end only (the partner of higher PETSc index): every block of both
  operators is a sum of ``alpha(s) I + beta(s) e e`` over the pair's images, exactly symmetric
  (``e_a e_b == e_b e_a``), so the block (j, i) is a copy of (i, j), and the pair's share of
  the diagonal block (j, j) is added from the same values.  Pairs with a partner on another
  rank are evaluated here in full (that rank evaluates them for its own row);
* each function (the Jeffrey-Onishi lubrication correction, the real-space Ewald F, G) is
  evaluated once per distinct separation of a block: in the thesis cell (Ly = 2, every centre
  at y = 1) the images +n and -n along y have the same distance bit for bit, and the sums over
  the images of one block evaluate each distance once (65.6k image pairs, 33.9k from one end,
  19.3k distinct distances);
* the block structure (unique sorted columns per row) and the values come out of one compiled
  pass per operator, and the lubrication functions and F, G are evaluated on compact arrays of
  the distinct distances, not on the image-pair list.

Same formulas: the distance fed to the functions is ``sqrt((r_x^2 + r_z^2) + r_y^2)`` (the
order NumPy's einsum uses in the per-operator path), the cut-off tests ``(r_x^2 + r_y^2) +
r_z^2 < c^2`` (that of the search and of `geometry.pairs_within`), e = r / |r| as in
`block_sparse.build_block_csr`; a block that its row computes (partner of higher index, or on
another rank) is the per-operator one bit for bit; the copied blocks and the diagonal blocks
differ in the summation order only.  The search has room for twice the one-ended pairs of a
uniform suspension; a denser arrangement is searched again with the exact count.

Units: lengths in a; R_lub in 6 pi mu a, M_real in 1/(6 pi mu a).
"""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from petsc4py import PETSc

from ..block_sparse import petsc_block_matrix
from ..farfield.parameters import self_term
from ..farfield.real import real_space_FG_pairs
from ..geometry import Box, _build_cells, _cell_geometry
from ..nearfield.lubrication import GAP_FLOOR
from ..profiling import event
from ..nearfield.two_sphere import lubrication_block_coefficients


@numba.njit(cache=True, inline="always")
def _slab_gap2(xa, t, h, margin):
    """Squared distance from coordinate xa to [t h - margin, (t + 1) h + margin] (0 inside)."""
    lo = t * h - margin - xa
    if lo > 0.0:
        return lo * lo
    hi = xa - (t + 1) * h - margin
    if hi > 0.0:
        return hi * hi
    return 0.0


@numba.njit(cache=True)
def _search(x, L, nc, D, rows, head, nxt, cell_of, col_of, start, cuts2, fixed, cap, planar):
    """The image pairs of every local row within the largest cut-off, from one end, by block.

    Row k is sphere rows[k] of PETSc index start + k; partners j owned here with a lower
    PETSc index are skipped (their row holds the pair).  Same visiting order as
    `geometry._pair_search`, less the cells wholly out of reach (in the thesis cell most of the
    y-images: a cell list has one cell across Ly = 2, visited at 11 image shifts).  Returns

    * per row k: its blocks row_bptr[k]..row_bptr[k+1]-1, sorted by column;
    * per block: the partner's PETSc column bcol, its first pair bfirst, the OR of its pairs'
      masks bmask; the pairs of a block are chained by pnext (-1 ends), in visiting order;
    * per pair: e = r/|r| (pe), the bit mask of the operators whose cut-off it is within
      (bit q: |r|^2 < cuts2[q]), and puid, the index of its distance among the block's
      distinct ones (a later image at a bit-equal distance reuses the first one's), and its
      weight pw: 1, or 2 for a mirrored couple of images (``planar``);
    * per distinct distance: d, whether the pair moves together (a sphere's own image, or two
      fixed spheres), and the OR of its pairs' masks.

    ``planar`` (the caller checks: every centre at one y, one cell across Ly): the images of a
    pair at y-shifts +n and -n are mirror images (r_y of opposite sign, r_x, r_z and |r| the
    same), so only n >= 0 is visited and an image with n > 0 stands for both (weight 2); the
    couple's xy and yz block entries cancel exactly, `_assemble_rows` leaves them 0.

    Room for ``cap`` pairs: with more, only their number comes back (n_pairs; call again with
    that cap).  Arrays grown inside the loop instead made it 15x slower (numba's reference
    counting of reassigned arrays).
    """
    n_rows = rows.shape[0]
    n_ops = cuts2.shape[0]
    cmax2 = 0.0
    for q in range(n_ops):
        cmax2 = max(cmax2, cuts2[q])
    N = col_of.shape[0]
    row_bptr = np.zeros(n_rows + 1, np.int64)
    bcol = np.empty(cap, np.int64)
    bfirst = np.empty(cap, np.int64)
    bmask = np.empty(cap, np.int64)
    pe = np.empty((cap, 3))
    pmask = np.empty(cap, np.int64)
    puid = np.empty(cap, np.int64)
    pkey = np.empty(cap)
    pnext = np.empty(cap, np.int64)
    pw = np.empty(cap)
    ud = np.empty(cap)
    utog = np.empty(cap, np.bool_)
    umask = np.empty(cap, np.int64)
    stamp = -np.ones(N, np.int64)
    blk_first = np.empty(N, np.int64)       # first and last pair of a partner's block in this row
    blk_last = np.empty(N, np.int64)
    blk_mask = np.empty(N, np.int64)
    row_js = np.empty(N, np.int64)          # the partners of this row, in order of appearance
    row_cols = np.empty(N, np.int64)
    h = np.empty(3)
    margin = np.empty(3)
    for a in range(3):
        h[a] = L[a] / nc[a]
        margin[a] = 1e-9 * L[a]
    Dm = max(D[0], max(D[1], D[2]))
    tc = np.empty((3, 2 * Dm + 1), np.int64)
    ts = np.empty((3, 2 * Dm + 1), np.int64)
    tg = np.empty((3, 2 * Dm + 1))
    npair = 0
    nu = 0
    nb = 0
    for k in range(n_rows):
        i = rows[k]
        ci = start + k
        xi0 = x[i, 0]
        xi1 = x[i, 1]
        xi2 = x[i, 2]
        nj = 0
        # per axis and cell offset d: the target cell, its image shift, and the squared
        # distance from x_i to the slab the image covers ([(c + d) h, (c + d + 1) h), less a
        # margin for the rounding of the cell assignment): cells out of reach are skipped
        for a in range(3):
            for d in range(-D[a], D[a] + 1):
                t = cell_of[i, a] + d
                c = t % nc[a]
                tc[a, d + D[a]] = c
                ts[a, d + D[a]] = (t - c) // nc[a]
                tg[a, d + D[a]] = _slab_gap2(x[i, a], t, h[a], margin[a])
        for a0 in range(2 * D[0] + 1):
            c0 = tc[0, a0]
            s0 = ts[0, a0]
            # planar (one cell across Ly, every centre at one y): only the offset 0 along y;
            # each candidate's y-images follow in the innermost loop, n = 0, 1, ... while
            # within reach (|r| grows with n), n > 0 standing for +n and -n (weight 2)
            for a1 in range(D[1] if planar else 0, D[1] + 1 if planar else 2 * D[1] + 1):
                g01 = tg[0, a0] + tg[1, a1]
                if g01 >= cmax2:
                    continue
                c1 = tc[1, a1]
                for a2 in range(2 * D[2] + 1):
                    if g01 + tg[2, a2] >= cmax2:
                        continue
                    c2 = tc[2, a2]
                    s2 = ts[2, a2]
                    j = head[(c0 * nc[1] + c1) * nc[2] + c2]
                    while j >= 0:
                        cj = col_of[j]
                        if start <= cj < ci:
                            j = nxt[j]
                            continue
                        r0 = (x[j, 0] - xi0) + s0 * L[0]
                        r2 = (x[j, 2] - xi2) + s2 * L[2]
                        for n in range(D[1] + 1 if planar else 1):
                            s1 = n if planar else ts[1, a1]
                            if j == i and s0 == 0 and s1 == 0 and s2 == 0:
                                continue
                            r1 = (x[j, 1] - xi1) + s1 * L[1]
                            rr = r0 * r0 + r1 * r1 + r2 * r2
                            if rr >= cmax2:
                                break
                            if npair >= cap:
                                # out of room: only count (the caller searches again)
                                npair += 1
                                continue
                            m = 0
                            for q in range(n_ops):
                                if rr < cuts2[q]:
                                    m |= 1 << q
                            nr = np.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
                            pe[npair, 0] = r0 / nr
                            pe[npair, 1] = r1 / nr
                            pe[npair, 2] = r2 / nr
                            pmask[npair] = m
                            key = (r0 * r0 + r2 * r2) + r1 * r1
                            pkey[npair] = key
                            pnext[npair] = -1
                            pw[npair] = 2.0 if (planar and n > 0) else 1.0
                            # the same distance earlier in this block: its values serve
                            u = -1
                            if stamp[j] == k:
                                q = blk_first[j]
                                while q >= 0:
                                    if pkey[q] == key:
                                        u = puid[q]
                                        break
                                    q = pnext[q]
                                pnext[blk_last[j]] = npair
                                blk_last[j] = npair
                                blk_mask[j] |= m
                            else:
                                stamp[j] = k
                                blk_first[j] = npair
                                blk_last[j] = npair
                                blk_mask[j] = m
                                row_js[nj] = j
                                row_cols[nj] = cj
                                nj += 1
                            if u < 0:
                                u = nu
                                ud[u] = np.sqrt(key)
                                utog[u] = j == i or (fixed[i] and fixed[j])
                                umask[u] = 0
                                nu += 1
                            umask[u] |= m
                            puid[npair] = u
                            npair += 1
                        j = nxt[j]
        if npair <= cap:
            order = np.argsort(row_cols[:nj])
            for q in range(nj):
                j = row_js[order[q]]
                bcol[nb] = row_cols[order[q]]
                bfirst[nb] = blk_first[j]
                bmask[nb] = blk_mask[j]
                nb += 1
        row_bptr[k + 1] = nb
    if npair > cap:
        nb = 0
        nu = 0
    return (npair, row_bptr, bcol[:nb], bfirst[:nb], bmask[:nb], pnext[:npair], pe[:npair],
            pmask[:npair], puid[:npair], ud[:nu], utog[:nu], umask[:nu], pw[:npair])


@numba.njit(cache=True)
def _assemble_rows(start, row_bptr, bcol, bfirst, bmask, pnext, pe, pmask, puid, pw, planar,
                   bit, a_off, b_off, a_diag, b_diag, has_diag, diag_shift):
    """Block CSR (indptr, indices, values (nnz, 3, 3)) of the full local rows of one operator.

    From `_search`'s one-ended blocks, the pairs with ``pmask & bit``: per pair, with u its
    distinct distance, ``a_off[u] I + b_off[u] e e`` is summed into block (i, j) and (if
    ``has_diag``) ``a_diag[u] I + b_diag[u] e e`` into the block's diagonal share; a sphere's
    own images go to (i, i) whole.  Per block (i, j) the sum goes to (i, j) and its share to
    (i, i), and for a partner j owned here the same block to (j, i) (the sums are exactly
    symmetric: each term is) and the same share to (j, j).  ``diag_shift`` is added to every
    diagonal entry first.  The diagonal block is always stored; columns sorted.  Each term is
    weighted by its pair's pw; ``planar``: the xy and yz entries are the exact 0 of the
    mirrored couples (`_search`), so the y rows decouple exactly.
    """
    n_rows = row_bptr.shape[0] - 1
    end = start + n_rows
    # pass 1: blocks per row; a row's columns are [other ranks' below start] [mirrored blocks
    # start..ci-1] [ci] [owned above ci] [other ranks' from end]
    n_below = np.zeros(n_rows, np.int64)
    n_up = np.zeros(n_rows, np.int64)
    n_low = np.zeros(n_rows, np.int64)
    for k in range(n_rows):
        ci = start + k
        for b in range(row_bptr[k], row_bptr[k + 1]):
            if bmask[b] & bit:
                c = bcol[b]
                if c < start:
                    n_below[k] += 1
                elif c != ci:
                    n_up[k] += 1
                    if c < end:
                        n_low[c - start] += 1
    indptr = np.zeros(n_rows + 1, np.int64)
    dslot = np.empty(n_rows, np.int64)
    fill = np.empty(n_rows, np.int64)
    for k in range(n_rows):
        fill[k] = indptr[k] + n_below[k]
        dslot[k] = fill[k] + n_low[k]
        indptr[k + 1] = dslot[k] + 1 + n_up[k]
    nnz = indptr[n_rows]
    indices = np.empty(nnz, np.int64)
    values = np.zeros((nnz, 3, 3))
    for k in range(n_rows):
        indices[dslot[k]] = start + k
        for a in range(3):
            values[dslot[k], a, a] = diag_shift
    # pass 2: in row order, so that a row's mirrored blocks and shares (from lower rows) are in
    # before its own
    for k in range(n_rows):
        ci = start + k
        q = indptr[k]
        dk = dslot[k]
        for b in range(row_bptr[k], row_bptr[k + 1]):
            if not (bmask[b] & bit):
                continue
            c = bcol[b]
            v00 = v11 = v22 = v01 = v02 = v12 = 0.0
            w00 = w11 = w22 = w01 = w02 = w12 = 0.0
            p = bfirst[b]
            while p >= 0:
                if pmask[p] & bit:
                    u = puid[p]
                    e0 = pe[p, 0]
                    e1 = pe[p, 1]
                    e2 = pe[p, 2]
                    ao = a_off[u]
                    bo = b_off[u]
                    if pw[p] != 1.0:
                        ao *= pw[p]
                        bo *= pw[p]
                    v00 = (v00 + ao) + bo * (e0 * e0)
                    v11 = (v11 + ao) + bo * (e1 * e1)
                    v22 = (v22 + ao) + bo * (e2 * e2)
                    v02 = v02 + bo * (e0 * e2)
                    if not planar:
                        v01 = v01 + bo * (e0 * e1)
                        v12 = v12 + bo * (e1 * e2)
                    if has_diag:
                        ad = a_diag[u]
                        bd = b_diag[u]
                        if pw[p] != 1.0:
                            ad *= pw[p]
                            bd *= pw[p]
                        w00 = (w00 + ad) + bd * (e0 * e0)
                        w11 = (w11 + ad) + bd * (e1 * e1)
                        w22 = (w22 + ad) + bd * (e2 * e2)
                        w02 = w02 + bd * (e0 * e2)
                        if not planar:
                            w01 = w01 + bd * (e0 * e1)
                            w12 = w12 + bd * (e1 * e2)
                p = pnext[p]
            if c == ci:
                # the sphere's own images: all of it on the diagonal
                w00 += v00
                w11 += v11
                w22 += v22
                w01 += v01
                w02 += v02
                w12 += v12
            else:
                if c < start:
                    s = q
                    q += 1
                else:
                    if q < dk + 1:
                        q = dk + 1
                    s = q
                    q += 1
                _put_sym(values, s, v00, v11, v22, v01, v02, v12)
                indices[s] = c
                if start <= c < end:
                    kj = c - start
                    s = fill[kj]
                    fill[kj] = s + 1
                    _put_sym(values, s, v00, v11, v22, v01, v02, v12)
                    indices[s] = ci
                    if has_diag:
                        _add_sym(values, dslot[kj], w00, w11, w22, w01, w02, w12)
            if has_diag or c == ci:
                _add_sym(values, dk, w00, w11, w22, w01, w02, w12)
    return indptr, indices, values


@numba.njit(cache=True, inline="always")
def _put_sym(values, s, v00, v11, v22, v01, v02, v12):
    values[s, 0, 0] = v00
    values[s, 1, 1] = v11
    values[s, 2, 2] = v22
    values[s, 0, 1] = v01
    values[s, 1, 0] = v01
    values[s, 0, 2] = v02
    values[s, 2, 0] = v02
    values[s, 1, 2] = v12
    values[s, 2, 1] = v12


@numba.njit(cache=True, inline="always")
def _add_sym(values, s, v00, v11, v22, v01, v02, v12):
    values[s, 0, 0] += v00
    values[s, 1, 1] += v11
    values[s, 2, 2] += v22
    values[s, 0, 1] += v01
    values[s, 1, 0] += v01
    values[s, 0, 2] += v02
    values[s, 2, 0] += v02
    values[s, 1, 2] += v12
    values[s, 2, 1] += v12


def _block_matrix(layout, csr, prefix: str | None):
    """`block_sparse.petsc_block_matrix` of block CSR rows whose blocks are exactly symmetric
    (all of `_assemble_rows`'s), the same matrix.

    On one process the blocks are handed to PETSc column-oriented (its own storage order; the
    transposed block is the block): half the time of the row-oriented insertion (measured
    0.18 against 0.39 ms for the thesis cell's 9.9k blocks).  In parallel the option cannot be
    set before MATMPIBAIJ's preallocation (PETSc 3.18 crashes), so there the plain path.
    """
    if layout.comm.getSize() > 1:
        return petsc_block_matrix(layout, csr, prefix)
    indptr, indices, values = csr
    n = 3 * layout.n_global
    A = PETSc.Mat().create(comm=layout.comm)
    A.setSizes(((n, n), (n, n)), bsize=3)
    A.setType(PETSc.Mat.Type.BAIJ)
    A.setOption(PETSc.Mat.Option.ROW_ORIENTED, False)
    A.setPreallocationCSR((indptr.astype(PETSc.IntType), indices.astype(PETSc.IntType),
                           values.reshape(-1)))
    A.setOption(PETSc.Mat.Option.ROW_ORIENTED, True)
    if prefix:
        A.setOptionsPrefix(prefix)
    A.assemble()
    return A


@dataclass
class ShortRangeOperators:
    """What `assemble_short_range` gives: PETSc MATMPIBAIJ (bs 3, full rows, assembled) the
    caller destroys.

    rlub : R_lub (options prefix ``lub_prefix``)
    rlub_pc : K's R_lub, the pairs below ``pc_lub_cutoff`` (no prefix), or None
    m_real : list, M_real (with the Ewald self term) per parameter set of ``params``
    rlub_csr : R_lub's owned block rows (indptr, global block columns, (nnz, 3, 3) blocks) as
        `lubrication.assemble_lubrication(..., return_csr=True)` gives them, or None
    n_pairs : image pairs visited from one end; n_distinct : their distinct distances per block
    """

    rlub: object
    rlub_pc: object
    m_real: list
    rlub_csr: tuple | None
    n_pairs: int
    n_distinct: int


def assemble_short_range(layout, positions: np.ndarray, box: Box, lub_cutoff: float, *,
                         pc_lub_cutoff: float | None = None, fixed: np.ndarray | None = None,
                         params=(), lub_prefix: str | None = "fb_rlub_", real_prefixes=(),
                         return_csr: bool = False) -> ShortRangeOperators:
    """R_lub, K's R_lub (if ``pc_lub_cutoff < lub_cutoff``) and M_real for each EwaldParameters
    of ``params``, for the owned rows, from one neighbour search (module docstring).

    Parameters as `lubrication.assemble_lubrication` (layout, positions (N, 3) global centres
    in a, box, lub_cutoff, fixed (N,) bool) and `farfield.real.assemble_real_space` (params:
    ``xi``, ``real_cutoff``); real_prefixes: the options prefix of each M_real.  The timings go
    to the events FBPairSearch (the search), FBLubAsm (R_lub and K's R_lub) and FBFarRealAsm
    (each M_real).
    """
    x = np.ascontiguousarray(positions, dtype=np.float64)
    N = x.shape[0]
    fixed = np.zeros(N, np.bool_) if fixed is None else np.ascontiguousarray(fixed, np.bool_)
    lub_cutoff = float(lub_cutoff)
    params = list(params)
    with_pc = pc_lub_cutoff is not None and float(pc_lub_cutoff) < lub_cutoff
    cuts = [lub_cutoff] + ([float(pc_lub_cutoff)] if with_pc else [])
    real_bit0 = len(cuts)
    cuts += [float(p.real_cutoff) for p in params]
    # the cut-off tests of `geometry.pairs_within`: |r|^2 < float(c) * float(c)
    cuts2 = np.array([c * c for c in cuts])
    L = box.L
    start = int(layout.start)
    with event("FBPairSearch"):
        nc, D = _cell_geometry(L, float(max(cuts)), N)
        head, nxt, cell_of = _build_cells(x, L, nc)
        rows = np.ascontiguousarray(layout.owned, dtype=np.int64)
        col_of = np.ascontiguousarray(layout.iperm, dtype=np.int64)
        # room for twice the one-ended pairs of a uniform suspension (image pairs within c of
        # a sphere: N/V 4/3 pi c^3, whatever the box); a denser arrangement (the thesis cell's
        # monolayer: 1.6x) may need a second search with the exact count
        cap = int(rows.size * (N / box.volume) * 4.0 / 3.0 * np.pi * max(cuts) ** 3) + 1024
        # a monolayer one cell thick in y (the thesis cell): mirrored y-images visited once
        planar = bool(nc[1] == 1 and N > 0 and np.all(x[:, 1] == x[0, 1]))
        while True:
            (n_pairs, row_bptr, bcol, bfirst, bmask, pnext, pe, pmask, puid, ud, utog,
             umask, pw) = _search(x, L, nc, D, rows, head, nxt, cell_of, col_of, start, cuts2,
                                  fixed, cap, planar)
            if n_pairs <= cap:
                break
            cap = int(n_pairs)
    blocks = (start, row_bptr, bcol, bfirst, bmask, pnext, pe, pmask, puid, pw, planar)
    with event("FBLubAsm"):
        lub = (umask & 1) != 0
        # the lubrication functions of the distinct distances within lub_cutoff (the others
        # are never read)
        coef = [np.zeros(ud.size) for _ in range(4)]
        vals = lubrication_block_coefficients(np.maximum(ud[lub], 2.0 + GAP_FLOOR), utog[lub])
        for c, v in zip(coef, vals):
            c[lub] = v
        csr = _assemble_rows(*blocks, 1, *coef, True, 0.0)
        rlub = _block_matrix(layout, csr, lub_prefix)
        rlub_csr = csr if return_csr else None
        rlub_pc = None
        if with_pc:
            rlub_pc = _block_matrix(layout, _assemble_rows(*blocks, 2, *coef, True, 0.0),
                                         None)
        del csr, coef
    m_real = []
    zero = np.zeros(ud.size)
    for q, p in enumerate(params):
        bit = 1 << (real_bit0 + q)
        with event("FBFarRealAsm"):
            need = (umask & bit) != 0
            F = np.zeros(ud.size)
            G = np.zeros(ud.size)
            F[need], G[need] = real_space_FG_pairs(ud[need], float(p.xi))
            csr = _assemble_rows(*blocks, bit, F, G, zero, zero, False, self_term(p.xi))
            m_real.append(_block_matrix(layout, csr,
                                             real_prefixes[q] if q < len(real_prefixes) else None))
            del csr
    return ShortRangeOperators(rlub, rlub_pc, m_real, rlub_csr, int(n_pairs), int(ud.size))
