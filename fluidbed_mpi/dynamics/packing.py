"""Equilibrium hard-sphere configurations of unit spheres in a periodic box.

`random_hard_spheres` works in two stages.

1. Start (`start`).  "lattice" (default): N sites drawn at random from a rectangular
   lattice whose vacancy fraction is the equilibrium S(k -> 0) (`_lattice_start`: why).
   "random" (also the fallback where no such lattice fits, phi >~ 0.45): N centres
   uniformly at random, then overlaps removed by repeated pairwise push-apart moves
   (each overlapping pair separated along its line of centres by a little more than
   the overlap; vectorised over pairs, cell-list search), which reaches volume
   fractions up to ~0.55.  That placement alone -- the generator before issue 12 --
   is *not* an equilibrium state: every pushed pair ends at contact (distance 2.004),
   so at phi = 0.3 g(2..2.05) ~ 12.7 instead of ~2.45 (Carnahan-Starling contact
   value 2.48): the spheres are clustered.
2. Relaxation (`mc_sweeps`, default `default_mc_sweeps`): hard-sphere Metropolis
   Monte Carlo -- each sweep tries one uniform displacement per sphere, accepted
   iff it creates no overlap (the Boltzmann factor of hard spheres is 0 or 1),
   so the chain samples the equilibrium hard-sphere ensemble (uniform over
   non-overlapping configurations).  The step is adapted to `MC_TARGET_ACCEPTANCE`
   during the first half of the sweeps only and then held fixed, so the second
   half is an exact Markov chain of that ensemble.  Compiled (numba), cell list
   rebuilt every sweep.  With ``quasi2d`` every centre keeps y = Ly/2 and moves
   only in x and z (hard disks in the x-z plane).  With ``z_range`` the centres
   are confined to [zmin, zmax] (hard walls for the centres).

The result is reproducible from ``seed`` (numpy default_rng drives both stages;
the compiled kernel draws no random numbers of its own) and independent of the
number of MPI ranks (every rank computes the same configuration serially).
"""
from __future__ import annotations

import numba
import numpy as np

from ..errors import InputError
from ..geometry import Box, as_box, image_pairs, wrap

SPHERE_VOLUME = 4.0 * np.pi / 3.0

#: Monte Carlo sweeps (one trial move per sphere each) after the placement, at phi <= 0.3;
#: denser suspensions get DEFAULT_MC_SWEEPS * (phi / 0.3)^6 (at most MC_MAX_DEFAULT_SWEEPS),
#: see `default_mc_sweeps`.  Measured (N = 300-500, 6-10 seeds; docs/sedimentation.md): from the
#: push-apart start the contact excess g(2..2.05) falls at phi = 0.3 from 12.7 to 2.62 after 50
#: sweeps, 2.47 after 100, 2.48 after 200 (equilibrium ~2.45); at phi = 0.45 from ~11 to 4.40
#: after 400 and 4.20 after 1000; at phi = 0.5 it is still 5.7 after 1000 (local moves slow down
#: as the suspension approaches freezing, and the clustered start holds the step small).
DEFAULT_MC_SWEEPS = 100
MC_MAX_DEFAULT_SWEEPS = 3000
#: target acceptance of the trial moves (the step is adapted to it in the first half)
MC_TARGET_ACCEPTANCE = 0.4
#: largest trial step per component (a): dilute suspensions accept nearly everything
MC_MAX_STEP = 1.0
#: the lattice start's smallest spacing, in contact distances (`_lattice_start`)
LATTICE_SPACING_FACTOR = 1.05


def volume_fraction(n: int, box) -> float:
    """phi = N (4 pi / 3) / V for unit spheres."""
    return n * SPHERE_VOLUME / as_box(box).volume


@numba.njit(cache=True)
def _mc_sweeps(x, L, dmin, step, rand, move, zlo, zhi, adapt, target):
    """Hard-sphere Metropolis sweeps, in place.

    x : (n, 3) centres in [0, L) (modified); L : (3,) box; dmin : contact distance
    step : trial step per component (a); rand : (sweeps, n, 3) uniforms in [0, 1)
    move : (3,) 1.0 for the axes that move, 0.0 for the others; zlo, zhi : centre walls in z
    adapt : adapt the step after each sweep towards acceptance ``target`` (factor clipped
    to [0.7, 1.4], step clipped to [1e-4, MC_MAX_STEP])
    Returns (step, accepted trials, trials).

    The cell list is rebuilt every sweep with cells >= dmin + 2 step wide: a sphere moves at
    most `step` per component per sweep (one trial each), so any pair closer than dmin now
    lay in neighbouring cells at the rebuild.  Axes with < 3 such cells use one cell (the
    whole axis).  Separations are minimum-image, which is the closest image along each axis
    and hence decides overlap exactly for any box; a sphere's own images never overlap
    it (L >= 2) and do not move relative to it, so j == i is skipped.
    """
    n = x.shape[0]
    n_sweeps = rand.shape[0]
    d2min = dmin * dmin
    acc_total = 0
    nc = np.empty(3, np.int64)
    cidx = np.empty((n, 3), np.int64)
    for sw in range(n_sweeps):
        for a in range(3):
            k = int(L[a] // (dmin + 2.0 * step))
            nc[a] = k if k >= 3 else 1
        ncell = nc[0] * nc[1] * nc[2]
        count = np.zeros(ncell + 1, np.int64)
        cell = np.empty(n, np.int64)
        for i in range(n):
            for a in range(3):
                c = int(x[i, a] / L[a] * nc[a])
                if c >= nc[a]:
                    c = nc[a] - 1
                cidx[i, a] = c
            cell[i] = (cidx[i, 0] * nc[1] + cidx[i, 1]) * nc[2] + cidx[i, 2]
            count[cell[i] + 1] += 1
        for c in range(ncell):
            count[c + 1] += count[c]
        fill = count[:-1].copy()
        members = np.empty(n, np.int64)
        for i in range(n):
            members[fill[cell[i]]] = i
            fill[cell[i]] += 1
        acc = 0
        for i in range(n):
            t0 = x[i, 0] + move[0] * step * (2.0 * rand[sw, i, 0] - 1.0)
            t1 = x[i, 1] + move[1] * step * (2.0 * rand[sw, i, 1] - 1.0)
            t2 = x[i, 2] + move[2] * step * (2.0 * rand[sw, i, 2] - 1.0)
            if t2 < zlo or t2 > zhi:
                continue
            t0 -= L[0] * np.floor(t0 / L[0])
            t1 -= L[1] * np.floor(t1 / L[1])
            t2 -= L[2] * np.floor(t2 / L[2])
            ok = True
            r0 = 1 if nc[0] >= 3 else 0
            r1 = 1 if nc[1] >= 3 else 0
            r2 = 1 if nc[2] >= 3 else 0
            for o0 in range(-r0, r0 + 1):
                c0 = (cidx[i, 0] + o0) % nc[0]
                for o1 in range(-r1, r1 + 1):
                    c1 = (cidx[i, 1] + o1) % nc[1]
                    for o2 in range(-r2, r2 + 1):
                        c2 = (cidx[i, 2] + o2) % nc[2]
                        c = (c0 * nc[1] + c1) * nc[2] + c2
                        for m in range(count[c], count[c + 1]):
                            j = members[m]
                            if j == i:
                                continue
                            d0 = x[j, 0] - t0
                            d0 -= L[0] * np.rint(d0 / L[0])
                            d1 = x[j, 1] - t1
                            d1 -= L[1] * np.rint(d1 / L[1])
                            d2 = x[j, 2] - t2
                            d2 -= L[2] * np.rint(d2 / L[2])
                            if d0 * d0 + d1 * d1 + d2 * d2 < d2min:
                                ok = False
                                break
                        if not ok:
                            break
                    if not ok:
                        break
                if not ok:
                    break
            if ok:
                # a wrap can give exactly L through round-off: keep x in [0, L)
                x[i, 0] = t0 if t0 < L[0] else 0.0
                x[i, 1] = t1 if t1 < L[1] else 0.0
                x[i, 2] = t2 if t2 < L[2] else 0.0
                acc += 1
        acc_total += acc
        if adapt:
            f = (acc / n) / target
            f = min(max(f, 0.7), 1.4)
            step = min(max(step * f, 1e-4), MC_MAX_STEP)
    return step, acc_total, n_sweeps * n


def default_mc_sweeps(phi: float) -> int:
    """Default Monte Carlo sweeps at volume (or area) fraction phi (see DEFAULT_MC_SWEEPS)."""
    return int(min(MC_MAX_DEFAULT_SWEEPS, round(DEFAULT_MC_SWEEPS * max(1.0, (phi / 0.3) ** 6))))


def random_hard_spheres(n: int, box, seed: int = 0, *, min_gap: float = 0.0,
                        max_sweeps: int = 20000, quasi2d: bool = False,
                        z_range=None, mc_sweeps: int | None = None,
                        start: str = "lattice", return_info: bool = False):
    """(n, 3) float64 centres of non-overlapping unit spheres: an equilibrium hard-sphere sample.

    Uniform random placement, overlaps pushed apart, then `mc_sweeps` hard-sphere Monte Carlo
    sweeps (module docstring) so that the pair distribution is the equilibrium one (contact
    value ~ Carnahan-Starling, g(r) ~ Percus-Yevick; tests/test_packing.py).

    Parameters
    ----------
    n : number of spheres
    box : Box or side lengths (a)
    seed : random seed (numpy default_rng); same seed -> same bytes
    min_gap : required surface gap between spheres (a), >= 0: equilibrium hard spheres of
        diameter 2 + min_gap
    max_sweeps : budget of push-apart sweeps of the placement stage
    quasi2d : keep every y at Ly/2 (the thesis's motion in the x-z plane): hard disks
    z_range : optional (zmin, zmax) for the centres
    mc_sweeps : Monte Carlo sweeps after the placement, >= 0 (None: `default_mc_sweeps(phi)`,
        100 up to phi = 0.3; 0: the bare push-apart placement, clustered at contact)
    start : "lattice" (default): N sites drawn at random from a simple-cubic (quasi-2D: square)
        lattice of >= N sites with spacing >= 2 + min_gap, randomly shifted; when no such
        lattice fits (phi >~ 0.5) the "random" start: uniform points pushed apart
    return_info : also return a dict (mc_sweeps, mc_step: the final trial step per
        component in a, mc_acceptance: accepted fraction over all trials)

    Returns
    -------
    x : (n, 3) float64, centres in [0, L); with ``return_info`` the tuple (x, info)
    """
    if not np.isfinite(min_gap) or min_gap < 0:
        raise InputError(f"min_gap = {min_gap!r}: must be a finite number >= 0")
    b = as_box(box)
    L = b.L
    phi = volume_fraction(n, b)
    if phi > 0.58:
        raise InputError(f"volume fraction {phi:.3f} of {n} spheres in box {b.lengths}: must be <= 0.58")
    if mc_sweeps is None:
        # the crowding that sets the relaxation time: the volume fraction of the region the
        # centres may occupy, or in quasi-2D the area fraction of the disks in the x-z plane
        Lz = b.L[2] if z_range is None else min(b.L[2], float(z_range[1]) - float(z_range[0]) + 2.0)
        crowd = n * np.pi / (b.L[0] * Lz) if quasi2d else n * SPHERE_VOLUME / (b.L[0] * b.L[1] * Lz)
        mc_sweeps = default_mc_sweeps(crowd)
    if isinstance(mc_sweeps, bool) or not isinstance(mc_sweeps, (int, np.integer)) or mc_sweeps < 0:
        raise InputError(f"mc_sweeps = {mc_sweeps!r}: must be an integer >= 0")
    if start not in ("lattice", "random"):
        raise InputError(f"start = {start!r}: must be 'lattice' or 'random'")
    rng = np.random.default_rng(seed)
    dmin = 2.0 + min_gap
    if start == "lattice":
        x = _lattice_start(n, b, dmin, rng, quasi2d, z_range)
        if x is not None:
            return _relax(x, b, dmin, rng, int(mc_sweeps), quasi2d, z_range, return_info)
    x = rng.random((n, 3)) * L
    if z_range is not None:
        z0, z1 = z_range
        x[:, 2] = z0 + rng.random(n) * (z1 - z0)
    if quasi2d:
        x[:, 1] = 0.5 * L[1]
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
            return _relax(x, b, dmin, rng, int(mc_sweeps), quasi2d, z_range, return_info)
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


def _lattice_start(n: int, b: Box, dmin: float, rng, quasi2d: bool, z_range):
    """n sites drawn at random from a rectangular lattice (every spacing >= 1.05 dmin), or None.

    Why a lattice and not uniform points: the far-field mean velocity (and any long-wave
    observable) depends on the density fluctuations at the box scale, S(k_min), and local Monte
    Carlo relaxes them only diffusively, in ~L^2 / (4 pi^2 D_c) sweeps (hundreds for N >~ 1000).
    Uniform points have S(k) = 1 (measured: <U>/U0 at phi = 0.3, N = 1000, is 0.245 after 100
    sweeps from the pushed random start, 0.224 after 500).  Drawing n of M lattice sites at
    random gives S(k -> 0) = 1 - n / M, so M is chosen to make that the equilibrium value
    (`equilibrium_s0`: 0.67 at phi 0.05, 0.09 at 0.3); the local moves then only melt the
    lattice.  Where so fine a lattice does not fit, the finest one with >= n sites is taken.
    """
    L = b.L
    # spacing >= 1.05 dmin: a lattice at exactly contact is jammed (rows of touching spheres, moves
    # only into vacancies: measured acceptance 2 % at phi 0.46, step collapsed); denser
    # suspensions (phi >~ 0.45) take the random start
    dmin = LATTICE_SPACING_FACTOR * dmin
    lo = np.zeros(3)
    ext = L.copy()
    periodic = np.array([True, True, True])
    if z_range is not None:
        lo[2], ext[2], periodic[2] = float(z_range[0]), float(z_range[1]) - float(z_range[0]), False
    axes = [0, 2] if quasi2d else [0, 1, 2]
    # sites along a periodic axis: spacing ext / k; along the walled z: k sites over [z0, z1]
    # with spacing ext / (k - 1) (k = 1: one plane at the middle)
    def spacing(a, k):
        if periodic[a]:
            return ext[a] / k
        return np.inf if k == 1 else ext[a] / (k - 1)
    vol = np.prod([max(ext[a], dmin) for a in axes])
    h = (vol / max(n, 1)) ** (1.0 / len(axes))
    k = {a: max(1, int(ext[a] // h)) for a in axes}
    for a in axes:
        while spacing(a, k[a]) < dmin and k[a] > 1:
            k[a] -= 1
    crowd = n * (np.pi / np.prod([ext[a] for a in axes]) if quasi2d
                 else SPHERE_VOLUME / np.prod([max(ext[a], dmin) for a in axes]))
    want = int(np.ceil(n / max(1.0 - equilibrium_s0(min(crowd, 0.6), 2 if quasi2d else 3), 1e-3)))
    while np.prod([k[a] for a in axes]) < want:
        ok = [a for a in axes if spacing(a, k[a] + 1) >= dmin]
        if not ok:
            break
        a = max(ok, key=lambda a: spacing(a, k[a]))       # refine the coarsest axis
        k[a] += 1
    if np.prod([k[a] for a in axes]) < n:
        return None
    coords = []
    for a in range(3):
        if a not in axes:
            coords.append(np.array([0.5 * L[a]]))
        elif periodic[a]:
            coords.append(np.mod((np.arange(k[a]) + rng.random()) * ext[a] / k[a], L[a]))
        elif k[a] == 1:
            coords.append(np.array([lo[a] + 0.5 * ext[a]]))
        else:
            coords.append(lo[a] + np.arange(k[a]) * ext[a] / (k[a] - 1))
    grid = np.stack(np.meshgrid(*coords, indexing="ij"), axis=-1).reshape(-1, 3)
    pick = rng.choice(grid.shape[0], size=n, replace=False)
    x = np.ascontiguousarray(grid[np.sort(pick)])
    x[x >= L] = 0.0                                   # round-off of the modulo
    return x


def equilibrium_s0(fraction: float, dim: int = 3) -> float:
    """S(k -> 0) of equilibrium hard spheres (dim 3, volume fraction; Carnahan-Starling
    compressibility (1 - phi)^4 / (1 + 4 phi + 4 phi^2 - 4 phi^3 + phi^4)) or hard disks
    (dim 2, area fraction; Henderson's equation of state: (1 - eta)^3 / (1 + eta + 3 eta^2/8
    - eta^3/8))."""
    f = float(fraction)
    if dim == 2:
        return (1 - f) ** 3 / (1 + f + 3 * f * f / 8 - f ** 3 / 8)
    return (1 - f) ** 4 / (1 + 4 * f + 4 * f * f - 4 * f ** 3 + f ** 4)


def _relax(x, b: Box, dmin: float, rng, sweeps: int, quasi2d: bool, z_range, return_info: bool):
    """Hard-sphere MC relaxation of a non-overlapping x (see `_mc_sweeps`); rng continues the
    placement's generator, so the whole configuration follows from the seed."""
    x = np.ascontiguousarray(x, dtype=np.float64)
    n = x.shape[0]
    L = b.L
    move = np.array([1.0, 0.0 if quasi2d else 1.0, 1.0])
    zlo, zhi = (-np.inf, np.inf) if z_range is None else (float(z_range[0]), float(z_range[1]))
    # start near the mean free spacing; the adaptation takes it to the target within ~10 sweeps
    step = 0.2
    acc = trials = 0
    adapt_sweeps = sweeps // 2
    # uniforms in batches of <= ~2e6 numbers: bounded memory for any n
    batch = max(1, 2_000_000 // (3 * max(n, 1)))
    done = 0
    while done < sweeps and n > 0:
        k = min(batch, sweeps - done)
        if done < adapt_sweeps:
            k = min(k, adapt_sweeps - done)
        rand = rng.random((k, n, 3))
        step, a, t = _mc_sweeps(x, L, dmin, step, rand, move, zlo, zhi,
                                done < adapt_sweeps, MC_TARGET_ACCEPTANCE)
        if done >= adapt_sweeps:        # acceptance measured at the fixed step only
            acc += a
            trials += t
        done += k
    if not return_info:
        return x
    return x, dict(mc_sweeps=sweeps, mc_step=float(step),
                   mc_acceptance=float(acc / trials) if trials else float("nan"))


# ----------------------------------------------------------------------------
# equilibrium hard-sphere references (the checks of the generator)
# ----------------------------------------------------------------------------

def carnahan_starling_contact(phi):
    """Contact value g(2+) of equilibrium hard spheres from the Carnahan-Starling equation of
    state, Z = 1 + 4 phi g(2+) (Carnahan & Starling 1969): (1 - phi/2) / (1 - phi)^3."""
    phi = np.asarray(phi, dtype=float)
    return (1.0 - 0.5 * phi) / (1.0 - phi) ** 3


def henderson_disk_contact(eta):
    """Contact value g(2+) of equilibrium hard disks (area fraction eta) from Henderson's
    equation of state Z = (1 + eta^2/8) / (1 - eta)^2 (Mol. Phys. 30, 971 (1975)) and
    Z = 1 + 2 eta g(2+): (1 - 7 eta / 16) / (1 - eta)^2."""
    eta = np.asarray(eta, dtype=float)
    return (1.0 - 7.0 * eta / 16.0) / (1.0 - eta) ** 2


def percus_yevick_rdf(r, phi, *, dr: float = 1e-3, n_grid: int = 1 << 15):
    """Percus-Yevick pair distribution g(r) of hard spheres of radius 1 (r in a), shape of r.

    The P-Y direct correlation function is known in closed form (Wertheim, PRL 10, 321 (1963);
    Thiele, J. Chem. Phys. 39, 474 (1963)); with x = r / sigma, sigma = 2 the diameter,
        c(x) = -[(1 + 2 phi)^2 - 6 phi (1 + phi/2)^2 x + (phi/2)(1 + 2 phi)^2 x^3] / (1 - phi)^4
    for x < 1 and 0 outside.  The Ornstein-Zernike equation h = c + rho c * h is solved in
    Fourier space for the continuous indirect part gamma = h - c,
        gamma^(k) = rho c^(k)^2 / (1 - rho c^(k)),
    (which decays like k^-4, so the discrete sine transforms converge fast) and
    g = 1 + gamma for x > 1, 0 inside.  Grid: r_i = i dr (units of sigma), n_grid points
    (r up to 32.8 sigma), the discontinuity of c at x = 1 sampled at its mean; the O(dr) error
    of that (1.6e-3 at contact, phi = 0.3) is removed by Richardson extrapolation from dr and
    dr/2.  Check (tests/test_packing.py): the exact P-Y contact value (1 + phi/2)/(1 - phi)^2.
    """
    eta = float(phi)
    if not 0.0 <= eta < 0.6:
        raise InputError(f"phi = {phi!r}: must be in [0, 0.6) for the Percus-Yevick g(r)")
    rs = np.asarray(r, dtype=float) / 2.0
    g = 2.0 * _py_gamma(rs, eta, 0.5 * dr, 2 * int(n_grid)) - _py_gamma(rs, eta, dr, int(n_grid))
    return np.where(rs >= 1.0, 1.0 + g, 0.0)


def percus_yevick_far_field_mean(phi: float) -> float:
    """<U>/U0 of the far-field mobility M_inf (RPY, zero mean flow) averaged over P-Y hard spheres.

    The mean of a pairwise-additive mobility over the pair distribution g (thesis eq. 3.79
    without its fourth, two-body-beyond-RPY term):
        1 - 5 phi + 3 phi int_2^inf r (g(r) - 1) dr,
    -5 phi being the RPY overlap form integrated over r < 2 (the zero-mean-flow backflow).
    The tail of h = g - 1 beyond r = 60 a is < 1e-6.  Low-density check (tests): the exact
    O(phi^2) term of g gives 1 - 5 phi + 13.2 phi^2; Brady & Durlofsky's closed form (3.84)
    (1 - phi)^3/(1 + 2 phi) = 1 - 5 phi + 13 phi^2 - ..., so (3.84) is close to, not equal to,
    this mean (0.2144 against 0.2324 at phi = 0.3).
    """
    r = np.linspace(2.0, 60.0, 290001)
    h = percus_yevick_rdf(r, phi) - 1.0
    return float(1.0 - 5.0 * phi + 3.0 * phi * np.trapz(r * h, r))


def _py_gamma(xs, eta, dr, M):
    """gamma = h - c of the P-Y hard spheres at xs (units of sigma) on a grid dr, M points."""
    from scipy.fft import dst
    rho = 6.0 * eta / np.pi                               # number density, sigma = 1
    x = np.arange(1, M) * dr
    l1 = (1.0 + 2.0 * eta) ** 2 / (1.0 - eta) ** 4
    l2 = -6.0 * eta * (1.0 + 0.5 * eta) ** 2 / (1.0 - eta) ** 4
    c = np.where(x < 1.0, -(l1 + l2 * x + 0.5 * eta * l1 * x ** 3), 0.0)
    i1 = int(round(1.0 / dr)) - 1                          # x[i1] == 1
    c[i1] *= 0.5
    k = np.arange(1, M) * np.pi / (M * dr)
    # sum_i f_i sin(pi i j / M) = DST-I / 2
    ck = 4.0 * np.pi * dr / k * 0.5 * dst(x * c, type=1)
    gk = rho * ck ** 2 / (1.0 - rho * ck)
    dk = np.pi / (M * dr)
    gam = dk / (2.0 * np.pi ** 2 * x) * 0.5 * dst(k * gk, type=1)
    return np.interp(xs, x, gam)
