"""`short_range.assemble_short_range` against the per-operator assembly it replaces.

The reference is the path the solver took before: one `image_pairs` search to the largest
cut-off, then `lubrication.assemble_lubrication` (R_lub, K's R_lub) and
`farfield.real.assemble_real_space` (M_real with the self term) from that list, plus the dense
oracle `lubrication.dense_lubrication`.  The new assembly sums the same terms in another order
(each pair from one end, the lower blocks copied from the upper ones), so the matrices agree to
round-off: 1e-14 of the largest entry of the row (the sums of ~10 image terms of mixed sign in a
block lose a few ulps of the row's scale, not of the entry).  Structures (row pointers and block
columns) must be identical: K's LU fill depends on them.
"""
import importlib

import numpy as np
import pytest
from mpi4py import MPI
from petsc4py import PETSc

from fluidbed_mpi.distribution import ParticleLayout
from fluidbed_mpi.farfield.parameters import choose_parameters
from fluidbed_mpi.farfield.real import assemble_real_space
from fluidbed_mpi.geometry import Box, _build_cells, _cell_geometry, image_pairs
from fluidbed_mpi.nearfield.lubrication import assemble_lubrication, dense_lubrication
from fluidbed_mpi.solver.short_range import _search, assemble_short_range

from conftest import rsa_positions

rf = importlib.import_module("fluidbed_mpi.nearfield.two_sphere")

#: entrywise agreement with the per-operator path, relative to the row's largest entry
TOL = 1e-14


def _thesis_like(seed=3):
    """Quasi-2D cell (every centre at y = 1, Ly = 2: ~10 y-images per pair, each sphere touching
    its own images), a fixed layer on a lattice of spacing 2 (fixed pairs touching exactly) and
    a few near-contact mobile pairs."""
    L = np.array([20.0, 2.0, 30.0])
    rng = np.random.default_rng(seed)
    fixed_x = np.arange(0.0, 20.0, 2.0) + 0.5
    pts = [np.array([fx, 1.0, 1.0]) for fx in fixed_x]
    while len(pts) < 70:
        p = np.array([rng.uniform(0, 20), 1.0, rng.uniform(3.5, 30)])
        if all(np.sum(((p - q + L / 2) % L - L / 2) ** 2) >= 4.0 for q in pts):
            pts.append(p)
    x = np.array(pts)
    x[11, [0, 2]] = x[10, [0, 2]] + np.array([0.6, 0.8]) * (2.0 + 1e-9)   # gap 1e-9
    x[11] %= L
    fixed = np.zeros(len(x), bool)
    fixed[:fixed_x.size] = True
    return x, Box(tuple(L)), fixed


def _cases():
    x, box, fixed = _thesis_like()
    yield "thesis_like", x, box, fixed, 10.0, 4.0
    L = 9.0
    x3 = rsa_positions(60, L, seed=5)
    f3 = np.zeros(60, bool)
    f3[::7] = True
    # cut-offs above L/2: several images of one pair in a block, also in 3-D
    yield "cube", x3, Box((L, L, L)), f3, 6.0, 3.0


def _csr_rows(A):
    indptr, indices, _ = A.getValuesCSR()
    return indptr.copy(), indices.copy()


def _local_dense(A):
    """The owned rows of A as a dense (n_local_rows, n_columns) array."""
    indptr, indices, values = A.getValuesCSR()
    a = np.zeros((indptr.size - 1, A.getSize()[1]))
    rows = np.repeat(np.arange(indptr.size - 1), np.diff(indptr))
    a[rows, indices] = values
    return a


def _compare(A, B):
    """(identical structure, max |A - B| / row max |A|) over all ranks."""
    ia, ja = _csr_rows(A)
    ib, jb = _csr_rows(B)
    same = np.array_equal(ia, ib) and np.array_equal(ja, jb)
    a, b = _local_dense(A), _local_dense(B)
    scale = np.maximum(np.abs(a).max(axis=1, keepdims=True), 1e-300) if a.size else 1.0
    err = float((np.abs(a - b) / scale).max()) if a.size else 0.0
    comm = MPI.COMM_WORLD
    return comm.allreduce(same, op=MPI.LAND), comm.allreduce(err, op=MPI.MAX)


@pytest.mark.mpi
@pytest.mark.parametrize("case", ["thesis_like", "cube"])
def test_short_range_equals_per_operator_assembly(case):
    name, x, box, fixed, lub_cutoff, pc_cutoff = next(c for c in _cases() if c[0] == case)
    comm = PETSc.COMM_WORLD
    lay = ParticleLayout.from_positions(comm, x, box.L)
    params = choose_parameters(box.L, x.shape[0], 1e-5)
    inner = choose_parameters(box.L, x.shape[0], 0.5)
    cut = max(lub_cutoff, params.real_cutoff, inner.real_cutoff)
    pairs = image_pairs(x, box, cut, rows=lay.owned)
    ref = [assemble_lubrication(lay, x, box, lub_cutoff, fixed, pairs=pairs),
           assemble_lubrication(lay, x, box, pc_cutoff, fixed, pairs=pairs),
           assemble_real_space(lay, x, box, params, pairs=pairs),
           assemble_real_space(lay, x, box, inner, pairs=pairs)]
    ops = assemble_short_range(lay, x, box, lub_cutoff, pc_lub_cutoff=pc_cutoff, fixed=fixed,
                               params=[params, inner], return_csr=True)
    new = [ops.rlub, ops.rlub_pc] + ops.m_real
    try:
        for A, B in zip(ref, new):
            same, err = _compare(A, B)
            assert same
            assert err < TOL
            # symmetric: exactly where the lower blocks are copies of the upper ones (one rank);
            # a block between two ranks' spheres is summed by each from its own end
            T = B.transpose(PETSc.Mat())     # (no argument: in place)
            _, asym = _compare(B, T)
            T.destroy()
            assert asym <= (0.0 if MPI.COMM_WORLD.size == 1 else TOL)
        # the kept block rows are those of the Mat
        indptr, indices, values = ops.rlub_csr
        dense = np.zeros((3 * lay.n_local, 3 * lay.n_global))
        for k in range(lay.n_local):
            for q in range(indptr[k], indptr[k + 1]):
                dense[3 * k:3 * k + 3, 3 * indices[q]:3 * indices[q] + 3] = values[q]
        assert np.array_equal(dense, _local_dense(ops.rlub))
    finally:
        for A in ref + new:
            A.destroy()


@pytest.mark.mpi
def test_planar_monolayer_blocks_decouple_y_exactly():
    """Every centre at y = 1 in a box one cell thick (the thesis cell): the y-images +n and -n
    are visited as one couple of weight 2 (`_search`'s planar mode: a pair list half as long),
    the xy and yz entries of every block are exactly 0 (so the solve's y rows decouple and the
    planar far field skips its y transforms), and the matrices are the per-operator ones to
    round-off (the test above, same case)."""
    x, box, fixed = _thesis_like()
    comm = PETSc.COMM_WORLD
    lay = ParticleLayout.from_positions(comm, x, box.L)
    params = choose_parameters(box.L, x.shape[0], 1e-5)
    ops = assemble_short_range(lay, x, box, 10.0, pc_lub_cutoff=4.0, fixed=fixed,
                               params=[params])
    try:
        for A in [ops.rlub, ops.rlub_pc] + ops.m_real:
            a = _local_dense(A)
            assert np.abs(a).max() > 0.0
            rows = np.arange(a.shape[0]) % 3
            cols = np.arange(a.shape[1]) % 3
            coupled = (rows[:, None] == 1) != (cols[None, :] == 1)     # y with x or z
            assert np.all(a[coupled] == 0.0)
    finally:
        for A in [ops.rlub, ops.rlub_pc] + ops.m_real:
            A.destroy()
    # the pair list: each mirrored couple once with weight 2, the rest once with weight 1
    lay1 = ParticleLayout.from_positions(PETSc.COMM_SELF, x, box.L)
    nc, D = _cell_geometry(box.L, 10.0, x.shape[0])
    assert nc[1] == 1
    head, nxt, cell_of = _build_cells(x, box.L, nc)
    args = (x, box.L, nc, D, np.ascontiguousarray(lay1.owned), head, nxt, cell_of,
            np.ascontiguousarray(lay1.iperm), 0, np.array([100.0, 16.0]), fixed)
    full = _search(*args, 10 ** 6, False)
    half = _search(*args, 10 ** 6, True)
    pe_f, pe_h, pw_f, pw_h = full[6], half[6], full[12], half[12]
    assert np.all(pw_f == 1.0)
    assert np.array_equal(pw_h == 2.0, pe_h[:, 1] > 0.0)     # n > 0 stands for +n and -n
    assert np.all(pe_h[:, 1] >= 0.0)
    assert pw_h.sum() == full[0] and half[0] < 0.7 * full[0]
    assert np.sum(pe_f[:, 1] > 0) == np.sum(pe_f[:, 1] < 0) == np.sum(pw_h == 2.0)


def test_short_range_against_dense_lubrication():
    """R_lub (one rank: every row) against the plain-loop dense oracle."""
    for name, x, box, fixed, lub_cutoff, _ in _cases():
        lay = ParticleLayout.from_positions(PETSc.COMM_SELF, x, box.L)
        ops = assemble_short_range(lay, x, box, lub_cutoff, fixed=fixed)
        try:
            assert ops.rlub_pc is None and ops.m_real == []
            R = _local_dense(ops.rlub)
            # PETSc order -> sphere order
            p = np.repeat(3 * lay.perm, 3) + np.tile(np.arange(3), x.shape[0])
            Rs = np.empty_like(R)
            Rs[np.ix_(p, p)] = R
            Rd = dense_lubrication(x, box, lub_cutoff, fixed)
            scale = np.abs(Rd).max(axis=1, keepdims=True)
            assert (np.abs(Rs - Rd) / scale).max() < TOL, name
        finally:
            ops.rlub.destroy()


def test_search_counts_when_out_of_room():
    """With too little room `_search` returns only the number of pairs; with that room the
    same pairs as with plenty (what `assemble_short_range` relies on)."""
    x, box, fixed = _thesis_like()
    lay = ParticleLayout.from_positions(PETSc.COMM_SELF, x, box.L)
    L = box.L
    nc, D = _cell_geometry(L, 10.0, x.shape[0])
    head, nxt, cell_of = _build_cells(x, L, nc)
    args = (x, L, nc, D, np.ascontiguousarray(lay.owned), head, nxt, cell_of,
            np.ascontiguousarray(lay.iperm), 0, np.array([100.0, 16.0]), fixed)
    small = _search(*args, 10, False)
    n = small[0]
    assert n > 10 and small[2].size == 0
    exact = _search(*args, n, False)
    big = _search(*args, 10 * n, False)
    assert exact[0] == big[0] == n
    for a, b in zip(exact[1:], big[1:]):
        assert np.array_equal(a, b)
    # one-ended: every unordered pair of spheres once, plus the spheres' own images
    pi, pj, _ = image_pairs(x, box, 10.0)
    assert n == int(np.sum(lay.iperm[pj] >= lay.iperm[pi]))


def test_lubrication_block_coefficients_are_the_functions_bit_for_bit():
    rng = np.random.default_rng(1)
    s = np.concatenate([2.0 + np.exp(rng.uniform(-40.0, 2.0, 4000)), rng.uniform(2.0, 12.0, 4000),
                        [2.0, 2.0 + 1e-12, rf.S_FAR, np.nextafter(rf.S_FAR, 0.0), 1e6]])
    tog = rng.random(s.size) < 0.3
    tog[s <= 2.0] = True
    a_off, b_off, a_diag, b_diag = rf.lubrication_block_coefficients(s, tog)
    X11, X12, Y11, Y12 = rf.lubrication_functions(np.where(tog, 3.0, s))
    Xs, Ys = rf.lubrication_pair_sum_functions(s)
    assert np.array_equal(a_off, np.where(tog, 0.0, Y12))
    assert np.array_equal(b_off, np.where(tog, 0.0, X12 - Y12))
    assert np.array_equal(a_diag, np.where(tog, Ys, Y11))
    assert np.array_equal(b_diag, np.where(tog, Xs - Ys, X11 - Y11))


@pytest.mark.mpi
def test_solver_above_the_shared_size_builds_the_same_r_lub():
    """Above SHARED_PAIRS_MAX_N the solver builds R_lub and K's R_lub by `assemble_short_range`
    without the far fields (M_real has its own storage there): the same R_lub as the
    per-operator `assemble_lubrication`, product for product, with fixed spheres and a K
    cut-off below R_lub's."""
    from fluidbed_mpi.solver.terminal import SHARED_PAIRS_MAX_N, TerminalVelocitySolver
    n = SHARED_PAIRS_MAX_N + 400
    L = np.full(3, (n * 4.0 / 3.0 * np.pi / 0.25) ** (1.0 / 3.0))
    x = rsa_positions(n, L, seed=12, min_gap=0.005)
    fixed = np.zeros(n, bool)
    fixed[::50] = True
    box = Box(L)
    s = TerminalVelocitySolver(PETSc.COMM_WORLD, x, box, fixed, tol=1e-3, lub_cutoff=5.0)
    try:
        assert s.pc_lub_cutoff < s.lub_cutoff
        ref = assemble_lubrication(s.layout, x, box, s.lub_cutoff, fixed)
        v = s.layout.create_vec()
        v.setRandom()
        ya, yb = s.layout.create_vec(), s.layout.create_vec()
        s.rlub.mult(v, ya)
        ref.mult(v, yb)
        assert s.rlub.getInfo()["nz_used"] == ref.getInfo()["nz_used"]   # the same blocks
        d = ya.copy()
        d.axpy(-1.0, yb)
        assert d.norm() <= 1e-13 * yb.norm()
        for o in (v, ya, yb, d, ref):
            o.destroy()
    finally:
        s.destroy()
