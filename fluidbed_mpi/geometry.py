"""Periodic boxes, input validation and the cell-list pair search.

Units: lengths in sphere radii ``a`` (every sphere has radius 1).

The pair search is the one place where neighbours are found, for every
short-ranged operator (real-space Ewald, lubrication, collision checks).  It
returns *image pairs*: a triple (i, j, r_ij) for every periodic image of
sphere j within the cut-off of sphere i, where ``r_ij = x_j + n L - x_i``.
Several images of the same j may appear (cut-offs larger than half the box,
e.g. the thesis cell with Ly = 2), and sphere i's own images (j == i, n != 0)
appear too; only the trivial self pair (j == i, n == 0) is excluded.

Why a cell list with image offsets rather than minimum image: the real-space
Ewald cut-off is typically several radii, larger than Ly/2 = 1 in the thesis
cell, so one pair has many contributing images.  Visiting cell offsets
d = -D..D along each axis, where the target cell is (c + d) mod nc and the
image shift is floor((c + d) / nc), enumerates every (cell, image) combination
exactly once, so the search is correct for any box and cut-off.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from .errors import InputError
from .profiling import profiled

#: spheres closer than 2 * (1 - CONTACT_SLACK) are reported as overlapping.
#: Touching spheres (gap 0 to round-off) are legal: a sphere touches its own
#: image in the thesis cell (Ly = 2).
CONTACT_SLACK = 1e-12


@dataclass(frozen=True)
class Box:
    """Orthorhombic periodic box ``[0, Lx) x [0, Ly) x [0, Lz)``.

    Attributes
    ----------
    lengths : tuple of 3 floats
        Box side lengths (Lx, Ly, Lz) in sphere radii; each must be >= 2 so a
        sphere does not overlap its own periodic image.
    """

    lengths: tuple

    def __post_init__(self):
        L = np.asarray(self.lengths, dtype=float).reshape(-1)
        if L.shape != (3,):
            raise InputError(f"box: expected 3 side lengths (Lx, Ly, Lz), got shape {np.shape(self.lengths)}")
        if not np.all(np.isfinite(L)):
            raise InputError(f"box = {tuple(L)}: side lengths must be finite")
        if np.any(L < 2.0):
            raise InputError(
                f"box = {tuple(L)}: every side must be >= 2 (one sphere diameter), "
                "otherwise a sphere overlaps its own periodic image")
        object.__setattr__(self, "lengths", tuple(float(x) for x in L))

    @property
    def L(self) -> np.ndarray:
        """Side lengths as a (3,) float64 array."""
        return np.array(self.lengths)

    @property
    def volume(self) -> float:
        return float(np.prod(self.lengths))


def as_box(box) -> Box:
    """Accept a `Box`, a scalar (cube) or a 3-sequence and return a `Box`."""
    if isinstance(box, Box):
        return box
    arr = np.asarray(box, dtype=float)
    if arr.ndim == 0:
        arr = np.repeat(arr, 3)
    return Box(tuple(arr.reshape(-1)))


def validate_positions(positions, box: Box, *, check_overlap: bool = True,
                       name: str = "positions") -> np.ndarray:
    """Check sphere centres and return them as a C-contiguous (N, 3) float64 array.

    Raises `InputError` (identically on every rank: it only reads global data)
    for a wrong shape, NaN/inf, a centre outside ``[0, L)`` and, if
    ``check_overlap``, two spheres closer than 2 (overlap, any periodic image).
    """
    x = np.asarray(positions)
    if x.ndim != 2 or x.shape[1] != 3:
        raise InputError(f"{name}: expected shape (N, 3), got {x.shape}")
    if x.shape[0] == 0:
        raise InputError(f"{name}: need at least one sphere (N >= 1), got N = 0")
    if not np.issubdtype(x.dtype, np.number):
        raise InputError(f"{name}: expected a float array, got dtype {x.dtype}")
    x = np.ascontiguousarray(x, dtype=np.float64)
    bad = ~np.all(np.isfinite(x), axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InputError(f"{name}[{i}] = {x[i]}: coordinates must be finite (no NaN/inf)")
    L = box.L
    out = np.any((x < 0.0) | (x >= L), axis=1)
    if out.any():
        i = int(np.flatnonzero(out)[0])
        raise InputError(
            f"{name}[{i}] = {x[i]}: outside the box; allowed 0 <= x < {L[0]}, "
            f"0 <= y < {L[1]}, 0 <= z < {L[2]} (wrap positions into the box first)")
    if check_overlap:
        # only pairs closer than contact matter here: a cut-off of 2 keeps the
        # search ~8x smaller than min_separation's reach of 4
        i, j, r = min_separation(x, box, reach=2.0 * (1.0 - CONTACT_SLACK))
        if r < 2.0 * (1.0 - CONTACT_SLACK):
            raise InputError(
                f"{name}: spheres {i} and {j} overlap (centre distance {r:.6g} < 2, "
                "radius 1); allowed centre distance >= 2 including periodic images")
    return x


def validate_vectors(v, n: int, name: str) -> np.ndarray:
    """Check a per-sphere vector field (forces, velocities): shape (n, 3), finite."""
    a = np.asarray(v)
    if a.shape != (n, 3):
        raise InputError(f"{name}: expected shape ({n}, 3), got {a.shape}")
    a = np.ascontiguousarray(a, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        i = int(np.flatnonzero(~np.all(np.isfinite(a), axis=1))[0])
        raise InputError(f"{name}[{i}] = {a[i]}: must be finite (no NaN/inf)")
    return a


def wrap(positions: np.ndarray, box: Box) -> np.ndarray:
    """Map centres into ``[0, L)`` (periodic wrap), shape (N, 3)."""
    L = box.L
    x = np.mod(positions, L)
    # np.mod can return L itself for tiny negative inputs through round-off
    x[x >= L] -= np.broadcast_to(L, x.shape)[x >= L]
    return x


def minimum_image(dr: np.ndarray, box: Box) -> np.ndarray:
    """Nearest-image separation vectors, shape (..., 3)."""
    L = box.L
    return dr - L * np.round(dr / L)


# ----------------------------------------------------------------------------
# cell-list image-pair search (compiled)
# ----------------------------------------------------------------------------

#: the search uses cells of half the cut-off (a 5 x 5 x 5 block of them, 15.6 rc^3, instead of
#: 3 x 3 x 3 cells of side rc, 27 rc^3, is visited per sphere) once a half cell holds this many
#: spheres on average; below, the per-cell overhead wins.  Measured at N = 1e5, phi 0.3, 5e4
#: rows (one process, machine busy): cut-off 8.3 (5.2 spheres a half cell) 0.73 s against
#: 1.0-1.8 s; cut-off 4 (0.57 a half cell) 0.33 s against 0.22 s.
FINE_CELL_MIN_OCCUPANCY = 2.0


def _cell_geometry(L: np.ndarray, cutoff: float, n_points: int = 0):
    """Cells per axis (each >= cutoff wide, or >= cutoff / 2 when that holds enough of the
    n_points spheres: FINE_CELL_MIN_OCCUPANCY) and offset range D per axis."""
    L = np.asarray(L, dtype=float)
    per_cutoff = 1
    if n_points and n_points / float(np.prod(L)) * (0.5 * cutoff) ** 3 >= FINE_CELL_MIN_OCCUPANCY:
        per_cutoff = 2
    nc = np.maximum(1, np.floor(L * per_cutoff / cutoff)).astype(np.int64)
    # cap the cell count so memory stays O(N) for tiny cut-offs in big boxes
    while np.prod(nc) > 8 * 10**7:
        nc = np.maximum(1, nc // 2)
    size = L / nc
    D = np.ceil(cutoff / size).astype(np.int64)
    return nc, D


@numba.njit(cache=True)
def _build_cells(x, L, nc):
    n = x.shape[0]
    ncell = nc[0] * nc[1] * nc[2]
    head = -np.ones(ncell, np.int64)
    nxt = -np.ones(n, np.int64)
    cell_of = np.empty((n, 3), np.int64)
    for i in range(n):
        c = np.empty(3, np.int64)
        for k in range(3):
            ck = int(x[i, k] / L[k] * nc[k])
            if ck >= nc[k]:
                ck = nc[k] - 1
            if ck < 0:
                ck = 0
            c[k] = ck
            cell_of[i, k] = ck
        lin = (c[0] * nc[1] + c[1]) * nc[2] + c[2]
        nxt[i] = head[lin]
        head[lin] = i
    return head, nxt, cell_of


@numba.njit(cache=True, inline="always")
def _y_images(r0, r2, dy, L1, rc2):
    """The y-images ``s1`` (an integer range ``lo..hi``) of a partner at in-plane offset
    (r0, r2) and ``dy`` = y_j - y_i with ``r0^2 + (dy + s1 L1)^2 + r2^2 < rc2`` (empty: lo > hi).

    Used when one cell spans the box in y (a thin box such as the quasi-2D cell, Ly = 2 against
    cut-offs of 4-10 a): the y-images then follow from the in-plane distance at once, instead of
    walking the same x-z cells once for each of the 2 D_y + 1 y-offsets."""
    rem = rc2 - r0 * r0 - r2 * r2
    if rem <= 0.0:
        return 1, 0
    w = math.sqrt(rem)
    lo = int(math.ceil((-w - dy) / L1))
    hi = int(math.floor((w - dy) / L1))
    # the bounds are exact up to round-off: the caller tests |r|^2 < rc2 itself
    return lo - 1, hi + 1


@numba.njit(cache=True)
def _pair_search(x, L, nc, D, cutoff, rows, head, nxt, cell_of, count_only, out_i, out_j, out_r,
                 rank_of):
    """Visit every image pair of rows[k] within cutoff; count, or fill the out arrays (never
    beyond their length: the caller compares the returned count with it).  With rank_of (N,)
    non-empty only the pairs with rank_of[j] >= rank_of[i] (the upper triangle)."""
    rc2 = cutoff * cutoff
    npair = 0
    cap = out_i.shape[0]
    upper = rank_of.shape[0] > 0
    thin_y = nc[1] == 1
    for kk in range(rows.shape[0]):
        i = rows[kk]
        xi0 = x[i, 0]
        xi1 = x[i, 1]
        xi2 = x[i, 2]
        if thin_y:
            # one cell spans y: each x-z neighbour is visited once and its y-images follow
            # from the in-plane distance (`_y_images`); pairs come in the order (x cell, z cell,
            # partner, y-image).  A loop nest of its own, twin of the general one below (and
            # of _pair_row_counts'): folding the y-image range into the general nest gave the
            # same pairs but made the 3D search 20-30 % slower (measured at 1e5 spheres, cut-off
            # 8.3), so the general nest is left as it was
            for d0 in range(-D[0], D[0] + 1):
                t0 = cell_of[i, 0] + d0
                c0 = t0 % nc[0]
                s0 = (t0 - c0) // nc[0]
                for d2 in range(-D[2], D[2] + 1):
                    t2 = cell_of[i, 2] + d2
                    c2 = t2 % nc[2]
                    s2 = (t2 - c2) // nc[2]
                    j = head[c0 * nc[2] + c2]
                    while j >= 0:
                        if not (upper and rank_of[j] < rank_of[i]):
                            r0 = (x[j, 0] - xi0) + s0 * L[0]
                            r2 = (x[j, 2] - xi2) + s2 * L[2]
                            lo, hi = _y_images(r0, r2, x[j, 1] - xi1, L[1], rc2)
                            for s1 in range(lo, hi + 1):
                                if j == i and s0 == 0 and s1 == 0 and s2 == 0:
                                    continue
                                r1 = (x[j, 1] - xi1) + s1 * L[1]
                                if r0 * r0 + r1 * r1 + r2 * r2 < rc2:
                                    if not count_only and npair < cap:
                                        out_i[npair] = i
                                        out_j[npair] = j
                                        out_r[npair, 0] = r0
                                        out_r[npair, 1] = r1
                                        out_r[npair, 2] = r2
                                    npair += 1
                        j = nxt[j]
            continue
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
                        if not (j == i and s0 == 0 and s1 == 0 and s2 == 0) and not (
                                upper and rank_of[j] < rank_of[i]):
                            # (x_j - x_i) first: the (j, i) pair then gets the
                            # bit-exact negative vector, so near-contact gaps (and
                            # lubrication blocks) are identical from both ends
                            r0 = (x[j, 0] - xi0) + s0 * L[0]
                            r1 = (x[j, 1] - xi1) + s1 * L[1]
                            r2 = (x[j, 2] - xi2) + s2 * L[2]
                            rr = r0 * r0 + r1 * r1 + r2 * r2
                            if rr < rc2:
                                if not count_only and npair < cap:
                                    out_i[npair] = i
                                    out_j[npair] = j
                                    out_r[npair, 0] = r0
                                    out_r[npair, 1] = r1
                                    out_r[npair, 2] = r2
                                npair += 1
                        j = nxt[j]
    return npair


@numba.njit(cache=True)
def _pair_row_counts(x, L, nc, D, cutoff, rows, head, nxt, cell_of, group, rank_of, out):
    """out[k, group[j]] += 1 for every image pair (rows[k], j) within cutoff (same visit as _pair_search).

    With rank_of (N,) non-empty, partners with rank_of[j] >= rank_of[rows[k]]
    count in column group[j] + G (G = out.shape[1] // 2), the others in group[j].
    """
    upper = rank_of.shape[0] > 0
    G = out.shape[1] // 2
    rc2 = cutoff * cutoff
    thin_y = nc[1] == 1
    for kk in range(rows.shape[0]):
        i = rows[kk]
        xi0 = x[i, 0]
        xi1 = x[i, 1]
        xi2 = x[i, 2]
        if thin_y:
            # as in _pair_search
            for d0 in range(-D[0], D[0] + 1):
                t0 = cell_of[i, 0] + d0
                c0 = t0 % nc[0]
                s0 = (t0 - c0) // nc[0]
                for d2 in range(-D[2], D[2] + 1):
                    t2 = cell_of[i, 2] + d2
                    c2 = t2 % nc[2]
                    s2 = (t2 - c2) // nc[2]
                    j = head[c0 * nc[2] + c2]
                    while j >= 0:
                        r0 = (x[j, 0] - xi0) + s0 * L[0]
                        r2 = (x[j, 2] - xi2) + s2 * L[2]
                        lo, hi = _y_images(r0, r2, x[j, 1] - xi1, L[1], rc2)
                        for s1 in range(lo, hi + 1):
                            if j == i and s0 == 0 and s1 == 0 and s2 == 0:
                                continue
                            r1 = (x[j, 1] - xi1) + s1 * L[1]
                            if r0 * r0 + r1 * r1 + r2 * r2 < rc2:
                                if upper and rank_of[j] >= rank_of[i]:
                                    out[kk, group[j] + G] += 1
                                else:
                                    out[kk, group[j]] += 1
                        j = nxt[j]
            continue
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
                        if not (j == i and s0 == 0 and s1 == 0 and s2 == 0):
                            r0 = (x[j, 0] - xi0) + s0 * L[0]
                            r1 = (x[j, 1] - xi1) + s1 * L[1]
                            r2 = (x[j, 2] - xi2) + s2 * L[2]
                            if r0 * r0 + r1 * r1 + r2 * r2 < rc2:
                                if upper and rank_of[j] >= rank_of[i]:
                                    out[kk, group[j] + G] += 1
                                else:
                                    out[kk, group[j]] += 1
                        j = nxt[j]


@profiled("FBPairSearch")
def image_pair_counts(positions: np.ndarray, box: Box, cutoff: float, rows, group,
                      upper_by=None) -> np.ndarray:
    """Per row, the number of image pairs within ``cutoff``, split by the partner's group.

    Parameters as `image_pairs`; group : (N,) int64 in 0..G-1 for every sphere.
    Returns (len(rows), G) int64: counts[k, g] pairs (rows[k], j) with group[j] == g
    (images of the same j counted separately).  Used to preallocate a sparse
    matrix before filling it chunk by chunk, without storing the pair list.
    upper_by : optional (N,) int64 order (e.g. the matrix index of each sphere):
    then (len(rows), 2 G): columns G + g count the partners j with
    upper_by[j] >= upper_by[i] (the upper triangle a symmetric matrix
    stores), columns g the others.
    """
    x = np.ascontiguousarray(positions, dtype=np.float64)
    L = box.L
    rows = np.ascontiguousarray(rows, dtype=np.int64)
    group = np.ascontiguousarray(group, dtype=np.int64)
    nc, D = _cell_geometry(L, float(cutoff), x.shape[0])
    head, nxt, cell_of = _build_cells(x, L, nc)
    n_groups = int(group.max()) + 1 if group.size else 1
    out = np.zeros((rows.size, n_groups * (1 if upper_by is None else 2)), np.int64)
    rank_of = np.zeros(0, np.int64) if upper_by is None else np.ascontiguousarray(upper_by, dtype=np.int64)
    _pair_row_counts(x, L, nc, D, float(cutoff), rows, head, nxt, cell_of, group, rank_of, out)
    return out


@profiled("FBPairSearch")
def image_pairs(positions: np.ndarray, box: Box, cutoff: float, rows=None, n_pairs=None,
                upper_by=None):
    """All periodic image pairs closer than ``cutoff``.

    Parameters
    ----------
    positions : (N, 3) float64, centres inside the box.
    box : Box
    cutoff : float, centre distance (a); any value > 0, also larger than the box.
    rows : (n,) int64 array of sphere indices whose pairs are wanted (default all).
    n_pairs : optional number of pairs, known from `image_pair_counts` (same positions,
        cut-off and rows): saves the counting pass of the search.
    upper_by : optional (N,) int64 order (the matrix index of each sphere): only the pairs
        with upper_by[j] >= upper_by[i], the upper triangle a symmetric matrix stores (the
        upper columns of `image_pair_counts` with the same ``upper_by`` count them).

    Returns
    -------
    i, j : (P,) int64 -- pair (i in rows, j any sphere), grouped by i in the
        order of ``rows``.
    r : (P, 3) float64 -- ``x_j + n L - x_i`` for the image n found.
    Each unordered pair appears from both ends when both are in ``rows``.
    """
    x = np.ascontiguousarray(positions, dtype=np.float64)
    L = box.L
    if rows is None:
        rows = np.arange(x.shape[0], dtype=np.int64)
    rows = np.ascontiguousarray(rows, dtype=np.int64)
    nc, D = _cell_geometry(L, float(cutoff), x.shape[0])
    head, nxt, cell_of = _build_cells(x, L, nc)
    rank_of = (np.zeros(0, np.int64) if upper_by is None
               else np.ascontiguousarray(upper_by, dtype=np.int64))
    if n_pairs is None:
        dummy_i = np.empty(0, np.int64)
        dummy_r = np.empty((0, 3), np.float64)
        n = _pair_search(x, L, nc, D, float(cutoff), rows, head, nxt, cell_of, True,
                         dummy_i, dummy_i, dummy_r, rank_of)
    else:
        n = int(n_pairs)
    pi = np.empty(n, np.int64)
    pj = np.empty(n, np.int64)
    pr = np.empty((n, 3), np.float64)
    found = _pair_search(x, L, nc, D, float(cutoff), rows, head, nxt, cell_of, False, pi, pj, pr,
                         rank_of)
    if found != n:
        raise ValueError(f"image_pairs: n_pairs = {n} given, {found} pairs found")
    return pi, pj, pr


def pairs_within(pairs, cutoff: float):
    """The subset of an `image_pairs` result closer than ``cutoff`` (order kept).

    ``pairs = (i, j, r)`` from a search with a cut-off >= ``cutoff``; the result equals
    ``image_pairs(positions, box, cutoff, rows)`` (same test ``|r|^2 < cutoff^2``, same
    order), so one search can serve several operators with different cut-offs.
    """
    pi, pj, r = pairs
    rr = (r[:, 0] * r[:, 0] + r[:, 1] * r[:, 1]) + r[:, 2] * r[:, 2]
    keep = rr < float(cutoff) * float(cutoff)
    if keep.all():
        return pi, pj, r
    return pi[keep], pj[keep], r[keep]


def min_separation(positions: np.ndarray, box: Box, reach: float = 4.0):
    """Closest pair (i, j, distance) over all periodic images; (-1, -1, inf) if none < reach."""
    x = np.ascontiguousarray(positions, dtype=np.float64)
    i, j, r = image_pairs(x, box, reach)
    if i.size == 0:
        return -1, -1, float("inf")
    d = np.sqrt(np.einsum("ij,ij->i", r, r))
    k = int(np.argmin(d))
    return int(i[k]), int(j[k]), float(d[k])
