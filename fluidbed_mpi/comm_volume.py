"""Communication volume of one operator apply, counted (not estimated): the scaling study's counts.

Three independent ways of counting, which the tests hold against each other:

1. **Structural counts** (any rank count P, computed on one process from the positions and the
   decomposition rules of the code, so a 1024-rank run can be counted here):

   * `ghost_partners`: for a block-sparse operator whose blocks are the image pairs closer than a
     cut-off (R_lub: ``lub_cutoff``, no fixed-fixed pairs; M_real: ``real_cutoff``; K's R_lub:
     ``PC_LUB_CUTOFF``), each rank's number of distinct spheres owned elsewhere that it needs:
     the ghost blocks (3 doubles each) a MATMPIBAIJ ``MatMult`` receives, and the number of
     ranks they come from.  The spheres are owned as `distribution.ParticleLayout.from_positions`
     owns them (equal x-slabs; `slab_owners`).
   * `slab_fft_bytes`: bytes each rank sends to / receives from other ranks in the distributed
     transposes of one reciprocal apply (`farfield.fft.SlabFFT`: forward and backward, three
     components, complex values), from the same `split_range` of the grid planes.
   * `halo_plane_bytes`: bytes of the spreading / interpolation ghost planes of one 3-D
     reciprocal apply (`farfield.reciprocal.ReciprocalEwald._fold` / ``_unfold``): the planes of
     each rank's extended window range owned by other ranks, once each way.
   * `planar_allreduce_bytes`: the monolayer far field's one Allreduce of the whole 2-D grid.

2. **PETSc's own counters** (`petsc_counts`): the messages, bytes and reductions PETSc logs
   between the begin and end of a log event (``-log_view``'s Mess, AvgLen, Reduct columns;
   ``PETSc.LogEvent.getPerfInfo``).  PETSc counts a message on both ends: on a rank,
   ``messageLength`` is the bytes it sent plus those it received.  mpi4py's collectives
   (the FFT transposes, ghost planes, the planar Allreduce) do not pass PETSc's counters.

3. **A counting communicator** (`CountingComm`, installed on the far-field objects by
   `counting_far_field`): wraps the mpi4py communicator of the reciprocal operator, its FFT and
   the long-wave correction, and adds up, per collective call, the bytes this rank sends to and
   receives from *other* ranks (Alltoallv counts and datatypes; Allreduce: the buffer's bytes).

The cost model of docs/scaling.md multiplies these counts by a latency and a bandwidth.
Units: bytes; counts per rank, arrays (P,) indexed by rank.
"""
from __future__ import annotations

import contextlib
import pickle

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from .farfield.fft import split_range
from .farfield.reciprocal import window_starts
from .geometry import Box, image_pairs

__all__ = ["slab_owners", "ghost_partners", "slab_fft_bytes", "halo_plane_bytes",
           "planar_allreduce_bytes", "petsc_counts", "CountingComm", "counting_far_field",
           "COUNT_EVENT"]

#: the PETSc log event `petsc_counts` brackets its call with (16 characters at most)
COUNT_EVENT = "FBCommCount"
_count_event: list = []

#: bytes of one block's values in a PETSc vector (3 PetscScalar, float64)
BLOCK_BYTES = 3 * 8


def _check_ranks(n_ranks) -> int:
    p = int(n_ranks)
    if p < 1 or p != n_ranks:
        raise ValueError(f"n_ranks: a whole number >= 1, got {n_ranks!r}")
    return p


def slab_owners(positions: np.ndarray, Lx: float, n_ranks: int) -> np.ndarray:
    """Owner rank (N,) int64 of each sphere on ``n_ranks`` ranks: equal x-slabs of [0, Lx), the rule
    of `ParticleLayout.from_positions` (the test checks the two agree)."""
    p = _check_ranks(n_ranks)
    owner = np.floor(np.asarray(positions)[:, 0] / float(Lx) * p).astype(np.int64)
    np.clip(owner, 0, p - 1, out=owner)
    return owner


def ghost_partners(positions: np.ndarray, box: Box, cutoff: float, n_ranks: int,
                   fixed: np.ndarray | None = None, owner: np.ndarray | None = None,
                   symmetric: bool = False) -> dict:
    """Ghost blocks per rank of a pair operator with cut-off ``cutoff`` on ``n_ranks`` ranks.

    Parameters
    ----------
    positions : (N, 3) centres (a)
    box : Box
    cutoff : centre-distance cut-off (a) of the operator's blocks (> 0)
    n_ranks : P, the rank count (need not be the one running)
    fixed : optional (N,) bool: pairs of two fixed spheres carry no block (R_lub's rule)
    owner : optional (N,) owner ranks (default `slab_owners`)
    symmetric : the operator stores its upper block triangle (MATMPISBAIJ, M_real above
        ``SHARED_PAIRS_MAX_N``): then a rank receives the x values of its upper ghosts (partners
        on higher ranks) and, from each lower rank, the partial products for its own spheres
        that rank needs (its spheres paired with that rank)

    Returns
    -------
    dict of (P,) int64 arrays: ``ghost_blocks`` (distinct off-rank blocks received per MatMult),
    ``blocks_sent`` (blocks it sends to other ranks), ``neighbours`` (ranks it receives from;
    the pairs are symmetric, so also those it sends to), ``pairs_off_rank`` (image pairs of
    its rows whose partner is elsewhere), ``bytes_received`` / ``bytes_sent`` (24 bytes a block:
    3 float64).
    """
    p = _check_ranks(n_ranks)
    if not cutoff > 0:
        raise ValueError(f"cutoff: must be > 0 (a), got {cutoff!r}")
    x = np.asarray(positions, dtype=np.float64)
    n = x.shape[0]
    own = slab_owners(x, box.L[0], p) if owner is None else np.asarray(owner, dtype=np.int64)
    pi, pj, _ = image_pairs(x, box, float(cutoff))
    keep = (own[pi] != own[pj]) & (pi != pj)
    if fixed is not None:
        fx = np.asarray(fixed, dtype=bool)
        keep &= ~(fx[pi] & fx[pj])
    pi, pj = pi[keep], pj[keep]
    ri, rj = own[pi], own[pj]
    pairs_off = np.bincount(ri, minlength=p)
    if symmetric:
        # rank ri receives the x values of its upper ghosts (owner[j] > owner[i]) and, from each
        # lower rank rj, one partial product per own sphere i paired there; it sends the same
        # amount (partial sums to the higher owners, its x values to the lower ranks)
        up = rj > ri
        k_up = np.unique(ri[up] * n + pj[up])
        k_lo = np.unique((ri[~up] * p + rj[~up]) * n + pi[~up])
        blocks = np.bincount(k_up // n, minlength=p) + np.bincount((k_lo // n) // p, minlength=p)
        sent = blocks.copy()
    else:
        keys = np.unique(ri * n + pj)
        blocks = np.bincount(keys // n, minlength=p)
        sent = np.bincount(own[keys % n], minlength=p)
    nb = np.bincount(np.unique(ri * p + rj) // p, minlength=p)
    return dict(ghost_blocks=blocks.astype(np.int64), blocks_sent=sent.astype(np.int64),
                neighbours=nb.astype(np.int64), pairs_off_rank=pairs_off.astype(np.int64),
                bytes_received=(BLOCK_BYTES * blocks).astype(np.int64),
                bytes_sent=(BLOCK_BYTES * sent).astype(np.int64))


def slab_fft_bytes(M, n_ranks: int, dtype=np.float64) -> dict:
    """Off-rank bytes of the transposes of one reciprocal apply (`farfield.fft.SlabFFT`).

    M : (3,) grid points; n_ranks : P (needs M0 >= P and M1 >= P, else the code falls back to
    mpi4py-fft's PencilFFT: ``slab`` is then False and the counts are those a slab split would
    have); dtype : real dtype of the grids (float64 or float32; values travel complex).

    Per rank r (nx_r x-planes, ny_r y-planes, Mh = M2 // 2 + 1): the forward transpose sends
    3 nx_r (M1 - ny_r) Mh and receives 3 ny_r (M0 - nx_r) Mh complex values, the backward the
    reverse, so ``bytes_sent`` = ``bytes_received`` = 3 Mh csize (nx_r (M1 - ny_r) + ny_r (M0 - nx_r)).
    Returns dict of (P,) arrays ``bytes_sent``, ``bytes_received``, ``messages_sent``
    (3 components x 2 directions x the ranks with a non-empty block), and ``slab`` (bool).
    """
    p = _check_ranks(n_ranks)
    M0, M1, M2 = (int(m) for m in M)
    csize = 2 * np.dtype(dtype).itemsize
    Mh = M2 // 2 + 1
    nx = np.diff(split_range(M0, p))
    ny = np.diff(split_range(M1, p))
    fwd_sent = 3 * nx * (M1 - ny) * Mh * csize
    fwd_recv = 3 * ny * (M0 - nx) * Mh * csize
    # a message to rank q carries nx_r ny_q Mh values: sent when both are non-empty
    partners = np.array([int(np.count_nonzero(ny[np.arange(p) != r])) if nx[r] else 0
                         for r in range(p)], dtype=np.int64)
    return dict(bytes_sent=(fwd_sent + fwd_recv).astype(np.int64),
                bytes_received=(fwd_recv + fwd_sent).astype(np.int64),
                messages_sent=(6 * partners).astype(np.int64),
                slab=bool(M0 >= p and M1 >= p))


def halo_plane_bytes(positions: np.ndarray, box: Box, M, support, n_ranks: int,
                     dtype=np.float64, owner: np.ndarray | None = None) -> dict:
    """Ghost-plane bytes of one 3-D reciprocal apply (spreading fold + interpolation unfold).

    positions (N, 3); M (3,) grid; support (3,) window points per axis (``EwaldParameters.
    support_axes``); n_ranks P; dtype of the grids; owner as in `ghost_partners`.  Rank q
    spreads its spheres onto the x-planes [min s, min s + n_ext), n_ext = max s + P0 - min s
    (s the window starts, `reciprocal.window_starts`, wrapped mod M0).  The planes of that range
    owned by another rank r (`split_range`), T[q, r] of them, go to r in the fold and come back
    in the unfold, M1 M2 x 3 values each.  Per rank, sent = received =
    (sum_r T[q, r] + sum_r T[r, q]) x plane bytes.  Returns dict of (P,) arrays
    ``ghost_planes`` (sum_r T[q, r]), ``bytes_sent``, ``bytes_received``, ``neighbours``
    (ranks exchanged with), and ``T`` (P, P).
    """
    p = _check_ranks(n_ranks)
    x = np.asarray(positions, dtype=np.float64)
    M = np.asarray(M, dtype=np.int64)
    PP = np.asarray(support, dtype=np.int64)
    own = slab_owners(x, box.L[0], p) if owner is None else np.asarray(owner, dtype=np.int64)
    st = window_starts(x, box.L / M, PP)[:, 0]
    xb = split_range(int(M[0]), p)
    plane_owner = np.repeat(np.arange(p), np.diff(xb))
    lo = np.full(p, np.iinfo(np.int64).max)
    hi = np.full(p, np.iinfo(np.int64).min)
    np.minimum.at(lo, own, st)
    np.maximum.at(hi, own, st)
    T = np.zeros((p, p), np.int64)
    for q in range(p):               # one pass per rank (not per sphere)
        if lo[q] > hi[q]:
            continue
        g = np.arange(lo[q], hi[q] + int(PP[0])) % int(M[0])
        T[q] = np.bincount(plane_owner[g], minlength=p)
        T[q, q] = 0
    per_plane = int(M[1] * M[2]) * 3 * np.dtype(dtype).itemsize
    moved = (T.sum(axis=1) + T.sum(axis=0)) * per_plane
    nbrs = np.count_nonzero((T + T.T) > 0, axis=1)
    return dict(ghost_planes=T.sum(axis=1), bytes_sent=moved, bytes_received=moved.copy(),
                neighbours=nbrs.astype(np.int64), T=T)


def planar_allreduce_bytes(M, n_ranks: int) -> int:
    """Bytes of the monolayer far field's one Allreduce per apply (3 Mx Mz float64 grid; zero on
    one rank).  An Allreduce of B bytes costs about 2 B (P - 1)/P / bandwidth plus
    2 log2(P) latencies (reduce-scatter + allgather)."""
    p = _check_ranks(n_ranks)
    return 0 if p == 1 else 3 * int(M[0]) * int(M[2]) * 8


# -------------------------------------------------------------------------- PETSc's counters
def petsc_counts(func, *args, **kwargs) -> tuple:
    """Call ``func(*args, **kwargs)`` inside the PETSc log event `COUNT_EVENT`; returns (its result,
    dict of this rank's ``messages``, ``bytes`` (sent + received), ``reductions`` logged in the
    call).  Needs PETSc logging on (``PETSc.Log.begin()`` or ``-log_view``).  Collective if func is."""
    if not _count_event:
        _count_event.append(PETSc.Log.Event(COUNT_EVENT))
    ev = _count_event[0]
    before = dict(ev.getPerfInfo())
    ev.begin()
    try:
        out = func(*args, **kwargs)
    finally:
        ev.end()
    after = dict(ev.getPerfInfo())
    return out, dict(messages=after["numMessages"] - before["numMessages"],
                     bytes=after["messageLength"] - before["messageLength"],
                     reductions=after["numReductions"] - before["numReductions"])


# -------------------------------------------------------------------------- counting communicator
def _spec_bytes(spec, rank: int):
    """(bytes to/from other ranks, total bytes) of an mpi4py vector spec [buf, counts, displ, type]."""
    buf, counts, _, dtype = spec
    counts = np.asarray(counts, dtype=np.int64)
    size = dtype.Get_size()
    other = int(counts.sum() - counts[rank]) * size
    return other, int(counts.sum()) * size


class CountingComm:
    """An mpi4py communicator that counts what its collectives move to and from other ranks.

    Wraps ``comm`` (every call is passed on); ``stats`` holds per collective name the number of
    calls and this rank's off-rank ``sent`` / ``received`` bytes.  Counted: Alltoallv (from the
    counts and datatypes), Allreduce (the send buffer's bytes, both ways: the data a reduction
    must move per rank is its size whatever the algorithm), allreduce / alltoall (pickled
    objects: their pickle's bytes).  Everything else (Get_rank, Barrier ...) is passed on uncounted.
    """

    def __init__(self, comm):
        self._comm = comm
        self._rank = comm.Get_rank()
        self.stats: dict[str, dict] = {}

    def _add(self, name, sent, received):
        s = self.stats.setdefault(name, dict(calls=0, sent=0, received=0))
        s["calls"] += 1
        s["sent"] += int(sent)
        s["received"] += int(received)

    def Alltoallv(self, send, recv):
        self._add("Alltoallv", _spec_bytes(send, self._rank)[0], _spec_bytes(recv, self._rank)[0])
        return self._comm.Alltoallv(send, recv)

    def Allreduce(self, sendbuf, recvbuf, op=MPI.SUM):
        nb = 0 if self._comm.Get_size() == 1 else np.asarray(recvbuf).nbytes
        self._add("Allreduce", nb, nb)
        return self._comm.Allreduce(sendbuf, recvbuf, op=op)

    def allreduce(self, obj, op=MPI.SUM):
        nb = 0 if self._comm.Get_size() == 1 else len(pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL))
        self._add("allreduce", nb, nb)
        return self._comm.allreduce(obj, op=op)

    def alltoall(self, obj):
        self._add("alltoall", 0, 0)
        return self._comm.alltoall(obj)

    def __getattr__(self, name):
        return getattr(self._comm, name)

    def totals(self) -> dict:
        """calls, sent, received summed over the collectives."""
        out = dict(calls=0, sent=0, received=0)
        for s in self.stats.values():
            for k in out:
                out[k] += s[k]
        return out


@contextlib.contextmanager
def counting_far_field(*objects):
    """Within the block, the mpi4py communicators of ``objects`` (a `FarFieldMobility`, a
    reciprocal operator, a `LongWaveCorrection`, or None) count their collectives; yields the
    `CountingComm` (one shared by all, so its stats are the total).  Restored on exit."""
    swapped = []
    counter = None
    for obj in objects:
        if obj is None:
            continue
        targets = [obj]
        recip = getattr(obj, "recip", None)
        if recip is not None:
            targets = [recip]
        for t in list(targets):
            fft = getattr(t, "fft", None)
            if fft is not None and hasattr(fft, "mpi"):
                targets.append(fft)
        for t in targets:
            if not hasattr(t, "mpi"):
                continue
            if counter is None:
                counter = CountingComm(t.mpi)
            swapped.append((t, t.mpi))
            t.mpi = counter
    try:
        yield counter
    finally:
        for t, m in swapped:
            t.mpi = m
