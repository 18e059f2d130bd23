"""Periodic far-field mobility M_inf: the direct Ewald oracle and the fast path.

References: Hasimoto (1959) for a single sphere in a cubic lattice; the
free-space RPY tensor (physics.md §3.1) as the large-box limit; the Ewald sum's
independence of the splitting parameter xi (physics.md §8).
"""
import numpy as np
import pytest
from mpi4py import MPI
from petsc4py import PETSc

import fluidbed_mpi as fb
from fluidbed_mpi.farfield.direct import ewald_mobility_matrix, free_space_rpy_matrix
from fluidbed_mpi.geometry import Box

from conftest import rel_err

# Hasimoto's constant to 13 digits (physics.md quotes 2.837297; the extra
# digits matter at the 1e-10 level of this test)
HASIMOTO = 2.8372974794806

BOXES = {
    "cube": (12.0, 12.0, 12.0),
    "thesis_cell": (34.0, 2.0, 100.0),
    "slab": (8.0, 30.0, 12.0),
}


def config(name, n=40, seed=3):
    L = BOXES[name]
    return fb.random_hard_spheres(n, L, seed=seed), Box(L)


@pytest.mark.parametrize("name", list(BOXES))
def test_ewald_independent_of_xi(name):
    x, box = config(name, n=25)
    ref = ewald_mobility_matrix(x, box)
    V = box.volume
    for f in (0.5, 2.0):
        other = ewald_mobility_matrix(x, box, xi=f * np.sqrt(np.pi) / V ** (1 / 3))
        # both sums are truncated below 1e-15 relative; 1e-10 leaves room for
        # round-off in ~10^5 summed terms of size <= O(10)
        assert np.max(np.abs(other - ref)) < 1e-10


@pytest.mark.parametrize("L", [4.0, 10.0, 30.0])
def test_hasimoto_single_sphere(L):
    M = fb.mobility_matrix(np.array([[0.3, 1.7, 2.9]]), L, method="ewald")
    expect = 1.0 - HASIMOTO / L + (4 * np.pi / 3) / L**3
    np.testing.assert_allclose(np.diag(M), expect, rtol=0, atol=1e-10)
    assert np.max(np.abs(M - np.diag(np.diag(M)))) < 1e-12   # isotropic


@pytest.mark.parametrize("tol", [1e-4, 1e-8])
def test_hasimoto_fast_path(tol):
    L = 10.0
    U = fb.apply_mobility(np.array([[5.0, 5.0, 5.0]]), L, np.array([[0.0, 0.0, -1.0]]),
                          tol=tol, method="fast")
    expect = 1.0 - HASIMOTO / L + (4 * np.pi / 3) / L**3
    assert abs(-U[0, 2] - expect) <= tol * expect


def test_large_box_gives_free_space_rpy():
    # two spheres 3 apart in a box of side L: the periodic tensor is the
    # free-space RPY tensor plus the uniform finite-size shift -2.837/L I
    # (the same as for the self term) up to O(r^2/L^3)
    x = np.array([[50.0, 50.0, 50.0], [52.0, 51.0, 52.0]])
    r = np.linalg.norm(x[1] - x[0])
    for L in (100.0, 200.0):
        Mp = fb.mobility_matrix(x, L, method="ewald")
        Mf = free_space_rpy_matrix(x)
        shift = Mp[0, 0] - 1.0
        dev = np.max(np.abs(Mp - Mf - shift * np.kron(np.ones((2, 2)), np.eye(3))))
        assert dev < 10 * r**2 / L**3
        assert abs(shift + HASIMOTO / L) < 5 / L**3


@pytest.mark.parametrize("name", list(BOXES))
def test_symmetric_positive_definite(name):
    x, box = config(name, n=30, seed=11)
    M = fb.mobility_matrix(x, box.lengths, method="ewald")
    assert np.max(np.abs(M - M.T)) < 1e-13
    ev = np.linalg.eigvalsh(0.5 * (M + M.T))
    assert ev.min() > 1e-3   # RPY is positive definite for non-overlapping spheres


@pytest.mark.mpi
@pytest.mark.parametrize("name", list(BOXES))
@pytest.mark.parametrize("tol", [1e-2, 1e-4, 1e-6, 1e-8])
def test_fast_matches_direct(name, tol):
    x, box = config(name, n=40, seed=5)
    rng = np.random.default_rng(7)
    M = ewald_mobility_matrix(x, box)
    for F in (rng.standard_normal(x.shape), np.tile([0.0, 0.0, -1.0], (x.shape[0], 1))):
        ref = (M @ F.reshape(-1)).reshape(-1, 3)
        U = fb.apply_mobility(x, box.lengths, F, tol=tol, method="fast", comm=PETSc.COMM_WORLD)
        # the requested tolerance is a relative 2-norm bound on the velocities
        assert rel_err(U, ref) <= tol


@pytest.mark.mpi
def test_same_result_on_one_and_all_ranks():
    x, box = config("thesis_cell", n=60, seed=9)
    F = np.random.default_rng(1).standard_normal(x.shape)
    U_all = fb.apply_mobility(x, box.lengths, F, tol=1e-6, method="fast", comm=PETSc.COMM_WORLD)
    U_one = fb.apply_mobility(x, box.lengths, F, tol=1e-6, method="fast", comm=PETSc.COMM_SELF)
    # same parameters, only the summation order differs between decompositions
    assert rel_err(U_all, U_one) < 1e-12
    # and every rank holds the same global result
    gathered = MPI.COMM_WORLD.allgather(U_all)
    assert all(np.array_equal(g, gathered[0]) for g in gathered)


@pytest.mark.mpi
def test_fast_dense_matrix_matches_direct():
    x, box = config("slab", n=12, seed=2)
    Mf = fb.mobility_matrix(x, box.lengths, method="fast", tol=1e-8, comm=PETSc.COMM_WORLD)
    Me = fb.mobility_matrix(x, box.lengths, method="ewald")
    assert np.linalg.norm(Mf - Me) / np.linalg.norm(Me) < 1e-8


def test_parameters_from_one_tolerance_and_by_hand():
    L = (34.0, 2.0, 100.0)
    x = fb.random_hard_spheres(50, L, seed=1)
    p4 = fb.far_field_parameters(x, L, tol=1e-4)
    p8 = fb.far_field_parameters(x, L, tol=1e-8)
    # tighter tolerance: longer cut-off or larger xi, finer grid, wider window
    assert p8.real_cutoff * p8.xi > p4.real_cutoff * p4.xi
    assert p8.support > p4.support
    assert all(g8 >= g4 for g8, g4 in zip(p8.grid, p4.grid))
    assert p4.grid[1] < p4.grid[2]       # grid per axis follows the box shape
    d = p4.to_dict()
    for key in ("xi", "real_cutoff", "grid", "support", "eta", "est_real", "est_recip", "est_window"):
        assert key in d
    # every knob can be forced; the result still meets the tolerance when the
    # forced values are sensible, and is reported as set by hand
    ph = fb.choose_parameters(L, 50, 1e-6, xi=0.5)
    assert ph.xi == 0.5 and "xi" in ph.by_hand
    F = np.random.default_rng(0).standard_normal(x.shape)
    ref = ewald_mobility_matrix(x, Box(L)) @ F.reshape(-1)
    from fluidbed_mpi.distribution import ParticleLayout
    from fluidbed_mpi.farfield.mobility import FarFieldMobility
    lay = ParticleLayout.from_positions(PETSc.COMM_SELF, x, L)
    op = FarFieldMobility(lay, x, Box(L), ph)
    try:
        assert rel_err(op.apply_global(F), ref) <= 1e-6
    finally:
        op.destroy()
    coarse = fb.choose_parameters(L, 50, 1e-6, xi=0.5, grid=(32, 4, 96), support=6,
                                  real_cutoff=3.0)
    assert coarse.grid == (32, 4, 96) and coarse.support == 6 and coarse.real_cutoff == 3.0
    assert set(coarse.by_hand) == {"xi", "grid", "support", "real_cutoff"}
    assert coarse.est_real > 1e-6          # the report shows the hand-set cut-off is too short
    # an inconsistent hand-set combination is refused with the reason (the
    # Gaussian window's width parameter eta must stay below 1) ...
    with pytest.raises(fb.InputError, match="eta"):
        fb.choose_parameters(L, 50, 1e-6, xi=0.5, grid=(8, 4, 16), support=4, window="gaussian")
    # ... the ES window has no such limit: a too coarse hand-set grid and
    # support are reported through the estimates, like a short cut-off
    es = fb.choose_parameters(L, 50, 1e-6, xi=0.5, grid=(8, 4, 16), support=4)
    assert es.window == "es" and es.est_window + es.est_recip > 1e-6


# -- bad input: clear errors naming the field, on every rank, no hang ---------------

@pytest.mark.mpi
@pytest.mark.parametrize("method", ["ewald", "fast"])
def test_bad_input(method):
    L = (10.0, 10.0, 10.0)
    good = np.array([[1.0, 1.0, 1.0], [5.0, 5.0, 5.0]])
    F = np.ones((2, 3))
    cases = [
        (np.array([[1.0, 1.0, 1.0], [2.5, 1.0, 1.0]]), L, F, "overlap"),
        (np.array([[1.0, 1.0, 1.0], [9.5, 1.0, 1.0]]), (10.0, 10.0, 10.0), F, "overlap"),  # via image
        (np.array([[1.0, 1.0, 1.0], [11.0, 5.0, 5.0]]), L, F, "outside the box"),
        (np.array([[1.0, 1.0, 1.0], [-0.1, 5.0, 5.0]]), L, F, "outside the box"),
        (np.array([[1.0, np.nan, 1.0], [5.0, 5.0, 5.0]]), L, F, "finite"),
        (good, (10.0, 1.5, 10.0), F, "box"),
        (good, (10.0, np.inf, 10.0), F, "box"),
        (good[:, :2], L, F, "shape"),
        (good, L, np.ones((3, 3)), "forces"),
        (good, L, np.array([[1.0, 0, 0], [np.nan, 0, 0]]), "forces"),
    ]
    for x, box, f, msg in cases:
        with pytest.raises(fb.InputError, match=msg):
            fb.apply_mobility(x, box, f, method=method, comm=PETSc.COMM_WORLD)
    with pytest.raises(fb.InputError, match="tol"):
        fb.apply_mobility(good, L, F, tol=-1.0, method=method)
    with pytest.raises(fb.InputError, match="method"):
        fb.apply_mobility(good, L, F, method="spectral")
    # still collective-safe after all those errors
    MPI.COMM_WORLD.Barrier()


def test_compiled_real_space_kernel_matches_numpy():
    from fluidbed_mpi.farfield.parameters import real_space_FG
    from fluidbed_mpi.farfield.real import real_space_FG_pairs
    d = np.linspace(2.0, 15.0, 301)
    for xi in (0.2, 0.5, 1.3):
        F1, G1 = real_space_FG(d, xi)
        F2, G2 = real_space_FG_pairs(d, xi)
        np.testing.assert_allclose(F2, F1, rtol=1e-12, atol=1e-300)
        np.testing.assert_allclose(G2, G1, rtol=1e-12, atol=1e-300)


@pytest.mark.parametrize("tol", [1e-3, 1e-4, 1e-6])
def test_fast_matches_direct_dense_small_box(tol):
    # regression: phi 0.3 in a small cube (N = 60, grid ~15^3), where the
    # window error once came out at 1.06 tol; several configurations
    N = 60
    L = (N * 4 * np.pi / 3 / 0.3) ** (1 / 3)
    F = np.random.default_rng(3).standard_normal((N, 3))
    for seed in (2, 14):
        x = fb.random_hard_spheres(N, L, seed=seed)
        ref = (ewald_mobility_matrix(x, Box((L, L, L))) @ F.reshape(-1)).reshape(-1, 3)
        U = fb.apply_mobility(x, L, F, tol=tol, method="fast")
        assert rel_err(U, ref) <= tol


# -- spreading windows: ES (default) and Gaussian ------------------------------------

def _fast_apply(x, L, F, params, comm):
    from fluidbed_mpi.distribution import ParticleLayout
    from fluidbed_mpi.farfield.mobility import FarFieldMobility
    lay = ParticleLayout.from_positions(comm, x, L)
    op = FarFieldMobility(lay, x, Box(L), params)
    try:
        return op.apply_global(F)
    finally:
        op.destroy()


def test_es_fourier_transform_against_adaptive_quadrature():
    from scipy.integrate import quad
    from fluidbed_mpi.farfield.windows import es_fourier, es_kernel
    for w, beta in [(0.5, 6.0), (3.5, 16.0), (7.0, 30.0)]:
        k = np.array([0.0, 0.3, 1.0 / w, 2.5 / w, 8.0 / w, 40.0 / w])
        got = es_fourier(k, w, beta)
        # independent: adaptive quadrature of the kernel itself in x (not the
        # theta-substituted form the implementation uses)
        ref = [2 * quad(lambda s: es_kernel(s / w, beta) * np.cos(kk * s), 0.0, w,
                        limit=400, epsabs=1e-14, epsrel=1e-13)[0] for kk in k]
        # quad resolves the square-root edge (where the kernel is exp(-beta))
        # to ~1e-13 of psi_hat(0); 1e-10 leaves room for both rules' round-off
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-10 * got[0])


def test_es_fourier_transform_large_beta_asymptotics():
    from fluidbed_mpi.farfield.windows import es_fourier
    # Laplace's method: exp(beta (sqrt(1 - z^2) - 1)) ~ exp(-beta z^2/2) (1 - beta z^4/8 ...),
    # so psi_hat(0) / (w sqrt(2 pi / beta)) = 1 - 3/(8 beta) - (15/128)/beta^2 + O(beta^-3);
    # the bound 1/beta^3 covers the next term (the remainder measured at beta = 20 is -0.0055/beta^2 ~ -0.11/beta^3)
    for beta in (20.0, 50.0, 200.0):
        r = es_fourier(np.zeros(1), 2.0, beta)[0] / (2.0 * np.sqrt(2 * np.pi / beta))
        assert abs(r - (1 - 3 / (8 * beta) - 15 / 128 / beta**2)) < 1.0 / beta**3


def test_window_is_a_reported_knob():
    L = (34.0, 2.0, 100.0)
    es = fb.choose_parameters(L, 50, 1e-6)
    ga = fb.choose_parameters(L, 50, 1e-6, window="gaussian")
    assert es.window == "es" and ga.window == "gaussian"
    assert "window=es" in es.describe() and "window=gaussian" in ga.describe()
    assert es.to_dict()["window"] == "es" and ga.to_dict()["window"] == "gaussian"
    assert es.beta > 0 and es.upsampling > 1 and ga.beta == 0.0
    # ES: P points on every axis (tensor product); the Gaussian widens finer axes
    assert es.support_axes == (es.support,) * 3
    with pytest.raises(fb.InputError, match="window"):
        fb.choose_parameters(L, 50, 1e-6, window="bspline")
    # a hand-set ES support is kept; sigma and grid are still chosen for tol
    p = fb.choose_parameters(L, 50, 1e-6, support=12)
    assert p.support == 12 and "support" in p.by_hand and p.est_window <= 1e-6 / 5


@pytest.mark.mpi
@pytest.mark.parametrize("window", ["es", "gaussian"])
@pytest.mark.parametrize("name", ["cube", "thesis_cell"])
@pytest.mark.parametrize("tol", [1e-2, 1e-4, 1e-6, 1e-8])
def test_fast_matches_direct_both_windows(window, name, tol):
    x, box = config(name, n=40, seed=8)
    rng = np.random.default_rng(4)
    M = ewald_mobility_matrix(x, box)
    params = fb.choose_parameters(box.lengths, x.shape[0], tol, window=window)
    assert params.window == window
    for F in (rng.standard_normal(x.shape), np.tile([0.0, 0.0, -1.0], (x.shape[0], 1))):
        ref = (M @ F.reshape(-1)).reshape(-1, 3)
        U = _fast_apply(x, box.lengths, F, params, PETSc.COMM_WORLD)
        # the requested tolerance is a relative 2-norm bound on the velocities
        assert rel_err(U, ref) <= tol


@pytest.mark.mpi
@pytest.mark.parametrize("window", ["es", "gaussian"])
def test_both_windows_same_result_on_one_and_all_ranks(window):
    x, box = config("thesis_cell", n=60, seed=9)
    F = np.random.default_rng(1).standard_normal(x.shape)
    params = fb.choose_parameters(box.lengths, x.shape[0], 1e-6, window=window)
    U_all = _fast_apply(x, box.lengths, F, params, PETSc.COMM_WORLD)
    U_one = _fast_apply(x, box.lengths, F, params, PETSc.COMM_SELF)
    # same parameters; only the summation order (ghost folding, FFT plan) differs
    assert rel_err(U_all, U_one) < 1e-12


@pytest.mark.parametrize("window", ["es", "gaussian"])
def test_both_windows_small_dense_box(window):
    # the phi 0.3, N = 60 cube (grid ~15^3) where the Gaussian calibration once
    # missed by 6 %: both windows' estimates must hold there too
    N = 60
    L = (N * 4 * np.pi / 3 / 0.3) ** (1 / 3)
    F = np.random.default_rng(3).standard_normal((N, 3))
    for tol in (1e-3, 1e-5, 1e-7):
        params = fb.choose_parameters((L, L, L), N, tol, window=window)
        for seed in (2, 14):
            x = fb.random_hard_spheres(N, L, seed=seed)
            ref = (ewald_mobility_matrix(x, Box((L, L, L))) @ F.reshape(-1)).reshape(-1, 3)
            U = _fast_apply(x, (L, L, L), F, params, PETSc.COMM_SELF)
            assert rel_err(U, ref) <= tol


@pytest.mark.mpi
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("kind", ["auto", "pencil"])
def test_distributed_fft_matches_numpy(kind, dtype):
    from fluidbed_mpi.farfield.fft import PencilFFT, make_fft
    mpi = MPI.COMM_WORLD
    M = (7, 5, 6)           # odd sizes: uneven slabs on 2 ranks
    data = np.random.default_rng(0).standard_normal((3,) + M)
    fft = make_fft(mpi, M, dtype) if kind == "auto" else PencilFFT(mpi, M, dtype)
    assert all(r.dtype == dtype for r in fft.real)
    try:
        x0, x1 = fft.real_planes
        for c in range(3):
            fft.real[c][...] = data[c, x0:x1]
        fft.forward()
        ref = np.fft.rfftn(data, axes=(1, 2, 3))
        err_f = max(np.max(np.abs(fft.spec[c] - ref[c][fft.spec_slices])) for c in range(3))
        fft.backward()
        err_b = max(np.max(np.abs(fft.real[c] - data[c, x0:x1])) for c in range(3))
    finally:
        fft.destroy()
    # O(1) data, 210 points: round-off of a few 1e-15 per value in double, a few 1e-7 in
    # single (epsilon 6e-8)
    bound = 1e-12 if dtype == np.float64 else 1e-5
    assert mpi.allreduce(err_f, op=MPI.MAX) < bound
    assert mpi.allreduce(err_b, op=MPI.MAX) < bound


@pytest.mark.mpi
def test_single_precision_reciprocal_operator():
    # the "auto" precision: float32 grids and FFTs from SINGLE_PRECISION_MIN_TOL on, float64
    # below; single precision adds only float32 round-off (measured 1.6e-7 relative at N = 1e5),
    # so it still meets tol against the direct Ewald sum, on 1 or 2 ranks
    import dataclasses
    from fluidbed_mpi.farfield.parameters import SINGLE_PRECISION_MIN_TOL
    x, box = config("cube", n=40, seed=5)
    L = box.lengths
    F = np.random.default_rng(8).standard_normal((40, 3))
    ref = (ewald_mobility_matrix(x, box) @ F.reshape(-1)).reshape(-1, 3)
    assert fb.choose_parameters(L, 40, 1e-6).precision == "double"
    assert fb.choose_parameters(L, 40, 1e-6, precision="single").precision == "single"
    with pytest.raises(fb.InputError, match="precision"):
        fb.choose_parameters(L, 40, 1e-4, precision="half")
    for tol in (SINGLE_PRECISION_MIN_TOL, 1e-3):
        p = fb.choose_parameters(L, 40, tol)
        assert p.precision == "single"
        U1 = _fast_apply(x, L, F, p, PETSc.COMM_WORLD)
        U2 = _fast_apply(x, L, F, dataclasses.replace(p, precision="double"), PETSc.COMM_WORLD)
        assert rel_err(U1, ref) <= tol
        assert 0 < rel_err(U1, U2) <= 2e-6


@pytest.mark.mpi
def test_real_space_assembly_in_chunks_matches_one_chunk(monkeypatch):
    from fluidbed_mpi.farfield import real
    from fluidbed_mpi.distribution import ParticleLayout
    x, box = config("slab", n=40, seed=4)
    params = fb.choose_parameters(box.lengths, 40, 1e-6)
    lay = ParticleLayout.from_positions(PETSc.COMM_WORLD, x, box.lengths)
    A = real.assemble_real_space(lay, x, box, params)
    monkeypatch.setattr(real, "CHUNK_PAIRS", 7)       # many chunks, some of one row
    B = real.assemble_real_space(lay, x, box, params)
    try:
        v = lay.create_vec()
        v.setArray(np.random.default_rng(0).standard_normal(3 * lay.n_local))
        ya, yb = lay.create_vec(), lay.create_vec()
        A.mult(v, ya)
        B.mult(v, yb)
        # same blocks, same order of summation within each block: identical
        assert MPI.COMM_WORLD.allreduce(float(np.max(np.abs(ya.getArray() - yb.getArray()))
                                              if lay.n_local else 0.0), op=MPI.MAX) == 0.0
        assert A.getInfo()["nz_used"] == B.getInfo()["nz_used"]
        for w in (v, ya, yb):
            w.destroy()
    finally:
        A.destroy()
        B.destroy()


@pytest.mark.mpi
def test_fast_path_with_a_rank_owning_no_sphere():
    # one sphere on all ranks: the others own nothing (regression: a collective
    # preallocation with empty per-row arrays once left the owner waiting)
    L = 12.0
    U = fb.apply_mobility(np.array([[3.0, 4.0, 5.0]]), L, np.array([[0.0, 0.0, -1.0]]),
                          tol=1e-6, method="fast", comm=PETSc.COMM_WORLD)
    expect = 1.0 - HASIMOTO / L + (4 * np.pi / 3) / L**3
    assert abs(-U[0, 2] - expect) <= 1e-6 * expect
