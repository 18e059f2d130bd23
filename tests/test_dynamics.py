"""Dynamics: exponential integrators, hard-core collisions, initial conditions, Simulation.

Every check states its tolerance and why.  Tests marked ``mpi`` also run under
``mpirun -n 2``; all their assertions are evaluated on every rank from data that is identical
on every rank (no rank-dependent branches around collectives).
"""
import logging
import math

import numpy as np
import pytest
from mpi4py import MPI
from petsc4py import PETSc

from fluidbed_mpi.dynamics import integrator
from fluidbed_mpi.dynamics.collisions import min_gap, resolve_collisions
from fluidbed_mpi.config import ConfigError, apply_overrides, load_scene, scene_from_dict
from fluidbed_mpi.errors import InputError
from fluidbed_mpi.geometry import Box, min_separation, wrap
from fluidbed_mpi.dynamics.initial_conditions import (fixed_layer_positions, initial_positions,
                                             settle)
from fluidbed_mpi.dynamics.packing import random_hard_spheres
from fluidbed_mpi.solver.terminal import TerminalVelocitySolver, terminal_velocity
from fluidbed_mpi.dynamics.simulation import Simulation, State, StepStats


def make_scene(**sections):
    """A scene from section dicts on top of small-run defaults (output quiet)."""
    d = {"output": {"every": 1000000, "checkpoint_every": 1000000}}
    for k, v in sections.items():
        d.setdefault(k, {}).update(v)
    return scene_from_dict(d)


def same_on_all_ranks(a) -> bool:
    """True on every rank iff ``a`` is bitwise identical on every rank (collective)."""
    world = MPI.COMM_WORLD
    ref = world.bcast(np.asarray(a), root=0)
    ok = bool(np.array_equal(np.asarray(a), ref))
    return world.allreduce(ok, op=MPI.LAND)


# A small thesis-like cell: quasi-2D, Ly = 2, a fixed line at the bottom, full hydrodynamics
# with lubrication.  15 spheres: cheap enough for tight tolerances and many solves.
SMALL_CELL = dict(
    box={"size": [12.0, 2.0, 16.0]},
    particles={"n_mobile": 12, "init": "lattice"},
    fixed_layer={"count": [3, 1]},
    physics={"u_inf": 0.3, "stokes": 1.0},
    time={"dt": 0.1, "t_end": 1.0, "scheme": "exp2"},
)


# ----------------------------------------------------------------------------------------
# integrator: the exponential update and its limits


def test_exponential_update_limits():
    rng = np.random.default_rng(0)
    x, U, V = rng.normal(size=(3, 5, 3))
    h = 0.1
    # St = 0 and St so small that h/St overflows: exactly U = V, x + V h (no NaN, no overflow)
    for st in (0.0, 1e-310, 1e-300):
        x1, U1 = integrator.exponential_update(x, U, V, h, st)
        assert np.array_equal(U1, V) and np.array_equal(x1, x + V * h)
    # large St: x + U h - (U - V) h^2/(2 St) to rounding (expm1 keeps the small term)
    for st in (1e6, 1e12):
        x1, U1 = integrator.exponential_update(x, U, V, h, st)
        ref = x + U * h - (U - V) * h * h / (2 * st)
        assert np.allclose(x1, ref, rtol=0, atol=1e-15)
        z = h / st
        assert np.allclose(U1, U - (U - V) * (z - z * z / 2), rtol=0, atol=1e-15)
    # psi: the series (z < 0.1) meets the closed form, which loses ~2 eps/z there (1e-14);
    # limits 1/2 and 0
    for z in (0.0999999, 0.05):
        assert abs(integrator.psi(z) - (z + math.expm1(-z)) / z**2) < 1e-13
    assert integrator.psi(0.0) == 0.5 and integrator.psi(math.inf) == 0.0
    assert abs(integrator.psi(1e-9) - (0.5 - 1e-9 / 6)) < 1e-17
    # exp2 with constant V is exactly the exponential update
    x2, U2, n = integrator.exp2_step(x, U, h, 2.0, lambda y: V)
    x1, U1 = integrator.exponential_update(x, U, V, h, 2.0)
    assert n == 2 and np.allclose(x2, x1, rtol=0, atol=1e-15)
    assert np.allclose(U2, U1, rtol=0, atol=1e-15)
    # sub-steps bound the path by h max(|U|, |V|)
    n = integrator.substeps(U, V, 1.0, 1.0, 0.05)
    vmax = max(np.linalg.norm(U, axis=1).max(), np.linalg.norm(V, axis=1).max())
    assert n == math.ceil(vmax / 0.05 * (1 - 1e-12))
    assert integrator.substeps(U, V, 1.0, 0.1, 100.0, "rk4") == 4        # h/St <= 2.5


# ----------------------------------------------------------------------------------------
# a lone sphere relaxes exactly to its terminal velocity


@pytest.mark.mpi
@pytest.mark.parametrize("scheme", ["exp1", "exp2", "exp2ab", "rk4"])
def test_lone_sphere_relaxes_exactly(scheme):
    St, u_inf, dt, n = 2.0, 0.25, 0.1, 30
    scene = make_scene(box={"size": [20.0, 20.0, 20.0]},
                       particles={"n_mobile": 1, "init": "lattice", "region_z": [10.0, 10.5]},
                       fixed_layer={"enabled": False},
                       physics={"hydrodynamics": "stokes_drag", "lubrication": False,
                                "u_inf": u_inf, "stokes": St, "motion": "3d"},
                       time={"dt": dt, "t_end": 10.0, "scheme": scheme,
                             "max_displacement": 0.04})
    x0 = np.array([[10.0, 10.0, 10.0]])
    U0 = np.array([[0.3, -0.2, 0.5]])
    sim = Simulation(scene, state=State(0, 0.0, x0, U0, None, np.array([False])))
    V = np.array([0.0, 0.0, u_inf - 1.0])          # stokes_drag: V = u_inf + F, F = -e_z
    traj = []
    sim.run(n, callback=lambda s, st: traj.append((s.t, s.positions[0].copy(), s.U[0].copy(),
                                                  st.substeps)))
    # exp1/exp2: the update is exact for fixed V; sub-steps compose e^{-h/St} n times, so
    # only rounding (1e-12 over 30 steps). rk4 approximates e^{-h/St}: error ~ (h/St)^4 h ~ 1e-8
    tol = 1e-12 if scheme != "rk4" else 1e-7
    assert any(s > 1 for *_, s in traj)             # max_displacement split some steps
    for t, x, U, _ in traj:
        assert np.allclose(U, V + (U0[0] - V) * math.exp(-t / St), rtol=0, atol=tol)
        xe = wrap((x0[0] + V * t + (U0[0] - V) * St * (1 - math.exp(-t / St)))[None],
                  sim.box)[0]
        assert np.allclose(x, xe, rtol=0, atol=tol)
    assert same_on_all_ranks(sim.state.positions)


@pytest.mark.mpi
def test_lone_sphere_with_hydrodynamics():
    # full hydrodynamics, one sphere in a periodic cube: V is the same at every position
    # (translation invariance), so U(t) = V + (U0 - V) e^{-t/St} up to the solver tolerance
    St, L = 0.5, 12.0
    scene = make_scene(box={"size": [L, L, L]},
                       particles={"n_mobile": 1, "init": "lattice"},
                       fixed_layer={"enabled": False},
                       physics={"u_inf": 0.0, "stokes": St, "motion": "3d"},
                       accuracy={"tol": 1e-6},
                       time={"dt": 0.2, "t_end": 10.0, "scheme": "exp2", "max_displacement": 1.0})
    U0 = np.array([[0.0, 0.4, -0.1]])
    sim = Simulation(scene, state=State(0, 0.0, np.array([[3.0, 4.0, 5.0]]), U0, None,
                                        np.array([False])))
    V = sim.state.V[0].copy()
    # Hasimoto: the settling speed of a periodic array, 1 - 2.837297/L + (4 pi/3)/L^3 (tol 1e-6)
    assert abs(-V[2] - (1 - 2.837297 / L + 4 * np.pi / 3 / L**3)) < 1e-5
    sim.run(5)
    t = sim.state.t
    assert np.allclose(sim.state.U[0], V + (U0[0] - V) * math.exp(-t / St), rtol=0, atol=1e-6)


# ----------------------------------------------------------------------------------------
# St = 0 is Stokesian dynamics


@pytest.mark.mpi
def test_zero_stokes_is_stokesian_dynamics():
    scene = make_scene(box={"size": [10.0, 10.0, 10.0]},
                       particles={"n_mobile": 6, "init": "random", "seed": 3},
                       fixed_layer={"enabled": False},
                       physics={"u_inf": 0.0, "stokes": 0.0, "motion": "3d"},
                       accuracy={"tol": 1e-6},
                       time={"dt": 0.05, "t_end": 1.0, "scheme": "exp1",
                             "max_displacement": 0.5})
    sim = Simulation(scene, comm=PETSc.COMM_WORLD)
    for _ in range(3):
        x0 = sim.state.positions.copy()
        Vd = terminal_velocity(x0, sim.box, method="direct")     # dense oracle at x_n
        stats = sim.step()
        s = sim.state
        assert np.array_equal(s.U, s.V)                            # no inertia: U is V, exactly
        assert stats.collisions == 0 and stats.substeps == 1 and stats.solves == 1
        # exp1 at St = 0 is x_{n+1} = x_n + V(x_n) dt; V to the solver tolerance (1e-6)
        assert np.allclose(s.positions, wrap(x0 + Vd * 0.05, sim.box), rtol=0, atol=1e-6 * 0.05)
    assert same_on_all_ranks(sim.state.positions)


# ----------------------------------------------------------------------------------------
# collisions


def test_collision_routine_conserves_momentum_and_energy():
    # ballistic motion only (no relaxation): each exchange conserves sum w and sum |w|^2 up
    # to rounding; 1e-12 relative leaves a margin of ~100 over thousands of collisions
    box = Box((16.0, 16.0, 16.0))
    n = 300
    x = random_hard_spheres(n, box, seed=3)
    w = np.random.default_rng(0).normal(size=(n, 3))
    P0, E0 = w.sum(0), (w * w).sum()
    count = 0
    for _ in range(800):
        res = resolve_collisions(x, w, 0.02, box, carried=w)
        assert np.array_equal(res.carried, res.velocities)   # U gets the same exchange
        x, w = wrap(res.positions, box), res.velocities
        count += res.mobile
        assert res.fixed == 0
        assert min_gap(x, box) >= -1e-12
    assert count > 5000
    assert np.abs(w.sum(0) - P0).max() <= 1e-12 * np.sqrt(E0)
    assert abs((w * w).sum() - E0) <= 1e-12 * E0
    i, j, d = min_separation(x, box)
    assert d >= 2.0 - 1e-12


def test_collisions_with_fixed_spheres_and_quasi2d():
    # quasi-2D gas (Ly = 2) above a line of fixed spheres: y never changes, every collision
    # normal is in-plane (so w_y stays 0), reflections off fixed spheres conserve each |w|,
    # hence the total energy (1e-12 relative)
    box = Box((20.0, 2.0, 20.0))
    xf = np.column_stack([(np.arange(5) + 0.5) * 4.0, np.ones(5), np.zeros(5)])
    x = random_hard_spheres(40, box, seed=5, quasi2d=True, z_range=(2.0, 18.0))
    w = np.random.default_rng(2).normal(size=(40, 3))
    w[:, 1] = 0.0
    E0 = (w * w).sum()
    nf = 0
    for _ in range(1000):
        res = resolve_collisions(x, w, 0.05, box, xf, quasi2d=True)
        x, w = wrap(res.positions, box), res.velocities
        nf += res.fixed
        assert np.all(x[:, 1] == 1.0) and np.all(w[:, 1] == 0.0)
        xa = np.vstack([x, xf])
        assert min_gap(xa, box, np.r_[np.zeros(40, bool), np.ones(5, bool)], True) >= -1e-12
    assert nf > 20
    assert abs((w * w).sum() - E0) <= 1e-12 * E0


def test_bounce_gap_head_on_exact():
    # two spheres closing at relative speed 2 from a centre distance 2.5: with a bounce gap g
    # they touch (2 + g) at t = (0.5 - g) / 2 and exchange velocities; the end positions are
    # exact straight-line arithmetic (1e-13 a: a few roundings of O(1) numbers)
    box = Box((20.0, 20.0, 20.0))
    x = np.array([[5.0, 10.0, 10.0], [7.5, 10.0, 10.0]])
    w = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    for g in (0.0, 0.02, 0.1):
        res = resolve_collisions(x, w, 0.5, box, bounce_gap=g)
        tc = (0.5 - g) / 2.0
        assert res.mobile == 1
        assert np.allclose(res.velocities, -w, rtol=0, atol=1e-15)
        assert abs(res.positions[0, 0] - (5.0 + tc - (0.5 - tc))) <= 1e-13
        assert abs(res.positions[1, 0] - (7.5 - tc + (0.5 - tc))) <= 1e-13
    # a fixed sphere: the mobile one reflects at 2 + g from its centre
    xf = np.array([[10.0, 10.0, 5.0]])
    xm = np.array([[10.0, 10.0, 7.5]])
    wm = np.array([[0.0, 0.0, -1.0]])
    res = resolve_collisions(xm, wm, 1.0, box, xf, bounce_gap=0.05)
    tc = 0.5 - 0.05
    assert res.fixed == 1 and res.velocities[0, 2] == 1.0
    assert abs(res.positions[0, 2] - (7.5 - tc + (1.0 - tc))) <= 1e-13


def test_bounce_gap_inside_band_and_gas():
    box = Box((16.0, 16.0, 16.0))
    # a pair starting inside the band (gap 0.01 < g = 0.05): approaching bounces at once,
    # separating is left alone
    x = np.array([[5.0, 8.0, 8.0], [7.01, 8.0, 8.0]])
    w = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    res = resolve_collisions(x, w, 0.1, box, bounce_gap=0.05)
    assert res.mobile == 1 and np.allclose(res.positions[:, 0], [4.9, 7.11], atol=1e-13)
    res = resolve_collisions(x, -w, 0.1, box, bounce_gap=0.05)
    assert res.mobile == 0 and np.allclose(res.positions[:, 0], [4.9, 7.11], atol=1e-13)
    # a gas whose gaps all start above g keeps every centre distance >= 2 + g (to round-off,
    # 1e-12 a) while conserving energy (1e-12 relative), and it does collide
    g = 0.05
    n = 200
    x = random_hard_spheres(n, Box((16.0 / 1.0252,) * 3), seed=8) * 1.0252  # gaps >= 0.0504
    assert min_separation(x, box)[2] >= 2.0 + g
    w = np.random.default_rng(1).normal(size=(n, 3))
    E0 = (w * w).sum()
    count = 0
    for _ in range(300):
        res = resolve_collisions(x, w, 0.02, box, bounce_gap=g)
        x, w = wrap(res.positions, box), res.velocities
        count += res.mobile
        assert min_separation(x, box)[2] >= 2.0 + g - 1e-12
    assert count > 500
    assert abs((w * w).sum() - E0) <= 1e-12 * E0


def test_simulation_bounces_at_collision_gap():
    # the scene's physics.collision_gap reaches the collision pass: two free spheres (no
    # gravity, free draining, St = 1e6 so U barely relaxes) closing at relative speed 2 from
    # 2.5 a bounce at 2 + g instead of 2, i.e. (0.5 - g)/2 earlier, and end 2 g farther apart
    # (1e-4 a: the relaxation over t = 1 changes the speeds by ~1e-6 relative)
    ends = {}
    for g in (0.0, 0.05):
        scene = make_scene(box={"size": [20.0, 20.0, 20.0]},
                           particles={"n_mobile": 2, "init": "random", "seed": 1},
                           fixed_layer={"enabled": False},
                           physics={"hydrodynamics": "stokes_drag", "lubrication": False,
                                    "u_inf": 0.0, "stokes": 1e6, "motion": "3d",
                                    "gravity": [0.0, 0.0, 0.0], "collision_gap": g},
                           time={"dt": 0.01, "t_end": 1.0, "scheme": "exp1"})
        x = np.array([[5.0, 10.0, 10.0], [7.5, 10.0, 10.0]])
        U = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
        sim = Simulation(scene, state=State(0, 0.0, x, U, None, np.zeros(2, bool)))
        sim.run(100)
        ends[g] = np.diff(sim.state.positions[:, 0])[0]
        sim.close()
    assert abs(ends[0.0] - 3.5) <= 1e-4
    assert abs(ends[0.05] - ends[0.0] - 0.1) <= 1e-4


def test_bounce_gap_bad_input():
    box = Box((16.0, 16.0, 16.0))
    x = np.array([[5.0, 8.0, 8.0], [8.0, 8.0, 8.0]])
    w = np.zeros((2, 3))
    for g in (-0.01, 0.2, float("nan")):
        with pytest.raises(ValueError, match="bounce_gap"):
            resolve_collisions(x, w, 0.1, box, bounce_gap=g)
    with pytest.raises(ValueError, match="bounce_gap.*constraint"):
        resolve_collisions(x, w, 0.1, box, contact="constraint", bounce_gap=0.01)
    for physics in ({"stokes": 0.0, "collision_gap": 0.01},
                    {"collisions": False, "collision_gap": 0.01},
                    {"collision_gap": -0.01}, {"collision_gap": 0.5}):
        with pytest.raises(ConfigError, match="physics.collision_gap"):
            make_scene(physics=physics)


def collision_rich_scene(motion="3d"):
    if motion == "3d":
        return make_scene(box={"size": [16.0, 16.0, 16.0]},
                          particles={"n_mobile": 200, "init": "random", "seed": 4},
                          fixed_layer={"arrangement": "lattice", "count": [8, 8]},
                          physics={"hydrodynamics": "stokes_drag", "lubrication": False,
                                   "u_inf": 0.0, "stokes": 1.0, "motion": "3d"},
                          time={"dt": 0.01, "t_end": 100.0, "scheme": "exp2",
                                "max_displacement": 0.1})
    return make_scene(box={"size": [34.0, 2.0, 40.0]},
                      particles={"n_mobile": 120, "init": "random", "seed": 7,
                                 "region_z": [2.0, 38.0]},
                      physics={"hydrodynamics": "stokes_drag", "lubrication": False,
                               "u_inf": 0.3, "stokes": 1.0, "motion": "quasi2d"},
                      time={"dt": 0.02, "t_end": 100.0, "scheme": "exp1",
                            "max_displacement": 0.1})


def test_collision_rich_run_never_overlaps():
    # 200 spheres falling onto a fixed floor (8 x 8 lattice, spacing 2) with random initial
    # velocities: ~10^4 collisions in 2000 steps; no overlap at any step (gap >= -1e-12:
    # contacts are found as exact roots, so only rounding is left)
    scene = collision_rich_scene("3d")
    x, fixed = initial_positions(scene)
    U = 2.0 * np.random.default_rng(1).normal(size=(200, 3))
    sim = Simulation(scene, state=State(0, 0.0, x, U, None, fixed))
    gaps, counts = [], [0, 0]

    def check(state, stats):
        gaps.append(stats.min_gap)
        counts[0] += stats.collisions
        counts[1] += stats.collisions_fixed

    sim.run(2000, callback=check)
    assert len(gaps) == 2000 and min(gaps) >= -1e-12
    assert counts[0] > 3000 and counts[1] > 300
    pos = sim.state.positions
    assert min_gap(pos, sim.box, fixed) >= -1e-12


def test_quasi2d_keeps_y_exactly():
    scene = collision_rich_scene("quasi2d")
    x, fixed = initial_positions(scene)
    y0 = x[:, 1].copy()
    assert np.all(y0 == 1.0)                       # the generator puts every y at Ly/2
    U = np.random.default_rng(3).normal(size=(120, 3))   # U_y is dropped (in-plane motion)
    sim = Simulation(scene, state=State(0, 0.0, x, U, None, fixed))
    ncoll = [0]

    def check(state, stats):
        assert np.array_equal(state.positions[:, 1], y0)
        assert np.all(state.U[:, 1] == 0.0) and np.all(state.V[:, 1] == 0.0)
        assert stats.min_gap >= -1e-12
        ncoll[0] += stats.collisions

    sim.run(400, callback=check)
    assert ncoll[0] > 100


# ----------------------------------------------------------------------------------------
# initial conditions


@pytest.mark.mpi
def test_initial_conditions():
    thesis = load_scene("thesis_cell")
    xf = fixed_layer_positions(thesis)
    assert np.allclose(xf[:, 0], 1.7 + 3.4 * np.arange(10), rtol=0, atol=1e-12)
    assert np.all(xf[:, 1] == 1.0) and np.all(xf[:, 2] == 0.0)
    sc = apply_overrides(thesis, ["particles.init=random"])
    x, fixed = initial_positions(sc)
    assert x.shape == (266, 3) and fixed.sum() == 10 and not fixed[:256].any()
    assert np.all(x[:, 1] == 1.0)                                   # quasi-2D
    assert np.all((x[:256, 2] >= 2.0) & (x[:256, 2] <= 60.0))       # region_z
    assert min_gap(x, Box(sc.box.size), fixed, True) >= 0.0
    assert same_on_all_ranks(x)                                     # reproducible, rank-free
    x2, _ = initial_positions(sc)
    assert np.array_equal(x, x2)
    # a lattice floor and a 3D random gas that may not touch it
    sc3 = make_scene(box={"size": [10.0, 10.0, 10.0]},
                     particles={"n_mobile": 30, "init": "random", "seed": 2,
                                "region_z": [0.0, 10.0]},
                     fixed_layer={"arrangement": "lattice", "count": [5, 5], "z": 1.0},
                     physics={"motion": "3d"})
    x, fixed = initial_positions(sc3)
    assert fixed.sum() == 25 and np.allclose(x[fixed][:5, 1], [1, 3, 5, 7, 9])
    assert min_gap(x, Box(sc3.box.size), fixed) >= 0.0
    # lattice placement
    lat = make_scene(**SMALL_CELL)
    x, fixed = initial_positions(lat)
    assert np.all(x[:12, 2] >= 2.2 - 1e-12) and np.all(x[:, 1] == 1.0)
    assert abs(min_gap(x, Box(lat.box.size), fixed, True) - 0.2) < 1e-9


def test_settled_initial_bed(caplog):
    # settling with the model itself: cheap free-draining run, bounded by the step budget;
    # the bed ends lower, without overlaps, and one log line reports how it ended
    scene = make_scene(box={"size": [12.0, 2.0, 20.0]},
                       particles={"n_mobile": 10, "init": "settled", "seed": 1,
                                  "region_z": [6.0, 16.0]},
                       fixed_layer={"count": [3, 1]},
                       physics={"hydrodynamics": "stokes_drag", "lubrication": False})
    xf = fixed_layer_positions(scene)
    x0 = initial_positions(apply_overrides(scene, ["particles.init=random"]))[0][:10]
    with caplog.at_level(logging.INFO, logger="fluidbed_mpi.dynamics.initial_conditions"):
        x = settle(scene, x0, xf, PETSc.COMM_SELF, max_steps=4)
    assert "settled initial bed" in caplog.text and "step budget" in caplog.text
    assert x[:, 2].mean() < x0[:, 2].mean() - 1.0
    xa = np.vstack([x, xf])
    assert min_gap(xa, Box(scene.box.size), np.r_[np.zeros(10, bool), np.ones(3, bool)],
                   True) >= -1e-12


# ----------------------------------------------------------------------------------------
# restart, writer, ranks


class FakeWriter:
    def __init__(self):
        self.steps, self.checkpoints = [], []

    def write_step(self, state, stats):
        assert isinstance(stats, StepStats) and state.step == stats.step
        self.steps.append(state.step)

    def write_checkpoint(self, state):
        self.checkpoints.append(state.copy())


@pytest.mark.mpi
def test_restart_is_bit_identical():
    scene = make_scene(**SMALL_CELL, output={"every": 2, "checkpoint_every": 4})
    writer = FakeWriter()
    full = Simulation(scene, writer=writer)
    ref = full.run(7)
    assert writer.steps == [2, 4, 6] and [c.step for c in writer.checkpoints] == [4]
    first = Simulation(scene)
    mid = first.run(4)
    cont = Simulation(scene, state=writer.checkpoints[0]).run(3)
    for a, b in ((cont, ref), (mid, writer.checkpoints[0])):
        assert a.step == b.step and a.t == b.t
        assert np.array_equal(a.positions, b.positions)
        assert np.array_equal(a.U, b.U) and np.array_equal(a.V, b.V)
        assert np.array_equal(a.fixed, b.fixed)
    assert ref.step == 7 and abs(ref.t - 0.7) < 1e-12


@pytest.mark.mpi
def test_restart_from_checkpoint_file_is_bit_identical(tmp_path):
    """Through the HDF5 checkpoint (not an in-memory copy): the solver's warm-start history
    (solver_guess, solver_guess_prev, prev_h) is part of the State, so a run resumed
    from the file repeats the uninterrupted one bit for bit."""
    from fluidbed_mpi.io import TrajectoryWriter, read_checkpoint
    scene = make_scene(**SMALL_CELL)
    ref = Simulation(scene, log_steps=False).run(6)
    first = Simulation(scene, log_steps=False)
    mid = first.run(3)
    assert mid.solver_guess_prev is not None and mid.prev_h > 0.0
    path = MPI.COMM_WORLD.bcast(str(tmp_path / "ck.h5"), root=0)
    with TrajectoryWriter(path, scene, MPI.COMM_WORLD, overwrite=True) as w:
        w.write_checkpoint(mid)
    _, back = read_checkpoint(path)
    assert np.array_equal(back.solver_guess_prev, mid.solver_guess_prev)
    cont = Simulation(scene, state=back, log_steps=False).run(3)
    assert cont.step == ref.step and cont.t == ref.t
    assert np.array_equal(cont.positions, ref.positions)
    assert np.array_equal(cont.U, ref.U) and np.array_equal(cont.V, ref.V)


@pytest.mark.mpi
def test_restart_at_st0_keeps_the_contact_memory(tmp_path):
    """St = 0 (the non-overlap constraint) on a packed heap: the contact impulses that
    warm-start the constraint (State.contact_keys / contact_impulses) go through the HDF5
    checkpoint, so the resumed run repeats the uninterrupted one bit for bit; a resume without
    them (a cold start) rests the same heap."""
    from test_contacts import jammed_heap
    from fluidbed_mpi.dynamics.collisions import CONTACT_GAP
    from fluidbed_mpi.io import TrajectoryWriter, read_checkpoint
    box, x, xf = jammed_heap(n=60, L=8.0, H=24.0)
    n = x.shape[0]
    scene = make_scene(box={"size": [float(v) for v in box.L]},
                       particles={"n_mobile": n, "init": "random"},
                       fixed_layer={"arrangement": "lattice", "count": [4, 4]},
                       physics={"hydrodynamics": "stokes_drag", "lubrication": False,
                                "stokes": 0.0, "u_inf": 0.0, "motion": "3d"},
                       time={"dt": 0.5, "t_end": 3.0, "scheme": "exp1",
                             "max_displacement": 0.5})
    state0 = State(0, 0.0, np.vstack([x, xf]), np.zeros((n, 3)), None,
                   np.r_[np.zeros(n, bool), np.ones(len(xf), bool)])
    ref = Simulation(scene, state=state0, log_steps=False).run(6)
    mid = Simulation(scene, state=state0, log_steps=False).run(3)
    assert mid.contact_keys is not None and mid.contact_keys.size > n
    path = MPI.COMM_WORLD.bcast(str(tmp_path / "ck.h5"), root=0)
    with TrajectoryWriter(path, scene, MPI.COMM_WORLD, overwrite=True) as w:
        w.write_checkpoint(mid)
    _, back = read_checkpoint(path)
    assert np.array_equal(back.contact_keys, mid.contact_keys)
    assert np.array_equal(back.contact_impulses, mid.contact_impulses)
    cont = Simulation(scene, state=back, log_steps=False).run(3)
    assert cont.step == ref.step and np.array_equal(cont.positions, ref.positions)
    cold = mid.copy()
    cold.contact_keys = cold.contact_impulses = None
    again = Simulation(scene, state=cold, log_steps=False).run(3)
    # the frictionless heap still slides into lower seats, so paths that differ by the
    # constraint's tolerance part by a few 0.01 a (measured: median 0.025 a after 3 steps);
    # the heap itself is the same: mean height within 0.004 a (measured)
    assert abs(again.positions[:n, 2].mean() - ref.positions[:n, 2].mean()) < CONTACT_GAP


def test_extrapolated_solver_guess():
    """The first solve of a sub-step starts from z0 + c (z0 - z_prev), c = (stage time)/h_prev:
    exact for unknowns linear in time; falls back to z0 without history."""
    sim = Simulation(make_scene(**SMALL_CELL), log_steps=False)
    z0, zp = np.full((15, 3), 2.0), np.full((15, 3), 1.0)
    sim._guess_prev, sim._prev_h = zp, 0.1
    assert np.array_equal(sim._extrapolated_guess(z0, 0.05, "exp2"), np.full((15, 3), 2.5))
    assert np.array_equal(sim._extrapolated_guess(z0, 0.1, "rk4"), np.full((15, 3), 2.5))
    sim._guess_prev = None
    assert sim._extrapolated_guess(z0, 0.1, "exp2") is z0


@pytest.mark.mpi
def test_one_and_all_ranks_agree():
    # thesis-like small cell, lubrication, tol 1e-8 (Krylov rtol 1e-9): a run on COMM_SELF
    # (one rank) and on COMM_WORLD agree to 1e-6 after 5 steps (solver tolerance, amplified
    # a little by the dynamics); y stays exactly fixed (quasi-2D)
    scene = make_scene(**SMALL_CELL, accuracy={"tol": 1e-8, "solver_tol": 1e-9})
    runs = []
    for comm in (PETSc.COMM_SELF, PETSc.COMM_WORLD):
        sim = Simulation(scene, comm=comm)
        y0 = sim.state.positions[:, 1].copy()
        s = sim.run(5)
        assert np.array_equal(s.positions[:, 1], y0)
        runs.append(s)
    a, b = runs
    assert np.abs(a.positions - b.positions).max() < 1e-6
    assert np.abs(a.U - b.U).max() < 1e-6 and np.abs(a.V - b.V).max() < 1e-6
    assert same_on_all_ranks(b.positions) and same_on_all_ranks(b.U)


# ----------------------------------------------------------------------------------------
# order of convergence


def order_problem():
    """Three spheres within lubrication range (gaps 0.5-1), random velocities, St given."""
    box = Box((10.0, 10.0, 10.0))
    x0 = np.array([[2.0, 5.0, 5.0], [5.0, 5.3, 5.2], [3.2, 5.5, 7.8]])
    U0 = np.array([[0.2, 0.0, 0.3], [-0.2, 0.1, 0.0], [0.1, -0.2, -0.3]])
    F = np.tile([0.0, 0.0, -1.0], (3, 1))

    def field_(x):
        s = TerminalVelocitySolver(PETSc.COMM_SELF, wrap(x, box), box, None, tol=1e-8,
                                   solver_tol=1e-9)
        try:
            return s.solve(F, np.zeros(3))[0]
        finally:
            s.destroy()
    return x0, U0, field_


@pytest.mark.parametrize("St", [1.0, 0.0])
def test_order_of_convergence(St):
    # errors at T = 1.6 for dt = 0.2, 0.1, 0.05 against RK4 at dt = 0.025 (its error, ~1e-9,
    # is far below the smallest exp2 error ~1e-5; solver noise ~1e-9 too); the fitted
    # order must be within 0.3 of 1 (exp1) and 2 (exp2), for the positions and the velocities
    x0, U0, field_ = order_problem()
    T = 1.6

    def run(scheme, dt):
        x, U = x0.copy(), U0.copy()
        V_prev = None                       # the multistep exp2ab's history
        for _ in range(round(T / dt)):
            V0 = field_(x)
            x, U, _ = integrator.step(scheme, x, U, dt, St, field_, V0=V0, V_prev=V_prev,
                                      h_prev=dt)
            V_prev = V0
        return x, U

    xr, Ur = run("rk4", 0.025)
    dts = np.array([0.2, 0.1, 0.05])
    for scheme, expected in (("exp1", 1.0), ("exp2", 2.0), ("exp2ab", 2.0)):
        ex, eu = [], []
        for dt in dts:
            x, U = run(scheme, dt)
            ex.append(np.abs(x - xr).max())
            eu.append(np.abs(U - Ur).max())
        px = np.polyfit(np.log(dts), np.log(ex), 1)[0]
        assert abs(px - expected) < 0.3, (scheme, ex, px)
        if St > 0:
            pu = np.polyfit(np.log(dts), np.log(eu), 1)[0]
            assert abs(pu - expected) < 0.3, (scheme, eu, pu)


# ----------------------------------------------------------------------------------------
# bad input


def test_bad_scenes_and_states(tmp_path):
    base = make_scene(**SMALL_CELL)
    with pytest.raises(ConfigError, match=r"time\.scheme"):
        apply_overrides(base, ["time.scheme=rk5"])
    with pytest.raises(ConfigError, match=r"physics\.stokes"):
        apply_overrides(base, ["physics.stokes=-1"])
    with pytest.raises(ConfigError, match=r"time\.max_displacement"):
        apply_overrides(base, ["time.max_displacement=0"])
    with pytest.raises(InputError, match=r"time\.scheme"):
        integrator.step("euler", np.zeros((1, 3)), np.zeros((1, 3)), 0.1, 1.0, lambda x: x)
    # file init: wrong shape, overlaps, quasi-2D y
    bad = tmp_path / "bad.npy"
    np.save(bad, np.zeros((5, 3)))
    sc = apply_overrides(base, ["particles.init=file", f"particles.file={bad}"])
    with pytest.raises(InputError, match=r"particles\.file.*shape"):
        initial_positions(sc)
    x = np.column_stack([np.linspace(1, 11, 12), np.ones(12), np.full(12, 8.0)])
    x[1] = x[0] + [1.0, 0.0, 0.0]
    np.save(bad, x)
    with pytest.raises(InputError, match=r"overlaps.*particles\.file"):
        initial_positions(sc)
    x[1, 1] = 1.5
    np.save(bad, x)
    with pytest.raises(InputError, match=r"particles\.file.*quasi2d"):
        initial_positions(sc)
    with pytest.raises(InputError, match=r"particles\.file.*no such file"):
        initial_positions(apply_overrides(base, ["particles.init=file",
                                                 f"particles.file={tmp_path / 'none.npy'}"]))
    with pytest.raises(InputError, match=r"particles\.n_mobile.*lattice"):
        initial_positions(apply_overrides(base, ["particles.n_mobile=200",
                                                 "particles.region_z=[2.0, 14.0]"]))
    # states that do not fit the scene
    x, fixed = initial_positions(base)
    with pytest.raises(InputError, match=r"state\.U"):
        Simulation(base, state=State(0, 0.0, x, np.zeros((3, 3)), None, fixed))
    with pytest.raises(InputError, match=r"state\.fixed"):
        Simulation(base, state=State(0, 0.0, x, np.zeros((12, 3)), None, fixed[:-1]))
    xo = x.copy()
    xo[1] = xo[0] + [0.5, 0.0, 0.0]
    with pytest.raises(InputError, match=r"state\.positions.*overlap"):
        Simulation(base, state=State(0, 0.0, xo, np.zeros((12, 3)), None, fixed))
    with pytest.raises(InputError, match=r"n_steps"):
        Simulation(base, state=State(0, 0.0, x, np.zeros((12, 3)), np.zeros((12, 3)),
                                     fixed)).run(-1)


def test_scene_ewald_knobs_reach_the_solver():
    """accuracy.ewald_xi / real_cutoff / window set in a scene are the parameters the run's
    far field uses (they were once ignored by the Simulation)."""
    scene = make_scene(**SMALL_CELL, accuracy={"ewald_xi": 0.7, "real_cutoff": 5.0,
                                                "window": "gaussian"})
    sim = Simulation(scene, log_steps=False)
    p = sim._solver.far.recip.params
    assert (p.xi, p.real_cutoff, p.window) == (0.7, 5.0, "gaussian")
    assert {"xi", "real_cutoff"} <= set(p.by_hand)
    sim.close()
    with pytest.raises(ConfigError, match=r"accuracy\.window"):
        make_scene(**SMALL_CELL, accuracy={"window": "kaiser"})
