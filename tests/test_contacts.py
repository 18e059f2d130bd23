"""The hard-core constraint of overdamped motion and the jammed-cluster fallback.

`collisions.project_overlaps` (St = 0, and the fallback of the elastic pass) against exact
two-sphere answers, a ring that fits its periodic box exactly, and jammed heaps on a fixed
lattice (the bed3d failure: >201000 elastic events in one sub-step of a settled bed).
"""
import numpy as np
import pytest

from fluidbed_mpi.dynamics.collisions import (CONTACT_GAP, collision_pairs, min_gap,
                                              project_overlaps, resolve_collisions)
from fluidbed_mpi.geometry import Box, wrap
from fluidbed_mpi.dynamics.packing import random_hard_spheres

# round-off overlap the constraint accepts (as the input checks do: distance >= 2 (1 - 1e-12))
ROUND_OFF = 2.5e-12


def lattice_layer(L, m, z=0.0):
    g = (np.arange(m) + 0.5) * L / m
    X, Y = np.meshgrid(g, g, indexing="ij")
    return np.c_[X.ravel(), Y.ravel(), np.full(m * m, z)]


def jammed_heap(n=120, L=8.8, H=40.0, seed=2):
    """A heap pressed onto a 4 x 4 fixed lattice (spacing L/4; 2.2 or 2: closed, no sphere falls
    through; at spacing 2 the fixed spheres touch, as in the old bed3d and thesis_tall, and the
    lowest mobile spheres, in the lattice's pockets, form touching rows that close around the
    periodic box): random spheres moved down by 0.5 a
    per pass and projected, until the heap stops sinking (every sphere resting on others)."""
    box = Box((L, L, H))
    xf = lattice_layer(L, int(L // 2))
    x = random_hard_spheres(n, box, seed=seed, z_range=(2.0, H - 2.0))
    down = np.zeros((n, 3))
    down[:, 2] = -1.0
    for _ in range(80):
        x = wrap(project_overlaps(x + 0.5 * down, box, xf)[0], box)
    return box, x, xf


@pytest.fixture(scope="module")
def heap():
    return jammed_heap()


@pytest.fixture(scope="module")
def heap_on_touching_lattice():
    return jammed_heap(L=8.0)


def test_projection_leaves_separated_spheres_alone():
    box = Box((10.0, 10.0, 10.0))
    x = random_hard_spheres(40, box, seed=1, min_gap=0.01)
    y, _, corrections, sweeps = project_overlaps(x, box)
    assert corrections == 0 and sweeps == 1
    assert np.array_equal(y, x)                       # bit-identical: nothing to do


def test_projection_of_two_spheres_and_of_a_sphere_on_a_fixed_one():
    # exact: an overlapping mobile pair moves half the overlap each way along the line of
    # centres (to the distance 2 + CONTACT_GAP), the centroid is unchanged; a sphere
    # overlapping a fixed one moves the whole overlap; carried approach velocities are removed
    box = Box((20.0, 20.0, 20.0))
    d = np.array([0.6, 0.0, 0.8])                     # unit line of centres
    x = np.array([[10.0, 10.0, 10.0], 10.0 + 1.5 * d + np.array([0, 10.0, 0])])
    x[1, 1] -= 10.0
    c = np.array([[1.0, 0.0, 0.0], [-1.0, 0.5, 0.0]])
    y, cv, corr, _ = project_overlaps(x, box, carried=c)
    sep = y[1] - y[0]
    assert np.linalg.norm(sep) == pytest.approx(2.0 + CONTACT_GAP, abs=1e-14)
    assert np.allclose(sep / np.linalg.norm(sep), d, atol=1e-14)
    assert np.allclose(y.mean(0), x.mean(0), atol=1e-14)
    assert np.allclose(cv.sum(0), c.sum(0), atol=1e-14)            # momentum conserved
    assert (cv[1] - cv[0]) @ d == pytest.approx(0.0, abs=1e-14)   # perfectly inelastic normal
    # the tangential parts are untouched
    t = lambda v: v - (v @ d) * d
    assert np.allclose(t(cv[0]), t(c[0]), atol=1e-14) and np.allclose(t(cv[1]), t(c[1]), atol=1e-14)
    xf = np.array([[10.0, 10.0, 5.0]])
    xm = np.array([[10.0, 10.0, 6.5]])
    y, cv, _, _ = project_overlaps(xm, box, xf, carried=np.array([[0.3, 0.0, -2.0]]))
    assert np.allclose(y, [[10.0, 10.0, 7.0 + CONTACT_GAP]], atol=1e-14)
    assert np.allclose(cv, [[0.3, 0.0, 0.0]], atol=1e-14)


def test_projection_of_a_ring_that_fits_its_box_exactly():
    # 17 spheres on a line in Lx = 34 (a quasi-2D row): the gaps around the periodic ring sum
    # to zero, so no gap can stay above 0; compressed by random moves, the projection must end
    # at contact everywhere (to round-off) rather than cycling for ever
    box = Box((34.0, 2.0, 20.0))
    rng = np.random.default_rng(3)
    x = np.c_[2.0 * np.arange(17) + 1.0, np.ones(17), np.full(17, 10.0)]
    x[:, 0] += rng.uniform(-0.2, 0.2, 17)
    y, _, _, sweeps = project_overlaps(x, box, quasi2d=True)
    g = min_gap(wrap(y, box), box, quasi2d=True)
    assert g >= -ROUND_OFF
    assert np.all(y[:, 1] == 1.0) and np.all(y[:, 2] == 10.0)    # stays in the row's line


def test_jammed_heap_elastic_pass_falls_back_to_the_constraint(heap_on_touching_lattice):
    # the settled-bed failure of bed3d and thesis_tall: on a touching fixed lattice the lowest
    # spheres form touching rows closed by the periodic box; pushed together, the elastic pass
    # re-bounced them without end (the old code raised CollisionError after 1000 + 200 N
    # events).  Now the pass stops at its event budget and redoes the sub-step as a constraint
    box, x, xf = heap_on_touching_lattice
    n = x.shape[0]
    fx = np.r_[np.zeros(n, bool), np.ones(len(xf), bool)]
    assert min_gap(np.vstack([x, xf]), box, fx) < CONTACT_GAP   # the heap is in contact
    rng = np.random.default_rng(0)
    w = rng.normal(0.0, 0.3, (n, 3))
    w[:, 2] -= 1.0
    # (a budget of one event per sphere: this pressed heap needs ~35 per sphere elastically;
    # the shipped budget, 200 + 50 N, is what an unending re-bounce exceeds)
    res = resolve_collisions(x, w, 0.25, box, xf, carried=w.copy(), max_events=n)
    assert res.fallback and res.mode == "constraint"
    xe = wrap(res.positions, box)
    assert min_gap(np.vstack([xe, xf]), box, fx) >= -ROUND_OFF
    # the contacts' approach in the carried velocities is removed (perfectly inelastic normal,
    # Gauss-Seidel: in a jammed heap it converges geometrically and slowly, so what is asserted
    # is that >= 95 % of the approach is gone after the _APPROACH_SWEEPS sweeps (measured:
    # 97.6 %), not 100 %; the positions, which never overlap, are what the constraint guarantees)
    xa = np.vstack([xe, xf])
    pi, pj, shift = collision_pairs(xa, n, box, 2.0 + 2.0 * CONTACT_GAP)
    r = xa[pj] + shift - xa[pi]
    nrm = r / np.linalg.norm(r, axis=1)[:, None]

    def approach(c):
        ca = np.vstack([c, np.zeros((len(xf), 3))])
        vn = np.einsum("ij,ij->i", ca[pj] - ca[pi], nrm)
        return -vn[vn < 0].sum()
    assert approach(res.carried) < 0.05 * approach(w)
    # the same sub-step as a constraint from the start gives the same positions
    res2 = resolve_collisions(x, w, 0.25, box, xf, contact="constraint")
    assert np.array_equal(res2.positions, res.positions)


def test_jammed_heap_on_an_open_lattice_stays_elastic(heap):
    # without closed rings of contacts a jammed heap is resolved by the exact elastic events
    # within the budget (no fallback), momentum conserved up to what the fixed layer takes
    box, x, xf = heap
    n = x.shape[0]
    fx = np.r_[np.zeros(n, bool), np.ones(len(xf), bool)]
    w = np.random.default_rng(1).normal(0.0, 0.3, (n, 3))
    w[:, 2] -= 1.0
    res = resolve_collisions(x, w, 0.25, box, xf, carried=w.copy())
    assert not res.fallback and res.total > n          # many events, all elastic
    assert min_gap(np.vstack([wrap(res.positions, box), xf]), box, fx) >= -ROUND_OFF
    # elastic: |w| changes only by exchanges and reflections: the kinetic energy is conserved
    assert abs((res.velocities ** 2).sum() - (w ** 2).sum()) <= 1e-10 * (w ** 2).sum()


@pytest.mark.parametrize("stokes", [0.0, 10.0])
def test_jammed_heap_steps_with_full_hydrodynamics(heap, stokes):
    # the heap as the initial state of a full Stokesian-dynamics run (far field + lubrication)
    # at St = 0 (constraint) and St = 10 (elastic, with fallback): a few steps at u_inf = 0.3
    # without CollisionError, without overlap, finite state
    from fluidbed_mpi.config import scene_from_dict
    from fluidbed_mpi.dynamics.simulation import Simulation, State
    box, x, xf = heap
    n = x.shape[0]
    scene = scene_from_dict(dict(output={"every": 10**6, "checkpoint_every": 10**6},
                       box={"size": [float(v) for v in box.L]},
                       particles={"n_mobile": n, "init": "random", "seed": 1},
                       fixed_layer={"arrangement": "lattice", "count": [4, 4]},
                       physics={"hydrodynamics": "full", "lubrication": True, "u_inf": 0.3,
                                "stokes": stokes, "motion": "3d"},
                       accuracy={"tol": 1e-3, "lub_cutoff": 4.0},
                       time={"dt": 0.1, "t_end": 1.0, "scheme": "exp2ab",
                             "max_displacement": 0.25}))
    fixed = np.r_[np.zeros(n, bool), np.ones(len(xf), bool)]
    sim = Simulation(scene, state=State(0, 0.0, np.vstack([x, xf]), np.zeros((n, 3)), None,
                                        fixed), log_steps=False)
    try:
        for _ in range(3):
            st = sim.step()
            assert st.min_gap >= -ROUND_OFF
        assert np.all(np.isfinite(sim.state.positions)) and np.all(np.isfinite(sim.state.U))
    finally:
        sim.close()


# -- the velocity level: contact impulses, their warm start and their keys -----------------

def _column(n=5, gap=0.01):
    """``n`` mobile spheres stacked straight up above one fixed sphere, gaps ``gap``."""
    box = Box((10.0, 10.0, 40.0))
    xf = np.array([[5.0, 5.0, 1.0]])
    x = np.array([[5.0, 5.0, 1.0 + (k + 1) * (2.0 + gap)] for k in range(n)])
    return box, x, xf


def _approach(x, v, box, xf, lam=None, sweeps=5000, tol=1e-13):
    """`_remove_approach` on the pairs of the contact band: (velocities, impulses, sweeps)."""
    from fluidbed_mpi.dynamics.collisions import CONTACT, _remove_approach
    nm = x.shape[0]
    x_all = np.ascontiguousarray(np.vstack([wrap(x, box), xf]))
    pi, pj, shift = collision_pairs(x_all, nm, box, CONTACT + 2.0 * CONTACT_GAP)
    lam = np.zeros(pi.size) if lam is None else np.array(lam, dtype=np.float64)
    v_all = np.ascontiguousarray(np.vstack([v, np.zeros((xf.shape[0], 3))]))
    used = _remove_approach(x_all, v_all, nm, pi, pj, np.ascontiguousarray(shift),
                            CONTACT + 2.0 * CONTACT_GAP, sweeps, lam, tol)
    return v_all[:nm], lam, used, (pi, pj, shift)


def test_velocity_level_carries_a_column_s_weight_exactly():
    # n spheres falling at U0 onto a fixed sphere, each resting on the one below: the answer
    # is rest (w = 0), with the impulses of a static column: the contact below sphere k
    # carries the spheres above it, 2 (n - k) in the half-each-way convention of a mobile
    # pair, and the fixed contact all n (the exact solution of the complementarity problem)
    box, x, xf = _column()
    n = x.shape[0]
    down = np.tile([0.0, 0.0, -1.0], (n, 1))
    v, lam, used, (pi, pj, _) = _approach(x, down, box, xf)
    assert used <= 5000 and np.abs(v).max() < 1e-10
    expect = np.where(pj >= n, float(n), 2.0 * (n - 1 - np.minimum(pi, pj)))
    assert np.allclose(lam, expect, atol=1e-9)
    # warm start from those impulses: the answer at once (one sweep that changes nothing)
    v2, lam2, used2, _ = _approach(x, down, box, xf, lam=lam)
    assert used2 == 1 and np.abs(v2).max() < 1e-10 and np.allclose(lam2, lam, atol=1e-12)


def test_velocity_level_lowers_an_impulse_found_too_large():
    # a warm start with every impulse twice its value (the column pushed upward) is brought back
    # to the same answer: an accumulated impulse can decrease (projected Gauss-Seidel), so
    # the warm start never leaves spheres separating that should rest
    box, x, xf = _column()
    down = np.tile([0.0, 0.0, -1.0], (x.shape[0], 1))
    v, lam, _, _ = _approach(x, down, box, xf)
    v2, lam2, used2, _ = _approach(x, down, box, xf, lam=2.0 * lam)
    assert used2 > 1 and np.abs(v2).max() < 1e-9 and np.allclose(lam2, lam, atol=1e-8)
    # a separating column (moving up) needs no impulse at all: every remembered one goes to 0
    v3, lam3, _, _ = _approach(x, -down, box, xf, lam=lam)
    assert lam3.max() < 1e-10 and np.allclose(v3, -down, atol=1e-10)


def test_velocity_level_on_a_heap_is_complementary(heap):
    # the jammed heap falling onto its lattice: no contact approaches, no impulse is negative,
    # and a contact that carries an impulse does not separate (lam (normal velocity) = 0),
    # to the sweeps' tolerance; warm-started from that answer the sweeps end at once
    box, x, xf = heap
    n = x.shape[0]
    down = np.tile([0.0, 0.0, -1.0], (n, 1))
    v, lam, used, (pi, pj, shift) = _approach(x, down, box, xf, sweeps=200000, tol=1e-11)
    assert used <= 200000
    x_all = np.vstack([wrap(x, box), xf])
    r = x_all[pj] + shift - x_all[pi]
    nrm = r / np.linalg.norm(r, axis=1)[:, None]
    v_all = np.vstack([v, np.zeros((xf.shape[0], 3))])
    dn = np.einsum("ij,ij->i", v_all[pj] - v_all[pi], nrm)     # separating > 0
    assert lam.min() >= 0.0 and (lam > 0).sum() > n
    assert dn.min() > -1e-8 and np.abs(lam * dn).max() < 1e-7
    _, lam2, used2, _ = _approach(x, down, box, xf, lam=lam, tol=1e-11)
    assert used2 <= 3


def test_contact_keys_do_not_depend_on_the_numbering(heap):
    # the spheres renumbered (as `_constrained` does, bottom-up): the same pair images get
    # the same keys, so the memory of one sub-step finds its contacts in the next
    from fluidbed_mpi.dynamics.collisions import contact_keys
    box, x, xf = heap
    n = x.shape[0]
    ids = np.random.default_rng(3).permutation(n)
    a = np.vstack([wrap(x, box), xf])
    b = np.vstack([wrap(x[ids], box), xf])
    ka = contact_keys(*collision_pairs(a, n, box, 2.5), box, a.shape[0])
    kb = contact_keys(*collision_pairs(b, n, box, 2.5), box, b.shape[0], n, ids)
    assert ka.size > n and np.unique(ka).size == ka.size
    assert np.array_equal(np.sort(ka), np.sort(kb))


def test_contact_memory_lookup():
    from fluidbed_mpi.dynamics.collisions import ContactMemory
    mem = ContactMemory.from_pairs(np.array([40, 7, 19, 3]), np.array([1.0, 0.0, 2.5, 0.5]))
    assert np.array_equal(mem.keys, [3, 19, 40]) and np.array_equal(mem.impulses, [0.5, 2.5, 1.0])
    assert np.array_equal(mem.lookup(np.array([19, 5, 3, 41, 40])), [2.5, 0.0, 0.5, 0.0, 1.0])
    assert np.array_equal(ContactMemory.empty().lookup(np.array([1, 2])), [0.0, 0.0])


def test_warm_started_constraint_agrees_with_a_cold_one(heap):
    # a free-draining sub-step of the heap with and without the memory of the previous one:
    # the same non-overlapping answer to the constraint's tolerance (its contact band)
    # (the sweeps saved are measured at scale: docs/solver_benchmarks.md §17)
    box, x, xf = heap
    n = x.shape[0]
    down = np.tile([0.0, 0.0, -1.0], (n, 1))
    first = resolve_collisions(x, down, 0.5, box, xf, contact="constraint")
    x1 = wrap(first.positions, box)
    cold = resolve_collisions(x1, down, 0.5, box, xf, contact="constraint")
    warm = resolve_collisions(x1, down, 0.5, box, xf, contact="constraint",
                              memory=first.contacts)
    assert first.contacts.keys.size > n
    mask = np.r_[np.zeros(n, bool), np.ones(len(xf), bool)]
    for r in (cold, warm):
        assert min_gap(np.vstack([wrap(r.positions, box), xf]), box, mask) >= -ROUND_OFF
    # both rest on the heap: they differ by less than the contact band's width
    assert np.abs(warm.positions - cold.positions).max() < 2.0 * CONTACT_GAP
