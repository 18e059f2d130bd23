"""One solver moved from configuration to configuration (`TerminalVelocitySolver.update`)
against a new solver per configuration and against the dense direct oracle.

The update path keeps the layout, the Krylov solvers, the work vectors and the FFT plans and
re-assembles the position-dependent operators; the answer must be that of a solver built at
the new positions, bit for bit (same layout, same operators, preconditioners set up afresh), so
that a run restarted from a checkpoint continues bit-identically.  Against the dense oracle the
velocity error of a fast solve is <= tol (as in tests/test_resistance_solve.py).
"""
import numpy as np
import pytest
from petsc4py import PETSc

import fluidbed_mpi as fb
from fluidbed_mpi.config import apply_overrides
from fluidbed_mpi.dynamics.initial_conditions import initial_positions
from fluidbed_mpi.solver.terminal import (PC_LUB_CUTOFF, TerminalVelocitySolver,
                                           dense_terminal_velocity)
from fluidbed_mpi.geometry import Box

from conftest import rel_err

TOL = 1e-6


def _moved(x, L, seed, step=0.12):
    """x moved by random displacements of up to ``step`` (a) per axis, wrapped; from surface
    gaps >= 0.5 (`_bed`) no pair closes by more than 2 sqrt(3) 0.12 = 0.42, so no overlap."""
    rng = np.random.default_rng(seed)
    L = np.asarray(L, float)
    for _ in range(100):
        y = np.mod(x + rng.uniform(-step, step, x.shape), L)
        d = y[:, None, :] - y[None, :, :]
        d -= L * np.round(d / L)
        r = np.sqrt((d * d).sum(-1)) + 10 * np.eye(len(y))
        if r.min() > 2.0 + 1e-3:
            return y
    raise AssertionError("no non-overlapping move found")


def _bed(n, L, seed, n_fixed):
    x = fb.random_hard_spheres(n, L, seed=seed, min_gap=0.5)
    fixed = np.zeros(n, bool)
    fixed[:n_fixed] = True
    return x, fixed


def _fresh(x, box, fixed, F, u, **kw):
    s = TerminalVelocitySolver(PETSc.COMM_WORLD, x, box, fixed, tol=TOL, **kw)
    try:
        V, info = s.solve(F, u)
    finally:
        s.destroy()
    return V, info


@pytest.mark.mpi
@pytest.mark.parametrize("kw", [dict(), dict(lub_cutoff=6.0),
                                dict(preconditioner="two_level", long_wave_modes=1.0)],
                         ids=["near_field", "pc_cut", "two_level_long_wave"])
def test_updated_solver_equals_new_solver_and_dense(kw):
    n, L = 60, (12.0, 12.0, 12.0)
    x0, fixed = _bed(n, L, 3, 6)
    box = Box(L)
    F = np.tile([0.0, 0.0, -1.0], (n - 6, 1))
    u = np.array([0.0, 0.0, 0.3])
    s = TerminalVelocitySolver(PETSc.COMM_WORLD, x0, box, fixed, tol=TOL, **kw)
    try:
        s.solve(F, u)
        x = x0
        for k in range(3):
            x = _moved(x, L, 10 + k)
            s.update(x)
            V, info = s.solve(F, u)
            Vn, _ = _fresh(x, box, fixed, F, u, **kw)
            # same layout, same operators, preconditioners set up afresh: the same bits
            # (from the same initial guess, zero here)
            assert np.array_equal(V, Vn)
        assert info["updates"] == 3
        lub = kw.get("lub_cutoff", fb.solver.terminal.DEFAULT_LUB_CUTOFF)
        Vd, _ = dense_terminal_velocity(x, box, F, fixed, u, lub_cutoff=lub)
        assert rel_err(V, Vd) <= TOL
    finally:
        s.destroy()


def test_update_moves_spheres_out_of_their_plane():
    """Spheres that start in one plane get the planar reciprocal operator; once they leave it
    the update must switch to the 3-D one (same answer as a new solver)."""
    n, L = 30, (14.0, 2.0, 14.0)
    x0 = fb.random_hard_spheres(n, L, seed=5, quasi2d=True, min_gap=0.5)
    box = Box(L)
    F = np.tile([0.0, 0.0, -1.0], (n, 1))
    u = np.zeros(3)
    s = TerminalVelocitySolver(PETSc.COMM_WORLD, x0, box, None, tol=TOL)
    try:
        assert getattr(s.far.recip, "planar", False)
        s.solve(F, u)
        x = x0.copy()
        x[::2, 1] += 0.2                  # out of the plane y = 1, still no overlap (gap >= 0.5)
        s.update(x)
        assert not getattr(s.far.recip, "planar", False)
        V, _ = s.solve(F, u)
        Vn, _ = _fresh(x, box, None, F, u)
        assert np.array_equal(V, Vn)
    finally:
        s.destroy()


@pytest.mark.mpi
def test_update_rebuilds_on_a_new_layout_when_spheres_change_slab():
    """Mirroring the bed in x (an isometry: no overlap) swaps the two slabs' sphere counts: on
    2 ranks the ownership ranges change and the solver is rebuilt on the new layout (counted);
    on 1 rank the layout is kept.  The answer is a new solver's either way, bit for bit."""
    n, L = 41, (12.0, 12.0, 12.0)
    x0, fixed = _bed(n, L, 7, 4)
    box = Box(L)
    F = np.tile([0.0, 0.0, -1.0], (n - 4, 1))
    u = np.array([0.0, 0.0, 0.2])
    s = TerminalVelocitySolver(PETSc.COMM_WORLD, x0, box, fixed, tol=TOL)
    try:
        s.solve(F, u)
        x = x0.copy()
        x[:, 0] = np.mod(12.0 - x[:, 0], 12.0)
        s.update(x)
        # 41 spheres: the slab counts cannot be equal, so the mirror swaps them
        assert s.rebuilds == (1 if PETSc.COMM_WORLD.getSize() == 2 else 0)
        assert s.updates == 1
        V, _ = s.solve(F, u)
        Vn, _ = _fresh(x, box, fixed, F, u)
        assert np.array_equal(V, Vn)
    finally:
        s.destroy()


def test_preconditioner_cutoff_changes_iterations_not_the_answer():
    """K with R_lub cut at PC_LUB_CUTOFF (default) or at the full lub_cutoff: same V (to the
    solver tolerance), and the iterations within a few of each other (the far tail of R_lub is
    not what K is for).  A cut-off <= 2 is refused with the field named."""
    n, L = 60, (12.0, 12.0, 12.0)
    x, fixed = _bed(n, L, 9, 6)
    box = Box(L)
    F = np.tile([0.0, 0.0, -1.0], (n - 6, 1))
    u = np.array([0.0, 0.0, 0.3])
    V1, i1 = _fresh(x, box, fixed, F, u, lub_cutoff=8.0)
    V2, i2 = _fresh(x, box, fixed, F, u, lub_cutoff=8.0, pc_lub_cutoff=8.0)
    assert i1["pc_lub_cutoff"] == PC_LUB_CUTOFF and i2["pc_lub_cutoff"] == 8.0
    assert rel_err(V1, V2) <= 2 * TOL
    assert abs(i1["iterations"] - i2["iterations"]) <= 3
    with pytest.raises(fb.InputError, match="pc_lub_cutoff"):
        TerminalVelocitySolver(PETSc.COMM_WORLD, x, box, fixed, pc_lub_cutoff=2.0)


@pytest.mark.mpi
def test_simulation_with_one_solver_follows_the_rebuilt_trajectory():
    """20 steps of the thesis cell (random start, colliding at the bottom) with one solver for
    the run and with a new solver per solve (``-fb_solver_reuse 0``, the path before the update
    existed): the same trajectory bit for bit (each updated solve equals a new solver's)."""
    sc = apply_overrides(fb.load_scene("thesis_cell"), ["particles.init=random",
                                                        "time.t_end=100", "physics.stokes=10"])
    runs = []
    opts = PETSc.Options()
    for reuse in (True, False):
        if not reuse:
            opts.setValue("fb_solver_reuse", 0)
        try:
            sim = fb.Simulation(sc, log_steps=False)
            sim.run(20)
            runs.append((sim.state.positions.copy(), sim._solver.updates if reuse else None))
            sim.close()
        finally:
            if not reuse:
                opts.delValue("fb_solver_reuse")
    (x1, updates), (x2, _) = runs
    assert updates == 20                 # one solve a step (exp2ab), all by update
    assert np.array_equal(x1, x2)


def test_scene_solver_options_hold_for_the_run_only():
    """A scene's ``solver.options`` reach the run's solver and leave the PETSc options database
    when the Simulation is closed (an option set before keeps its earlier value)."""
    opts = PETSc.Options()
    opts.setValue("fb_test_kept", "before")
    try:
        sc = apply_overrides(fb.load_scene("thesis_cell"), [
            "particles.init=random", "particles.n_mobile=40",
            'solver.options=-fb_pc_lub_cutoff 3 -fb_test_kept during -fb_test_flag'])
        sim = fb.Simulation(sc, log_steps=False)
        assert sim.solver_record()["pc_lub_cutoff"] == 3.0
        assert opts.getString("fb_test_kept") == "during" and opts.hasName("fb_test_flag")
        sim.close()
        assert not opts.hasName("fb_pc_lub_cutoff") and not opts.hasName("fb_test_flag")
        assert opts.getString("fb_test_kept") == "before"
    finally:
        opts.delValue("fb_test_kept")


def test_solver_settings_are_typed_validated_and_reach_the_solver():
    """SolverSettings names the field and the allowed values of a bad knob; the scene's solver
    section builds the run's settings (validated when the Simulation is made), and what the
    solver set up (`describe`) follows them."""
    from fluidbed_mpi.solver.settings import PRECONDITIONERS, SolverSettings
    for kw, field in ((dict(tol=0.0), "tol"), (dict(preconditioner="jacobi"), "preconditioner"),
                      (dict(lub_cutoff=1.5), "lub_cutoff"), (dict(max_iterations=0), "max_iterations"),
                      (dict(long_wave_modes=-1.0), "long_wave_modes"),
                      (dict(inner_far_tol=0.9), "inner_far_tol"),
                      (dict(hydrodynamics="stokes"), "hydrodynamics"),
                      (dict(formulation="nested", preconditioner="two_level"), "two_level")):
        with pytest.raises(fb.InputError, match=field):
            SolverSettings(**kw)
    assert SolverSettings().preconditioner in PRECONDITIONERS
    sc = apply_overrides(fb.load_scene("thesis_cell"), [
        "particles.init=random", "particles.n_mobile=40", "solver.preconditioner=two_level",
        "solver.pc_lub_cutoff=3", "solver.inner_far_tol=0.3", "solver.recovery=false"])
    st = SolverSettings.from_scene(sc)
    assert (st.preconditioner, st.pc_lub_cutoff, st.inner_far_tol, st.recovery, st.lub_cutoff,
            st.tol) == ("two_level", 3.0, 0.3, False, 10.0, 1e-4)
    sim = fb.Simulation(sc, log_steps=False)
    try:
        rec = sim.solver_record()
        assert rec["preconditioner"] == "two_level" and rec["ksp_type"] == "fgmres"
        assert rec["pc_lub_cutoff"] == 3.0 and rec["inner_far_tol"] == 0.3
        assert rec["recovery"] is False
    finally:
        sim.close()
    with pytest.raises(fb.ConfigError, match="solver.preconditioner"):
        apply_overrides(fb.load_scene("thesis_cell"), ["solver.preconditioner=jacobi"])


def test_a_script_that_never_destroys_its_solver_exits_cleanly(tmp_path):
    """A run's solver left alive at the end of a script (no `Simulation.close`) is freed before
    PETSc finalizes (`solver.terminal._destroy_live_solvers`): the process ends with status 0
    and no PETSc error, where it used to end in a segmentation fault after its work."""
    import subprocess
    import sys
    script = tmp_path / "no_close.py"
    script.write_text(
        "import fluidbed_mpi as fb\n"
        "from fluidbed_mpi.config import apply_overrides\n"
        "sc = apply_overrides(fb.load_scene('thesis_cell'), ['particles.init=random'])\n"
        "sim = fb.Simulation(sc, log_steps=False)\n"
        "sim.run(2)\n"
        "print('ran', sim.state.step)\n")
    res = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "ran 2" in res.stdout
    assert "PETSC ERROR" not in res.stderr and "SEGV" not in res.stderr, res.stderr[-2000:]
