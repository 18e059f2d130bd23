"""``particles.settle_hydrodynamics``: how a settled bed is prepared ("model" or "stokes_drag").

Serial (every rank computes the same settled bed; the settle itself is collective and is run
on 2 ranks by the scene smoke test, tests/scene_smoke.py).  The cache is off here
(``cache=False``).
"""
import json
from pathlib import Path

import numpy as np
import pytest

from fluidbed_mpi.config import ConfigError, apply_overrides, load_scene, scene_from_dict
from fluidbed_mpi.dynamics.collisions import min_gap
from fluidbed_mpi.dynamics.placement import fixed_layer_positions
from fluidbed_mpi.dynamics.settling import settle_bed, settle_key
from fluidbed_mpi.geometry import Box

DATA = Path(__file__).resolve().parent / "data"


def _bed(**particles):
    """A small 3D bed: mobile spheres above a touching 4 x 4 fixed lattice in (8, 8, Lz)."""
    p = {"n_mobile": 32, "init": "settled", "seed": 2, "region_z": [2.5, 8.0]}
    p.update(particles)
    return scene_from_dict({"box": {"size": [8.0, 8.0, 12.0]}, "particles": p,
                            "fixed_layer": {"arrangement": "lattice", "count": [4, 4]},
                            "physics": {"motion": "3d"}, "accuracy": {"lub_cutoff": 4.0}})


def test_settle_hydrodynamics_is_validated_and_defaults_to_model():
    assert load_scene("bed3d").particles.settle_hydrodynamics == "model"
    with pytest.raises(ConfigError, match=r"particles\.settle_hydrodynamics.*\"model\", "
                                          r"\"stokes_drag\""):
        apply_overrides(load_scene("bed3d"), ["particles.settle_hydrodynamics=free"])


def test_settle_hydrodynamics_is_part_of_the_cache_key():
    a = _bed()
    b = _bed(settle_hydrodynamics="stokes_drag")
    assert settle_key(a, 10, 1e-3) != settle_key(b, 10, 1e-3)


def test_free_draining_key_ignores_what_it_does_not_use():
    # free draining solves nothing: the Ewald split, lubrication and solver method leave its key
    # (and so its cached bed) alone; the model's settle depends on them
    fd = _bed(settle_hydrodynamics="stokes_drag")
    model = _bed()
    for ov in (["accuracy.ewald_xi=0.7"], ["physics.lubrication=false"], ["accuracy.tol=1e-3"],
               ["solver.method=direct"]):
        assert settle_key(apply_overrides(fd, ov), 10, 1e-3) == settle_key(fd, 10, 1e-3)
        assert settle_key(apply_overrides(model, ov), 10, 1e-3) != settle_key(model, 10, 1e-3)
    assert settle_key(apply_overrides(fd, ["particles.seed=5"]), 10, 1e-3) != settle_key(
        fd, 10, 1e-3)


def test_model_settle_is_main_s_code_path():
    # The default ("model") must settle exactly as before the knob: the fixture holds the
    # positions that main's code (commit in the file) gave for this tiny bed, 10 steps, dense
    # direct solve (deterministic: no Krylov iteration count that round-off could change).
    # Bit-identical on the machine that made it (checked); 1e-9 a allows another BLAS's
    # round-off, amplified by 10 steps of contacts, and is still 1e6 below any change of
    # the algorithm (a changed step moves spheres by ~0.1-1 a).
    ref = np.load(DATA / "settled_tiny3d_main.npz")
    sc = scene_from_dict({"box": {"size": [8.0, 8.0, 14.0]},
                          "particles": {"n_mobile": 12, "init": "settled", "seed": 3,
                                        "region_z": [3.0, 12.0], "settle_steps": 10},
                          "fixed_layer": {"arrangement": "lattice", "count": [4, 4]},
                          "physics": {"motion": "3d"}, "solver": {"method": "direct"}})
    res = settle_bed(sc, None, fixed_layer_positions(sc), max_steps=10, cache=False)
    assert res.hydrodynamics == "model" and res.record()["hydrodynamics"] == "model"
    np.testing.assert_allclose(res.positions, ref["positions"], rtol=0, atol=1e-9)


def test_both_preparations_end_in_a_packed_bed_at_rest_on_the_lattice():
    # The same 32 spheres settled by the model (60 steps) and free draining (30 steps) both
    # end packed on the lattice: no overlap, and mean heights within 16% of each other.
    # Why 16%: H ~ 1/phi_bed, and frictionless random packings lie between random loose
    # (phi ~ 0.55) and random close packing (~0.64), a ratio of 1.16; a bed still falling
    # fails (the placement's mean height 5.25 a is ~2.2x the settled ~2.4 a; measured: model
    # 2.43, stokes_drag 2.43 a).
    runs = {}
    for how, steps in (("model", 60), ("stokes_drag", 30)):
        sc = _bed(settle_hydrodynamics=how, settle_steps=steps)
        xf = fixed_layer_positions(sc)
        res = settle_bed(sc, None, xf, max_steps=steps, cache=False)
        x = np.vstack([res.positions, xf])
        fixed = np.r_[np.zeros(sc.particles.n_mobile, bool), np.ones(len(xf), bool)]
        # no overlap beyond round-off (the input checks' 2 (1 - 1e-12))
        assert min_gap(x, Box(sc.box.size), fixed, False) >= -2.5e-12, how
        rec = res.record()
        json.dumps(rec)                                   # what the output file stores
        assert rec["hydrodynamics"] == how
        # how it ended is recorded: converged, or the budget used up
        assert rec["converged"] or (rec["steps"] == steps and "budget" in rec["status"])
        # every sphere rests above the lattice (centres >= sqrt(2) a: a square-pocket seat)
        # and below the placement's top
        z = res.positions[:, 2]
        assert z.min() > np.sqrt(2.0) - 1e-6 and z.max() < 8.0, how
        runs[how] = res
    assert runs["model"].solves > 0
    h_m, h_s = runs["model"].height, runs["stokes_drag"].height
    assert abs(h_m / h_s - 1.0) < 0.16, (h_m, h_s)


def test_drift_speed_sees_drift_and_not_jiggle():
    """The settle criterion (`settling._drift_speed`): spheres jiggling about fixed places by
    +-0.05 a every step (the constraint's back-and-forth in a bed at rest) have a drift far below
    one step's speed; spheres drifting at v keep drift v whatever the jiggle on top."""
    from fluidbed_mpi.dynamics.settling import SETTLE_WINDOW, _drift_speed
    rng = np.random.default_rng(4)
    n, w = 500, SETTLE_WINDOW
    base = rng.uniform(0, 10, (n, 3))
    jiggle = [base + rng.choice([-0.05, 0.05], (n, 3)) for _ in range(2 * w)]
    step = np.mean(np.linalg.norm(jiggle[-1] - jiggle[-2], axis=1))     # ~0.1 a per step of 1
    still = _drift_speed(jiggle, 1.0)
    # independent +-0.05 a per component: the mean of w of them has sd 0.05 / sqrt(w) per
    # component, the difference of two means sqrt(2) x that, its norm ~ sqrt(3) x, over w steps
    expect = np.sqrt(3.0 * 2.0) * 0.05 / np.sqrt(w) / w
    assert step > 0.08 and 0.5 * expect < still < 1.5 * expect and still < 1e-3
    v = 0.01
    drift = [x + np.array([0.0, 0.0, -v]) * k for k, x in enumerate(jiggle)]
    assert abs(_drift_speed(drift, 1.0) - v) < 0.3 * v
    # fewer than four configurations: the end-to-end displacement
    assert _drift_speed(drift[:3], 1.0) == pytest.approx(
        np.mean(np.linalg.norm(drift[2] - drift[0], axis=1)) / 2.0)


def test_model_settle_stops_on_its_criterion():
    # the 32-sphere bed settled by the model reaches the criterion before its budget (measured:
    # step 103 of 200, drift 9.9e-4 U0), never before two windows; and it is at rest: one
    # step's speed is 5e-8 U0 at the end (the contact impulses of the constraint's velocity
    # level, warm-started from step to step, carry the bed's weight; before that warm start one
    # step's speed stayed at ~0.01 U0, a jiggle that the criterion averaged out)
    from fluidbed_mpi.dynamics.settling import SETTLE_TOL, SETTLE_WINDOW
    sc = _bed(settle_steps=200)
    res = settle_bed(sc, None, fixed_layer_positions(sc), max_steps=200, cache=False)
    assert res.converged and "converged" in res.status
    assert 2 * SETTLE_WINDOW <= res.steps < 200
    assert res.mean_speed < SETTLE_TOL and res.step_speed < 1e-2 * SETTLE_TOL
    rec = res.record()
    assert rec["window"] == SETTLE_WINDOW and rec["step_speed"] == res.step_speed


def test_collision_gap_does_not_reach_the_settling():
    # the settled bed is prepared at St = 0 with the non-overlap constraint, which has no bounce
    # gap: a scene with physics.collision_gap > 0 settles (it once raised ConfigError: "needs
    # stokes > 0"), to the same bed as without the gap (same key, same positions bit for bit:
    # the gap never reaches the settling run)
    sc = scene_from_dict({"box": {"size": [8.0, 8.0, 14.0]},
                          "particles": {"n_mobile": 12, "init": "settled", "seed": 3,
                                        "region_z": [3.0, 12.0], "settle_steps": 10},
                          "fixed_layer": {"arrangement": "lattice", "count": [4, 4]},
                          "physics": {"motion": "3d"}, "solver": {"method": "direct"}})
    gap = apply_overrides(sc, ["physics.collision_gap=0.05"])
    assert settle_key(gap, 10, 1e-3) == settle_key(sc, 10, 1e-3)
    a = settle_bed(sc, None, fixed_layer_positions(sc), max_steps=10, cache=False)
    b = settle_bed(gap, None, fixed_layer_positions(gap), max_steps=10, cache=False)
    assert np.array_equal(a.positions, b.positions)
