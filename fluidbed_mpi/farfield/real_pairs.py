"""Real-space Ewald sum M_real applied from a compact pair list (no 3x3 blocks stored).

Same operator as `farfield.real.assemble_real_space` (physics.md §3.2):

    (M_real x)_a = (1 - (6 xi - 40/3 xi^3)/sqrt(pi)) x_a + sum_{b: |r_ab| < rc} (F I + G e e) x_b,
    r_ab = x_b - x_a (nearest image),  e = r_ab / |r_ab|,  F, G = `real_space_FG_pairs`(|r_ab|)

but instead of the symmetric block matrix (MATMPISBAIJ: 72 bytes of values and a column index,
76 bytes a stored pair), each rank keeps per pair only the partner's index (int32) and F, G
(float64): 20 bytes a pair, and e is recomputed from the positions in every apply.  At N = 1e6,
phi 0.3, tol 1e-4 (cut-off 8.33 a) the fine far field's real space drops from 6.2 GB to
~1.7 GB on two ranks (docs/solver_benchmarks.md §21); the apply does a few more flops a pair and
reads fewer bytes.

Which pairs a rank stores, for its owned spheres in PETSc order (local index k):

* partners it owns with a higher local index, once: the apply adds the pair to both rows (the
  block is symmetric, e e^T = (e e^T)^T, and r_ba = -r_ab gives the same e e);
* partners owned by another rank ("ghosts"), from its own side only: that rank stores the pair
  from its side too, so no contributions travel back; the ghosts' x is gathered before each
  apply (one PETSc scatter).

Needs one image per pair: every real-space cut-off below half of every box length
(`pair_list_fits`); thinner boxes (the thesis cell) keep the assembled matrix.

Units: lengths in a; mobility in 1/(6 pi mu a).
"""
from __future__ import annotations

import math

import numba
import numpy as np
from petsc4py import PETSc

from ..geometry import Box, _build_cells, _cell_geometry
from ..profiling import profiled
from .parameters import EwaldParameters, self_term
from .real import pair_list_fits, real_space_FG


@numba.njit(cache=True, fastmath=True)
def _apply_pairs(indptr, col, F, G, pos, L, x, n_local, shift, y):
    """y = shift x + sum over the stored pairs (both rows where the partner is local).

    indptr (n_local+1,), col (P,) int32 local (< n_local) or ghost (>= n_local) index, F, G (P,),
    pos (n_local + n_ghost, 3), x (n_local + n_ghost, 3) (ghost rows gathered), y (n_local, 3).
    """
    L0, L1, L2 = L[0], L[1], L[2]
    i0, i1, i2 = 1.0 / L0, 1.0 / L1, 1.0 / L2
    for k in range(n_local):
        y[k, 0] = shift * x[k, 0]
        y[k, 1] = shift * x[k, 1]
        y[k, 2] = shift * x[k, 2]
    for k in range(n_local):
        p0, p1, p2 = pos[k, 0], pos[k, 1], pos[k, 2]
        xk0, xk1, xk2 = x[k, 0], x[k, 1], x[k, 2]
        a0 = 0.0
        a1 = 0.0
        a2 = 0.0
        for p in range(indptr[k], indptr[k + 1]):
            j = col[p]
            r0 = pos[j, 0] - p0
            r1 = pos[j, 1] - p1
            r2 = pos[j, 2] - p2
            # nearest image: |r| < cut-off < L/2 on each axis
            r0 -= L0 * np.rint(r0 * i0)
            r1 -= L1 * np.rint(r1 * i1)
            r2 -= L2 * np.rint(r2 * i2)
            inv = 1.0 / np.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
            e0 = r0 * inv
            e1 = r1 * inv
            e2 = r2 * inv
            f = F[p]
            g = G[p]
            xj0, xj1, xj2 = x[j, 0], x[j, 1], x[j, 2]
            s = g * (e0 * xj0 + e1 * xj1 + e2 * xj2)
            a0 += f * xj0 + s * e0
            a1 += f * xj1 + s * e1
            a2 += f * xj2 + s * e2
            if j < n_local:
                t = g * (e0 * xk0 + e1 * xk1 + e2 * xk2)
                y[j, 0] += f * xk0 + t * e0
                y[j, 1] += f * xk1 + t * e1
                y[j, 2] += f * xk2 + t * e2
        y[k, 0] += a0
        y[k, 1] += a1
        y[k, 2] += a2


@numba.njit(cache=True)
def _pair_list_pass(x, L, nc, D, rc2, xi, rows, head, nxt, cell_of, index, n_local, count_only,
                    stored, indptr, col, F, G, ghost_list):
    """One pass over the owned rows' partners within the cut-off (cell list of
    `geometry._build_cells`, the visiting order of `geometry._pair_search`), keeping an owned
    partner of higher local index or any partner owned elsewhere.  count_only: stored[k] = the
    kept pairs of row k.  Otherwise fill col, F, G at indptr[k]..: the partner's local index
    (ghosts numbered n_local, n_local + 1, ... as first met, their sphere index in ghost_list;
    ``index`` is updated) and F, G of `real.real_space_FG`; returns the number of ghosts.

    The cell loop nest is the one of `geometry._pair_search` (and `short_range._search`), kept
    here rather than called so that the filter, the ghost numbering and F, G run inside the
    visit: the first version called `geometry.image_pairs` in chunks and filtered the pair
    arrays, and its build took 1.6-1.8x as long (N = 3e4, one rank, back to back on a busy
    machine: 0.49-0.57 s against 0.31-0.34 s).  One visitor for the three kernels is left for later (it must be
    measured not to slow the searches, as folding the thin-box nest into the general one did)."""
    x3 = xi ** 3
    x5 = xi ** 5
    x7 = xi ** 7
    n_ghost = 0
    for k in range(rows.shape[0]):
        i = rows[k]
        xi0 = x[i, 0]
        xi1 = x[i, 1]
        xi2 = x[i, 2]
        q = 0 if count_only else indptr[k]
        for d0 in range(-D[0], D[0] + 1):
            t0 = cell_of[i, 0] + d0
            c0 = t0 % nc[0]
            s0 = (t0 - c0) // nc[0]
            for d1 in range(-D[1], D[1] + 1):
                t1 = cell_of[i, 1] + d1
                c1 = t1 % nc[1]
                s1 = (t1 - c1) // nc[1]
                for d2 in range(-D[2], D[2] + 1):
                    t2 = cell_of[i, 2] + d2
                    c2 = t2 % nc[2]
                    s2 = (t2 - c2) // nc[2]
                    j = head[(c0 * nc[1] + c1) * nc[2] + c2]
                    while j >= 0:
                        kj = index[j]
                        if (0 <= kj < n_local) and kj <= k:
                            j = nxt[j]
                            continue
                        r0 = (x[j, 0] - xi0) + s0 * L[0]
                        r1 = (x[j, 1] - xi1) + s1 * L[1]
                        r2 = (x[j, 2] - xi2) + s2 * L[2]
                        rr = r0 * r0 + r1 * r1 + r2 * r2
                        if rr < rc2:
                            if not count_only:
                                if kj < 0:
                                    kj = n_local + n_ghost
                                    index[j] = kj
                                    ghost_list[n_ghost] = j
                                    n_ghost += 1
                                col[q] = kj
                                # the distance as the matrix path computes it (einsum order)
                                F[q], G[q] = real_space_FG(math.sqrt((r0 * r0 + r1 * r1) + r2 * r2),
                                                           xi, x3, x5, x7)
                            q += 1
                        j = nxt[j]
        if count_only:
            stored[k] = q
    return n_ghost


class RealSpacePairs:
    """MatPython context: y = M_real x from the compact pair list (module docstring).

    Parameters
    ----------
    layout : ParticleLayout (the operator's vector layout: owned spheres in PETSc order)
    positions : (N, 3) float64 global centres (a)
    box : Box (every cut-off < L/2: `pair_list_fits`)
    params : EwaldParameters (``xi``, ``real_cutoff``)

    Attributes: ``indptr`` (n_local+1,) int64, ``col`` (P,) int32, ``F``, ``G`` (P,) float64,
    ``pos`` (n_local + n_ghost, 3), ``ghosts`` (n_ghost,) global sphere indices; ``nbytes``
    what they hold.
    """

    def __init__(self, layout, positions: np.ndarray, box: Box, params: EwaldParameters):
        if not pair_list_fits(box, params):
            raise ValueError(f"real_cutoff {params.real_cutoff} >= L/2 of box {box.L.tolist()}: "
                             "the pair list needs one image a pair (use the assembled matrix)")
        self.L = np.ascontiguousarray(box.L, dtype=np.float64)
        self.shift = float(self_term(params.xi))
        self._build(layout, np.ascontiguousarray(positions, dtype=np.float64), box, params)
        self._x = np.zeros((self.pos.shape[0], 3))
        self._scatter = self._xg = None
        # collective (the Vec and the scatter): made on every rank of a parallel layout, also
        # where this rank has no ghost (an empty index set), so that every rank takes the
        # same branch here and in `mult`
        if layout.comm.getSize() > 1:
            vec = layout.create_vec()
            iset = PETSc.IS().createBlock(3, layout.iperm[self.ghosts].astype(PETSc.IntType),
                                          comm=PETSc.COMM_SELF)
            self._xg = PETSc.Vec().createSeq(3 * self.ghosts.size, bsize=3, comm=PETSc.COMM_SELF)
            self._scatter = PETSc.Scatter().create(vec, iset, self._xg, None)
            iset.destroy()
            vec.destroy()

    @profiled("FBFarRealAsm")
    def _build(self, layout, x, box, params):
        rc = float(params.real_cutoff)
        owned = np.ascontiguousarray(layout.owned, dtype=np.int64)
        n_local = owned.size
        N = x.shape[0]
        nc, D = _cell_geometry(box.L, rc, N)
        head, nxt, cell_of = _build_cells(x, box.L, nc)
        # local index of each sphere: owned ones 0..n_local-1 (PETSc order), the others -1
        # until the fill pass numbers them as ghosts in the order it meets them
        index = np.full(N, -1, np.int64)
        index[owned] = np.arange(n_local)
        args = (x, box.L, nc, D, rc * rc, float(params.xi), owned, head, nxt, cell_of, index,
                n_local)
        stored = np.zeros(n_local, np.int64)
        _pair_list_pass(*args, True, stored, np.zeros(0, np.int64), np.zeros(0, np.int32),
                        np.zeros(0), np.zeros(0), np.zeros(0, np.int64))
        self.indptr = np.zeros(n_local + 1, np.int64)
        np.cumsum(stored, out=self.indptr[1:])
        P = int(self.indptr[-1])
        self.col = np.empty(P, np.int32)
        self.F = np.empty(P)
        self.G = np.empty(P)
        ghost_list = np.empty(N - n_local, np.int64)
        n_ghost = _pair_list_pass(*args, False, stored, self.indptr, self.col, self.F, self.G,
                                  ghost_list)
        self.ghosts = ghost_list[:n_ghost].copy()
        self.pos = np.ascontiguousarray(np.concatenate([x[owned], x[self.ghosts]]))
        self.n_local = n_local

    @property
    def nbytes(self) -> int:
        return int(sum(a.nbytes for a in (self.indptr, self.col, self.F, self.G, self.pos,
                                          self.ghosts, self._x)))

    def mult(self, A, x, y):
        n = self.n_local
        self._x[:n] = x.getArray(readonly=True).reshape(-1, 3)
        if self._scatter is not None:
            self._scatter.scatter(x, self._xg, addv=PETSc.InsertMode.INSERT_VALUES,
                                  mode=PETSc.ScatterMode.FORWARD)
            self._x[n:] = self._xg.getArray(readonly=True).reshape(-1, 3)
        with y as ya:
            _apply_pairs(self.indptr, self.col, self.F, self.G, self.pos, self.L, self._x, n,
                         self.shift, ya.reshape(-1, 3))

    def multTranspose(self, A, x, y):   # symmetric
        self.mult(A, x, y)

    def destroy(self, A=None):
        if not PETSc.Sys.isFinalized():
            for obj in (self._scatter, self._xg):
                if obj is not None:
                    obj.destroy()
        self._scatter = self._xg = None


def real_space_pair_operator(layout, positions: np.ndarray, box: Box, params: EwaldParameters,
                             prefix: str = "fb_mreal_"):
    """M_real as a PETSc Mat of type python around `RealSpacePairs` (global size 3N x 3N,
    block size 3, ``layout``'s vector layout); the caller destroys it (and so the context)."""
    ctx = RealSpacePairs(layout, positions, box, params)
    n = 3 * layout.n_global
    nl = 3 * layout.n_local
    A = PETSc.Mat().createPython(((nl, n), (nl, n)), context=ctx, comm=layout.comm)
    A.setBlockSize(3)
    if prefix:
        A.setOptionsPrefix(prefix)
    A.setUp()
    return A
