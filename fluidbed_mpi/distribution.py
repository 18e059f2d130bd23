"""Ownership of spheres across MPI ranks.

Every rank holds the global positions (they are small: 24 bytes a sphere),
but each rank *owns* a subset of spheres: it computes their rows of every
sparse operator, their share of the FFT spreading, and their entries of every
PETSc vector.  PETSc needs contiguous ownership ranges, so the layout defines
a permutation ``perm``: PETSc block index k holds sphere ``perm[k]``, and rank
r owns blocks ``offsets[r]:offsets[r+1]``.

The partition is spatial: equal slabs along x (axis 0), the axis along which
the FFT grid is distributed, so a rank spreads its spheres mostly onto its
own grid planes.  Within a rank the spheres are in spatial order too (cells of
side SORT_CELL, `spatial_order`): rows of neighbouring spheres then share most
of their partners, so every sparse operator (real-space Ewald, R_lub, the
preconditioner's triangular solves) reads cached vector entries.  In the
caller's numbering (random for `random_hard_spheres`) the real-space SpMV of the
N = 1e5 solve took 2x as long (docs/solver_benchmarks.md §9).  A layout is cheap to rebuild, so dynamics re-balances by
building a new one from the current positions (`ParticleLayout.from_positions`)
whenever spheres have moved across slab boundaries.
"""
from __future__ import annotations

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc


#: cell side (a) of `spatial_order`: about the lubrication cut-off, so that one cell
#: column's partners lie in its 5 x 5 neighbouring columns at the real-space cut-off
SORT_CELL = 4.0


def spatial_order(x: np.ndarray, box_lengths, cell: float = SORT_CELL) -> np.ndarray:
    """Permutation (n,) that puts centres x (n, 3) in spatial order: cells of side ~``cell``,
    lexicographic in the (x, y) cell, then by z (a walk along z columns)."""
    L = np.asarray(box_lengths, dtype=float)
    nc = np.maximum(np.floor(L / cell), 1.0)
    c = np.minimum(np.floor(np.asarray(x, float) / (L / nc)), nc - 1).astype(np.int64)
    return np.lexsort((x[:, 2], c[:, 1], c[:, 0]))


class ParticleLayout:
    """Spatial slab partition of N spheres over the ranks of ``comm``.

    Attributes
    ----------
    comm : petsc4py.PETSc.Comm
    n_global : int
    perm : (N,) int64 -- PETSc order -> global sphere index.
    offsets : (size+1,) int64 -- block ownership ranges in PETSc order.
    owned : (n_local,) int64 -- global indices of the spheres this rank owns.
    """

    def __init__(self, comm, owner: np.ndarray, order: np.ndarray | None = None):
        """owner (N,): rank of each sphere; order (N,) optional sphere order within the ranks
        (a permutation of range(N): ``perm`` lists each rank's spheres as they come in it;
        default the global index order)."""
        self.comm = comm
        self.mpi_comm = comm.tompi4py() if hasattr(comm, "tompi4py") else comm
        size = self.mpi_comm.Get_size()
        rank = self.mpi_comm.Get_rank()
        owner = np.asarray(owner, dtype=np.int64)
        self.n_global = int(owner.size)
        if order is None:
            self.perm = np.argsort(owner, kind="stable").astype(np.int64)
        else:
            order = np.asarray(order, dtype=np.int64)
            self.perm = order[np.argsort(owner[order], kind="stable")]
        counts = np.bincount(owner, minlength=size).astype(np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self.rank = rank
        self.size = size
        self.start = int(self.offsets[rank])
        self.end = int(self.offsets[rank + 1])
        self.owned = self.perm[self.start:self.end]
        # inverse permutation: global sphere index -> PETSc block index
        self.iperm = np.empty_like(self.perm)
        self.iperm[self.perm] = np.arange(self.n_global, dtype=np.int64)

    @classmethod
    def from_positions(cls, comm, positions: np.ndarray, box_lengths) -> "ParticleLayout":
        """Equal-width slabs along x: sphere with x in [r Lx/p, (r+1) Lx/p) goes to rank r;
        within a rank in `spatial_order`."""
        mpi = comm.tompi4py() if hasattr(comm, "tompi4py") else comm
        size = mpi.Get_size()
        Lx = float(box_lengths[0])
        owner = np.floor(positions[:, 0] / Lx * size).astype(np.int64)
        np.clip(owner, 0, size - 1, out=owner)
        return cls(comm, owner, spatial_order(positions, box_lengths))

    @property
    def n_local(self) -> int:
        return self.end - self.start

    # -- vectors -----------------------------------------------------------
    def create_vec(self) -> PETSc.Vec:
        """A PETSc Vec (block size 3) laid out as this partition; caller destroys it."""
        v = PETSc.Vec().createMPI((3 * self.n_local, 3 * self.n_global), bsize=3, comm=self.comm)
        return v

    def local_from_global(self, a: np.ndarray) -> np.ndarray:
        """Rows of a global (N, 3) array owned here, in PETSc order, shape (n_local, 3)."""
        return np.ascontiguousarray(a[self.owned])

    def global_from_local(self, local: np.ndarray) -> np.ndarray:
        """Allgather owned rows (n_local, 3) into the global (N, 3) array on every rank."""
        local = np.ascontiguousarray(local, dtype=np.float64).reshape(-1)
        counts = 3 * np.diff(self.offsets)
        buf = np.empty(3 * self.n_global, dtype=np.float64)
        self.mpi_comm.Allgatherv(local, [buf, counts, 3 * self.offsets[:-1], MPI.DOUBLE])
        out = np.empty((self.n_global, 3), dtype=np.float64)
        out[self.perm] = buf.reshape(-1, 3)
        return out

    def global_from_vec(self, v: PETSc.Vec) -> np.ndarray:
        return self.global_from_local(v.getArray(readonly=True).reshape(-1, 3))
