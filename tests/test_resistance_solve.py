"""Terminal-velocity solve: fast (Krylov) path against the dense direct oracle,
exact two-sphere mobility, the thesis cell geometry, and extreme configurations."""
import numpy as np
import pytest
from mpi4py import MPI
from petsc4py import PETSc

import fluidbed_mpi as fb
from fluidbed_mpi.nearfield.two_sphere import two_sphere_mobility
from fluidbed_mpi.geometry import Box
from fluidbed_mpi.solver.terminal import TerminalVelocitySolver, terminal_velocity

from conftest import rel_err


def config_with_close_pair(n, L, seed, gap):
    """Random spheres with sphere 1 moved to a surface gap `gap` from sphere 0."""
    x = fb.random_hard_spheres(n, L, seed=seed, min_gap=0.5)
    L = np.asarray(L, float)
    e = np.array([0.6, 0.0, 0.8])
    x[1] = np.mod(x[0] + (2.0 + gap) * e, L)
    d = x[2:] - x[1]
    d -= L * np.round(d / L)
    keep = np.concatenate([[True, True], np.sqrt((d * d).sum(1)) >= 2.0])
    return x[keep]


@pytest.mark.mpi
@pytest.mark.parametrize("phi", [0.1, 0.3, 0.5])
@pytest.mark.parametrize("with_fixed", [False, True])
def test_fast_equals_direct(phi, with_fixed):
    n = 40
    L = (n * 4 * np.pi / 3 / phi) ** (1 / 3)
    x = fb.random_hard_spheres(n, L, seed=int(phi * 100))
    fixed = None
    if with_fixed:
        fixed = np.zeros(n, bool)
        fixed[::7] = True
    tol = 1e-6
    for u in ((0.0, 0.0, 0.0), (0.0, 0.0, 0.4)):
        Vd, infd = terminal_velocity(x, L, fixed=fixed, u_inf=u, method="direct", return_info=True)
        Vf, inf = terminal_velocity(x, L, fixed=fixed, u_inf=u, method="fast", tol=tol,
                                    return_info=True, comm=PETSc.COMM_WORLD)
        assert rel_err(Vf, Vd) <= tol
        assert inf["iterations"] > 0 and inf["reason"].startswith("CONVERGED")
        if with_fixed:
            assert rel_err(inf["fixed_forces"], infd["fixed_forces"]) <= tol


@pytest.mark.mpi
@pytest.mark.parametrize("hydro,lub", [("full", False), ("farfield", False), ("stokes_drag", False)])
def test_hydrodynamics_levels_with_fixed_spheres(hydro, lub):
    # every hydrodynamics level of a scene, with fixed spheres and inflow: fast == direct
    n = 30
    L = 11.0
    x = fb.random_hard_spheres(n, L, seed=12)
    fixed = np.zeros(n, bool)
    fixed[::5] = True
    kw = dict(fixed=fixed, u_inf=(0.0, 0.0, 0.3), lubrication=lub, hydrodynamics=hydro)
    Vd, infd = terminal_velocity(x, L, method="direct", return_info=True, **kw)
    Vf, inf = terminal_velocity(x, L, method="fast", tol=1e-6, return_info=True,
                                comm=PETSc.COMM_WORLD, **kw)
    assert rel_err(Vf, Vd) <= 1e-6
    assert rel_err(inf["fixed_forces"], infd["fixed_forces"]) <= 1e-6
    if hydro == "stokes_drag":
        np.testing.assert_allclose(Vf, np.tile([0.0, 0.0, -0.7], (int((~fixed).sum()), 1)))


@pytest.mark.parametrize("gap", [1e-4, 1e-3, 1e-2, 0.1, 1.0, 4.0])
@pytest.mark.parametrize("direction", ["along", "across", "oblique"])
def test_two_spheres_reproduce_exact_mobility(gap, direction):
    # SD is exact for a pair by construction (R = M2B^-1 + R2B - M2B^-1);
    # the periodic images of a box of side 2e4 shift velocities by 2.84/L ~ 1.4e-4
    L = 20000.0
    s = 2.0 + gap
    e = {"along": [0, 0, 1.0], "across": [1.0, 0, 0], "oblique": [0.6, 0, 0.8]}[direction]
    e = np.array(e)
    x = np.array([[L / 2] * 3, np.array([L / 2] * 3) + s * e])
    F = np.array([[0.0, 0.0, -1.0], [0.3, 0.0, 0.5]])
    V = terminal_velocity(x, L, forces=F, method="direct", lub_cutoff=max(4.0, s + 1))
    x11, x12, y11, y12 = two_sphere_mobility(np.array([s]))
    ee = np.outer(e, e)
    A11 = x11[0] * ee + y11[0] * (np.eye(3) - ee)
    A12 = x12[0] * ee + y12[0] * (np.eye(3) - ee)
    exact = np.array([A11 @ F[0] + A12 @ F[1], A12 @ F[0] + A11 @ F[1]])
    assert np.max(np.abs(V - exact)) < 1e-3


@pytest.mark.mpi
def test_two_spheres_fast_path_near_contact():
    L = 400.0
    x = np.array([[200.0, 200.0, 200.0], [200.0, 200.0, 202.0001]])
    Vd = terminal_velocity(x, L, method="direct")
    Vf, info = terminal_velocity(x, L, method="fast", tol=1e-8, return_info=True)
    assert rel_err(Vf, Vd) < 1e-8


@pytest.mark.mpi
def test_thesis_cell_equals_doubled_cell():
    # Ly = 2: each sphere touches its own images; doubling the cell along y
    # with a copy of every sphere at y + 2 is the same periodic system
    n = 30
    fixed = np.zeros(n, bool)
    fixed[:4] = True
    x = np.concatenate([[[4.0, 1.0, 1.0], [12.5, 1.0, 1.0], [21.0, 1.0, 1.0], [29.5, 1.0, 1.0]],
                        fb.random_hard_spheres(n - 4, (34.0, 2.0, 30.0), seed=3, quasi2d=True)
                        + [0.0, 0.0, 4.0]])
    assert fb.geometry.min_separation(x, fb.Box((34.0, 2.0, 40.0)))[2] >= 2.0
    x2 = np.concatenate([x, x + [0.0, 2.0, 0.0]])
    f2 = np.concatenate([fixed, fixed])
    tol = 1e-6
    V1 = terminal_velocity(x, (34.0, 2.0, 40.0), fixed=fixed, u_inf=(0, 0, 0.3), tol=tol, method="fast")
    V2 = terminal_velocity(x2, (34.0, 4.0, 40.0), fixed=f2, u_inf=(0, 0, 0.3), tol=tol, method="fast")
    m = int((~fixed).sum())
    assert rel_err(V2[:m], V1) < 10 * tol
    assert rel_err(V2[m:], V1) < 10 * tol
    # and the thesis-cell answer is right: against the dense oracle
    Vd = terminal_velocity(x, (34.0, 2.0, 40.0), fixed=fixed, u_inf=(0, 0, 0.3), method="direct")
    assert rel_err(V1, Vd) <= tol


@pytest.mark.mpi
def test_same_result_on_one_and_all_ranks():
    x = config_with_close_pair(50, (14.0, 14.0, 14.0), 4, 1e-3)
    fixed = np.zeros(len(x), bool)      # the helper drops spheres that overlap the moved one
    fixed[10:15] = True
    a = terminal_velocity(x, 14.0, fixed=fixed, u_inf=(0, 0, 0.2), tol=1e-7, method="fast",
                          comm=PETSc.COMM_WORLD)
    b = terminal_velocity(x, 14.0, fixed=fixed, u_inf=(0, 0, 0.2), tol=1e-7, method="fast",
                          comm=PETSc.COMM_SELF)
    assert rel_err(a, b) < 1e-7
    g = MPI.COMM_WORLD.allgather(a)
    assert all(np.array_equal(v, g[0]) for v in g)


# -- stability at the extremes ------------------------------------------------------

@pytest.mark.mpi
@pytest.mark.parametrize("gap", [1e-2, 1e-4, 1e-6, 1e-8])
def test_tiny_gaps_converge(gap):
    x = config_with_close_pair(30, (12.0, 12.0, 12.0), 1, gap)
    V, info = terminal_velocity(x, 12.0, tol=1e-6, method="fast", return_info=True)
    assert np.all(np.isfinite(V))
    assert info["reason"].startswith("CONVERGED") and 0 < info["iterations"] < 100
    Vd = terminal_velocity(x, 12.0, method="direct")
    # near-contact R ~ 1/gap is ill conditioned: allow the condition-number factor
    assert rel_err(V, Vd) < 1e-5
    # the pair moves almost rigidly along its line of centres
    # the line of centres by the minimum image: x[1] was wrapped into the box
    d = x[1] - x[0]
    d -= 12.0 * np.round(d / 12.0)
    e = d / np.linalg.norm(d)
    assert abs((V[1] - V[0]) @ e) < 50 * gap + 1e-6


def test_dense_packing():
    n = 50
    L = (n * 4 * np.pi / 3 / 0.55) ** (1 / 3)
    x = fb.random_hard_spheres(n, L, seed=8)
    V, info = terminal_velocity(x, L, tol=1e-6, method="fast", return_info=True)
    Vd = terminal_velocity(x, L, method="direct")
    assert info["reason"].startswith("CONVERGED")
    assert rel_err(V, Vd) < 1e-5
    # hindered settling: far slower than an isolated sphere
    assert 0 < -V[:, 2].mean() < 0.3


def test_single_sphere():
    for L in (10.0, 30.0):
        V = terminal_velocity(np.array([[1.0, 2.0, 3.0]]), L, method="fast", tol=1e-8)
        np.testing.assert_allclose(V, [[0, 0, -(1 - 2.8372974794806 / L + 4 * np.pi / 3 / L**3)]],
                                   atol=1e-8)


@pytest.mark.mpi
def test_touching_fixed_spheres_and_strong_inflow():
    # a row of fixed spheres touching each other (spacing 2) and a mobile
    # sphere resting on them at contact; u_inf = 0 and u_inf > 1
    L = (20.0, 20.0, 20.0)
    fixed_pos = np.array([[2.0 * i + 1, 10.0, 2.0] for i in range(10)])
    mob = np.array([[6.0, 10.0, 2.0 + np.sqrt(3.0)]])   # exactly touches both (5,10,2) and (7,10,2)
    x = np.concatenate([fixed_pos, mob, [[10.0, 10.0, 12.0]]])
    fixed = np.zeros(len(x), bool)
    fixed[:10] = True
    for u in ((0.0, 0.0, 0.0), (0.0, 0.0, 1.5)):
        V, info = terminal_velocity(x, L, fixed=fixed, u_inf=u, tol=1e-6, method="fast",
                                    return_info=True)
        assert np.all(np.isfinite(V)) and np.all(np.isfinite(info["fixed_forces"]))
        Vd, infd = terminal_velocity(x, L, fixed=fixed, u_inf=u, method="direct", return_info=True)
        assert rel_err(V, Vd) < 1e-5
        # the sphere at contact cannot move into the fixed spheres
        assert abs(V[0, 2]) < 1e-6
    # u_inf > 1 blows the free sphere upward
    assert V[1, 2] > 0


def test_failed_solve_reports_reason():
    x = config_with_close_pair(30, (12.0, 12.0, 12.0), 1, 1e-3)
    # without the recovery ladder the KSP's failure is reported as it is
    with pytest.raises(fb.SolverError, match="DIVERGED_MAX_IT") as e:
        terminal_velocity(x, 12.0, tol=1e-10, method="fast", max_iterations=2, recovery=False)
    assert e.value.iterations == 2 and e.value.reason == "DIVERGED_MAX_IT"


def test_bad_input():
    x = np.array([[1.0, 1.0, 1.0], [5.0, 5.0, 5.0]])
    with pytest.raises(fb.InputError, match="fixed"):
        terminal_velocity(x, 10.0, fixed=np.array([True, False, True]))
    with pytest.raises(fb.InputError, match="every sphere is fixed"):
        terminal_velocity(x, 10.0, fixed=np.array([True, True]))
    with pytest.raises(fb.InputError, match="lub_cutoff"):
        terminal_velocity(x, 10.0, lub_cutoff=1.5)
    with pytest.raises(fb.InputError, match="u_inf"):
        terminal_velocity(x, 10.0, u_inf=(0, 0, np.nan))
    with pytest.raises(fb.InputError, match="forces"):
        terminal_velocity(x, 10.0, forces=np.ones((3, 3)))
    with pytest.raises(fb.InputError, match="method"):
        terminal_velocity(x, 10.0, method="cholesky")


@pytest.mark.mpi
def test_settled_thesis_cell_converges():
    # regression: a bed settled by the model itself (spheres resting on each
    # other and on the fixed layer, each touching its own images at +-Ly);
    # with ILU(2) subdomains GMRES broke down on 2 ranks for this configuration
    import os
    d = np.load(os.path.join(os.path.dirname(__file__), "data", "settled_thesis_cell.npz"))
    x, fixed = d["x"], d["fixed"]
    V, info = terminal_velocity(x, (34.0, 2.0, 100.0), fixed=fixed, u_inf=(0, 0, 0.3), tol=1e-4,
                                method="fast", return_info=True, comm=PETSc.COMM_WORLD)
    assert info["reason"].startswith("CONVERGED") and np.all(np.isfinite(V))
    V1 = terminal_velocity(x, (34.0, 2.0, 100.0), fixed=fixed, u_inf=(0, 0, 0.3), tol=1e-4,
                           method="fast", comm=PETSc.COMM_SELF)
    assert rel_err(V, V1) < 1e-4


def test_pair_across_boundary_is_symmetric_at_tiny_gap():
    # regression: a near-contact pair across the periodic boundary must give the
    # bit-identical gap from both ends (else R_lub is not symmetric at gap 1e-8
    # and the Cholesky oracle fails); reproducer from the solver benchmark
    from fluidbed_mpi.nearfield.lubrication import dense_lubrication
    L = 16.11991954
    box = fb.Box((L, L, L))
    xi = np.array([13.39180184, 9.5681363, 1.13250207])
    r = np.array([-0.44351088, 0.19927934, -1.93999643])
    r *= (2 + 1e-8) / np.linalg.norm(r)
    x = np.array([xi, np.mod(xi + r, L), [5.0, 5.0, 8.0]])
    R = dense_lubrication(x, box, 4.0)
    assert np.array_equal(R, R.T)
    # tol 1e-7 (residual target 1e-8 ||b||): the true residual of the exact (dense) answer,
    # evaluated with A, is 1.8e-9 - 5e-9 ||b|| here (R_lub ~ 2e7 at gap 1e-8, eps ||R_lub||; z
    # perturbed by 1e-16), so tol 1e-8 (target 1.9e-9) passed or failed with the rounding of
    # the assembly's summation order
    Vf = terminal_velocity(x, box.lengths, method="fast", tol=1e-7)
    Vd = terminal_velocity(x, box.lengths, method="direct")
    assert rel_err(Vf, Vd) < 1e-6


@pytest.mark.mpi
def test_initial_guess_with_huge_residual_near_contact():
    """Regression (a bed at rest, 03:09 UTC): at a gap of 1e-8 a guess that is only a little
    off in V has a residual ~ 1e5 ||b|| (R_lub ~ 1/gap), which PETSc's divergence test took for
    divergence at iteration 0 (DIVERGED_DTOL).  The solver corrects a guess instead (A d = b - A
    z0 to the target of the full problem) and drops one no better than zero; either way the
    answer equals the unguessed solve to the tolerance, and an exact guess costs 0 iterations."""
    from fluidbed_mpi.geometry import Box
    from fluidbed_mpi.solver.terminal import TerminalVelocitySolver
    x = config_with_close_pair(30, (12.0, 12.0, 12.0), 1, 1e-8)
    box = Box((12.0, 12.0, 12.0))
    F = np.tile([0.0, 0.0, -1.0], (x.shape[0], 1))
    s = TerminalVelocitySolver(PETSc.COMM_WORLD, x, box, None, tol=1e-6)
    try:
        V0, info0 = s.solve(F, np.zeros(3))
        z = info0["solution"]
        for scale in (1e-3, 1.0, 1e3):           # small, O(1) and wild perturbations of the guess
            g = z + scale * np.random.default_rng(3).standard_normal(z.shape)
            g = PETSc.COMM_WORLD.tompi4py().bcast(g, root=0)
            V, info = s.solve(F, np.zeros(3), guess=g)
            assert info["reason"].startswith("CONVERGED")
            assert rel_err(V, V0) < 1e-5          # both meet the 1e-6 target (condition factor)
    finally:
        s.destroy()
    # a guess that already meets the target (from a tighter solve of the same system): no
    # Krylov iteration, the guess itself comes back.  (At gap 1e-8 round-off in A z ~ 1e8 z
    # alone keeps the recomputed residual near 1e-7 ||b||, so this part uses gap 1e-2.)
    x = config_with_close_pair(30, (12.0, 12.0, 12.0), 1, 1e-2)
    F = np.tile([0.0, 0.0, -1.0], (x.shape[0], 1))
    s = TerminalVelocitySolver(PETSc.COMM_WORLD, x, box, None, tol=1e-6)
    try:
        rtol = s.ksp_rtol
        s.ksp_rtol = 1e-12
        Vt, info_t = s.solve(F, np.zeros(3))
        s.ksp_rtol = rtol
        V, info = s.solve(F, np.zeros(3), guess=info_t["solution"])
        assert info["iterations"] == 0 and info["reason"] == "CONVERGED_GUESS"
        assert np.isfinite(info["residual"]) and np.array_equal(V, Vt)
    finally:
        s.destroy()


def _clustered(n, phi, seed):
    """phi, with a third of the spheres pulled to gaps 1e-6..1e-2 of a neighbour (lubrication-stiff)."""
    L = (n * 4 * np.pi / 3 / phi) ** (1 / 3)
    x = fb.random_hard_spheres(n, L, seed=seed)
    rng = np.random.default_rng(seed)
    for i in range(0, n - 1, 3):
        d = x[i + 1] - x[i]
        d -= L * np.round(d / L)
        e = d / np.linalg.norm(d)
        trial = x.copy()
        trial[i + 1] = np.mod(x[i] + (2.0 + 10 ** rng.uniform(-6, -2)) * e, L)
        dd = trial[:, None, :] - trial[None, :, :]
        dd -= L * np.round(dd / L)
        r = np.sqrt((dd ** 2).sum(-1)) + 3 * np.eye(n)
        if r.min() > 2.0:
            x = trial
    return x, L


@pytest.mark.mpi
@pytest.mark.parametrize("with_fixed", [False, True])
def test_preconditioner_scale_changes_iterations_not_the_answer(with_fixed):
    # K = (I + c R_lub) P_m - c_f P_f: c, c_f only change the preconditioner, so V (and the
    # fixed forces) agree with the dense solve for every choice, while the iteration counts
    # change (measured, 150 clustered spheres, spatial layout: 34 / 28 / 34 mobile, 38 / 55 / 40
    # with fixed spheres; that the defaults pay off at larger N: the next test)
    from fluidbed_mpi.solver.terminal import PC_FIXED_SCALE, PC_MOBILITY_SCALE
    x, L = _clustered(150, 0.3, 4)
    fixed = None
    if with_fixed:
        fixed = np.zeros(x.shape[0], bool)
        fixed[::10] = True
    u = (0.0, 0.0, 0.3)
    Vd, infd = terminal_velocity(x, L, fixed=fixed, u_inf=u, method="direct", return_info=True)
    its = {}
    opts = PETSc.Options()
    for c, cf in ((1.0, 1.0), (0.3, 2.0), (None, None)):
        if c is not None:
            opts["fb_pc_mobility_scale"] = c
            opts["fb_pc_fixed_scale"] = cf
        try:
            V, info = terminal_velocity(x, L, fixed=fixed, u_inf=u, method="fast", tol=1e-6,
                                        return_info=True)
        finally:
            opts.delValue("fb_pc_mobility_scale")
            opts.delValue("fb_pc_fixed_scale")
        assert info["pc_mobility_scale"] == (PC_MOBILITY_SCALE if c is None else c)
        assert info["pc_fixed_scale"] == (PC_FIXED_SCALE if c is None else cf)
        assert info["reason"].startswith("CONVERGED")
        assert rel_err(V, Vd) <= 1e-6
        if with_fixed:
            assert rel_err(info["fixed_forces"], infd["fixed_forces"]) <= 1e-6
        its[c] = info["iterations"]
    assert len(set(its.values())) > 1


@pytest.mark.mpi
def test_default_preconditioner_scale_beats_the_self_mobility():
    # c = 1 (M_inf ~ I, the self mobility) overstates the relative mobility of near-contact
    # pairs in a crowd; the defaults (c = 0.05, c_f = 0.2) need fewer iterations: measured
    # 26 against 36 on 1 and 2 ranks (1000 spheres, phi 0.3, K alone, tol 1e-4), 29 against
    # 64 at N = 1e4 (PC_MOBILITY_SCALE)
    n = 1000
    L = (n * 4 / 3 * np.pi / 0.3) ** (1 / 3)
    x = fb.random_hard_spheres(n, (L, L, L), seed=4)
    its = {}
    opts = PETSc.Options()
    for c in (1.0, None):
        if c is not None:
            opts["fb_pc_mobility_scale"] = c
            opts["fb_pc_fixed_scale"] = c
        try:
            s = TerminalVelocitySolver(PETSc.COMM_WORLD, x, Box((L, L, L)), None, tol=1e-4,
                                       preconditioner="near_field")
            V, info = s.solve(np.tile([0.0, 0.0, -1.0], (n, 1)), np.zeros(3))
            s.destroy()
        finally:
            opts.delValue("fb_pc_mobility_scale")
            opts.delValue("fb_pc_fixed_scale")
        assert info["reason"].startswith("CONVERGED")
        its[c] = info["iterations"]
    assert its[None] <= 0.85 * its[1.0]


def test_preconditioner_scale_must_be_positive():
    x = fb.random_hard_spheres(10, 10.0, seed=1)
    opts = PETSc.Options()
    opts["fb_pc_mobility_scale"] = -0.5
    try:
        with pytest.raises(fb.InputError, match="pc_mobility_scale"):
            terminal_velocity(x, 10.0, method="fast")
    finally:
        opts.delValue("fb_pc_mobility_scale")
