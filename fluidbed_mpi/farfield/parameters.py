"""Choice of every Ewald accuracy knob from ONE requested tolerance.

The periodic RPY mobility (physics.md §3.2) is split by the parameter xi into a
real-space sum truncated at ``real_cutoff`` and a reciprocal sum truncated at
|k| <= k_max, which the spectral-Ewald method evaluates on an FFT grid with a
Gaussian window of ``support`` points per axis.  A mismatched xi / cut-off /
grid silently gives nonsense, so all of them are derived here together:

* real-space truncation error (random-force estimate, Kolafa-Perram style)::

      e_real^2 = n/3 int_rc^inf 4 pi r^2 (2 F^2 + (F+G)^2) dr + (n int_rc^inf 4 pi r^2 (F + G/3) dr)^2

  the first term for independent forces, the second for equal forces
  (sedimentation), n = N/V the number density;
* reciprocal truncation error::

      e_recip^2 = C_k^2 [n/(8 pi^3) int_kmax^inf 4 pi k^2 (2/3) m(k)^2 dk
                         + (1/(8 pi^3) int_kmax^inf 4 pi k^2 (2/3) m(k) dk)^2]

  with m(k) the scalar part of Mrecip (the second term: each sphere's own
  periodic images, coherent over k), C_k = RECIP_PREFACTOR calibrated against
  the direct sum (with the ES window the modes beyond k_max are dropped
  exactly, so this estimate is what the grid is built on); the grid M_i >= k_max L_i / pi per
  axis (Nyquist), so any box shape is covered;
* window error, for the window chosen (``window=``, `windows.WINDOWS`):

  ``"es"`` (default), exponential of semicircle with P points per axis, shape
  beta = 0.97 pi (1 - 1/(2 sigma)) P, on a grid that oversamples k_max by
  sigma = pi / (h k_max) (M_i >= sigma k_max L_i / pi per axis); the full
  Ewald factor is applied for |k| <= k_max.  Each mode k keeps a relative
  aliasing error e(k h) from spreading and another from interpolation,
  computed from the window's numerical Fourier transform
  (`windows.es_alias_table`); for random forces::

      e_window^2 = C_ES^2 n/(8 pi^3) int_0^kmax 4 pi k^2 (2/3) m(k)^2 2 * 3 <e^2>(k h) dk

  with <e^2> the mean over one axis component of k (directions averaged),
  h the largest spacing, C_ES = ES_PREFACTOR calibrated against the direct
  sum (tests/test_farfield.py).  (sigma, P) are scanned.

  ``"gaussian"``: window error of the Gaussian of shape parameter m = 0.976 sqrt(pi P)
  (Lindbo & Tornberg 2010): truncation C erfc(m / sqrt 2) plus aliasing
  C exp(-Q (2 eta - eta^2)), Q = (pi/h)^2 / (4 xi^2), which sets the grid
  spacing h; C = WINDOW_PREFACTOR is calibrated against the direct sum
  (tests/test_farfield.py);

each set to its share of ``tol`` (`SHARES`, relative to the velocity of an
isolated sphere, which is 1 in our units; the estimates are statistical; the
shares are calibrated so that the measured error stays below tol / 2,
bench/accuracy_scan.py).  Among all xi and supports P meeting the targets,
the one with the smallest modelled cost per apply (`apply_cost`: real-space
blocks, FFT time per grid size, spreading) is taken; xi is scanned
geometrically and refined around the cheapest value.  Grid sizes are the
cheapest FFTW sizes at or above what accuracy requires (`fast_fft_size`).
Every knob may be forced by hand; the chosen values and the error estimates
are reported by `describe`.

Units: lengths in sphere radii a, xi in 1/a, k in 1/a.
"""
from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np
from scipy.special import erfc

from ..errors import InputError
from .windows import WINDOWS, es_alias_table, es_beta

SHAPE_C = 0.976     # Gaussian shape factor m = SHAPE_C sqrt(pi P)
WINDOW_PREFACTOR = 10.0  # prefactor of the window error estimates, calibrated: at N = 60, phi 0.3,
                         # grid 15^3 the measured window error was 5x the estimate with 4.0 (then
                         # 1.06 tol); with 10 it is 0.75-0.87 tol there (tested), 20 cost +35 % at 1e5

RECIP_PREFACTOR = 3.0    # C_k: with the ES window's sharp cut-off the measured truncation error was up to
                         # 2.2x the bare estimate (N = 40..400 test boxes, tol 1e-2..1e-8); 3 keeps it below tol/5

#: window used when choose_parameters is not told (see module docstring)
DEFAULT_WINDOW = "es"
ES_PREFACTOR = 2.5       # C_ES, calibrated (bench/calibrate_es_window.py, docs/farfield_benchmarks.md §4):
                         # measured window error / estimate with C = 1 over the test boxes (N = 40, 60, 400;
                         # tol 1e-2..1e-8, random and equal forces) was <= 0.64 for the final choices and
                         # <= 1.35 for an earlier choice set; 2.5 keeps a factor ~2 over the worst
ES_UPSAMPLING = (1.1, 1.15, 1.2, 1.3, 1.4, 1.5, 1.65, 1.8, 2.0)   # sigma values scanned
ES_SUPPORTS = tuple(range(3, 17))                      # P values scanned
# beta = f * es_beta(P, sigma) for these f: FINUFFT's beta minimises the largest
# aliasing error at the grid's edge k_max; the velocity error is dominated by
# the low modes (m(k) ~ 1/k^2), where a larger beta is more accurate
ES_BETA_FACTORS = (1.0, 1.1, 1.2)

# Cost model constants (seconds, one core), measured with bench/profile_reciprocal.py and
# bench/bench_farfield.py at N = 1e5 (1 rank, docs/farfield_benchmarks.md); only their ratios
# matter for the choice of xi, support and upsampling.
COST_BLOCK = 1.1e-8     # one 3x3 block of the full real-space matrix in the SpMV (SBAIJ in spatial order, 1 rank)
COST_FFT = 0.2e-9       # per grid point per log2(points) per scalar transform (FFTW_MEASURE plans)
                        # for a power-of-2 size; other sizes x fft_size_factor
COST_GRID = 1.5e-8      # per grid point: zeroing, ghost folding, scaling/projection, unfolding
COST_SPREAD = 2.2e-9    # per particle per window point (3 components), spread or gather
COST_SPREAD_PARTICLE = 1e-7   # per particle, spread or gather (set-up of its rows)


#: share of tol given to each error estimate (real-space truncation, reciprocal truncation,
#: window), per window, calibrated with bench/accuracy_scan.py (docs/farfield_benchmarks.md):
#: the worst measured error over its boxes (N = 40..400, random and equal forces, tol
#: 1e-2..1e-8) stays <= tol / 2.  ES: 0.2 each gave at worst 0.35 tol, 0.3 each 0.52 tol.
#: Gaussian: with 0.2 each equal forces in the N = 60, phi 0.3 cube reached 1.33 tol (the
#: window error is coherent there), with the window at 0.05 0.50 tol, at 0.04 0.504 tol (tol 1e-2).
#: (Gaussian: the window share bounds the aliasing estimate, which sets the grid; the truncation
#: part is held at tol/5 by the support candidates, `support_for`.)
SHARES = {"es": (0.25, 0.25, 0.25), "gaussian": (0.2, 0.2, 0.03)}

#: xi refinement around the cheapest scanned value, in powers of the scan step
XI_REFINE = (-0.5, -0.25, 0.25, 0.5)

COST_TIE = 0.03         # relative cost difference treated as a tie (the model is not better than that)

#: "auto" precision of the reciprocal operator (grids, FFTs, ghost planes; `precision`):
#: single (float32) for tolerances >= SINGLE_PRECISION_MIN_TOL, double below.  The
#: reciprocal part is memory-bound, and float32 halves its traffic.  Measured at N = 1e5,
#: phi 0.3, 2 ranks (random forces, against the same operator in double): relative rms
#: difference 1.6e-7 at tol 1e-5 (192^3, P 9; 0.45 -> 0.34 s per apply) and 2.3e-7 at tol 0.5
#: (96^3, P 3; 0.045 -> 0.033 s), i.e. a few float32 epsilons (6e-8) of the velocity, <= 0.08 tol
#: at 1e-5 (velocities ~5 there).  The planar operator always runs in double.
SINGLE_PRECISION_MIN_TOL = 1e-5
PRECISIONS = ("auto", "single", "double")


def _factor_counts(n: int):
    """Exponents (a, b, c, d) of n = 2^a 3^b 5^c 7^d, or None if n has another prime factor."""
    e = []
    for p in (2, 3, 5, 7):
        k = 0
        while n % p == 0:
            n //= p
            k += 1
        e.append(k)
    return tuple(e) if n == 1 else None


@functools.lru_cache(maxsize=None)
def fft_size_factor(n: int) -> float:
    """FFTW time per point and log2(points) of a size-n axis relative to a power of 2.

    Fitted to FFTW_MEASURE 3-D r2c + c2r timings at 128..224 points per axis
    (docs/farfield_benchmarks.md): each factor 3 costs +15 %, 5 +20 %, 7 +50 %
    (175 = 5^2 7: 2.1x; 180 = 2^2 3^2 5: 1.5x; 192 = 2^6 3: 1.15x).  Sizes with
    3^3 7 or 7^2 were 2-5x slower still and are not offered (`fast_fft_size`).
    """
    a, b, c, d = _factor_counts(int(n))
    return 1.0 + 0.15 * b + 0.2 * c + 0.5 * d


def apply_cost(n_blocks: float, grid, n_particles: int, window_points: float) -> float:
    """Modelled seconds of one far-field apply (real-space SpMV + reciprocal part); grid (3,) sizes."""
    return _grid_cost(n_blocks, tuple(int(g) for g in np.atleast_1d(grid))) + _spread_cost(
        n_particles, window_points)


@functools.lru_cache(maxsize=4096)
def _grid_cost(n_blocks: float, grid: tuple) -> float:
    """The part of `apply_cost` that does not depend on the window: SpMV, FFTs, grid passes (s)."""
    grid_points = float(np.prod(grid))
    speed = float(np.mean([fft_size_factor(g) if _factor_counts(g) else 3.0 for g in grid]))
    fft = COST_FFT * speed * 6 * grid_points * np.log2(max(grid_points, 2.0))
    return COST_BLOCK * n_blocks + fft + COST_GRID * grid_points


def _spread_cost(n_particles: int, window_points: float) -> float:
    """The window's part of `apply_cost`: spreading and gathering (s)."""
    return 2 * n_particles * (COST_SPREAD_PARTICLE + COST_SPREAD * window_points)


@dataclass(frozen=True)
class EwaldParameters:
    """All knobs of the periodic far field.

    Attributes
    ----------
    xi : float            splitting parameter (1/a)
    real_cutoff : float   real-space cut-off radius (a)
    grid : tuple[int,int,int]   FFT grid points per axis
    support : int         Gaussian window support, grid points per axis
    tol : float           the requested tolerance they were derived from
    k_max : float         reciprocal truncation radius implied (1/a)
    shape : float         Gaussian shape parameter m
    eta : float           Gaussian width parameter (the window is exp(-2 xi^2 r^2/eta)); 0 for ES
    est_real, est_recip, est_window : float   error estimates (relative)
    box_lengths : (3,) box the grid was chosen for (a)
    by_hand : names of the knobs that were set by hand
    window : "gaussian" or "es" (the default of this dataclass is the Gaussian,
        so parameter sets built by hand before the ES window existed keep their
        meaning; `choose_parameters` defaults to DEFAULT_WINDOW)
    beta : float          ES shape parameter (0 for the Gaussian)
    upsampling : float    ES: sigma = pi / (h_max k_max), how finely the grid
        resolves the kept modes |k| <= k_max (0 for the Gaussian)
    precision : "double" or "single", the floating-point precision of the reciprocal
        operator's grids and FFTs (see SINGLE_PRECISION_MIN_TOL)
    """

    xi: float
    real_cutoff: float
    grid: tuple
    support: int
    tol: float
    k_max: float = 0.0
    shape: float = 0.0
    eta: float = 0.0
    est_real: float = 0.0
    est_recip: float = 0.0
    est_window: float = 0.0
    box_lengths: tuple = ()
    by_hand: tuple = field(default_factory=tuple)
    window: str = "gaussian"
    beta: float = 0.0
    upsampling: float = 0.0
    precision: str = "double"

    @property
    def support_axes(self) -> tuple:
        """Window points per axis.

        Gaussian: the window is isotropic, so an axis with a finer grid spacing
        needs more points to cover the same width P * max(h).  ES: a tensor
        product with half-width P h_i / 2 per axis, so P points on every axis
        (a finer axis is only better resolved).
        """
        L = np.asarray(self.box_lengths) if self.box_lengths else None
        if L is None or self.window == "es":
            return (self.support,) * 3
        h = L / np.asarray(self.grid)
        return tuple(int(np.ceil(self.support * h.max() / hi - 1e-9)) for hi in h)

    def describe(self) -> str:
        g = "x".join(str(m) for m in self.grid)
        if self.window == "es":
            win = f"window=es beta={self.beta:.4g} upsampling={self.upsampling:.3g} k_max={self.k_max:.4g}"
        else:
            win = f"window=gaussian eta={self.eta:.4g}"
        return (f"xi={self.xi:.5g} real_cutoff={self.real_cutoff:.5g} grid={g} "
                f"support={self.support} (per axis {self.support_axes}) {win} {self.precision} "
                f"(tol={self.tol:.3g}; est real "
                f"{self.est_real:.2e} recip {self.est_recip:.2e} window {self.est_window:.2e}"
                + (f"; set by hand: {','.join(self.by_hand)}" if self.by_hand else "") + ")")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["grid"] = list(self.grid)
        d["by_hand"] = list(self.by_hand)
        d["box_lengths"] = list(self.box_lengths)
        d["support_axes"] = list(self.support_axes)
        return d


# -- kernels used by the estimates (same formulas as farfield.real) -----------

def real_space_FG(r: np.ndarray, xi: float):
    """Scalar functions F(r), G(r) of the real-space Ewald RPY kernel (physics.md §3.2).

    Mreal(r) = F I + G rr/r^2; r in a (> 0), xi in 1/a; arrays of r's shape.
    """
    r = np.asarray(r, dtype=float)
    x2 = (xi * r) ** 2
    e = np.exp(-x2) / np.sqrt(np.pi)
    c = erfc(xi * r)
    r2 = r * r
    F = c * (0.75 / r + 0.5 / (r2 * r)) + e * (
        4 * xi**7 * r2 * r2 + 3 * xi**3 * r2 - 20 * xi**5 * r2 - 4.5 * xi + 14 * xi**3 + xi / r2)
    G = c * (0.75 / r - 1.5 / (r2 * r)) + e * (
        -4 * xi**7 * r2 * r2 - 3 * xi**3 * r2 + 16 * xi**5 * r2 + 1.5 * xi - 2 * xi**3 - 3 * xi / r2)
    return F, G


def reciprocal_scalar(k2: np.ndarray, xi: float) -> np.ndarray:
    """Scalar factor of Mrecip(k) = m(k) (I - kk/k^2), as a function of k^2 (k != 0)."""
    k2 = np.asarray(k2, dtype=float)
    q = k2 / (4 * xi * xi)
    return 6 * np.pi * (1 - k2 / 3) * (1 + q + 2 * q * q) * np.exp(-q) / k2


def self_term(xi: float) -> float:
    """Diagonal (self) part of the Ewald sum: 1 - (6 xi - 40/3 xi^3)/sqrt(pi)."""
    return 1.0 - (6 * xi - 40.0 / 3.0 * xi**3) / np.sqrt(np.pi)


# -- error estimates -------------------------------------------------------------

def _tail(integrand_x, x):
    """int_x^inf integrand for every grid point x (reverse cumulative trapezoid)."""
    dx = np.diff(x)
    seg = 0.5 * (integrand_x[1:] + integrand_x[:-1]) * dx
    out = np.zeros_like(x)
    out[:-1] = np.cumsum(seg[::-1])[::-1]
    return out


def real_error_curve(xi: float, density: float):
    """(rc grid, estimated relative real-space error at each rc)."""
    r = np.linspace(2.0, 2.0 + 12.0 / xi, 4000)
    F, G = real_space_FG(r, xi)
    inc = _tail(4 * np.pi * r**2 * (2 * F**2 + (F + G) ** 2) / 3.0, r)
    coh = _tail(4 * np.pi * r**2 * (F + G / 3.0), r)
    return r, np.sqrt(density * inc + (density * coh) ** 2)


def recip_error_curve(xi: float, density: float):
    """(k grid, estimated relative reciprocal truncation error at each k_max)."""
    k = np.linspace(1e-3, 14.0 * xi + 4.0, 4000)
    m = reciprocal_scalar(k * k, xi)
    inc = _tail(4 * np.pi * k**2 * (2.0 / 3.0) * m**2, k)
    # the sphere's own image (b = a) adds coherently over k: its dropped modes
    # shift every velocity by (1/V) sum_{|k| > kmax} (2/3) m(k), whatever the density
    own = _tail(4 * np.pi * k**2 * (2.0 / 3.0) * m, k) / (8 * np.pi**3)
    return k, RECIP_PREFACTOR * np.sqrt(density * inc / (8 * np.pi**3) + own**2)


def _first_below(x, e, target):
    ok = np.flatnonzero(e <= target)
    if ok.size == 0:
        return x[-1]
    i = ok[0]
    return x[max(i, 0)]


_NICE = None


def nice_fft_size(m: int) -> int:
    """Smallest n >= m of the form 2^a 3^b 5^c 7^d (fast for FFTW)."""
    global _NICE
    if _NICE is None:
        s = set()
        for a in range(0, 15):
            for b in range(0, 10):
                for c in range(0, 7):
                    for d in range(0, 5):
                        v = 2**a * 3**b * 5**c * 7**d
                        if v <= 20000:
                            s.add(v)
        _NICE = np.array(sorted(s))
    return int(_NICE[np.searchsorted(_NICE, m)])


_FAST = None


@functools.lru_cache(maxsize=None)
def fast_fft_size(m: int) -> int:
    """Size n >= m (of the form 2^a 3^b 5^c 7^d) with the smallest modelled FFT time n * fft_size_factor(n).

    Looks up to 25 % above m; sizes with 7^2 or 3^3 7 are skipped (slow in FFTW).
    """
    global _FAST
    if _FAST is None:
        # every 2^a 3^b 5^c 7^d <= 20000 with d <= 1 and not (b >= 3 and d = 1)
        ok = {2**a * 3**b * 5**c * 7**d for a in range(15) for b in range(10) for c in range(7)
              for d in range(2) if not (b >= 3 and d == 1)}
        _FAST = np.array(sorted(v for v in ok if v <= 20000))
    m = max(int(m), 1)
    cands = _FAST[(_FAST >= m) & (_FAST <= max(1.25 * m, m + 2))]
    if cands.size == 0:
        return nice_fft_size(m)
    cost = [c * fft_size_factor(int(c)) for c in cands]
    return int(cands[int(np.argmin(cost))])


def support_for(tol: float) -> int:
    """Smallest window support P whose Gaussian truncation error is <= tol/5."""
    for P in range(3, 40):
        m = SHAPE_C * np.sqrt(np.pi * P)
        if WINDOW_PREFACTOR * erfc(m / np.sqrt(2.0)) <= tol / 5.0:
            return P
    return 40


@functools.lru_cache(maxsize=64)
def _choose_cached(L3, n_particles, tol, xi, real_cutoff, grid, support, window, precision):
    p = _choose(L3, n_particles, tol, xi=xi, real_cutoff=real_cutoff, grid=grid, support=support,
                window=window)
    if precision == "auto":
        precision = "single" if tol >= SINGLE_PRECISION_MIN_TOL else "double"
    return replace(p, precision=precision)


def choose_parameters(box_lengths, n_particles: int, tol: float = 1e-6, *, xi=None, real_cutoff=None,
                      grid=None, support=None, window=None, precision=None) -> "EwaldParameters":
    """Derive (xi, real_cutoff, grid, support, window shape) from one tolerance (cached); see
    `_choose`.  precision: "auto" (default: single from SINGLE_PRECISION_MIN_TOL on), "single"
    or "double", the reciprocal operator's floating-point precision."""
    g = None if grid is None else tuple(int(v) for v in grid)
    w = DEFAULT_WINDOW if window is None else window
    if w not in WINDOWS:
        raise InputError(f"window = {window!r}: allowed values are {WINDOWS}")
    prec = "auto" if precision is None else str(precision)
    if prec not in PRECISIONS:
        raise InputError(f"precision = {precision!r}: allowed values are {PRECISIONS}")
    return _choose_cached(tuple(float(v) for v in np.asarray(box_lengths).reshape(-1)), int(n_particles),
                          float(tol), xi, real_cutoff, g, support, w, prec)


def es_window_error(P: int, beta: float, kmax: float, hmax: float, xi: float, density: float) -> float:
    """Estimated relative velocity error of the ES window (see the module docstring).

    P points, shape beta, modes |k| <= kmax (1/a) kept on a grid of largest
    spacing hmax (a); random forces at number density ``density`` (1/a^3).
    """
    return _es_window_error(P, beta, _es_error_weights(kmax, hmax, xi), density)


def _es_error_weights(kmax: float, hmax: float, xi: float):
    """The part of `es_window_error` shared by every window shape: the k grid (400,) (1/a),
    k h_max, its spacing (399,) and the weight 4 pi k^2 (2/3) m(k)^2 * 6 of each mode
    (2: spreading and interpolation; 3: three axes, each with its own images)."""
    k = np.linspace(kmax / 400.0, kmax, 400)
    m = reciprocal_scalar(k * k, xi)
    return k * hmax, np.diff(k), 4 * np.pi * k**2 * (2.0 / 3.0) * m**2 * 6.0


def _es_window_error(P: int, beta: float, weights, density: float) -> float:
    """`es_window_error` of shape (P, beta) with `_es_error_weights`' ``weights``."""
    u, _, e2_mean = es_alias_table(int(P), float(beta))
    kh_raw, dk, base = weights
    w = base * np.interp(np.minimum(kh_raw, u[-1]), u, e2_mean)
    integral = float((0.5 * (w[1:] + w[:-1]) * dk).sum())
    # (the scalar operations of math: this runs ~8000 times per parameter choice)
    return ES_PREFACTOR * math.sqrt(density * integral / (8 * np.pi**3))


def es_scan_shapes() -> list:
    """Every ES window shape (P, beta) the automatic choice can try: P in ES_SUPPORTS, beta =
    f * es_beta(P, sigma) for f in ES_BETA_FACTORS, sigma in ES_UPSAMPLING (the aliasing
    tables the set-up command precomputes, `windows.write_es_tables`)."""
    return [(P, float(f * es_beta(P, sigma))) for P in ES_SUPPORTS for sigma in ES_UPSAMPLING
            for f in ES_BETA_FACTORS]


#: the loosest tolerance the parameter choice accepts (see `_choose`)
MAX_TOL = 0.5


def _choose(box_lengths, n_particles: int, tol: float = 1e-6, *,
            xi: float | None = None, real_cutoff: float | None = None,
            grid=None, support: int | None = None, window: str = DEFAULT_WINDOW) -> EwaldParameters:
    """Derive (xi, real_cutoff, grid, support, window shape) from one tolerance, for any box.

    Parameters
    ----------
    box_lengths : (3,) side lengths (a)
    n_particles : number of spheres N (sets the density in the estimates)
    tol : requested relative accuracy of the far-field velocities, 1e-12..MAX_TOL (0.5)
    xi, real_cutoff, grid, support : optional hand-set values (None/0 = automatic);
        the others are still derived to meet ``tol`` given the hand-set ones.
    window : "es" or "gaussian" (`windows.WINDOWS`)
    """
    # up to 0.5: the two-level preconditioner's inner operator needs only a rough far field
    # (measured relative error at N = 1e4, phi 0.3: 6.1e-3 / 1.4e-2 / 2.2e-2 / 3.7e-2 at tol
    # 0.1 / 0.2 / 0.3 / 0.5); above 0.5 the real-space cut-off collapses towards contact (rc = 2
    # at tol 1).  The public far-field functions (farfield._check_tol) still stop at 0.1.
    if not (np.isfinite(tol) and 1e-12 <= tol <= MAX_TOL):
        raise InputError(f"tol = {tol}: must be in [1e-12, {MAX_TOL}] (relative far-field accuracy)")
    L = np.asarray(box_lengths, dtype=float)
    V = float(np.prod(L))
    n = max(n_particles, 1) / V
    by_hand = []
    if xi:
        if not (np.isfinite(xi) and xi > 0):
            raise InputError(f"ewald_xi = {xi}: must be > 0 (1/a)")
        by_hand.append("xi")
    if real_cutoff:
        if not (np.isfinite(real_cutoff) and real_cutoff > 0):
            raise InputError(f"real_cutoff = {real_cutoff}: must be > 0 (a)")
        by_hand.append("real_cutoff")
    if support:
        if not (3 <= int(support) <= 32):
            raise InputError(f"support = {support}: must be in 3..32 grid points")
        by_hand.append("support")
    if grid is not None and any(int(g) for g in grid):
        if len(grid) != 3 or any(int(g) < 4 for g in grid):
            raise InputError(f"grid = {tuple(grid)}: need 3 values, each >= 4 (or all 0 = automatic)")
        by_hand.append("grid")
        grid = tuple(int(g) for g in grid)
    else:
        grid = None

    # each error source gets its share of tol (SHARES): the estimates are
    # statistical, and measured totals reach ~2x the largest single estimate
    sh = SHARES[window]
    t_real, t_recip, t_window = sh[0] * tol, sh[1] * tol, sh[2] * tol
    if support:
        P_cands = [int(support)]
    else:
        P0 = support_for(tol)
        P_cands = list(range(P0, P0 + 9))

    def window_errors(P, u):
        """(truncation, aliasing) window error estimates for support P, u = h_max xi."""
        m = SHAPE_C * np.sqrt(np.pi * P)
        trunc = WINDOW_PREFACTOR * erfc(m / np.sqrt(2.0))
        eta = (P * u / m) ** 2
        if eta >= 1.0:
            expo = np.pi**2 / (4 * u * u)          # Q: aliasing as strong as the envelope
        else:
            expo = np.pi**2 * P**2 / (2 * m**2) - np.pi**2 * P**4 * u**2 / (4 * m**4)
        return trunc, WINDOW_PREFACTOR * np.exp(-expo), eta

    def design(x):
        r, e = real_error_curve(x, n)
        if real_cutoff:
            rc = float(real_cutoff)
            er = float(np.interp(rc, r, e)) if rc < r[-1] else 0.0
        else:
            rc = float(_first_below(r, e, t_real))
            er = float(np.interp(rc, r, e))
        k, e = recip_error_curve(x, n)
        N_eff = max(n_particles, 1)
        nblock = N_eff * (1 + n * 4 * np.pi / 3 * rc**3)
        if window == "es":
            return _es_design(x, rc, er, k, e, nblock)
        options = []
        for P in P_cands:
            m = SHAPE_C * np.sqrt(np.pi * P)
            if grid is not None:
                M = np.array(grid)
            else:
                kmax = float(_first_below(k, e, t_recip))
                # largest u = h xi with aliasing below target (eta < 1 branch), by bisection
                lo_u, hi_u = 1e-3, m / P          # eta = 1 at hi_u
                if window_errors(P, lo_u)[1] > t_window:
                    continue
                for _ in range(60):
                    mid = 0.5 * (lo_u + hi_u)
                    if window_errors(P, mid)[1] <= t_window:
                        lo_u = mid
                    else:
                        hi_u = mid
                hmax = min(lo_u / x, np.pi / kmax)
                M = np.array([fast_fft_size(int(max(4, np.ceil(Li / hmax - 1e-9)))) for Li in L])
            h = L / M
            kmax_eff = float(np.min(np.pi * M / L))
            ek = float(np.interp(kmax_eff, k, e)) if kmax_eff < k[-1] else 0.0
            wt, wa, eta = window_errors(P, float(np.max(h)) * x)
            PP = np.ceil(P * np.max(h) / h - 1e-9)
            cost = apply_cost(nblock, M, N_eff, float(np.prod(PP)))
            options.append(dict(xi=float(x), real_cutoff=rc, grid=tuple(int(v) for v in M),
                                k_max=kmax_eff, est_real=er, est_recip=ek, est_window=wt + wa,
                                eta=eta, cost=cost, support=P, shape=m))
        if not options:
            return None
        return min(options, key=lambda d: d["cost"])

    def _es_design(x, rc, er, k, e, nblock):
        """Cheapest ES option (sigma, P, grid) for splitting xi = x meeting the targets.

        Without a feasible option (hand-set grid or support too coarse) the
        most accurate one is returned, with its estimates, as for a hand-set
        cut-off.
        """
        kmax_target = float(_first_below(k, e, t_recip))
        N_eff = max(n_particles, 1)
        options = []
        for sigma in ES_UPSAMPLING:
            if grid is not None:
                M = np.array(grid)
                kmax = min(kmax_target, float(np.min(np.pi * M / L)) / sigma)
            else:
                kmax = kmax_target
                M = np.array([fast_fft_size(int(max(4, np.ceil(sigma * kmax * Li / np.pi - 1e-9))))
                              for Li in L])
            hmax = float(np.max(L / M))
            ek = float(np.interp(kmax, k, e)) if kmax < k[-1] else 0.0
            weights = _es_error_weights(kmax, hmax, x)     # shared by every (P, beta) below
            fixed_cost = _grid_cost(nblock, tuple(int(v) for v in M))
            for P in ([int(support)] if support else ES_SUPPORTS):
                # the most accurate of the scanned shapes for this P
                ew, beta = min((_es_window_error(P, f * es_beta(P, sigma), weights, n),
                                float(f * es_beta(P, sigma))) for f in ES_BETA_FACTORS)
                cost = fixed_cost + _spread_cost(N_eff, float(P) ** 3)
                options.append(dict(xi=float(x), real_cutoff=rc, grid=tuple(int(v) for v in M),
                                    k_max=kmax, est_real=er, est_recip=ek, est_window=ew, eta=0.0,
                                    cost=cost, support=P, shape=0.0, beta=beta,
                                    upsampling=float(np.pi / (hmax * kmax))))
                if ew <= t_window:
                    break          # larger P only costs more at this sigma
        ok = [d for d in options if d["est_window"] <= t_window and d["est_recip"] <= t_recip * (1 + 1e-9)]
        if ok:
            return min(ok, key=lambda d: d["cost"])
        if grid is not None or support:
            return min(options, key=lambda d: d["est_window"] + d["est_recip"])
        return None

    if xi:
        best = design(float(xi))
        if best is None:
            raise InputError(f"ewald_xi = {xi}: no grid/support meets tol = {tol}")
    else:
        # scan xi; the lower end keeps the grid small, the upper end the cut-off
        lo = max(0.05, 1.0 / np.min(L) * 0.5) if n_particles > 0 else 0.05
        cands = np.geomspace(min(lo, 0.3), 3.0, 48)
        designs = [d for d in (design(x) for x in cands) if d is not None]
        # the grid and support are discrete: refine around the cheapest xi with
        # quarter steps of the scan (grid sizes jump by the fast FFT sizes)
        if designs and XI_REFINE:
            x0 = min(designs, key=lambda d: d["cost"])["xi"]
            step = float(cands[1] / cands[0])
            designs += [d for d in (design(x0 * step ** f) for f in XI_REFINE) if d is not None]
        if window == "gaussian":
            designs = [d for d in designs if d["eta"] <= 1.0 + 1e-12] or designs
        cheapest = min(d["cost"] for d in designs)
        # near-ties in modelled time (within COST_TIE) go to the shortest cut-off:
        # fewer real-space blocks, less memory (76 bytes a block), and the sparse
        # part is the one that scales best over ranks
        # (ES only: the Gaussian's calibration, WINDOW_PREFACTOR, was made with the
        # plain cheapest choice and has little margin at other xi)
        tie = COST_TIE if window == "es" else 0.0
        close = [d for d in designs if d["cost"] <= (1.0 + tie) * cheapest]
        best = min(close, key=lambda d: (d["real_cutoff"], d["cost"]))
    if window == "gaussian" and best["eta"] > 1.0 + 1e-12:
        raise InputError(
            f"grid = {best['grid']} with support = {best['support']} and xi = {best['xi']:.4g} gives a Gaussian "
            f"window parameter eta = {best['eta']:.3g} > 1 (window wider than the reciprocal "
            "envelope); use a finer grid, a smaller support or a smaller xi")
    return EwaldParameters(
        xi=best["xi"], real_cutoff=best["real_cutoff"], grid=best["grid"], support=best["support"],
        tol=float(tol), k_max=best["k_max"], shape=float(best["shape"]), eta=best["eta"],
        est_real=best["est_real"], est_recip=best["est_recip"], est_window=float(best["est_window"]),
        by_hand=tuple(by_hand), box_lengths=tuple(float(v) for v in L), window=window,
        beta=float(best.get("beta", 0.0)), upsampling=float(best.get("upsampling", 0.0)))
