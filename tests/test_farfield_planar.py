"""The planar (monolayer) reciprocal operator: every centre at one y, 2-D FFTs, y summed exactly.

Checked against the dense direct Ewald sum (the oracle, which knows nothing of
planes) and against the 3-D reciprocal operator; plus the automatic choice
between the two and its fall-back when spheres leave the plane.
"""
import numpy as np
import pytest
from petsc4py import PETSc

import fluidbed_mpi as fb
from fluidbed_mpi.distribution import ParticleLayout
from fluidbed_mpi.errors import InputError
from fluidbed_mpi.farfield.mobility import FarFieldMobility, reciprocal_operator
from fluidbed_mpi.farfield.direct import ewald_mobility_matrix
from fluidbed_mpi.farfield.reciprocal import ReciprocalEwald
from fluidbed_mpi.farfield.reciprocal_planar import PlanarReciprocalEwald
from fluidbed_mpi.geometry import Box

from conftest import rel_err

# the thesis cell (Ly = 2: every sphere touches its own y-images), a plane in
# a thicker box (several k_y modes), a plane in a cube (many k_y modes)
PLANAR_BOXES = {
    "thesis_cell": ((34.0, 2.0, 100.0), 60),
    "thick": (20.0, 7.0, 30.0),
    "cube": (14.0, 14.0, 14.0),
}


def planar_config(name, n=40, seed=5):
    L = PLANAR_BOXES[name]
    if name == "thesis_cell":
        L, n = L
    x = fb.random_hard_spheres(n, L, seed=seed, quasi2d=True)
    assert np.ptp(x[:, 1]) == 0.0
    return x, Box(L)


def _apply(x, box, F, params, comm, planar="auto"):
    lay = ParticleLayout.from_positions(comm, x, box.L)
    op = FarFieldMobility(lay, x, box, params, planar=planar)
    try:
        kind = type(op.recip).__name__
        return op.apply_global(F), kind
    finally:
        op.destroy()


@pytest.mark.mpi
@pytest.mark.parametrize("window", ["es", "gaussian"])
@pytest.mark.parametrize("name", list(PLANAR_BOXES))
@pytest.mark.parametrize("tol", [1e-2, 1e-4, 1e-6, 1e-8])
def test_planar_matches_direct_ewald(window, name, tol):
    x, box = planar_config(name)
    M = ewald_mobility_matrix(x, box)
    params = fb.choose_parameters(box.lengths, x.shape[0], tol, window=window)
    rng = np.random.default_rng(7)
    # a general force (y components too: they decouple but must be right) and gravity
    for F in (rng.standard_normal(x.shape), np.tile([0.0, 0.0, -1.0], (x.shape[0], 1))):
        ref = (M @ F.reshape(-1)).reshape(-1, 3)
        U, kind = _apply(x, box, F, params, PETSc.COMM_WORLD)
        assert kind == "PlanarReciprocalEwald"
        # the same relative 2-norm bound the 3-D path guarantees: the planar sum has
        # the 3-D path's x-z window and truncation errors and no y window error
        assert rel_err(U, ref) <= tol


@pytest.mark.mpi
@pytest.mark.parametrize("window", ["es", "gaussian"])
def test_planar_equals_3d_operator_and_rank_independent(window):
    x, box = planar_config("thesis_cell", seed=11)
    F = np.random.default_rng(2).standard_normal(x.shape)
    params = fb.choose_parameters(box.lengths, x.shape[0], 1e-8, window=window)
    U2, k2 = _apply(x, box, F, params, PETSc.COMM_WORLD)
    U3, k3 = _apply(x, box, F, params, PETSc.COMM_WORLD, planar="off")
    assert (k2, k3) == ("PlanarReciprocalEwald", "ReciprocalEwald")
    # two approximations of one sum, each within 1e-8 of it
    assert rel_err(U2, U3) <= 2e-8
    U1, _ = _apply(x, box, F, params, PETSc.COMM_SELF)
    # the same arithmetic up to the order of the sum over ranks' partial grids
    assert rel_err(U2, U1) < 1e-12


@pytest.mark.mpi
def test_in_plane_forces_skip_the_y_transforms():
    """F_y = 0 on every sphere: the apply spreads, transforms and gathers x and z only (the
    thesis cell's Krylov vectors); the x, z velocities are those of the three-component path
    (forced here by a y force of 1e-300, which reaches no x or z velocity) to round-off, and
    U_y is exactly 0."""
    x, box = planar_config("thesis_cell", seed=13)
    comm = PETSc.COMM_WORLD
    lay = ParticleLayout.from_positions(comm, x, box.L)
    params = fb.choose_parameters(box.lengths, x.shape[0], 1e-6)
    R = PlanarReciprocalEwald(comm, box.L, params, float(x[0, 1]))
    try:
        xl = x[lay.owned]
        R.set_positions(xl)
        f = np.random.default_rng(8).standard_normal(xl.shape) * [1.0, 0.0, 1.0]
        u2 = R.apply(f)
        f3 = f.copy()
        f3[:, 1] = 1e-300
        u3 = R.apply(f3)
        assert np.all(u2[:, 1] == 0.0)
        scale = max(float(np.abs(u3).max()), 1e-300)
        assert np.abs(u2[:, [0, 2]] - u3[:, [0, 2]]).max(initial=0.0) <= 1e-13 * scale
        # and the three-component path is the one a y force takes, also after a skip
        f3[:, 1] = f[:, 0]
        u_y = R.apply(f3)
        assert np.abs(u_y[:, 1]).max() > 0.0
    finally:
        R.destroy()


def test_y_decouples_and_no_y_velocity_from_in_plane_forces():
    # mirror symmetry about the plane: in-plane forces give no y velocity, and a y force
    # gives only y velocities (checked on the oracle and on the planar operator)
    x, box = planar_config("thick", seed=3)
    params = fb.choose_parameters(box.lengths, x.shape[0], 1e-8)
    F = np.random.default_rng(4).standard_normal(x.shape)
    Fxz = F * [1.0, 0.0, 1.0]
    Fy = F * [0.0, 1.0, 0.0]
    Uxz, _ = _apply(x, box, Fxz, params, PETSc.COMM_SELF)
    Uy, _ = _apply(x, box, Fy, params, PETSc.COMM_SELF)
    scale = np.abs(Uxz).max()
    assert np.abs(Uxz[:, 1]).max() <= 1e-12 * scale
    assert np.abs(Uy[:, [0, 2]]).max() <= 1e-12 * np.abs(Uy).max()


@pytest.mark.mpi
def test_automatic_choice_and_fallback_off_the_plane():
    comm = PETSc.COMM_WORLD
    x, box = planar_config("thick", seed=6)
    params = fb.choose_parameters(box.lengths, x.shape[0], 1e-6)
    assert isinstance(reciprocal_operator(comm, box, params, x), PlanarReciprocalEwald)
    assert isinstance(reciprocal_operator(comm, box, params, x, planar="off"), ReciprocalEwald)
    x3 = x.copy()
    x3[0, 1] += 0.3                        # one sphere off the plane: 3-D
    assert isinstance(reciprocal_operator(comm, box, params, x3), ReciprocalEwald)
    with pytest.raises(InputError, match="planar"):
        reciprocal_operator(comm, box, params, x, planar="sometimes")
    # an operator of a planar configuration handed to a non-planar one is not used
    lay = ParticleLayout.from_positions(comm, x, box.L)
    first = FarFieldMobility(lay, x, box, params)
    rec = first.release_recip()
    first.destroy()
    lay3 = ParticleLayout.from_positions(comm, x3, box.L)
    second = FarFieldMobility(lay3, x3, box, params, recip=rec)
    assert isinstance(second.recip, ReciprocalEwald) and second.recip is not rec
    F = np.random.default_rng(1).standard_normal(x.shape)
    ref = (ewald_mobility_matrix(x3, box) @ F.reshape(-1)).reshape(-1, 3)
    assert rel_err(second.apply_global(F), ref) <= 1e-6
    second.destroy()
    # ... and is used again by a planar one
    third = FarFieldMobility(lay, x, box, params, recip=rec)
    assert third.recip is rec
    third.destroy()
    rec.destroy()
    # the operator itself refuses off-plane centres with a message naming them
    op = PlanarReciprocalEwald(comm, box.L, params, float(x[0, 1]))
    with pytest.raises(InputError, match=r"positions\[:, 1\]"):
        # collective check: every rank raises, also one that does not own the stray sphere
        op.set_positions(lay3.local_from_global(x3))
    op.destroy()


def test_petsc_option_turns_the_planar_path_off():
    x, box = planar_config("thick", seed=2)
    params = fb.choose_parameters(box.lengths, x.shape[0], 1e-4)
    opts = PETSc.Options()
    opts["fb_test_planar"] = "0"
    try:
        lay = ParticleLayout.from_positions(PETSc.COMM_SELF, x, box.L)
        op = FarFieldMobility(lay, x, box, params, prefix="fb_test_")
        assert isinstance(op.recip, ReciprocalEwald)
        op.destroy()
    finally:
        opts.delValue("fb_test_planar")


def test_quasi2d_run_uses_the_planar_operator_and_3d_does_not():
    # the thesis cell (quasi-2D: every centre at y = Ly/2) pays for 2-D FFTs only; a 3-D
    # scene in the same box keeps the 3-D operator
    from fluidbed_mpi.config import apply_overrides
    for motion, kind in (("quasi2d", PlanarReciprocalEwald), ("3d", ReciprocalEwald)):
        sc = apply_overrides(fb.load_scene("thesis_cell"),
                             ["particles.init=random", "time.t_end=0.2", f"physics.motion={motion}"])
        sim = fb.Simulation(sc, log_steps=False)
        try:
            sim.run(1)
            assert isinstance(sim._solver.far.recip, kind)
            if motion == "quasi2d":
                assert np.ptp(sim.state.positions[:, 1]) == 0.0
        finally:
            sim.close()
