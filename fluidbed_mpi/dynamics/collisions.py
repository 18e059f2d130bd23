"""Elastic hard-core collisions: spheres (radius 1) never overlap (physics.md §2).

Method: event-driven on the ballistic path of each (sub)step
--------------------------------------------------------------
The integrator proposes, for every mobile sphere a, a move ``d_a`` over a sub-step of length
``h`` (at most ``time.max_displacement``, so the exponential path is very nearly straight).
Over the sub-step each sphere is moved *ballistically* along that chord, with velocity
``w_a = d_a / h``; fixed spheres are at rest.  Contacts along these straight paths are found
exactly (the root of ``|r + dw t|^2 = (2 + g)^2``, a quadratic; ``g`` = ``bounce_gap``, 0 for
the thesis's smooth spheres) and processed in time order, as in event-driven hard-sphere
molecular dynamics:

* mobile-mobile: the normal components of the two velocities are exchanged (equal masses),
  which conserves momentum and kinetic energy exactly;
* mobile-fixed: the normal component of the mobile sphere's velocity is reversed.

``n`` is the unit line of centres at contact.  The same normal exchange/reflection is applied
at the same event to the *physical* velocity U of the integrator (``carried``), provided U
itself approaches along ``n`` (a pair whose U already separates is left alone); so collisions
conserve the momentum and energy of U too.  After an event only the pairs that involve one of
the two spheres are re-timed (a sphere carries its own clock, so nothing else is touched).

Why ballistic chords and not the exact exponential path: the chord and the path differ by
``O(h^2 |U - V| / St)``, far below the sub-step move, and contact times on straight lines are
exact roots of a quadratic; after a collision the rest of the sub-step continues along the
reflected chord (the velocity change enters the relaxation from the next sub-step on).

Periodic images: pairs come from `geometry.image_pairs` with a cut-off ``2 + 2 v_max h``
(two spheres each moving at most ``v_max h`` can close a gap of at most twice that); a
collision can raise a speed above ``v_max`` (an exchange gives at most ``sqrt(2) v_max``), and
then the pass stops at that event, re-searches pairs and goes on.  A sphere's own images move
with it and never collide (``j == i`` skipped).  Quasi-2D: velocities have no y component and
only pairs at the same y are considered (an image at ``y +- Ly`` is at least ``Ly >= 2`` away
and stays so), so the normal, and every exchange, is in the x-z plane.

All of this runs in one compiled (Numba) kernel; Python only loops over the rare re-searches.
Units: lengths in a, velocities in U0, time in a/U0.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from ..geometry import Box, image_pairs, wrap
from ..profiling import profiled

__all__ = ["CollisionError", "CollisionResult", "resolve_collisions", "project_overlaps",
           "collision_pairs", "min_gap", "CONTACT", "CONTACT_GAP", "CONTACT_MODES",
           "MAX_BOUNCE_GAP", "ContactMemory", "contact_keys"]

#: contact centre distance of two unit spheres (a)
CONTACT = 2.0
#: in quasi-2D, pairs whose y separation exceeds this (a) are periodic y-images, never in contact
_QUASI2D_DY = 1e-6
#: ``resolve_collisions(contact=...)``: event-driven elastic collisions, or the non-overlap
#: constraint of overdamped motion
CONTACT_MODES = ("elastic", "constraint")
#: surface gap (a) at which the constraint leaves two spheres it separated: a resting contact
#: (a roughness scale).  The constraint accepts a pair at CONTACT_GAP / 2 or more.  Why not
#: ~0: a settled bed then has hundreds of contacts at gaps ~1e-9..1e-12, where the lubrication
#: resistance (~1/gap) makes the terminal-velocity solve break down (measured: a jammed heap
#: of 120 spheres, GMRES DIVERGED_BREAKDOWN with contacts at 1e-9; the default thesis cell's
#: settling broke down after ~100 steps with CONTACT_GAP = 1e-6).  1e-2 a is the order of the
#: surface roughness of real particles, and of the gaps the elastic dynamics leaves
CONTACT_GAP = 1e-2
#: largest ``bounce_gap`` (a) of the elastic collisions (`resolve_collisions`): a roughness
#: model, not a soft shell; beyond a tenth of a radius the spheres are no longer the model's
MAX_BOUNCE_GAP = 0.1
#: the elastic pass allows ELASTIC_EVENTS_BASE + ELASTIC_EVENTS_PER_SPHERE * N_m events per
#: sub-step before it takes the cluster for jammed and falls back to the constraint; a
#: fluidized bed needs far fewer (thesis cell: at most a few events per sphere and step)
ELASTIC_EVENTS_BASE = 200
ELASTIC_EVENTS_PER_SPHERE = 50
#: sweeps the projection may take before it gives up (CollisionError)
PROJECTION_MAX_SWEEPS = 40000
#: sweeps removing approach velocities at contacts (converges geometrically; what is left
#: only makes the next sub-step's projection do a little more: positions never overlap)
_APPROACH_SWEEPS = 500
_APPROACH_TOL = 1e-12
#: a sphere may move this far (a) in the projection before the pair list is searched again
_PROJECTION_DRIFT = 0.5
#: over-relaxation of the projection's first phase (1: none; > 1 converges faster in tall
#: stacks but overshoots: an isolated pair would end farther apart than the nearest
#: configuration), and its sweeps before the second phase is tried
_PROJECTION_OMEGA = 1.0
_PROJECTION_PHASE1_SWEEPS = 20000


class CollisionError(RuntimeError):
    """The hard-core constraint could not be resolved in one sub-step (the projection did not
    converge)."""


@dataclass
class CollisionResult:
    """Outcome of one ballistic pass.

    Attributes
    ----------
    positions : (N_mobile, 3) float64 -- end positions, not wrapped (start + displacement)
    velocities : (N_mobile, 3) float64 -- chord velocities after the collisions
    carried : (N_mobile, 3) float64 or None -- the carried (physical) velocities after them
    mobile : int -- mobile-mobile collisions
    fixed : int -- mobile-fixed collisions
    searches : int -- pair searches (1 unless a collision raised a speed above the bound)
    mode : "elastic" (events) or "constraint" (overlap projection: St = 0, or a fallback)
    fallback : the elastic pass found a jammed cluster and the constraint resolved the sub-step
    corrections : pair corrections of the projection (0 in elastic mode)
    sweeps : projection sweeps (0 in elastic mode)
    contacts : `ContactMemory` or None -- the contact impulses of the constraint (its warm
        start for the next sub-step; None in elastic mode)
    """

    positions: np.ndarray
    velocities: np.ndarray
    carried: np.ndarray | None
    mobile: int
    fixed: int
    searches: int
    mode: str = "elastic"
    fallback: bool = False
    corrections: int = 0
    sweeps: int = 0
    contacts: "ContactMemory | None" = None

    @property
    def total(self) -> int:
        return self.mobile + self.fixed


def collision_pairs(x_all: np.ndarray, n_mobile: int, box: Box, cutoff: float,
                    quasi2d: bool = False):
    """Candidate pairs ``(i, j, shift)`` for the event loop, from wrapped positions ``x_all``.

    ``x_all``: (N, 3) float64 mobile spheres first (``0..n_mobile-1``), then fixed ones.  Each
    mobile-mobile pair (image) appears once with ``i < j``; mobile-fixed pairs with ``i`` mobile;
    fixed-fixed pairs and a sphere's own images are left out.  ``shift`` (P, 3) is the image
    offset ``n L`` so that ``r_ij = x_j + shift - x_i``.
    """
    pi, pj, r = image_pairs(x_all, box, cutoff, rows=np.arange(n_mobile, dtype=np.int64))
    keep = (pi < pj)                                  # j mobile with j > i, or j fixed
    if quasi2d:
        keep &= np.abs(r[:, 1]) < _QUASI2D_DY
    pi, pj, r = pi[keep], pj[keep], r[keep]
    shift = r - (x_all[pj] - x_all[pi])
    # the shift is an integer number of box lengths: round it so that it carries no round-off
    L = box.L
    shift = np.round(shift / L) * L
    return pi, pj, shift


@numba.njit(cache=True)
def _pair_time(k, tnow, p, tl, w, pi, pj, shift, bounce2):
    """Absolute time of the next contact of pair k from ``tnow`` on (inf if none); contact is
    the centre distance ``sqrt(bounce2)`` (a; ``(2 + bounce_gap)^2``)."""
    i = pi[k]
    j = pj[k]
    r0 = (p[j, 0] + w[j, 0] * (tnow - tl[j]) + shift[k, 0]) - (p[i, 0] + w[i, 0] * (tnow - tl[i]))
    r1 = (p[j, 1] + w[j, 1] * (tnow - tl[j]) + shift[k, 1]) - (p[i, 1] + w[i, 1] * (tnow - tl[i]))
    r2 = (p[j, 2] + w[j, 2] * (tnow - tl[j]) + shift[k, 2]) - (p[i, 2] + w[i, 2] * (tnow - tl[i]))
    d0 = w[j, 0] - w[i, 0]
    d1 = w[j, 1] - w[i, 1]
    d2 = w[j, 2] - w[i, 2]
    b = r0 * d0 + r1 * d1 + r2 * d2
    if b >= 0.0:                    # separating (or no relative motion): no contact ahead
        return np.inf
    c = r0 * r0 + r1 * r1 + r2 * r2 - bounce2
    if c <= 0.0:                    # touching (to round-off) and approaching: collide now
        return tnow
    a = d0 * d0 + d1 * d1 + d2 * d2
    disc = b * b - a * c
    if disc <= 0.0:
        return np.inf
    # smaller root of a t^2 + 2 b t + c = 0 in the cancellation-free form
    return tnow + c / (-b + math.sqrt(disc))


@numba.njit(cache=True)
def _event_loop(p, w, cv, use_c, n_mobile, pi, pj, shift, adj_ptr, adj, h, vmax2, max_events,
                bounce2, out):
    """Advance ``p`` by ``w`` over ``h`` with elastic collisions (in place).

    Returns 0 when done (p at time h), 1 when a collision raised a speed above the pair-list
    bound (p at the event time, stored in out[2]), 2 when max_events were exceeded.
    out[0], out[1]: mobile-mobile and mobile-fixed collision counts (accumulated).
    """
    n_all = p.shape[0]
    npair = pi.shape[0]
    tl = np.zeros(n_all)
    tp = np.empty(npair)
    for k in range(npair):
        tp[k] = _pair_time(k, 0.0, p, tl, w, pi, pj, shift, bounce2)
    status = 0
    tstop = h
    nev = 0
    while npair > 0:
        k = 0
        tmin = tp[0]
        for q in range(1, npair):
            if tp[q] < tmin:
                tmin = tp[q]
                k = q
        if not (tmin <= h):
            break
        t = tmin
        i = pi[k]
        j = pj[k]
        for c in range(3):
            p[i, c] += w[i, c] * (t - tl[i])
            p[j, c] += w[j, c] * (t - tl[j])
        tl[i] = t
        tl[j] = t
        r0 = p[j, 0] + shift[k, 0] - p[i, 0]
        r1 = p[j, 1] + shift[k, 1] - p[i, 1]
        r2 = p[j, 2] + shift[k, 2] - p[i, 2]
        rn = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
        n0 = r0 / rn
        n1 = r1 / rn
        n2 = r2 / rn
        if j < n_mobile:
            # equal masses: exchange the normal components
            dn = (w[j, 0] - w[i, 0]) * n0 + (w[j, 1] - w[i, 1]) * n1 + (w[j, 2] - w[i, 2]) * n2
            w[i, 0] += dn * n0
            w[i, 1] += dn * n1
            w[i, 2] += dn * n2
            w[j, 0] -= dn * n0
            w[j, 1] -= dn * n1
            w[j, 2] -= dn * n2
            if use_c:
                dc = ((cv[j, 0] - cv[i, 0]) * n0 + (cv[j, 1] - cv[i, 1]) * n1
                      + (cv[j, 2] - cv[i, 2]) * n2)
                if dc < 0.0:
                    cv[i, 0] += dc * n0
                    cv[i, 1] += dc * n1
                    cv[i, 2] += dc * n2
                    cv[j, 0] -= dc * n0
                    cv[j, 1] -= dc * n1
                    cv[j, 2] -= dc * n2
            out[0] += 1
        else:
            # fixed partner: reflect the normal velocity of the mobile sphere
            vn = w[i, 0] * n0 + w[i, 1] * n1 + w[i, 2] * n2
            w[i, 0] -= 2.0 * vn * n0
            w[i, 1] -= 2.0 * vn * n1
            w[i, 2] -= 2.0 * vn * n2
            if use_c:
                cn = cv[i, 0] * n0 + cv[i, 1] * n1 + cv[i, 2] * n2
                if cn > 0.0:
                    cv[i, 0] -= 2.0 * cn * n0
                    cv[i, 1] -= 2.0 * cn * n1
                    cv[i, 2] -= 2.0 * cn * n2
            out[1] += 1
        # re-time every pair that involves i or j
        for s in range(2):
            a = i if s == 0 else j
            if a >= n_mobile:
                continue
            for q in range(adj_ptr[a], adj_ptr[a + 1]):
                kk = adj[q]
                tp[kk] = _pair_time(kk, t, p, tl, w, pi, pj, shift, bounce2)
        nev += 1
        si = w[i, 0] * w[i, 0] + w[i, 1] * w[i, 1] + w[i, 2] * w[i, 2]
        sj = w[j, 0] * w[j, 0] + w[j, 1] * w[j, 1] + w[j, 2] * w[j, 2]
        if si > vmax2 or sj > vmax2:
            status = 1
            tstop = t
            break
        if nev >= max_events:
            status = 2
            tstop = t
            break
    for a in range(n_all):
        for c in range(3):
            p[a, c] += w[a, c] * (tstop - tl[a])
    out[2] = tstop
    return status


@numba.njit(cache=True, inline="always")
def _pair_vector(p, shift, i, j, k):
    """Centre vector ``r = p_j + shift_k - p_i`` of pair k and its length ``d``."""
    r0 = p[j, 0] + shift[k, 0] - p[i, 0]
    r1 = p[j, 1] + shift[k, 1] - p[i, 1]
    r2 = p[j, 2] + shift[k, 2] - p[i, 2]
    return r0, r1, r2, math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)


@numba.njit(cache=True, inline="always")
def _moved2(p, p0, a):
    """Squared distance of sphere ``a`` from its position ``p0[a]``."""
    d0 = p[a, 0] - p0[a, 0]
    d1 = p[a, 1] - p0[a, 1]
    d2 = p[a, 2] - p0[a, 2]
    return d0 * d0 + d1 * d1 + d2 * d2


@numba.njit(cache=True)
def _project_overlaps(p, n_mobile, pi, pj, shift, order, omega, target, d_ok, max_sweeps,
                      p0, drift_max, out):
    """Gauss-Seidel projection of ``p`` (in place) onto ``|r_k| >= d_ok`` for every pair k.

    A pair closer than ``d_ok`` is set to the centre distance ``target`` (slightly above
    2) along its line of centres: a mobile-mobile pair moves half each way (the move
    conserves the pair's centroid), a mobile-fixed pair moves the mobile sphere alone.  Sweeps
    repeat until one finds no pair below ``d_ok`` (converged), ``max_sweeps`` are used, or, at
    the end of a sweep, a sphere is more than ``drift_max`` from where the pair list was built
    (``p0``; the caller then re-searches pairs and goes on from these positions).  Why at the
    end of a sweep and not at the first sphere that drifts: in a large bed some sphere drifts
    in nearly every sweep while spheres land on the heap, and stopping there re-searched the
    whole pair list for each of them (measured: 41 searches in the first settle step of
    bed3d_1e5, 0.14 s each).  Nothing is lost by finishing the sweep: a pair missing from the
    list can only be missed for the rest of that sweep; it is found by the re-search, and
    convergence needs a sweep without corrections *and* without drift.

    ``omega`` > 1 over-relaxes each correction (projected SOR; 1 in use, see
    _PROJECTION_OMEGA); the pairs are swept in ``order`` (bottom-up by the height of their lower
    sphere, the direction in which a stack pressed into the fixed layer must be lifted: a stack
    needs a number of sweeps that grows with its height).

    Returns 0 converged, 1 re-search needed, 2 not converged.  out[0] += sweeps,
    out[1] += corrections, out[2] = the largest overlap ``2 - |r|`` seen in the last sweep.
    """
    npair = pi.shape[0]
    for sweep in range(max_sweeps):
        worst = 0.0
        # converged means a sweep that corrects nothing: a correction of a pair in the band
        # (2, d_ok) leaves worst at 0 but can push a pair visited earlier in this sweep into
        # overlap (measured: 1e-3 a overlaps left in a free-draining settle)
        fixes = 0
        for q in range(npair):
            k = order[q]
            i = pi[k]
            j = pj[k]
            r0, r1, r2, d = _pair_vector(p, shift, i, j, k)
            if d >= d_ok:
                continue
            if d < 1e-12:               # coincident centres (never from a sub-step's move):
                r2 = d = 1e-12          # separate them vertically
            if 2.0 - d > worst:
                worst = 2.0 - d
            out[1] += 1
            fixes += 1
            push = omega * (target - d) / d
            if j < n_mobile:
                hp = 0.5 * push
                for c in range(3):
                    rc = r0 if c == 0 else (r1 if c == 1 else r2)
                    p[i, c] -= hp * rc
                    p[j, c] += hp * rc
            else:
                for c in range(3):
                    rc = r0 if c == 0 else (r1 if c == 1 else r2)
                    p[i, c] -= push * rc
        out[2] = worst
        drifted = False
        if fixes:
            for a in range(n_mobile):
                if _moved2(p, p0, a) > drift_max * drift_max:
                    drifted = True
                    break
        if drifted:
            out[0] += sweep + 1
            return 1
        if fixes == 0:
            out[0] += sweep + 1
            return 0
    out[0] += max_sweeps
    return 2


@numba.njit(cache=True)
def _remove_approach(p, cv, n_mobile, pi, pj, shift, contact, max_sweeps, lam, tol):
    """Perfectly inelastic normal contacts for the velocities ``cv`` (in place).

    For every pair closer than ``contact`` (centre distance) the normal velocity impulse
    ``lam[k] >= 0`` (U0; in/out) is found such that no contact approaches along its line of
    centres n and no impulse pulls (``lam[k] (relative normal velocity) = 0``): a mobile pair
    i, j gets ``cv_i -= lam n / 2, cv_j += lam n / 2`` (momentum conserved, energy lost), a
    sphere on a fixed one ``cv_i -= lam n``.  Projected Gauss-Seidel on the accumulated
    impulses (Moreau / Jean's contact dynamics): an impulse found too large by a later pair
    is lowered again, down to 0, so the sweeps converge to the complementarity solution
    rather than to the first one-sided answer.

    Warm start: the ``lam`` passed in are applied first (pairs at or beyond ``contact`` get
    0).  With the impulses of the previous sub-step, a bed resting on the fixed layer starts
    near its answer (the load of the spheres above is carried by the same contacts): a cold
    start carries the load down about one layer of the heap per sweep or slower.  Measured: the
    jammed heap of tests/test_contacts.py ends in <= 3 sweeps from its own answer; in the
    free-draining settle of bed3d_1e4 (spheres still sliding) the sweeps still reach their
    limit, but the load left over is small, and the position projection's sweeps fell 4-5x
    (docs/solver_benchmarks.md §17).  Sweeps stop when no impulse changes by more than ``tol``
    (U0).
    Returns the sweeps used (``max_sweeps + 1`` if not settled; the remainder is then left).
    """
    npair = pi.shape[0]
    for k in range(npair):
        if lam[k] == 0.0:
            continue
        i = pi[k]
        j = pj[k]
        r0, r1, r2, d = _pair_vector(p, shift, i, j, k)
        if d >= contact or lam[k] < 0.0:
            lam[k] = 0.0
            continue
        g = (0.5 if j < n_mobile else 1.0) * lam[k] / d
        cv[i, 0] -= g * r0
        cv[i, 1] -= g * r1
        cv[i, 2] -= g * r2
        if j < n_mobile:
            cv[j, 0] += g * r0
            cv[j, 1] += g * r1
            cv[j, 2] += g * r2
    for sweep in range(max_sweeps):
        changed = False
        for k in range(npair):
            i = pi[k]
            j = pj[k]
            r0, r1, r2, d = _pair_vector(p, shift, i, j, k)
            if d >= contact:
                continue
            n0 = r0 / d
            n1 = r1 / d
            n2 = r2 / d
            if j < n_mobile:
                # relative normal velocity (separating > 0); an impulse dl raises it by dl
                dn = ((cv[j, 0] - cv[i, 0]) * n0 + (cv[j, 1] - cv[i, 1]) * n1
                      + (cv[j, 2] - cv[i, 2]) * n2)
                new = lam[k] - dn
                if new < 0.0:
                    new = 0.0
                dl = new - lam[k]
                if dl > tol or dl < -tol:
                    lam[k] = new
                    h = 0.5 * dl
                    cv[i, 0] -= h * n0
                    cv[i, 1] -= h * n1
                    cv[i, 2] -= h * n2
                    cv[j, 0] += h * n0
                    cv[j, 1] += h * n1
                    cv[j, 2] += h * n2
                    changed = True
            else:
                # velocity into the fixed sphere (approaching > 0); an impulse dl lowers it by dl
                cn = cv[i, 0] * n0 + cv[i, 1] * n1 + cv[i, 2] * n2
                new = lam[k] + cn
                if new < 0.0:
                    new = 0.0
                dl = new - lam[k]
                if dl > tol or dl < -tol:
                    lam[k] = new
                    cv[i, 0] -= dl * n0
                    cv[i, 1] -= dl * n1
                    cv[i, 2] -= dl * n2
                    changed = True
        if not changed:
            return sweep + 1
    return max_sweeps + 1


#: image offsets n = shift / L enter a pair's key with this base (|n_c| <= 3: a cut-off below
#: 3 box lengths; the contact cut-offs are ~2 a and every box side is > 2 a)
_KEY_IMAGE_BASE = 8


def contact_keys(pi: np.ndarray, pj: np.ndarray, shift: np.ndarray, box: Box,
                 n_all: int, n_mobile: int | None = None,
                 ids: np.ndarray | None = None) -> np.ndarray:
    """One int64 key per pair image ``(i, j, n)`` (``shift = n L``), the same in every sub-step
    while both spheres stay in the box (a sphere wrapped across a face changes its pairs' n,
    and so their keys: their memory is dropped, a cold start for those pairs only).

    ``ids`` (n_mobile,), if given: the mobile spheres are numbered ``ids[i]`` in the key (the
    caller's numbers when the pairs come from renumbered spheres; the fixed ones, from
    ``n_mobile`` on, keep theirs).  A mobile pair is keyed from its lower number, with the
    image offset seen from that end, so both numberings give the same key."""
    pi = np.asarray(pi, np.int64)
    pj = np.asarray(pj, np.int64)
    shift = np.asarray(shift, np.float64)
    if ids is not None:
        mob = pj < n_mobile
        oi = ids[pi]
        oj = pj.copy()
        oj[mob] = ids[pj[mob]]
        swap = mob & (oj < oi)
        pi = np.where(swap, oj, oi)
        pj = np.where(swap, oi, oj)
        shift = np.where(swap[:, None], -shift, shift)
    n = np.rint(shift / box.L).astype(np.int64) + _KEY_IMAGE_BASE // 2
    code = (n[:, 0] * _KEY_IMAGE_BASE + n[:, 1]) * _KEY_IMAGE_BASE + n[:, 2]
    return (pi * n_all + pj) * _KEY_IMAGE_BASE ** 3 + code


@dataclass
class ContactMemory:
    """The normal velocity impulses of the constraint's last sub-step, for its warm start.

    ``keys`` (K,) int64 sorted (`contact_keys`), ``impulses`` (K,) float64 > 0 (U0): the
    contacts that carried load.  Part of the simulation's `State` (``contact_keys``,
    ``contact_impulses``), so a run resumed from a checkpoint repeats the uninterrupted one.
    """

    keys: np.ndarray
    impulses: np.ndarray

    @classmethod
    def empty(cls) -> "ContactMemory":
        return cls(np.zeros(0, np.int64), np.zeros(0, np.float64))

    def lookup(self, keys: np.ndarray) -> np.ndarray:
        """The remembered impulse of each pair key (0 for pairs not remembered), a new array."""
        lam = np.zeros(keys.shape[0])
        if self.keys.size and keys.size:
            at = np.minimum(np.searchsorted(self.keys, keys), self.keys.size - 1)
            hit = self.keys[at] == keys
            lam[hit] = self.impulses[at[hit]]
        return lam

    @classmethod
    def from_pairs(cls, keys: np.ndarray, lam: np.ndarray) -> "ContactMemory":
        keep = lam > 0.0
        k, v = keys[keep], lam[keep]
        order = np.argsort(k, kind="stable")
        return cls(np.ascontiguousarray(k[order]), np.ascontiguousarray(v[order]))


def _height_order(x: np.ndarray, box: Box) -> np.ndarray:
    """(N_m,) int64: the mobile spheres ordered by the height of their wrapped centres (stable,
    so ties keep their order)."""
    if x.shape[0] == 0:
        return np.zeros(0, np.int64)
    return np.argsort(wrap(x, box)[:, 2], kind="stable").astype(np.int64)


def _without_contact_approach(x: np.ndarray, v: np.ndarray, box: Box, xf: np.ndarray,
                              quasi2d: bool, memory: ContactMemory | None = None,
                              ids: np.ndarray | None = None, remember: bool = False):
    """``v`` (N_m, 3) with the approaching normal part removed at every contact of the mobile
    spheres at ``x`` (any periodic representative) among themselves and with the fixed ``xf``:
    pairs closer than ``2 + 2 CONTACT_GAP`` (`_remove_approach`), warm-started from
    ``memory`` if given.  ``ids`` (N_m,): the caller's number of each mobile sphere, if
    they are passed renumbered (the memory's keys are in the caller's numbers).
    Returns ``(new velocities (N_m, 3), ContactMemory of this solve)``; the memory is None
    (and no pair keys are made) unless ``memory`` is given or ``remember`` is set."""
    nm = x.shape[0]
    x_all = np.ascontiguousarray(np.vstack([wrap(x, box), xf]))
    pi, pj, shift = collision_pairs(x_all, nm, box, CONTACT + 2.0 * CONTACT_GAP, quasi2d)
    keys = None
    if memory is not None or remember:
        keys = contact_keys(pi, pj, shift, box, x_all.shape[0], nm, ids)
    lam = np.zeros(pi.size) if memory is None else memory.lookup(keys)
    v_all = np.ascontiguousarray(np.vstack([v, np.zeros((xf.shape[0], 3))]))
    _remove_approach(x_all, v_all, nm, pi, pj, np.ascontiguousarray(shift),
                     CONTACT + 2.0 * CONTACT_GAP, _APPROACH_SWEEPS, lam, _APPROACH_TOL)
    return v_all[:nm].copy(), None if keys is None else ContactMemory.from_pairs(keys, lam)


def _adjacency(pi: np.ndarray, pj: np.ndarray, n_mobile: int):
    """CSR list of the pairs of each mobile sphere (as i or as mobile j)."""
    ends = np.concatenate([pi, pj])
    ids = np.concatenate([np.arange(pi.size), np.arange(pj.size)])
    m = ends < n_mobile
    ends, ids = ends[m], ids[m]
    order = np.argsort(ends, kind="stable")
    adj = ids[order].astype(np.int64)
    counts = np.bincount(ends, minlength=n_mobile)
    adj_ptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return adj_ptr, adj


@profiled("FBOverlapProj")
def project_overlaps(x_mobile: np.ndarray, box: Box, x_fixed: np.ndarray | None = None, *,
                     quasi2d: bool = False, carried: np.ndarray | None = None,
                     max_sweeps: int = PROJECTION_MAX_SWEEPS):
    """Nearest non-overlapping configuration to ``x_mobile`` (overdamped hard-core constraint).

    The hard-core constraint of overdamped (St = 0) motion: the proposed end positions of a
    sub-step are moved, pair by pair along the lines of centres, until no two spheres overlap
    (Gauss-Seidel projection, as in the hard-sphere Brownian dynamics of Heyes & Melrose, J.
    Non-Newt. Fluid Mech. 46 (1993) 1).  A pair found overlapping is set to the centre distance
    ``2 + CONTACT_GAP`` (a resting contact, not a bounce); a mobile-mobile pair moves half each
    way, so the projection conserves the pair's centroid; fixed spheres never move.  Each
    correction only separates spheres, so, unlike a sequence of elastic bounces, the work is
    bounded: a sweep costs O(pairs), and a jammed heap resting on the fixed layer converges in
    a number of sweeps that grows with the number of stacked layers, not with the number of
    contacts.

    ``carried`` (N_m, 3), if given, gets perfectly inelastic normal contacts: every pair left in
    contact (centre distance below ``2 + 2 CONTACT_GAP``) whose carried velocities approach
    loses the approaching normal component (momentum of a mobile pair conserved, energy not),
    in at most ``_APPROACH_SWEEPS`` Gauss-Seidel sweeps (in a jammed heap a small remainder
    can be left: the next sub-step's projection takes care of it).

    Returns ``(positions (N_m, 3) unwrapped, carried or None, corrections, sweeps)``.
    Raises `CollisionError` if the projection has not converged in ``max_sweeps`` sweeps.
    """
    x0 = np.ascontiguousarray(x_mobile, dtype=np.float64)
    nm = x0.shape[0]
    xf = np.zeros((0, 3)) if x_fixed is None else np.ascontiguousarray(x_fixed, np.float64)
    cv = None if carried is None else np.array(carried, dtype=np.float64, copy=True)
    if quasi2d and cv is not None:
        cv[:, 1] = 0.0
    counts = np.zeros(3)
    x = x0.copy()
    cutoff = CONTACT + 2.0 * _PROJECTION_DRIFT + 2.0 * CONTACT_GAP
    sweeps_left = int(max_sweeps)
    # Two phases, the second entered when the first has not converged in its sweeps:
    # 1. sweeps until every pair is at least CONTACT_GAP / 2 apart (a pair below that is set
    #    CONTACT_GAP apart);
    # 2. plain sweeps to contact itself, accepting round-off overlaps (2e-12 a, as the input
    #    checks do): a closed chain of contacts that fits its periodic box exactly (a row of 17
    #    spheres in Lx = 34) cannot have every gap > 0, its gaps sum to zero.
    phases = ((_PROJECTION_OMEGA, CONTACT + CONTACT_GAP, CONTACT + 0.5 * CONTACT_GAP,
               _PROJECTION_PHASE1_SWEEPS),
              (1.0, CONTACT, CONTACT * (1.0 - 1e-12), sweeps_left))
    phase = 0
    omega, target, d_ok, phase_left = phases[0]
    status = 0
    while nm:
        xw = wrap(x, box)
        x_all = np.ascontiguousarray(np.vstack([xw, xf]))
        pi, pj, shift = collision_pairs(x_all, nm, box, cutoff, quasi2d)
        shift = np.ascontiguousarray(shift)
        # pairs bottom-up by the height of their lower sphere
        order = np.argsort(np.minimum(x_all[pi, 2], x_all[pj, 2] + shift[:, 2]),
                           kind="stable").astype(np.int64)
        p = x_all.copy()
        used0 = counts[0]
        status = _project_overlaps(p, nm, pi, pj, shift, order, omega, target, d_ok,
                                   min(phase_left, sweeps_left), x_all, _PROJECTION_DRIFT,
                                   counts)
        used = int(counts[0] - used0)
        sweeps_left -= used
        phase_left -= used
        x = x + (p[:nm] - xw)
        if quasi2d:
            x[:, 1] = x0[:, 1]
        if status == 0 or sweeps_left <= 0:
            break
        if status == 2 or phase_left <= 0:
            if phase == len(phases) - 1:
                break
            phase += 1
            omega, target, d_ok, phase_left = phases[phase]
    if status != 0:
        raise CollisionError(
            f"overlap projection: {int(counts[0])} sweeps did not separate every pair (largest "
            f"overlap left {counts[2]:.3g} a); lower time.max_displacement or time.dt")
    if cv is not None and nm:
        cv, _ = _without_contact_approach(x, cv, box, xf, quasi2d)
    if quasi2d:
        x[:, 1] = x0[:, 1]
    return x, cv, int(counts[1]), int(counts[0])


@profiled("FBCollide")
def resolve_collisions(x_mobile: np.ndarray, velocities: np.ndarray, dt: float, box: Box,
                       x_fixed: np.ndarray | None = None, *, quasi2d: bool = False,
                       carried: np.ndarray | None = None, contact: str = "elastic",
                       max_events: int | None = None,
                       memory: ContactMemory | None = None,
                       bounce_gap: float = 0.0) -> CollisionResult:
    """Move the mobile spheres along straight paths for ``dt`` without any overlap.

    Parameters
    ----------
    x_mobile : (N_m, 3) float64 -- start centres (a), any periodic representative, not
        overlapping (touching is fine).
    velocities : (N_m, 3) float64 -- constant velocities of the straight paths (U0): the
        sub-step's displacement divided by ``dt``.
    dt : duration (a/U0), >= 0
    box : Box
    x_fixed : (N_f, 3) float64 or None -- fixed spheres (at rest), inside the box
    quasi2d : motion in the x-z plane (y components of the velocities are ignored)
    carried : (N_m, 3) or None -- velocities that receive the same normal exchange/reflection
        at each collision (the physical U of the integrator)
    contact : ``"elastic"`` -- event-driven elastic collisions (inertial motion, St > 0); if a
        jammed cluster needs more than ``max_events`` events, the sub-step is redone with the
        constraint below and ``CollisionResult.fallback`` is set (counted by the simulation).
        ``"constraint"`` -- overdamped motion (St = 0), where an elastic bounce has no
        meaning: the end positions are projected onto the non-overlap set
        (`project_overlaps`), contacts are kept at rest.
    max_events : events allowed in the elastic pass (default ``ELASTIC_EVENTS_BASE +
        ELASTIC_EVENTS_PER_SPHERE N_m``)
    memory : `ContactMemory` or None -- ``contact = "constraint"`` only: the contact impulses
        of the previous sub-step (``CollisionResult.contacts``), the warm start of the velocity
        level (see `_constrained`); the answer agrees with a cold start to the constraint's
        tolerance, it is only found in fewer sweeps
    bounce_gap : ``contact = "elastic"`` only: the surface gap (a, ``0 <= bounce_gap <=
        MAX_BOUNCE_GAP``) at which two spheres (or a sphere and a fixed one) bounce, i.e. the
        contact centre distance is ``2 + bounce_gap``.  0 (default) is the thesis's smooth hard
        sphere; a positive value models surface roughness, the mechanism the thesis names
        (sec. 3.3) for collisions that happen before the lubrication gap closes.  Pairs that
        start inside the band and approach bounce at once; pairs inside it that separate are
        left alone (so a configuration inside the band, e.g. a settled bed at ``CONTACT_GAP``,
        is a valid start).

    Returns a `CollisionResult`; ``positions`` are start + displacement, not wrapped.
    """
    if contact not in CONTACT_MODES:
        raise ValueError(f"contact = {contact!r}: allowed values are {CONTACT_MODES}")
    bounce_gap = float(bounce_gap)
    if not 0.0 <= bounce_gap <= MAX_BOUNCE_GAP:
        raise ValueError(f"bounce_gap = {bounce_gap!r}: must be in [0, {MAX_BOUNCE_GAP}] (a)")
    if bounce_gap > 0.0 and contact != "elastic":
        raise ValueError(f"bounce_gap = {bounce_gap!r} with contact = {contact!r}: the bounce "
                         "gap belongs to elastic collisions (the constraint rests at "
                         "CONTACT_GAP)")
    bounce = CONTACT + bounce_gap
    x0 = np.ascontiguousarray(x_mobile, dtype=np.float64)
    nm = x0.shape[0]
    w = np.array(velocities, dtype=np.float64, copy=True).reshape(nm, 3)
    if quasi2d:
        w[:, 1] = 0.0
    if contact == "constraint":
        return _constrained(x0, w, dt, box, x_fixed, quasi2d, carried, fallback=False,
                            memory=memory)
    cv = (np.zeros((nm, 3)) if carried is None else
          np.array(carried, dtype=np.float64, copy=True).reshape(nm, 3))
    xf = np.zeros((0, 3)) if x_fixed is None else np.ascontiguousarray(x_fixed, np.float64)
    nf = xf.shape[0]
    if max_events is None:
        max_events = ELASTIC_EVENTS_BASE + ELASTIC_EVENTS_PER_SPHERE * nm
    counts = np.zeros(3)
    x = x0.copy()
    t_left = float(dt)
    searches = 0
    while nm and t_left > 0.0:
        xw = wrap(x, box)
        x_all = np.ascontiguousarray(np.vstack([xw, xf]))
        vmax = float(np.sqrt(np.einsum("ij,ij->i", w, w).max()))
        cutoff = bounce + 2.0 * vmax * t_left * (1.0 + 1e-9) + 1e-9
        pi, pj, shift = collision_pairs(x_all, nm, box, cutoff, quasi2d)
        adj_ptr, adj = _adjacency(pi, pj, nm)
        searches += 1
        w_all = np.ascontiguousarray(np.vstack([w, np.zeros((nf, 3))]))
        c_all = np.ascontiguousarray(np.vstack([cv, np.zeros((nf, 3))]))
        p = x_all.copy()
        status = _event_loop(p, w_all, c_all, carried is not None, nm, pi, pj,
                             np.ascontiguousarray(shift), adj_ptr, adj, t_left,
                             (vmax * (1.0 + 1e-12)) ** 2,
                             max(1, int(max_events - counts[0] - counts[1])),
                             bounce * bounce, counts)
        x = x + (p[:nm] - xw)
        w = w_all[:nm].copy()
        cv = c_all[:nm].copy()
        if status == 2:
            # a jammed cluster (resting contacts re-bouncing without end): redo the whole
            # sub-step as a non-overlap constraint with resting contacts
            w0 = np.array(velocities, dtype=np.float64, copy=True).reshape(nm, 3)
            if quasi2d:
                w0[:, 1] = 0.0
            return _constrained(x0, w0, dt, box, x_fixed, quasi2d, carried, fallback=True)
        if status == 0:
            break
        t_left -= float(counts[2])
    return CollisionResult(positions=x, velocities=w, carried=None if carried is None else cv,
                           mobile=int(counts[0]), fixed=int(counts[1]), searches=searches)


def _constrained(x0, w, dt, box, x_fixed, quasi2d, carried, *, fallback, memory=None):
    """The sub-step as a non-overlap constraint.

    First the velocity level: at every contact present at the start (centre distance below
    ``2 + 2 CONTACT_GAP``) the approaching normal part of the chord velocities ``w`` is
    removed (`_remove_approach`), so a sphere resting on others slides but does not push into
    them (otherwise it would sink into the contact band and be pushed back every sub-step, a
    jiggle of ~CONTACT_GAP per step); then the positions ``x0 + w dt`` are projected onto the
    non-overlap set (`project_overlaps`), which catches the contacts made during the sub-step.

    The velocity level is warm-started from ``memory`` (the previous sub-step's impulses).
    Why it matters: in a packed bed under gravity every sphere's load is passed down through
    ~10 layers of contacts; from a cold start the 500 Gauss-Seidel sweeps of the velocity level
    did not carry it, so each sub-step pushed the bed ~0.5 a into itself and the position
    projection lifted it back in thousands of sweeps (measured: 3000-5000 sweeps per sub-step
    in the free-draining settle of bed3d_1e4, 95 % of its time).

    Both levels work on the spheres renumbered bottom-up (`_height_order`), and the answer is
    numbered back.  Why: their Gauss-Seidel sweeps visit the pairs bottom-up, and with the
    spheres stored in that order the pairs of one height are near each other in memory
    (measured at 1e5 spheres, 0.5 M pairs: 25 ns per pair and sweep in random order, against
    5 ns at 1e4 spheres, whose positions fit the cache).
    """
    contacts = None
    nm = x0.shape[0]
    ids = _height_order(x0, box)
    xs, ws = x0[ids], w[ids]
    cs = None if carried is None else np.asarray(carried, np.float64).reshape(nm, 3)[ids]
    if nm:
        xf = np.zeros((0, 3)) if x_fixed is None else np.ascontiguousarray(x_fixed, np.float64)
        ws, contacts = _without_contact_approach(xs, ws, box, xf, quasi2d, memory, ids,
                                                 remember=True)
    x1s, cvs, corrections, sweeps = project_overlaps(xs + ws * dt, box, x_fixed,
                                                     quasi2d=quasi2d, carried=cs)
    x1 = np.empty_like(x1s)
    x1[ids] = x1s
    cv = None
    if cvs is not None:
        cv = np.empty_like(cvs)
        cv[ids] = cvs
    wv = (x1 - x0) / dt if dt > 0.0 else np.zeros_like(x0)
    return CollisionResult(positions=x1, velocities=wv, carried=cv, mobile=0, fixed=0,
                           searches=1, mode="constraint", fallback=fallback,
                           corrections=corrections, sweeps=sweeps, contacts=contacts)


def min_gap(positions: np.ndarray, box: Box, fixed: np.ndarray | None = None,
            quasi2d: bool = False, cutoff: float = 4.0) -> float:
    """Smallest surface gap ``|r| - 2`` (a) over all pairs that can collide, or inf if no
    pair is closer than ``cutoff`` (centre distance).

    Left out: a sphere and its own images, fixed-fixed pairs, and in quasi-2D the periodic
    y-images (they cannot meet).  ``positions``: (N, 3) float64 in the box.
    """
    x = np.ascontiguousarray(positions, dtype=np.float64)
    pi, pj, r = image_pairs(x, box, cutoff)
    keep = pi < pj
    if fixed is not None:
        fx = np.asarray(fixed, bool)
        keep &= ~(fx[pi] & fx[pj])
    if quasi2d:
        keep &= np.abs(r[:, 1]) < _QUASI2D_DY
    r = r[keep]
    if r.shape[0] == 0:
        return float("inf")
    return float(np.sqrt(np.einsum("ij,ij->i", r, r).min()) - CONTACT)
