"""Communication counts of fluidbed_mpi.comm_volume against independent counts.

Every count here is an integer (blocks, planes, bytes, messages), so the checks are exact
equalities: a count off by one block is a wrong count, not round-off.  Run serially and, marked
``mpi``, under ``mpirun -n 2`` (scripts/test.sh); on one rank the measured counts must be zero
(nothing is off-rank), on two they must equal the structural counts of the running layout.
"""
import numpy as np
import pytest
from petsc4py import PETSc

from fluidbed_mpi import comm_volume as cv
from fluidbed_mpi.distribution import ParticleLayout
from fluidbed_mpi.farfield.mobility import far_field_parameters
from fluidbed_mpi.farfield.real import assemble_real_space
from fluidbed_mpi.farfield.reciprocal import ReciprocalEwald
from fluidbed_mpi.farfield.reciprocal_planar import PlanarReciprocalEwald
from fluidbed_mpi.geometry import Box
from fluidbed_mpi.nearfield.lubrication import assemble_lubrication

pytestmark = pytest.mark.mpi

# five spheres on a line along x (y = z = 4) in a (20, 8, 8) box; cut-off 4.  Pairs closer
# than 4: s0-s4 across the periodic face (1 + 20 - 18.5 = 2.5), s1-s2 (2.5), s2-s3 (3); all
# others >= 4.5.  On 2 ranks (slabs x < 10, x >= 10): rank 0 = {s0, s1}, rank 1 = {s2, s3, s4};
# s0-s4 and s1-s2 straddle, so each rank needs 2 ghost blocks: rank 0 {s2, s4}, rank 1 {s0, s1}.
LINE_X = np.array([1.0, 8.5, 11.0, 14.0, 18.5])
LINE = np.column_stack([LINE_X, np.full(5, 4.0), np.full(5, 4.0)])
LINE_BOX = Box((20.0, 8.0, 8.0))


def test_ghost_partners_by_hand():
    g = cv.ghost_partners(LINE, LINE_BOX, 4.0, 2)
    assert g["ghost_blocks"].tolist() == [2, 2]
    assert g["blocks_sent"].tolist() == [2, 2]
    assert g["neighbours"].tolist() == [1, 1]
    assert g["bytes_received"].tolist() == [48, 48]
    # 4 slabs of width 5: owners 0, 1, 2, 2, 3; s0-s4 links ranks 0 and 3, s1-s2 ranks 1 and 2
    g4 = cv.ghost_partners(LINE, LINE_BOX, 4.0, 4)
    assert g4["ghost_blocks"].tolist() == [1, 1, 1, 1]
    assert g4["blocks_sent"].tolist() == [1, 1, 1, 1]
    # one rank: nothing is off-rank
    assert cv.ghost_partners(LINE, LINE_BOX, 4.0, 1)["ghost_blocks"].tolist() == [0]
    # s1, s2 fixed: their pair carries no block (R_lub's rule), only s0-s4 straddles
    fixed = np.array([False, True, True, False, False])
    assert cv.ghost_partners(LINE, LINE_BOX, 4.0, 2, fixed=fixed)["ghost_blocks"].tolist() == [1, 1]
    # upper triangle only (SBAIJ): rank 0 takes x of its upper ghosts s2, s4; rank 1 the partial
    # products for its spheres paired with rank 0, s2 and s4
    sym = cv.ghost_partners(LINE, LINE_BOX, 4.0, 2, symmetric=True)
    assert sym["ghost_blocks"].tolist() == [2, 2]


def test_bad_input_named():
    with pytest.raises(ValueError, match="n_ranks"):
        cv.ghost_partners(LINE, LINE_BOX, 4.0, 0)
    with pytest.raises(ValueError, match="cutoff"):
        cv.ghost_partners(LINE, LINE_BOX, -1.0, 2)


def _ghost_columns(A, lay):
    """Distinct off-rank point columns of the local rows of A (from its own CSR)."""
    _, cols, _ = A.getValuesCSR()
    lo, hi = 3 * lay.start, 3 * lay.end
    return np.unique(cols[(cols < lo) | (cols >= hi)]).size


def _random_bed(n=60, L=(14.0, 9.0, 11.0), seed=3):
    from fluidbed_mpi import random_hard_spheres
    box = Box(L)
    return random_hard_spheres(n, box, seed=seed), box


@pytest.mark.parametrize("case", ["line", "random"])
def test_block_matrix_counts_match_petsc(comm, case):
    """R_lub (MATMPIBAIJ) and M_real (MATMPISBAIJ): the pair-list count equals the matrix's own
    off-diagonal columns and the bytes and messages PETSc logs for one MatMult."""
    PETSc.Log.begin()
    x, box = (LINE, LINE_BOX) if case == "line" else _random_bed()
    size, rank = comm.getSize(), comm.getRank()
    lay = ParticleLayout.from_positions(comm, x, box.L)
    owner = np.empty(x.shape[0], np.int64)
    for r in range(size):
        owner[lay.perm[lay.offsets[r]:lay.offsets[r + 1]]] = r
    assert np.array_equal(owner, cv.slab_owners(x, box.L[0], size))
    cut = 4.0
    g = cv.ghost_partners(x, box, cut, size)
    A = assemble_lubrication(lay, x, box, cut)
    assert _ghost_columns(A, lay) == 3 * g["ghost_blocks"][rank]
    v, y = A.createVecs()
    v.set(1.0)
    A.mult(v, y)                    # the first MatMult sets up PETSc's scatter (its own messages)
    _, c = cv.petsc_counts(A.mult, v, y)
    assert c["bytes"] == g["bytes_received"][rank] + g["bytes_sent"][rank]
    assert c["messages"] == (2 * g["neighbours"][rank])     # one send and one receive a neighbour
    assert c["reductions"] == 0
    # M_real as the solver assembles it above SHARED_PAIRS_MAX_N: upper triangle only
    params = far_field_parameters(x, box, tol=1e-3, real_cutoff=cut)
    R = assemble_real_space(lay, x, box, params)
    assert R.getType().endswith("sbaij")
    gs = cv.ghost_partners(x, box, params.real_cutoff, size, symmetric=True)
    R.mult(v, y)
    _, c = cv.petsc_counts(R.mult, v, y)
    assert c["bytes"] == gs["bytes_received"][rank] + gs["bytes_sent"][rank]
    if size == 1:
        assert c["bytes"] == 0
    for o in (A, R, v, y):
        o.destroy()


def test_reciprocal_counts_match_mpi_calls(comm):
    """3-D reciprocal apply: the structural transpose + ghost-plane bytes equal what the
    counting communicator sees pass through the operator's Alltoallv calls."""
    x, box = _random_bed(80, (12.0, 10.0, 9.0), seed=5)
    size, rank = comm.getSize(), comm.getRank()
    lay = ParticleLayout.from_positions(comm, x, box.L)
    params = far_field_parameters(x, box, tol=1e-3)
    rec = ReciprocalEwald(comm, box.L, params)
    rec.set_positions(lay.local_from_global(x))
    f = np.random.default_rng(1).normal(size=(lay.n_local, 3))
    u0 = rec.apply(f)
    with cv.counting_far_field(rec) as cc:
        u1 = rec.apply(f)
    assert np.array_equal(u0, u1)                    # counting changes nothing
    fft = cv.slab_fft_bytes(params.grid, size, rec.dtype)
    halo = cv.halo_plane_bytes(x, box, params.grid, params.support_axes, size, rec.dtype)
    tot = cc.totals()
    if size == 1:
        assert tot["sent"] == tot["received"] == 0
    else:
        assert fft["slab"]
        assert tot["sent"] == fft["bytes_sent"][rank] + halo["bytes_sent"][rank]
        assert tot["received"] == fft["bytes_received"][rank] + halo["bytes_received"][rank]
        assert cc.stats["Alltoallv"]["calls"] == 6 + 2 * (halo["T"].sum() > 0)
    rec.destroy()


def test_planar_allreduce_counted(comm):
    """Monolayer far field: one Allreduce of the 3 Mx Mz grid per apply."""
    box = Box((24.0, 2.0, 20.0))
    rng = np.random.default_rng(2)
    x = np.column_stack([np.arange(8) * 3.0 + 1.0, np.full(8, 1.0), rng.uniform(2, 18, 8)])
    size = comm.getSize()
    lay = ParticleLayout.from_positions(comm, x, box.L)
    params = far_field_parameters(x, box, tol=1e-3)
    rec = PlanarReciprocalEwald(comm, box.L, params, 1.0)
    rec.set_positions(lay.local_from_global(x))
    f = np.ones((lay.n_local, 3))
    with cv.counting_far_field(rec) as cc:
        rec.apply(f)
    expect = cv.planar_allreduce_bytes(params.grid, size)
    assert cc.totals()["sent"] == expect
    assert expect == (0 if size == 1 else 3 * params.grid[0] * params.grid[2] * 8)
    rec.destroy()


def test_slab_fft_bytes_by_hand():
    # M = (4, 6, 8), 2 ranks: nx = 2, ny = 3, Mh = 5; forward sends 3 * 2 * 3 * 5 values, backward
    # 3 * 3 * 2 * 5, 16 bytes each (complex128)
    c = cv.slab_fft_bytes((4, 6, 8), 2)
    assert c["bytes_sent"].tolist() == [2 * 3 * 2 * 3 * 5 * 16] * 2
    assert c["messages_sent"].tolist() == [6, 6]
    assert cv.slab_fft_bytes((4, 6, 8), 1)["bytes_sent"].tolist() == [0]
    assert not cv.slab_fft_bytes((4, 6, 8), 5)["slab"]
