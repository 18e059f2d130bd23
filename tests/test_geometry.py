"""Image-pair search, wrapping, validation and the particle layout."""
import itertools

import numpy as np
import pytest
from petsc4py import PETSc

import fluidbed_mpi as fb
from fluidbed_mpi.distribution import ParticleLayout
from fluidbed_mpi.geometry import Box, image_pairs, minimum_image, wrap


def brute_force_pairs(x, L, rc):
    """Every (i, j, n) with |x_j + n L - x_i| < rc, by explicit lattice loops."""
    out = set()
    m = np.ceil(rc / L).astype(int) + 1
    for n in itertools.product(*[range(-k, k + 1) for k in m]):
        s = np.array(n) * L
        for i in range(len(x)):
            for j in range(len(x)):
                if i == j and not any(n):
                    continue
                if np.linalg.norm(x[j] + s - x[i]) < rc:
                    out.add((i, j, *n))
    return out


@pytest.mark.parametrize("L,rc,n", [((10.0, 10.0, 10.0), 3.0, 12), ((34.0, 2.0, 20.0), 5.5, 12),
                                    ((3.0, 4.0, 5.0), 7.0, 12), ((6.0, 6.0, 6.0), 2.9, 12),
                                    # dense enough for cells of half the cut-off
                                    # (FINE_CELL_MIN_OCCUPANCY), also with Ly < cut-off
                                    ((8.0, 8.0, 8.0), 6.0, 60), ((20.0, 2.0, 10.0), 7.0, 60)])
def test_image_pairs_match_brute_force(L, rc, n):
    from fluidbed_mpi.geometry import _cell_geometry
    box = Box(L)
    rng = np.random.default_rng(0)
    x = rng.random((n, 3)) * box.L
    nc, D = _cell_geometry(box.L, rc, n)
    assert (D.max() == 2 and nc.max() > 1) == (n == 60) or nc.min() == 1
    i, j, r = image_pairs(x, box, rc)
    shifts = np.round((x[i] + r - x[j]) / box.L).astype(int)
    got = {(a, b, *s) for a, b, s in zip(i.tolist(), j.tolist(), shifts.tolist())}
    assert got == brute_force_pairs(x, box.L, rc)
    assert len(got) == len(i)          # no image counted twice


@pytest.mark.parametrize("rc", [10.0, 4.0, 2.5])
def test_thin_box_search_in_one_plane(rc):
    # the quasi-2D cell (Ly = 2, all centres at one y): one cell spans y, and the search takes
    # each x-z neighbour once with its y-images from the in-plane distance (geometry._y_images);
    # against the brute force, and the row counts of image_pair_counts (the same visit) against
    # the pairs, upper triangle included
    from fluidbed_mpi.geometry import _cell_geometry, image_pair_counts
    box = Box((14.0, 2.0, 30.0))
    rng = np.random.default_rng(5)
    x = rng.random((40, 3)) * box.L
    x[:, 1] = 1.0
    assert _cell_geometry(box.L, rc, 40)[0][1] == 1
    i, j, r = image_pairs(x, box, rc)
    shifts = np.round((x[i] + r - x[j]) / box.L).astype(int)
    got = {(a, b, *s) for a, b, s in zip(i.tolist(), j.tolist(), shifts.tolist())}
    assert got == brute_force_pairs(x, box.L, rc) and len(got) == len(i)
    assert np.all(np.abs(r[:, 1] - np.round(r[:, 1] / 2.0) * 2.0) < 1e-12)   # y-images only
    rows = np.arange(0, 40, 3)
    order = np.arange(40)[::-1].copy()
    counts = image_pair_counts(x, box, rc, rows, np.arange(40) % 4, upper_by=order)
    iu, ju, _ = image_pairs(x, box, rc, rows=rows, upper_by=order)
    full = image_pairs(x, box, rc, rows=rows)[0]
    assert counts.sum() == full.size and counts[:, 4:].sum() == iu.size
    assert np.all(order[ju] >= order[iu])


def test_wrap_and_minimum_image():
    box = Box((5.0, 2.0, 7.0))
    x = np.array([[-0.5, 2.0, 14.5], [5.0, -1e-17, 3.0]])
    w = wrap(x, box)
    assert np.all(w >= 0) and np.all(w < box.L)
    np.testing.assert_allclose(w[0], [4.5, 0.0, 0.5])
    d = minimum_image(np.array([[4.0, 1.5, -4.0]]), box)
    np.testing.assert_allclose(d, [[-1.0, -0.5, 3.0]])


def test_random_hard_spheres_do_not_overlap():
    for phi, L in ((0.1, (20.0, 20.0, 20.0)), (0.45, (12.0, 12.0, 12.0)), (0.2, (34.0, 2.0, 100.0))):
        n = int(round(phi * np.prod(L) / (4 * np.pi / 3)))
        x = fb.random_hard_spheres(n, L, seed=4)
        i, j, d = fb.geometry.min_separation(x, Box(L))
        assert d >= 2.0 * (1 - 1e-12)
    x1 = fb.random_hard_spheres(50, 12.0, seed=7)
    x2 = fb.random_hard_spheres(50, 12.0, seed=7)
    assert np.array_equal(x1, x2)


@pytest.mark.mpi
def test_layout_round_trip():
    comm = PETSc.COMM_WORLD
    x = fb.random_hard_spheres(37, (20.0, 10.0, 10.0), seed=1)
    lay = ParticleLayout.from_positions(comm, x, (20.0, 10.0, 10.0))
    assert lay.offsets[-1] == 37 and sorted(lay.perm.tolist()) == list(range(37))
    back = lay.global_from_local(lay.local_from_global(x))
    assert np.array_equal(back, x)
    # ownership is spatial: every owned sphere lies in this rank's x-slab
    size, rank = comm.getSize(), comm.getRank()
    xs = x[lay.owned, 0]
    assert np.all((xs >= rank * 20.0 / size) & (xs < (rank + 1) * 20.0 / size + 1e-12))


def test_image_pairs_with_a_known_count():
    # the chunked assembly passes the count from image_pair_counts and skips the counting pass
    from fluidbed_mpi.geometry import image_pair_counts
    box = Box((9.0, 7.0, 11.0))
    x = np.random.default_rng(4).random((50, 3)) * box.L
    rows = np.arange(10, 40)
    n = int(image_pair_counts(x, box, 4.5, rows, np.zeros(50, np.int64)).sum())
    a, b = image_pairs(x, box, 4.5, rows=rows), image_pairs(x, box, 4.5, rows=rows, n_pairs=n)
    assert all(np.array_equal(u, v) for u, v in zip(a, b))
    with pytest.raises(ValueError, match="n_pairs"):
        image_pairs(x, box, 4.5, rows=rows, n_pairs=n - 1)
    # the upper triangle only (the symmetric real-space assembly): the full search filtered,
    # in the same order, counted by the upper columns of image_pair_counts
    order = np.random.default_rng(5).permutation(50)
    up = order[a[1]] >= order[a[0]]
    c = image_pair_counts(x, box, 4.5, rows, np.zeros(50, np.int64), upper_by=order)
    u = image_pairs(x, box, 4.5, rows=rows, n_pairs=int(c[:, 1].sum()), upper_by=order)
    assert 0 < up.sum() < up.size
    assert all(np.array_equal(w[up], v) for w, v in zip(a, u))


def test_layout_is_in_spatial_order_within_each_rank():
    # the sparse operators' rows follow space (distribution.spatial_order): consecutive spheres
    # of a rank lie in the same or neighbouring cell columns
    from fluidbed_mpi.distribution import SORT_CELL, spatial_order
    L = (30.0, 20.0, 25.0)
    x = fb.random_hard_spheres(300, L, seed=2)
    lay = ParticleLayout.from_positions(PETSc.COMM_SELF, x, L)
    assert np.array_equal(lay.owned, np.arange(300)[spatial_order(x, L)])
    width = np.array(L[:2]) / np.floor(np.array(L[:2]) / SORT_CELL)     # cell columns ~SORT_CELL wide
    col = np.floor(x[lay.owned, :2] / width).astype(int)
    key = col[:, 0] * 1000 + col[:, 1]
    assert np.all(np.diff(key) >= 0)                                  # columns in order
    z = x[lay.owned, 2]
    same = np.diff(key) == 0
    assert np.all(np.diff(z)[same] >= 0)                              # z within a column


def test_pairs_within_equals_a_search_at_the_smaller_cutoff():
    """One search at the larger cut-off, filtered, holds the same image pairs as a search at
    the smaller one, still grouped by row in the order of ``rows`` (what the block assembly
    needs; within a row the visit order depends on the cell grid): the solver shares one
    search between R_lub and M_real."""
    from fluidbed_mpi.geometry import pairs_within
    box = Box((34.0, 2.0, 20.0))
    x = np.random.default_rng(1).random((40, 3)) * box.L
    rows = np.arange(5, 30)
    big = image_pairs(x, box, 9.0, rows=rows)
    for rc in (2.5, 6.0, 9.0):
        a, b = pairs_within(big, rc), image_pairs(x, box, rc, rows=rows)
        assert np.array_equal(a[0], b[0])                 # same rows, same grouping
        key = lambda p: sorted(zip(p[0].tolist(), p[1].tolist(), np.round(p[2], 12).tolist()))
        assert key(a) == key(b)
