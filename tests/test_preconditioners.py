"""Preconditioners of the terminal-velocity solve: the long-wave correction (Fourier-mode coarse
space, solver/long_wave.py) and the two-level (inner-outer) preconditioner.

Neither may change the answer: every solve is compared with the dense direct oracle.  The
correction's pieces are checked against independent dense formulas."""
import numpy as np
import pytest
from mpi4py import MPI
from petsc4py import PETSc

import fluidbed_mpi as fb
from fluidbed_mpi.errors import InputError
from fluidbed_mpi.geometry import Box
from fluidbed_mpi.solver.long_wave import (apply_to_columns, long_wave_modes,
                                                   long_wave_vectors, transposed_product)
from fluidbed_mpi.solver.terminal import TerminalVelocitySolver, terminal_velocity

from conftest import rel_err


class options:
    """Set PETSc options for the duration of a with-block."""

    def __init__(self, **kw):
        self.kw = kw

    def __enter__(self):
        o = PETSc.Options()
        for k, v in self.kw.items():
            o[k] = v

    def __exit__(self, *exc):
        o = PETSc.Options()
        for k in self.kw:
            o.delValue(k)


def _dense(mat_mult, n):
    """Dense matrix of a linear map on R^n given by mat_mult(x Vec, y Vec) (test use only)."""
    x = PETSc.Vec().createSeq(n)
    y = PETSc.Vec().createSeq(n)
    D = np.empty((n, n))
    for j in range(n):
        x.set(0.0)
        x.setValue(j, 1.0)
        x.assemble()
        mat_mult(x, y)
        D[:, j] = y.getArray()
    x.destroy()
    y.destroy()
    return D


def _suspension(n, phi, seed):
    """n random hard spheres at volume fraction phi in a periodic cube: (x (n, 3), L)."""
    L = (n * 4 * np.pi / 3 / phi) ** (1 / 3)
    return fb.random_hard_spheres(n, L, seed=seed), L


def test_long_wave_vectors_count_and_cut():
    # cube, n2 = 4: |n|^2 = 1, 2, 3, 4 have 6, 12, 8, 6 lattice vectors; one of each +-pair
    k = long_wave_vectors((30.0, 30.0, 30.0), 4)
    assert k.shape == (16, 3)
    n = np.rint(k * 30.0 / (2 * np.pi)).astype(int)
    assert sorted((n ** 2).sum(1).tolist()) == [1] * 3 + [2] * 6 + [3] * 4 + [4] * 3
    assert not any((-v == n).all(1).any() for v in n)          # never both k and -k
    # the thesis cell (34, 2, 100): only the two longest waves along z
    kt = long_wave_vectors((34.0, 2.0, 100.0), 4)
    assert np.allclose(kt, [[0, 0, 2 * np.pi / 100], [0, 0, 4 * np.pi / 100]])


def test_long_wave_modes_are_the_low_k_part_of_the_rpy_sum():
    # Q S Q^T must equal (1/V) sum over 0 < |k| <= k_cut (both signs) of
    # (6 pi / k^2) (I - k k / k^2) (sin k / k)^2 exp(i k.(x_p - x_q)), written here with
    # complex exponentials, independently of the real cos/sin basis of the module
    rng = np.random.default_rng(3)
    L = np.array([20.0, 24.0, 28.0])
    x = rng.uniform(0, 1, (7, 3)) * L
    Q, s = long_wave_modes(x, L, 4)
    got = Q @ np.diag(s) @ Q.T
    kh = long_wave_vectors(L, 4)
    ks = np.vstack([kh, -kh])
    M = np.zeros((21, 21), complex)
    for k in ks:
        kk = k @ k
        G = 6 * np.pi / kk * (np.eye(3) - np.outer(k, k) / kk) * (np.sin(np.sqrt(kk)) / np.sqrt(kk)) ** 2
        ph = np.exp(1j * (x @ k))
        M += np.kron(np.outer(ph, ph.conj()), G) / L.prod()
    assert np.abs(M.imag).max() < 1e-14
    assert np.allclose(got, M.real, rtol=0, atol=1e-14 * np.abs(M.real).max() * 100)
    assert Q.shape == (21, 4 * kh.shape[0])


@pytest.mark.parametrize("order", ["C", "F"])
@pytest.mark.parametrize("n", [0, 3, 4, 64, 1001])
def test_transposed_product_equals_numpy(n, order):
    # the compiled W^T Z of the correction's set-up, against numpy (rows not a multiple of 4
    # nor of the kernel's row block; row- and column-major inputs, as the set-up passes)
    rng = np.random.default_rng(n)
    W, Z = rng.normal(size=(n, 7)), rng.normal(size=(n, 5))
    got = transposed_product(np.asarray(W, order=order), np.asarray(Z, order=order))
    assert got.shape == (7, 5)
    assert np.allclose(got, W.T @ Z, rtol=0, atol=1e-12 * max(1, n))


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("m", [0, 3, 8, 7])
def test_mode_products_equal_numpy(m, dtype):
    # the correction's compiled thin products (four modes per pass, blocks of VECTOR_BLOCK
    # entries; here neither m nor n a multiple), summed in float64 whatever the storage
    from fluidbed_mpi.solver.long_wave import VECTOR_BLOCK, modes_dot, subtract_modes
    n = 2 * VECTOR_BLOCK + 37
    rng = np.random.default_rng(m)
    WT = rng.normal(size=(m, n)).astype(dtype)
    y = rng.normal(size=n)
    c = rng.normal(size=m)
    ref_t = WT.astype(float) @ y
    assert np.allclose(modes_dot(WT, y), ref_t, rtol=0, atol=1e-12 * n)
    z = y.copy()
    subtract_modes(WT, c, z)
    assert np.allclose(z, y - WT.astype(float).T @ c, rtol=0, atol=1e-12 * max(m, 1))


def test_long_wave_correction_is_the_woodbury_inverse():
    # one rank, ASM with one subdomain and an exact LU: K^-1 is exact, so the corrected
    # preconditioner must equal (K + Q S Q^T B)^-1 to round-off (B = R_lub P_m - P_f)
    n = 30
    x, L = _suspension(n, 0.3, 5)
    fixed = np.zeros(n, bool)
    fixed[::6] = True
    with options(fb_pc_long_wave_modes=4, fb_sub_pc_type="lu"):
        s = TerminalVelocitySolver(PETSc.COMM_SELF, x, Box((L,) * 3), fixed, tol=1e-6,
                                   preconditioner="near_field")
        s.long_wave.storage = np.dtype(np.float64)      # exact algebra first
        s.long_wave.setUp()          # the ASM sub-solvers read their options here
    try:
        lw = s.long_wave
        assert lw is not None and lw.n_modes == 64
        K = _dense(s.pcmat.mult, 3 * n)
        B = _dense(s.mobility.b_mult, 3 * n)
        K2 = K + lw.Q @ np.diag(lw.s) @ lw.Q.T @ B
        r = np.random.default_rng(1).normal(size=3 * n)
        rv = PETSc.Vec().createSeq(3 * n)
        yv = rv.duplicate()
        rv.getArray()[:] = r
        lw.apply(None, rv, yv)
        exact = np.linalg.solve(K2, r)
        assert rel_err(yv.getArray(), exact) < 1e-10
        # the default float32 storage of Z and W: their rounding (6e-8 relative) only, the
        # correction being a part of the apply (measured 2.0e-7 here)
        lw.ZT = None
        lw.storage = np.dtype(np.float32)
        lw.setUp()
        assert lw.ZT.dtype == np.float32 and lw.WT.dtype == np.float32
        lw.apply(None, rv, yv)
        assert 0 < rel_err(yv.getArray(), exact) < 1e-6
        rv.destroy()
        yv.destroy()
    finally:
        s.destroy()


@pytest.mark.mpi
def test_modes_times_lubrication_rows_equals_the_column_products():
    # B^T Q from R_lub's kept block rows and the analytic modes at the partner spheres (no
    # communication), against one B^T product per column through PETSc, with fixed spheres
    # and a thin box (a sphere's partners include periodic images of itself and of ghosts)
    n = 200
    L = np.array([12.0, 9.0, 30.0])
    x = fb.random_hard_spheres(n, tuple(L), seed=7)
    fixed = np.zeros(n, bool)
    fixed[::9] = True
    with options(fb_pc_long_wave_modes=4):
        s = TerminalVelocitySolver(PETSc.COMM_WORLD, x, Box(tuple(L)), fixed, tol=1e-4,
                                   preconditioner="near_field", lub_cutoff=5.0)
    try:
        lw = s.long_wave
        assert lw is not None and s._rlub_rows is not None
        u, v = s.layout.create_vec(), s.layout.create_vec()
        ref = apply_to_columns(s.mobility.bt_mult, lw.Q, u, v)
        got = s._bt_modes(lw.Q)
        assert s._rlub_rows is None                      # the rows are dropped once used
        assert got.shape == ref.shape == lw.Q.shape
        scale = MPI.COMM_WORLD.allreduce(float(np.abs(ref).max()) if ref.size else 0.0, op=MPI.MAX)
        err = MPI.COMM_WORLD.allreduce(float(np.abs(got - ref).max()) if ref.size else 0.0, op=MPI.MAX)
        assert scale > 1.0 and err <= 1e-12 * scale      # the same sums in another order
        u.destroy()
        v.destroy()
    finally:
        s.destroy()


def test_long_wave_correction_fixes_the_long_waves():
    # on the longest transverse wave q, M_inf acts ~ 6 pi n / k^2 ~ 20 times more strongly
    # than on a single sphere (phi 0.3, L = 24): A K^-1 q is far from q, A K_2^-1 q close to it
    n = 1000
    x, L = _suspension(n, 0.3, 2)
    box = Box((L,) * 3)
    res = {}
    for n2 in (0, 4):
        with options(fb_pc_long_wave_modes=n2):
            s = TerminalVelocitySolver(PETSc.COMM_SELF, x, box, None, tol=1e-4,
                                       preconditioner="near_field")
        try:
            pc = s.ksp.getPC()
            s.ksp.setUp()
            q = s.layout.create_vec()
            k = 2 * np.pi / L
            q.getArray()[:] = np.outer(np.cos(k * x[s.layout.owned, 2]), [1.0, 0.0, 0.0]).reshape(-1)
            y, z = q.duplicate(), q.duplicate()
            pc.apply(q, y)
            s.op.mult(y, z)
            z.axpy(-1.0, q)
            res[n2] = z.norm() / q.norm()
            for v in (q, y, z):
                v.destroy()
        finally:
            s.destroy()
    # measured 12.4 without and 0.135 with the correction (what is left is the part of
    # M_inf on this wave that the single-wave multiplier does not describe: the random
    # positions); thresholds at a quarter of the first and 1.5x the second
    assert res[0] > 3.0
    assert res[4] < 0.2


@pytest.mark.mpi
@pytest.mark.parametrize("with_fixed", [False, True])
@pytest.mark.parametrize("two_level", [False, True])
def test_new_preconditioners_do_not_change_the_answer(with_fixed, two_level):
    n = 60
    x, L = _suspension(n, 0.35, 9)
    fixed = None
    if with_fixed:
        fixed = np.zeros(n, bool)
        fixed[::8] = True
    u = (0.0, 0.0, 0.4)
    Vd, infd = terminal_velocity(x, L, fixed=fixed, u_inf=u, method="direct", return_info=True)
    with options(fb_pc_long_wave_modes=4, fb_two_level=int(two_level)):
        V, info = terminal_velocity(x, L, fixed=fixed, u_inf=u, method="fast", tol=1e-6,
                                    return_info=True, comm=PETSc.COMM_WORLD)
    assert info["reason"].startswith("CONVERGED")
    assert info["preconditioner"] == ("two_level" if two_level else "near_field")
    assert info["long_wave_columns"] == 64
    assert (info["inner_iterations"] > 0) == two_level
    assert rel_err(V, Vd) <= 1e-6
    if with_fixed:
        assert rel_err(info["fixed_forces"], infd["fixed_forces"]) <= 1e-6
    g = MPI.COMM_WORLD.allgather(V)
    assert all(np.array_equal(v, g[0]) for v in g)


@pytest.mark.mpi
def test_two_level_inner_operator_with_k_lubrication_keeps_the_answer():
    """lub_cutoff 6 > pc_lub_cutoff 4: the two-level inner operator A_c takes K's R_lub (to 4 a)
    by default, the full R_lub with -fb_inner_rlub_full.  A_c only preconditions, so both give
    the dense answer to the tolerance, and each other's to twice it."""
    n = 60
    x, L = _suspension(n, 0.35, 9)
    fixed = np.zeros(n, bool)
    fixed[::8] = True
    u = (0.0, 0.0, 0.4)
    Vd = terminal_velocity(x, L, fixed=fixed, u_inf=u, method="direct", lub_cutoff=6.0)
    out = {}
    for full in (0, 1):
        with options(fb_two_level=1, fb_inner_rlub_full=full):
            V, info = terminal_velocity(x, L, fixed=fixed, u_inf=u, method="fast", tol=1e-6,
                                        lub_cutoff=6.0, return_info=True, comm=PETSc.COMM_WORLD)
        assert info["reason"].startswith("CONVERGED")
        assert info["preconditioner"] == "two_level" and info["inner_iterations"] > 0
        assert info["inner_lub_cutoff"] == (6.0 if full else 4.0)
        assert rel_err(V, Vd) <= 1e-6
        out[full] = V
    assert rel_err(out[0], out[1]) <= 2e-6


@pytest.mark.mpi
def test_two_level_same_on_one_and_all_ranks():
    n = 80
    x, L = _suspension(n, 0.3, 12)
    with options(fb_pc_long_wave_modes=4, fb_two_level=1):
        a = terminal_velocity(x, L, tol=1e-7, method="fast", comm=PETSc.COMM_WORLD)
        b = terminal_velocity(x, L, tol=1e-7, method="fast", comm=PETSc.COMM_SELF)
    assert rel_err(a, b) < 1e-7


def test_auto_choice_at_large_n():
    # the policy of "auto" at the sizes a test cannot afford to build: the choice function
    # alone (a 1e5-sphere solver takes ~30 s)
    from fluidbed_mpi.solver import SolverSettings
    from fluidbed_mpi.solver.terminal import (LONG_WAVE_MIN_N, LONG_WAVE_MODES, TWO_LEVEL_MIN_N,
                                               choose_preconditioner, derived_tolerances)
    box = Box((100.0,) * 3)
    far_tol, _ = derived_tolerances(1e-4)

    def choose(n, **kw):
        return choose_preconditioner(SolverSettings(tol=1e-4, **kw), n, box, far_tol=far_tol,
                                     lubrication=True)

    for n, two_level, lw in [(TWO_LEVEL_MIN_N - 1, False, 0.0), (TWO_LEVEL_MIN_N, True, 0.0),
                             (LONG_WAVE_MIN_N - 1, True, 0.0),
                             (LONG_WAVE_MIN_N, True, float(LONG_WAVE_MODES))]:
        on, _, n2, inner_params = choose(n)
        assert (on, n2) == (two_level, lw), n
        if two_level:                    # the rough inner far field runs in single precision
            assert inner_params.precision == "single"
    with options(fb_two_level=0):      # K alone keeps the correction at large N
        on, _, n2, _ = choose(LONG_WAVE_MIN_N)
        assert (on, n2) == (False, float(LONG_WAVE_MODES))
    # a precision set by hand reaches the inner far field too
    assert choose(LONG_WAVE_MIN_N, ewald_overrides={"precision": "double"})[3].precision == "double"


def test_auto_choice_and_bad_values():
    x = fb.random_hard_spheres(40, 12.0, seed=1)
    box = Box((12.0,) * 3)
    s = TerminalVelocitySolver(PETSc.COMM_SELF, x, box, None, tol=1e-4)
    try:   # small N: the near-field preconditioner alone
        assert not s.two_level and s.long_wave_modes == 0
    finally:
        s.destroy()
    # a loose tol: the inner far field would be no cheaper than the outer one
    s = TerminalVelocitySolver(PETSc.COMM_SELF, x, box, None, tol=0.1, preconditioner="auto")
    try:
        assert not s.two_level
    finally:
        s.destroy()
    with pytest.raises(InputError, match="preconditioner"):
        TerminalVelocitySolver(PETSc.COMM_SELF, x, box, None, preconditioner="multigrid")
    with options(fb_inner_far_tol=0.7):
        with pytest.raises(InputError, match="inner_far_tol"):
            TerminalVelocitySolver(PETSc.COMM_SELF, x, box, None, preconditioner="two_level")
    with options(fb_pc_long_wave_modes=-1):
        with pytest.raises(InputError, match="long_wave_modes"):
            TerminalVelocitySolver(PETSc.COMM_SELF, x, box, None)
    with pytest.raises(InputError, match="two_level"):
        TerminalVelocitySolver(PETSc.COMM_SELF, x, box, None, lubrication=False,
                               preconditioner="two_level")


@pytest.mark.mpi
def test_two_level_inner_solve_stopping_at_its_limit_is_accepted():
    # the inner solve is only a preconditioner: stopping at -fb_inner_ksp_max_it is allowed (the
    # outer FGMRES still meets its own tolerance); this path once raised AttributeError
    # (petsc4py has DIVERGED_MAX_IT, not DIVERGED_ITS)
    n = 60
    x, L = _suspension(n, 0.3, 21)
    Vd = terminal_velocity(x, L, method="direct")
    with options(fb_two_level=1, fb_inner_ksp_max_it=2):
        V, info = terminal_velocity(x, L, tol=1e-6, method="fast", comm=PETSc.COMM_WORLD,
                                    return_info=True)
    assert info["preconditioner"] == "two_level" and info["reason"].startswith("CONVERGED")
    # every inner solve stopped at 2 iterations: 2 per outer iteration
    assert info["inner_iterations"] == 2 * info["iterations"]
    assert rel_err(V, Vd) < 1e-6


@pytest.mark.mpi
def test_two_level_with_an_initial_guess():
    # the time-stepping path: solve again from a perturbed previous solution (the correction
    # solve A d = b - A z0 runs through the same two-level preconditioner)
    n = 60
    x, L = _suspension(n, 0.3, 21)
    fixed = np.zeros(n, bool)
    fixed[::9] = True
    Fm = np.tile([0.0, 0.0, -1.0], (int((~fixed).sum()), 1))
    u = np.array([0.0, 0.0, 0.3])
    Vd, _ = terminal_velocity(x, L, fixed=fixed, u_inf=u, method="direct", return_info=True)
    with options(fb_pc_long_wave_modes=4, fb_two_level=1):
        s = TerminalVelocitySolver(PETSc.COMM_WORLD, x, Box((L,) * 3), fixed, tol=1e-6)
        try:
            V0, info0 = s.solve(Fm, u)
            guess = info0["solution"] * (1 + 1e-3 * np.random.default_rng(0).normal(size=(n, 3)))
            V1, info1 = s.solve(Fm, u, guess=guess)
        finally:
            s.destroy()
    assert info1["preconditioner"] == "two_level"
    assert info1["iterations"] < info0["iterations"] or info1["iterations"] <= 2
    assert rel_err(V0, Vd) <= 1e-6 and rel_err(V1, Vd) <= 1e-6


@pytest.mark.mpi
def test_simulation_with_the_large_n_preconditioners():
    # a dynamics run forced onto the two-level preconditioner with the long-wave correction
    # follows the default run to the solver tolerance (tol 1e-8), and its one solver keeps the
    # cheap far field's FFT plans from step to step
    from test_dynamics import SMALL_CELL, make_scene
    from fluidbed_mpi.dynamics.simulation import Simulation
    scene = make_scene(**SMALL_CELL, accuracy={"tol": 1e-8, "solver_tol": 1e-9})
    ref = Simulation(scene, comm=PETSc.COMM_WORLD).run(4)
    with options(fb_two_level=1, fb_pc_long_wave_modes=4):
        # an mpi4py communicator, as the drivers pass it (the correction once failed on one)
        sim = Simulation(scene, comm=MPI.COMM_WORLD)
        sim.run(1)
        first = sim._solver.far_inner.recip
        s = sim.run(3)
        assert first is not None and sim._solver.far_inner.recip is first
        assert sim._solver.updates >= 3
    assert np.abs(s.positions - ref.positions).max() < 1e-6
    assert np.abs(s.U - ref.U).max() < 1e-6


@pytest.mark.mpi
@pytest.mark.parametrize("tol", [0.2, 0.5])
def test_rough_far_field_of_the_inner_operator_meets_its_tolerance(tol):
    # the inner operator's far field is chosen for tol up to 0.5 (farfield.parameters.MAX_TOL);
    # against the dense Ewald sum its relative error must still be below tol (measured at
    # N = 1e4: 1.4e-2 at 0.2, 3.7e-2 at 0.5; here N = 300, phi 0.3, random forces)
    from fluidbed_mpi.distribution import ParticleLayout
    from fluidbed_mpi.farfield.parameters import choose_parameters
    from fluidbed_mpi.farfield.mobility import FarFieldMobility
    from fluidbed_mpi.farfield.direct import ewald_mobility_matrix
    n = 300
    x, L = _suspension(n, 0.3, 4)
    box = Box((L,) * 3)
    F = np.random.default_rng(2).normal(size=(n, 3))
    ref = (ewald_mobility_matrix(x, box) @ F.reshape(-1)).reshape(n, 3)
    lay = ParticleLayout.from_positions(PETSc.COMM_WORLD, x, box.L)
    p = choose_parameters(box.L, n, tol)
    far = FarFieldMobility(lay, x, box, p)
    try:
        got = far.apply_global(F)
    finally:
        far.destroy()
    assert rel_err(got, ref) < tol
    # and the looser tolerance buys a cheaper operator than the public limit 0.1 does
    p1 = choose_parameters(box.L, n, 0.1)
    cost = lambda q: np.prod(q.grid) * q.support ** 3
    assert cost(p) <= cost(p1) and (cost(p) < cost(p1) or p.real_cutoff < p1.real_cutoff)
