"""Exact two-sphere translational resistance functions (equal spheres) and the
lubrication correction used by Stokesian dynamics.

Model and units
---------------
Two rigid spheres of equal radius a in unbounded Stokes flow, centre distance
r, s = r/a (dimensionless), e = unit vector from sphere 1 to sphere 2.
Translation only (the "F version" of the thesis: no torques, rotations or
stresslets).  Forces are in units of 6 pi mu a U, so an isolated sphere has
X11A = Y11A = 1.  The 3x3 resistance blocks are (thesis 3.64-3.65)

    A_ab = X_ab e e + Y_ab (I - e e),   X22 = X11, X21 = X12 (equal spheres),

and F_1 = A_11 (U_1 - u_inf) + A_12 (U_2 - u_inf).

Far field (Jeffrey & Onishi 1984, lambda = 1; thesis Table 3.1):

    X11A =   sum_{k even} f_k^X / (2s)^k,   X12A = - sum_{k odd} f_k^X / (2s)^k
    Y11A =   sum_{k even} f_k^Y / (2s)^k,   Y12A = - sum_{k odd} f_k^Y / (2s)^k

with f_k from the JO recurrences, computed once by
``scripts/generate_jo_coefficients.py`` (exact rationals for k <= 300; a
float64 run of the same recurrences, agreeing with them to 5e-15 on k <= 300,
up to k = 4000) and shipped in ``data/jo_coefficients.json``
(`JO_COEFFICIENTS`, loaded on first use).

Near contact (thesis 3.70-3.73), with t = 2/s, u = 1 - t^2 = (s-2)(s+2)/s^2,
L = ln((s+2)/(s-2)), g1 = 1/4, g2 = 9/40, g3 = 3/112 (X) and g2 = 1/6, g3 = 0
(Y), the singular terms are summed in closed form:

    X11A = g1/u - g2 ln u - g3 u ln u + 1 - g1 + R^X_e(t)
    X12A = -( g1 t/u + g2 L + g3 u L + 2 g3 t + R^X_o(t) )        (2g1/(su) = g1 t/u, 4g3/s = 2g3 t)
    Y11A = -g2 ln u + 1 + R^Y_e(t)
    Y12A = -( g2 L + R^Y_o(t) )
    R_e = sum_{m even >= 2} b_m t^m,   R_o = sum_{m odd >= 1} b_m t^m,
    b_m = f_m/4^m - g1 - 2 g2/m + 4 g3/(m m1),   m1 = -2 if m == 2 else m - 2.

How the remainders R are evaluated
----------------------------------
The R are finite at contact, but their series converge slowly there: b_m
decays like m^-3, with an oscillating part (complex singularities of the
functions accumulating at s = 2) that dies out only by m ~ 2000.  So:

* all 4001 coefficients are used, and the tail beyond m = 4000 is added in
  closed form from the measured asymptotic form b_m = c/m^3 (c from the last
  800 coefficients; Euler-Maclaurin with E_3).  The tail is 5e-9 (X) and
  1e-10 (Y) at contact; after the correction the remainders at s = 2 are
  converged to ~1e-10 (X, individually), ~1e-11 (Y) and ~1e-11 (the pair-sum
  combinations R_e - R_o) -- measured by truncating at 3000 instead.
* for speed, the four R and the two combinations R_e - R_o are tabulated
  once (at first use, ~0.1 s, from the shipped coefficients) as piecewise
  Chebyshev interpolants in x = ln(s - 2) on [-36, ln 6] (76 intervals,
  degree 10): ln(s - 2) is the variable in which they are smooth down to
  contact.  Table vs direct summation: <= 3e-15 absolute (measured).
  Below s - 2 = e^-36 = 2.3e-16 (one ulp of 2) the table is clamped.

Switch-over: s < S_FAR = 8 uses the near-contact form; s >= 8 the far-field
series up to (2/s)^27, whose first omitted term is < 3e-18 there (measured:
the 28-term and the 4001-term series agree to 4e-16 for s >= 8, and at the
switch the two forms agree to 1e-15).  The near-contact form with directly
summed remainders and the full far-field series agree to 8e-16 over
3 <= s <= 20, where both converge.

Accuracy (measured; tests/test_resistance_functions.py)
--------------------------------------------------------
* X^A against the exact bispherical-coordinate solutions (Stimson & Jeffery
  1926 for X11A + X12A, Maude 1961 for X11A - X12A): X11A, X12A to <= 1e-13
  relative for 1e-7 <= s - 2 <= 10, X11A + X12A to <= 5e-13 absolute for all
  s >= 2.
* Y^A has no closed form; its remainders converge at least as fast as the X
  ones (see above), giving <= 1e-11 relative.  Independent check: the
  Townsend (2018) tables (mid-field values from Wilson's 2013 Lamb's-method
  code, 9 printed digits) agree to 1.9e-8 for 2.025 <= s <= 4.5.
* So every function here has relative error <= 1e-10 for all s > 2 (pair
  sums: absolute <= 1e-11, values ~0.6-1).
* Lubrication limit, xi = s - 2 -> 0 (from the same series, see
  `near_contact_constants`):
      X11A =  1/(4 xi) + (9/40) ln(1/xi) + 0.99536081 + (3/112) xi ln(1/xi) + O(xi)
      X12A = -1/(4 xi) - (9/40) ln(1/xi) - 0.35021939 - (3/112) xi ln(1/xi) + O(xi)
      Y11A =  (1/6) ln(1/xi) + 0.99832386 + O(xi ln xi)
      Y12A = -(1/6) ln(1/xi) - 0.27366276 + O(xi ln xi)
  (Jeffrey & Onishi print 0.9954, 0.9983, -0.2737; physics.md's contact sum
  0.6452 is 0.9954 - 0.3502 of rounded constants: the sum is 0.64514143.)

What happens at s = 2
---------------------
X11A, X12A, Y11A, Y12A diverge at contact (like 1/xi and ln(1/xi)), so
`resistance_functions` and `lubrication_functions` require s > 2.  The pair
sums X11A + X12A and Y11A + Y12A stay finite (two touching spheres moving
together), and `pair_sum_functions`, `lubrication_pair_sum_functions` and
`two_sphere_mobility` accept s >= 2, including s = 2 exactly, evaluating the
singular parts in combined closed form (g1/u - g1 t/u = g1/(1+t),
ln u + L = 2 ln(1+t); no log(0), no NaN):

    X11A + X12A = g1/(1+t) - 2 g2 ln(1+t) - 2 g3 u ln(1+t) - 2 g3 t + 1 - g1 + R^X_e - R^X_o
    Y11A + Y12A = -2 g2 ln(1+t) + 1 + R^Y_e - R^Y_o

At s = 2: X11A + X12A = 0.6451414255 (the Stimson-Jeffery value),
Y11A + Y12A = 0.7246610990 (`resistance_sums_at_contact`).  This is what
the model uses for a sphere touching its own periodic image (cell side 2,
e.g. Ly = 2 in the thesis cell): the image moves with the sphere, so only
R11 + R12 of that pair enters the resistance, and it is finite; its
lubrication part (minus the RPY pair sum 1/(1+x) = 8/13 along e, 16/23
across) is 0.0297568 along and 0.0290089 across e.

Far-field two-body part and lubrication
---------------------------------------
`rpy_two_body_resistance` inverts the free-space RPY two-sphere mobility
[[I, M(r)], [M(r), I]] in closed form per direction (thesis 3.88-3.96):
along e, x = 3/(2s) - 1/s^3; across e, y = 3/(4s) + 1/(2s^3);
[[1, x], [x, 1]]^-1 = [[1, -x], [-x, 1]] / (1 - x^2).  `lubrication_functions`
is the exact two-sphere resistance minus that part, R_2B - (M_2B_inf)^-1
(thesis 3.75), per direction; it decays like s^-4 (X11 ~ 15/(4 s^4),
Y11 ~ 3/(4 s^4), X12 ~ -45/(4 s^5), Y12 ~ -9/(8 s^5)).  For s >= 8 it is
summed from the far-field series with the RPY Taylor coefficients subtracted
term by term, so it keeps its relative accuracy at large s instead of being a
difference of two numbers close to 1 (below 8 that difference costs at most
4e-12 relative, measured).

Interface and speed
-------------------
All functions take s as a scalar or an ndarray of any shape and return
float64 arrays of that shape (0-d input gives numpy float64 scalars); bad s
raises `InputError` (a ValueError) naming s and the allowed range.  Each
formula above is written once, compiled (numba): the near-contact forms
(`_near_resistance`, `_near_pair_sums`), the far-field series (`_far_series`),
the remainder table (`_cheb_rows`) and the RPY two-body inverse
(`_rpy_two_body`); the kernels `_resistance_kernel` and `_pair_sum_kernel`
evaluate them per separation, for the resistance functions and, with the RPY
part subtracted, for the lubrication correction (the R_lub assembly's hot
path, ~70 ns per separation).  The tests check them against independent
NumPy evaluations of the published forms (tests/test_resistance_functions.py).
"""
from __future__ import annotations

import json
import math
import os
from fractions import Fraction
from typing import Any, Tuple

import numba
import numpy as np

from ..errors import InputError

__all__ = [
    "JO_COEFFICIENTS",
    "JOCoefficients",
    "resistance_functions",
    "pair_sum_functions",
    "resistance_sums_at_contact",
    "near_contact_constants",
    "rpy_two_body_resistance",
    "lubrication_functions",
    "lubrication_pair_sum_functions",
    "two_sphere_mobility",
    "S_FAR",
]

# ---- singular-term coefficients (Jeffrey & Onishi 1984, lambda = 1; physics.md 3.3)
G1X = 0.25           # 1/4      coefficient of 1/xi in X11A
G2X = 9.0 / 40.0     # 9/40     coefficient of ln(1/xi)
G3X = 3.0 / 112.0    # 3/112    coefficient of xi ln(1/xi)
G2Y = 1.0 / 6.0      # 1/6      coefficient of ln(1/xi) in Y11A (g1 = g3 = 0 for Y^A)

#: switch-over: near-contact form for s < S_FAR, far-field series for s >= S_FAR
S_FAR = 8.0
#: highest power of (2/s) kept in the far-field series (first omitted term
#: is ~0.25 (2/S_FAR)^28 < 3e-18 relative)
_M_FAR = 27

# Chebyshev table of the near-contact remainders in x = ln(s - 2)
_X_MIN = -36.0                      # below: remainders clamped (s - 2 < 2.3e-16)
_X_MAX = math.log(S_FAR - 2.0)
_N_INT = 76
_DEG = 10

# the package's data folder: fluidbed_mpi/data/ (one level up from nearfield/)
_DATA_PATH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "data",
                          "jo_coefficients.json")


# --------------------------------------------------------------------------
# coefficients
# --------------------------------------------------------------------------
class JOCoefficients:
    """Lazy, read-only view of ``data/jo_coefficients.json``.

    Nothing is read until an attribute is first used.

    Attributes
    ----------
    fX_over_4k, fY_over_4k : ndarray, shape (k_max + 1,)
        f_k^X / 4^k and f_k^Y / 4^k (the coefficients of (2/s)^k), float64.
    fX_exact, fY_exact : list of Fraction, length k_exact_max + 1
        the exact rationals f_k (thesis Table 3.1 for k <= 11).
    k_max, k_exact_max : int
    meta : dict
        the remaining JSON fields (description, generator, validation).
    """

    def __init__(self, path: str = _DATA_PATH):
        self._path = path
        self._cache: dict | None = None

    def _load(self) -> dict:
        if self._cache is None:
            with open(self._path) as fh:
                raw = json.load(fh)
            fx = np.array(raw.pop("fX_over_4k"), dtype=np.float64)
            fy = np.array(raw.pop("fY_over_4k"), dtype=np.float64)
            fx.setflags(write=False)
            fy.setflags(write=False)
            ex = raw.pop("fX_exact")
            ey = raw.pop("fY_exact")
            self._cache = {"fX_over_4k": fx, "fY_over_4k": fy,
                           "_fX_exact": ex, "_fY_exact": ey, "meta": raw}
        return self._cache

    @property
    def fX_over_4k(self) -> np.ndarray:
        return self._load()["fX_over_4k"]

    @property
    def fY_over_4k(self) -> np.ndarray:
        return self._load()["fY_over_4k"]

    @property
    def fX_exact(self) -> list:
        return [Fraction(v) for v in self._load()["_fX_exact"]]

    @property
    def fY_exact(self) -> list:
        return [Fraction(v) for v in self._load()["_fY_exact"]]

    @property
    def k_max(self) -> int:
        return int(self._load()["meta"]["k_max"])

    @property
    def k_exact_max(self) -> int:
        return int(self._load()["meta"]["k_exact_max"])

    @property
    def meta(self) -> dict:
        return dict(self._load()["meta"])

    def __repr__(self) -> str:
        state = "loaded" if self._cache is not None else "not loaded"
        return f"JOCoefficients({self._path!r}, {state})"


#: the shipped Jeffrey-Onishi coefficients (lambda = 1), loaded on first use
JO_COEFFICIENTS = JOCoefficients()


def _remainder_coefficients() -> Tuple[np.ndarray, np.ndarray]:
    """b_m for X and Y (m = 0..k_max; b_0 = 0): the far-field coefficients
    minus the Taylor coefficients (in t = 2/s) of the closed-form singular terms."""
    hX = JO_COEFFICIENTS.fX_over_4k
    hY = JO_COEFFICIENTS.fY_over_4k
    m = np.arange(hX.size, dtype=np.float64)
    m[0] = 1.0
    m1 = np.where(m == 2.0, -2.0, m - 2.0)
    # g1/u -> g1 each even m; -g2 ln u, g2 L -> 2 g2/m; -g3 u ln u, g3 (u L + 2t) -> -4 g3/(m m1)
    bX = hX - G1X - 2.0 * G2X / m + 4.0 * G3X / (m * m1)
    bY = hY - 2.0 * G2Y / m
    bX[0] = 0.0
    bY[0] = 0.0
    return bX, bY


def _rpy_inverse_taylor(M: int) -> Tuple[np.ndarray, np.ndarray]:
    """Taylor coefficients in t = 2/s (orders 0..M) of the RPY two-body inverse,
    arranged like the JO coefficients: even orders of 1/(1 - x^2), odd orders
    of x/(1 - x^2) (so X12inf = -sum_odd r_k t^k); same for y.  Here
    x = (3/4) t - (1/8) t^3 and y = (3/8) t + (1/16) t^3."""
    out = []
    for c1, c3 in ((0.75, -0.125), (0.375, 0.0625)):
        x = np.zeros(M + 1)
        x[1], x[3] = c1, c3
        x2 = np.convolve(x, x)[:M + 1]
        q = -x2
        q[0] += 1.0                     # q = 1 - x^2
        inv = np.zeros(M + 1)           # 1/q by power-series division
        inv[0] = 1.0
        for k in range(1, M + 1):
            inv[k] = -np.dot(q[1:k + 1], inv[k - 1::-1])
        odd = np.convolve(x, inv)[:M + 1]
        r = np.where(np.arange(M + 1) % 2 == 0, inv, odd)
        out.append(r)
    return out[0], out[1]


class _Tables:
    """Everything derived once from the coefficients (built on first use)."""

    def __init__(self) -> None:
        hX = np.asarray(JO_COEFFICIENTS.fX_over_4k)
        hY = np.asarray(JO_COEFFICIENTS.fY_over_4k)
        bX, bY = _remainder_coefficients()
        K = hX.size - 1
        self.K = K

        # far-field series: coefficients of w^j, w = t^2, for [X even, X odd,
        # Y even, Y odd] (orders 0..26 even, 1..27 odd), and the same with the
        # RPY-inverse Taylor coefficients subtracted (lubrication, s >= S_FAR)
        M = _M_FAR                      # odd: orders 1..M, even: 0..M-1
        J = (M + 1) // 2
        self.far = np.array([hX[0:2 * J:2], hX[1:2 * J:2], hY[0:2 * J:2], hY[1:2 * J:2]])
        rX, rY = _rpy_inverse_taylor(2 * J)
        lX = hX[:2 * J] - rX[:2 * J]
        lY = hY[:2 * J] - rY[:2 * J]
        self.lub = np.array([lX[0::2], lX[1::2], lY[0::2], lY[1::2]])

        # remainder coefficient columns: R^X_e, R^X_o, R^Y_e, R^Y_o
        even = (np.arange(K + 1) % 2 == 0)
        # plus the pair-sum combinations R_e - R_o (X, Y), tabulated directly
        # so that pair sums cost half a resistance evaluation
        Bcols = np.zeros((K + 1, 6))
        Bcols[even, 0] = bX[even]
        Bcols[~even, 1] = bX[~even]
        Bcols[even, 2] = bY[even]
        Bcols[~even, 3] = bY[~even]
        Bcols[:, 4] = Bcols[:, 0] - Bcols[:, 1]
        Bcols[:, 5] = Bcols[:, 2] - Bcols[:, 3]
        self.Bcols = Bcols
        # Tail beyond k = K: for k > ~2000 the b_m are smooth, b_m ~ c/m^3 (the
        # oscillating contributions of the complex singularities have died
        # out; measured m^3 b_m = 0.325..0.329 (X), 0.0072..0.0075 (Y) over
        # the last 800 terms).  c per parity class from the last 401
        # terms of that class; the tail is then summed in closed form
        # (`_tail`).  It is ~5e-9 (X) and ~1e-10 (Y) at contact; what is left
        # after the correction is ~1% of that.
        self.tail_c = np.empty(4)
        self.tail_a = np.empty(4)
        for col, b, par in ((0, bX, 0), (1, bX, 1), (2, bY, 0), (3, bY, 1)):
            m_last = K if K % 2 == par else K - 1
            mm = np.arange(m_last - 800, m_last + 1, 2)
            self.tail_c[col] = np.mean(b[mm] * mm.astype(float) ** 3)
            self.tail_a[col] = m_last + 2           # first omitted m of the class
        # values at contact (t = 1): sums of the b_m (compensated) plus tail
        raw = np.array([math.fsum(Bcols[:, i]) for i in range(6)])
        self.R_contact = raw + self._tail(np.zeros(1))[:, 0]

        # piecewise Chebyshev interpolants in x = ln(xi): on each interval the
        # coefficients in the local variable y in [-1, 1], from the values at
        # the first-kind Chebyshev nodes (with the tail included)
        h = (_X_MAX - _X_MIN) / _N_INT
        self.h = h
        j = np.arange(_DEG + 1)
        ynodes = np.cos(np.pi * (j + 0.5) / (_DEG + 1))
        xnodes = _X_MIN + h * (np.arange(_N_INT)[:, None] + 0.5 * (ynodes[None, :] + 1.0))
        vals = self.series_remainders(np.exp(xnodes.ravel())).reshape(6, _N_INT, _DEG + 1)
        # discrete Chebyshev transform at first-kind nodes
        T = np.cos(np.pi * np.outer(np.arange(_DEG + 1), j + 0.5) / (_DEG + 1))
        cheb = 2.0 / (_DEG + 1) * np.einsum("fid,kd->fik", vals, T)
        cheb[..., 0] *= 0.5
        # layout (interval, function, degree) for the evaluation
        self.cheb = np.ascontiguousarray(cheb.transpose(1, 0, 2))

    def _tail(self, tau: np.ndarray) -> np.ndarray:
        """sum over m > K (one parity class) of (c/m^3) t^m, t = exp(-tau).

        Euler-Maclaurin with step 2 from the first omitted m = a:
        sum_j f(a + 2j) = (1/2) int_a^inf f + f(a)/2 - (1/6) f'(a) + O(f'''(a)),
        with f(x) = exp(-tau x)/x^3 and int_a^inf f = E_3(tau a)/a^2; the
        omitted terms are ~1e-10 of the tail.  tau: (n,) >= 0.  Returns
        (6, n), rows as in `series_remainders`.
        """
        from scipy.special import expn

        tau = np.asarray(tau, dtype=np.float64)
        out = np.empty((6, tau.size))
        for col in range(4):
            c, a = self.tail_c[col], self.tail_a[col]
            f = np.exp(-tau * a) / a ** 3
            fp = -f * (tau + 3.0 / a)
            out[col] = c * (0.5 * expn(3, tau * a) / a ** 2 + 0.5 * f - fp / 6.0)
        out[4] = out[0] - out[1]
        out[5] = out[2] - out[3]
        return out

    def series_remainders(self, xi: np.ndarray, tail: bool = True) -> np.ndarray:
        """R^X_e, R^X_o, R^Y_e, R^Y_o, R^X_e - R^X_o, R^Y_e - R^Y_o by direct
        summation of all K+1 terms (plus, if `tail`, the c/m^3 tail beyond K).

        xi: ndarray (n,), s - 2 >= 0.  Returns (6, n).  Slow (O(n K)): used to
        build the table and by the tests, not at run time.
        """
        lt = -np.log1p(0.5 * np.asarray(xi, dtype=np.float64))   # ln t, accurate near t = 1
        out = np.empty((6, lt.size))
        chunk = 256
        m = np.arange(self.K + 1, dtype=np.float64)
        for a in range(0, lt.size, chunk):
            tp = np.exp(np.outer(lt[a:a + chunk], m))
            out[:, a:a + chunk] = (tp @ self.Bcols).T
        if tail:
            out += self._tail(-lt)
        return out


_TABLES: _Tables | None = None


def _tables() -> _Tables:
    global _TABLES
    if _TABLES is None:
        _TABLES = _Tables()
    return _TABLES


# --------------------------------------------------------------------------
# input handling
# --------------------------------------------------------------------------
def _as_s(s: Any, allow_contact: bool) -> Tuple[np.ndarray, tuple, bool]:
    """Validate s; return (flat float64 copy, shape, scalar_input)."""
    arr = np.asarray(s, dtype=np.float64)
    flat = arr.ravel()
    if flat.size:
        bad = np.isnan(flat) | ((flat < 2.0) if allow_contact else (flat <= 2.0))
        if bad.any():
            first = flat[np.flatnonzero(bad)[0]]
            rng = "s >= 2" if allow_contact else "s > 2"
            raise InputError(
                f"s (centre distance / sphere radius) must satisfy {rng} (s = inf allowed); "
                f"got {bad.sum()} bad value(s), e.g. s = {first!r}")
    return flat, arr.shape, arr.ndim == 0


def _shape(vals: tuple, shape: tuple, scalar: bool) -> tuple:
    if scalar:
        return tuple(np.float64(v[0]) for v in vals)
    return tuple(v.reshape(shape) for v in vals)


# --------------------------------------------------------------------------
# the formulas, compiled (each stated once; every public function evaluates them)
# --------------------------------------------------------------------------
# One pass per separation, no temporaries: the assembly of R_lub evaluates the lubrication
# functions for every image pair in every resistance solve (~70 ns per separation).
@numba.njit(cache=True, inline="always")
def _cheb_rows(cheb, x, h, first, nrows, out):
    """out[f] = remainder row first+f at x = ln(s - 2) from the Chebyshev table.

    Rows of ``cheb`` (interval, row, degree): R^X_e, R^X_o, R^Y_e, R^Y_o, R^X_e - R^X_o,
    R^Y_e - R^Y_o; x below _X_MIN (also -inf, s = 2) is clamped to it, above _X_MAX to that.
    """
    xc = min(max(x, _X_MIN), _X_MAX)
    v = (xc - _X_MIN) / h
    i = min(int(v), _N_INT - 1)
    y = 2.0 * (v - i) - 1.0
    for f in range(nrows):
        out[f] = 0.0
    t0 = 1.0
    t1 = y
    for f in range(nrows):
        out[f] += cheb[i, first + f, 0] * t0 + cheb[i, first + f, 1] * t1
    for k in range(2, cheb.shape[2]):
        t2 = 2.0 * y * t1 - t0
        for f in range(nrows):
            out[f] += cheb[i, first + f, k] * t2
        t0 = t1
        t1 = t2


@numba.njit(cache=True, inline="always")
def _far_series(coef, t, out):
    """out[f] = sum_j coef[f, j] (t^2)^j (Horner), f = 0..3: the far-field sums E_X, O_X / t,
    E_Y, O_Y / t (so X11 = out[0], X12 = -t out[1], ...), t = 2/s."""
    w = t * t
    J = coef.shape[1]
    for f in range(4):
        acc = 0.0
        for j in range(J - 1, -1, -1):
            acc = acc * w + coef[f, j]
        out[f] = acc


@numba.njit(cache=True, inline="always")
def _near_resistance(sp, cheb, h, R):
    """(X11A, X12A, Y11A, Y12A) in the near-contact form (thesis 3.70-3.73, module docstring),
    2 < sp < S_FAR; R: (4,) work array (the tabulated remainders)."""
    t = 2.0 / sp
    xi = sp - 2.0                                   # exact (Sterbenz) for s in [2, 4]
    u = xi * (sp + 2.0) / (sp * sp)                 # 1 - 4/s^2 without cancellation
    lnu = math.log(u)
    L = math.log((sp + 2.0) / xi)
    _cheb_rows(cheb, math.log(xi), h, 0, 4, R)
    x11 = G1X / u - G2X * lnu - G3X * u * lnu + (1.0 - G1X) + R[0]
    x12 = -(G1X * t / u + G2X * L + G3X * u * L + 2.0 * G3X * t + R[1])
    y11 = -G2Y * lnu + 1.0 + R[2]
    y12 = -(G2Y * L + R[3])
    return x11, x12, y11, y12


@numba.njit(cache=True, inline="always")
def _near_pair_sums(sp, cheb, h, R):
    """(X11A + X12A, Y11A + Y12A) in the near-contact form, 2 <= sp < S_FAR: the singular parts
    combined in closed form (g1/u - g1 t/u = g1/(1+t); ln u + L = 2 ln(1+t)), finite at s = 2.
    R: (2,) work array."""
    t = 2.0 / sp
    xi = sp - 2.0
    u = xi * (sp + 2.0) / (sp * sp)
    l1t = math.log1p(t)
    x_ln = math.log(xi) if xi > 0.0 else -math.inf     # contact: the table clamps
    _cheb_rows(cheb, x_ln, h, 4, 2, R)
    xs = (G1X / (1.0 + t) - 2.0 * G2X * l1t - 2.0 * G3X * u * l1t - 2.0 * G3X * t
          + (1.0 - G1X) + R[0])
    ys = -2.0 * G2Y * l1t + 1.0 + R[1]
    return xs, ys


@numba.njit(cache=True, inline="always")
def _rpy_pair_mobility(s):
    """RPY pair mobility along (x = 3/(2s) - 1/s^3) and across (y = 3/(4s) + 1/(2s^3)) e."""
    inv = 1.0 / s
    inv3 = inv * inv * inv
    return 1.5 * inv - inv3, 0.75 * inv + 0.5 * inv3


@numba.njit(cache=True, inline="always")
def _rpy_two_body(s):
    """(X11inf, X12inf, Y11inf, Y12inf): [[1, x], [x, 1]]^-1 = [[1, -x], [-x, 1]] / (1 - x^2)
    per direction (thesis 3.88-3.96), x, y of `_rpy_pair_mobility`."""
    x, y = _rpy_pair_mobility(s)
    dx = 1.0 / (1.0 - x * x)
    dy = 1.0 / (1.0 - y * y)
    return dx, -(x * dx), dy, -(y * dy)


@numba.njit(cache=True)
def _resistance_kernel(s, cheb, h, coef, lub):
    """(X11, X12, Y11, Y12), each (n,), for s (n,) > 2.

    lub False: the resistance functions X11A ... (``coef``: the far-field series, `_Tables.far`);
    lub True: the lubrication correction, X11A - X11inf ... (``coef``: the far-field series with
    the RPY Taylor coefficients subtracted, `_Tables.lub`, so it keeps its relative accuracy at
    large s).
    """
    n = s.shape[0]
    X11 = np.empty(n)
    X12 = np.empty(n)
    Y11 = np.empty(n)
    Y12 = np.empty(n)
    R = np.empty(4)
    for p in range(n):
        sp = s[p]
        if sp < S_FAR:
            x11, x12, y11, y12 = _near_resistance(sp, cheb, h, R)
            if lub:
                a11, a12, b11, b12 = _rpy_two_body(sp)
                x11 = x11 - a11
                x12 = x12 - a12
                y11 = y11 - b11
                y12 = y12 - b12
            X11[p] = x11
            X12[p] = x12
            Y11[p] = y11
            Y12[p] = y12
        else:
            t = 2.0 / sp
            _far_series(coef, t, R)
            X11[p] = R[0]
            X12[p] = -t * R[1]
            Y11[p] = R[2]
            Y12[p] = -t * R[3]
    return X11, X12, Y11, Y12


@numba.njit(cache=True)
def _pair_sum_kernel(s, cheb, h, coef, lub):
    """(X11 + X12, Y11 + Y12), each (n,), for s (n,) >= 2; ``coef`` and ``lub`` as in
    `_resistance_kernel` (lub True: minus the RPY pair sums 1/(1 + x), 1/(1 + y))."""
    n = s.shape[0]
    Xs = np.empty(n)
    Ys = np.empty(n)
    R = np.empty(4)
    for p in range(n):
        sp = s[p]
        if sp < S_FAR:
            xs, ys = _near_pair_sums(sp, cheb, h, R)
            if lub:
                x, y = _rpy_pair_mobility(sp)
                xs = xs - 1.0 / (1.0 + x)
                ys = ys - 1.0 / (1.0 + y)
            Xs[p] = xs
            Ys[p] = ys
        else:
            t = 2.0 / sp
            _far_series(coef, t, R)
            Xs[p] = R[0] - t * R[1]
            Ys[p] = R[2] - t * R[3]
    return Xs, Ys


@numba.njit(cache=True)
def _rpy_two_body_kernel(s):
    """`_rpy_two_body` of each s (n,): four (n,) arrays."""
    n = s.shape[0]
    out = np.empty((4, n))
    for p in range(n):
        out[0, p], out[1, p], out[2, p], out[3, p] = _rpy_two_body(s[p])
    return out[0], out[1], out[2], out[3]


def _evaluate(kernel, s: Any, allow_contact: bool, lub: bool) -> tuple:
    """Validate s, run a compiled kernel on it, give the results s's shape."""
    flat, shape, scalar = _as_s(s, allow_contact=allow_contact)
    tb = _tables()
    out = kernel(np.ascontiguousarray(flat), tb.cheb, tb.h, tb.lub if lub else tb.far, lub)
    return _shape(tuple(out), shape, scalar)


# --------------------------------------------------------------------------
# public functions
# --------------------------------------------------------------------------
def resistance_functions(s: Any) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Exact two-sphere translational resistance functions, equal spheres.

    Parameters
    ----------
    s : float or ndarray, any shape
        centre distance / sphere radius, s > 2 (s = inf gives the isolated
        spheres, (1, 0, 1, 0)).

    Returns
    -------
    X11A, X12A, Y11A, Y12A : ndarray, shape of `s`, float64
        in units of 6 pi mu a (an isolated sphere has X11A = Y11A = 1).
        Relative error <= 1e-10 for all s > 2 (see the module docstring).

    Raises
    ------
    InputError (a ValueError)
        if any s <= 2 or NaN.
    """
    return _evaluate(_resistance_kernel, s, allow_contact=False, lub=False)


def pair_sum_functions(s: Any) -> Tuple[np.ndarray, np.ndarray]:
    """X11A + X12A and Y11A + Y12A, finite and accurate down to s = 2 inclusive.

    These are the resistances of a pair moving together (e.g. a sphere and its
    own periodic image).  Near contact the singular parts are combined in
    closed form, so no large terms cancel and s = 2 gives the contact limit
    (`resistance_sums_at_contact`) without log(0) or NaN.

    Parameters
    ----------
    s : float or ndarray, any shape; s >= 2 (inf allowed).

    Returns
    -------
    XA_sum, YA_sum : ndarray, shape of `s`, float64 (units of 6 pi mu a);
        absolute error <= 5e-13 for X^A (measured against the exact
        Stimson-Jeffery solution) and ~1e-11 for Y^A (series convergence).
    """
    return _evaluate(_pair_sum_kernel, s, allow_contact=True, lub=False)



def resistance_sums_at_contact() -> Tuple[float, float]:
    """The finite limits of X11A + X12A and Y11A + Y12A as s -> 2.

    From the series: 1 - g1/2 - 2 g2 ln 2 - 2 g3 + R^X_e(1) - R^X_o(1), and
    1 - 2 g2 ln 2 + R^Y_e(1) - R^Y_o(1), with all 4001 coefficients and the
    c/m^3 tail: X 0.64514142551 (the Stimson-Jeffery value, to 5e-13),
    Y 0.72466109902 (converged to ~1e-11).
    """
    R = _tables().R_contact
    xs = 1.0 - 0.5 * G1X - 2.0 * G2X * math.log(2.0) - 2.0 * G3X + R[4]
    ys = 1.0 - 2.0 * G2Y * math.log(2.0) + R[5]
    return float(xs), float(ys)


def near_contact_constants() -> dict:
    """O(1) constants of the lubrication limit, xi = s - 2 -> 0.

        X11A =  1/(4 xi) + (9/40) ln(1/xi) + A["X11A"] + (3/112) xi ln(1/xi) + O(xi)
        X12A = -1/(4 xi) - (9/40) ln(1/xi) + A["X12A"] - (3/112) xi ln(1/xi) + O(xi)
        Y11A =  (1/6) ln(1/xi) + A["Y11A"] + O(xi ln xi)
        Y12A = -(1/6) ln(1/xi) + A["Y12A"] + O(xi ln xi)

    Derived from the near-contact form as t -> 1 (g1/u -> g1/xi + 3 g1/4,
    2 g1/(s u) -> g1/xi + g1/4, L -> ln(1/xi) + 2 ln 2, 4 g3/s -> 2 g3):
    A_X11 = 1 - g1/4 + R^X_e(1), A_X12 = -(g1/4 + 2 g2 ln 2 + 2 g3 + R^X_o(1)),
    A_Y11 = 1 + R^Y_e(1),        A_Y12 = -(2 g2 ln 2 + R^Y_o(1)).

    Returns a dict with keys "X11A", "X12A", "Y11A", "Y12A".
    """
    R = _tables().R_contact
    ln2 = math.log(2.0)
    return {
        "X11A": float(1.0 - 0.25 * G1X + R[0]),
        "X12A": float(-(0.25 * G1X + 2.0 * G2X * ln2 + 2.0 * G3X + R[1])),
        "Y11A": float(1.0 + R[2]),
        "Y12A": float(-(2.0 * G2Y * ln2 + R[3])),
    }


def rpy_two_body_resistance(s: Any) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of the free-space RPY two-sphere mobility, per direction.

    [[I, M(r)], [M(r), I]]^-1 with M = x e e + y (I - e e) (a = 1, units of
    6 pi mu a): x = 3/(2s) - 1/s^3, y = 3/(4s) + 1/(2s^3), and
    [[1, x], [x, 1]]^-1 = [[1, -x], [-x, 1]] / (1 - x^2)  (thesis 3.88-3.96).

    Parameters
    ----------
    s : float or ndarray, any shape; s >= 2 (the non-overlapping RPY form).

    Returns
    -------
    X11inf, X12inf, Y11inf, Y12inf : ndarray, shape of `s`, float64.
    """
    flat, shape, scalar = _as_s(s, allow_contact=True)
    return _shape(_rpy_two_body_kernel(np.ascontiguousarray(flat)), shape, scalar)


def lubrication_functions(s: Any) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Lubrication correction R_2B - (M_2B_inf)^-1 per direction (thesis 3.75).

    X11 = X11A - X11inf, X12 = X12A - X12inf, Y11, Y12 likewise, with the RPY
    two-body inverse of `rpy_two_body_resistance`.  Decays like s^-4
    (X11 ~ 15/(4 s^4), Y11 ~ 3/(4 s^4)); for s >= S_FAR it is summed from the
    far-field series with the RPY Taylor coefficients subtracted term by term
    (relative accuracy kept at large s).

    Parameters
    ----------
    s : float or ndarray, any shape; s > 2.

    Returns
    -------
    X11, X12, Y11, Y12 : ndarray, shape of `s`, float64 (units of 6 pi mu a).
    """
    return _evaluate(_resistance_kernel, s, allow_contact=False, lub=True)


def lubrication_pair_sum_functions(s: Any) -> Tuple[np.ndarray, np.ndarray]:
    """(X11 + X12, Y11 + Y12) of the lubrication correction, finite for s >= 2.

    = pair sums minus the RPY part, whose pair sum is 1/(1 + x) (along e)
    and 1/(1 + y) (across e).  At s = 2 this is the finite correction for a
    sphere touching its own periodic image.

    Parameters
    ----------
    s : float or ndarray, any shape; s >= 2 (inf allowed).

    Returns
    -------
    XA_lub_sum, YA_lub_sum : ndarray, shape of `s`, float64.
    """
    return _evaluate(_pair_sum_kernel, s, allow_contact=True, lub=True)



def two_sphere_mobility(s: Any) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Exact two-sphere mobility functions (translation), equal spheres.

    The mobility blocks are a_ab = x_ab e e + y_ab (I - e e), and per direction
    [[x11a, x12a], [x12a, x11a]] = [[X11A, X12A], [X12A, X11A]]^-1, evaluated as
    x11a = (1/(X11A + X12A) + 1/(X11A - X12A))/2,
    x12a = (1/(X11A + X12A) - 1/(X11A - X12A))/2
    (so nothing cancels near contact, where X11A - X12A ~ 1/(2 xi)).
    Units: 1/(6 pi mu a).  Reference for tests of the many-body solver.

    Parameters
    ----------
    s : float or ndarray, any shape; s >= 2 (at s = 2 the relative approach
        mobility x11a - x12a is exactly 0).

    Returns
    -------
    x11a, x12a, y11a, y12a : ndarray, shape of `s`, float64.
    """
    flat, shape, scalar = _as_s(s, allow_contact=True)
    Xs, Ys = pair_sum_functions(flat)
    inv_dx = np.zeros_like(flat)
    inv_dy = np.zeros_like(flat)
    ok = flat > 2.0                                 # at contact 1/(X11A - X12A) = 0
    if ok.any():
        X11, X12, Y11, Y12 = resistance_functions(flat[ok])
        inv_dx[ok] = 1.0 / (X11 - X12)
        inv_dy[ok] = 1.0 / (Y11 - Y12)
    inv_sx = 1.0 / Xs
    inv_sy = 1.0 / Ys
    return _shape((0.5 * (inv_sx + inv_dx), 0.5 * (inv_sx - inv_dx),
                   0.5 * (inv_sy + inv_dy), 0.5 * (inv_sy - inv_dy)), shape, scalar)


# --------------------------------------------------------------------------
# the R_lub block coefficients of many pairs in one compiled pass (`short_range`)
# --------------------------------------------------------------------------
@numba.njit(cache=True)
def _lubrication_block_kernel(s, together, cheb, h, lub):
    """(a_off, b_off, a_diag, b_diag), each (n,), of pairs at separations s (n,).

    The pair's block (i, j) is a_off I + b_off e e and its share of (i, i) is
    a_diag I + b_diag e e: Y12, X12 - Y12, Y11, X11 - Y11 of the lubrication correction, or for
    a pair that moves together (``together[p]``: a sphere's own image, two fixed spheres)
    0, 0 and the pair sums Ys, Xs - Ys.  The same operations in the same order as
    `_lubrication_kernel` and `_lubrication_pair_sum_kernel` (bit for bit the same values,
    tests/test_short_range.py), with the four Horner chains of the far series and the
    Chebyshev rows accumulated side by side in scalars: one chain after the other, through an
    array, took 3.5x as long for s >= S_FAR (107 against 30 ns a pair, measured).
    """
    n = s.shape[0]
    a_off = np.zeros(n)
    b_off = np.zeros(n)
    a_diag = np.empty(n)
    b_diag = np.empty(n)
    J = lub.shape[1]
    D = cheb.shape[2]
    for p in range(n):
        sp = s[p]
        t = 2.0 / sp
        tog = together[p]
        if sp < S_FAR:
            xi = sp - 2.0
            u = xi * (sp + 2.0) / (sp * sp)
            if tog:
                l1t = math.log1p(t)
                x = math.log(xi) if xi > 0.0 else -math.inf
                first = 4
            else:
                lnu = math.log(u)
                L = math.log((sp + 2.0) / xi)
                x = math.log(xi)
                first = 0
            # `_cheb_rows`
            xc = min(max(x, _X_MIN), _X_MAX)
            v = (xc - _X_MIN) / h
            i = min(int(v), _N_INT - 1)
            y = 2.0 * (v - i) - 1.0
            t0 = 1.0
            t1 = y
            R0 = 0.0
            R1 = 0.0
            R2 = 0.0
            R3 = 0.0
            R0 += cheb[i, first, 0] * t0 + cheb[i, first, 1] * t1
            R1 += cheb[i, first + 1, 0] * t0 + cheb[i, first + 1, 1] * t1
            if not tog:
                R2 += cheb[i, 2, 0] * t0 + cheb[i, 2, 1] * t1
                R3 += cheb[i, 3, 0] * t0 + cheb[i, 3, 1] * t1
            for k in range(2, D):
                t2 = 2.0 * y * t1 - t0
                R0 += cheb[i, first, k] * t2
                R1 += cheb[i, first + 1, k] * t2
                if not tog:
                    R2 += cheb[i, 2, k] * t2
                    R3 += cheb[i, 3, k] * t2
                t0 = t1
                t1 = t2
            x_, y_ = _rpy_pair_mobility(sp)
            if tog:
                xs = (G1X / (1.0 + t) - 2.0 * G2X * l1t - 2.0 * G3X * u * l1t - 2.0 * G3X * t
                      + (1.0 - G1X) + R0)
                ys = -2.0 * G2Y * l1t + 1.0 + R1
                Xs = xs - 1.0 / (1.0 + x_)
                Ys = ys - 1.0 / (1.0 + y_)
                a_diag[p] = Ys
                b_diag[p] = Xs - Ys
            else:
                x11 = G1X / u - G2X * lnu - G3X * u * lnu + (1.0 - G1X) + R0
                x12 = -(G1X * t / u + G2X * L + G3X * u * L + 2.0 * G3X * t + R1)
                y11 = -G2Y * lnu + 1.0 + R2
                y12 = -(G2Y * L + R3)
                dx = 1.0 / (1.0 - x_ * x_)
                dy = 1.0 / (1.0 - y_ * y_)
                X11 = x11 - dx
                X12 = x12 + x_ * dx
                Y11 = y11 - dy
                Y12 = y12 + y_ * dy
                a_off[p] = Y12
                b_off[p] = X12 - Y12
                a_diag[p] = Y11
                b_diag[p] = X11 - Y11
        else:
            # `_far_series`
            w = t * t
            F0 = 0.0
            F1 = 0.0
            F2 = 0.0
            F3 = 0.0
            for j in range(J - 1, -1, -1):
                F0 = F0 * w + lub[0, j]
                F1 = F1 * w + lub[1, j]
                F2 = F2 * w + lub[2, j]
                F3 = F3 * w + lub[3, j]
            if tog:
                Xs = F0 - t * F1
                Ys = F2 - t * F3
                a_diag[p] = Ys
                b_diag[p] = Xs - Ys
            else:
                X11 = F0
                X12 = -t * F1
                Y11 = F2
                Y12 = -t * F3
                a_off[p] = Y12
                b_off[p] = X12 - Y12
                a_diag[p] = Y11
                b_diag[p] = X11 - Y11
    return a_off, b_off, a_diag, b_diag


def lubrication_block_coefficients(s: np.ndarray, together: np.ndarray) -> tuple:
    """R_lub block coefficients (a_off, b_off, a_diag, b_diag), each (n,) float64, of pairs at
    separations s (n,) (s > 2, or s >= 2 where ``together``), ``together`` (n,) bool: see
    `_lubrication_block_kernel`; the values of `lubrication_functions` and
    `lubrication_pair_sum_functions` bit for bit."""
    tb = _tables()
    return _lubrication_block_kernel(np.ascontiguousarray(s, dtype=np.float64),
                                     np.ascontiguousarray(together, dtype=np.bool_),
                                     tb.cheb, tb.h, tb.lub)
