"""Random configurations of non-overlapping unit spheres in a periodic box.

`random_hard_spheres` places N centres uniformly at random and then removes
overlaps by repeated pairwise push-apart moves (each overlapping pair is
separated along its line of centres by a little more than the overlap).  It
is vectorised over pairs (cell-list search) and reaches volume fractions up
to ~0.55 in a few hundred sweeps.  The result is reproducible from ``seed``
and independent of the number of MPI ranks (every rank computes the same
configuration: it is generated from the global index order, serially).

It is not an equilibrium hard-sphere ensemble at high volume fraction (the
push-apart moves leave a slight excess of near-contact pairs), which is fine
for the purposes here: test configurations and initial conditions.
"""
from __future__ import annotations

import numpy as np

from .errors import InputError
from .geometry import Box, as_box, image_pairs, wrap

SPHERE_VOLUME = 4.0 * np.pi / 3.0


def volume_fraction(n: int, box) -> float:
    """phi = N (4 pi / 3) / V for unit spheres."""
    return n * SPHERE_VOLUME / as_box(box).volume


def random_hard_spheres(n: int, box, seed: int = 0, *, min_gap: float = 0.0,
                        max_sweeps: int = 20000, quasi2d: bool = False,
                        z_range=None) -> np.ndarray:
    """(n, 3) float64 centres of non-overlapping unit spheres, uniformly random.

    Parameters
    ----------
    n : number of spheres
    box : Box or side lengths (a)
    seed : random seed (numpy default_rng)
    min_gap : required surface gap between spheres (a), >= 0
    quasi2d : keep every y at Ly/2 (the thesis's motion in the x-z plane)
    z_range : optional (zmin, zmax) for the centres
    """
    b = as_box(box)
    L = b.L
    phi = volume_fraction(n, b)
    if phi > 0.58:
        raise InputError(f"volume fraction {phi:.3f} of {n} spheres in box {b.lengths}: must be <= 0.58")
    rng = np.random.default_rng(seed)
    x = rng.random((n, 3)) * L
    if z_range is not None:
        z0, z1 = z_range
        x[:, 2] = z0 + rng.random(n) * (z1 - z0)
    if quasi2d:
        x[:, 1] = 0.5 * L[1]
    dmin = 2.0 + min_gap
    # push to a slightly larger distance than needed: convergence is much
    # faster than pushing to exactly dmin (moves overshoot the crowd a bit)
    target = dmin * 1.002
    for sweep in range(max_sweeps):
        pi, pj, r = image_pairs(x, b, target)
        # a sphere's own images move with it: never push against them
        keep = pi != pj
        if quasi2d:
            keep &= np.abs(r[:, 1]) < 1e-12       # images along y never collide: they move together
        pi, pj, r = pi[keep], pj[keep], r[keep]
        d = np.sqrt(np.einsum("ij,ij->i", r, r))
        if pi.size == 0 or d.min() >= dmin:
            return x
        d = np.maximum(d, 1e-9)
        # move each sphere half the overlap (plus 1 %) away from its partner
        push = (0.5 * (target - d))[:, None] * r / d[:, None]
        dx = np.zeros_like(x)
        np.add.at(dx, pi, -push)
        if quasi2d:
            dx[:, 1] = 0.0
        x = wrap(x + dx, b)
        if z_range is not None:
            np.clip(x[:, 2], z_range[0], z_range[1], out=x[:, 2])
    raise InputError(f"random_hard_spheres: could not remove overlaps for phi = {phi:.3f} in "
                     f"{max_sweeps} sweeps; lower the volume fraction")
