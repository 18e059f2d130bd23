"""Tests of fluidbed_mpi.nearfield.two_sphere (two-sphere A functions, lambda = 1).

Independent references used here:

* thesis Table 3.1 (Ichiki 1996, from Jeffrey & Onishi 1984): exact f_k, k <= 11;
* physics.md 3.3 example values (s = 2.1, 3), printed with 7 decimals;
* the exact bispherical-coordinate solutions of the axisymmetric problem,
  coded below independently of the module: Stimson & Jeffery (1926) for two
  equal spheres moving together along their line of centres (= X11A + X12A)
  and Maude (1961) for two equal spheres approaching each other
  (= X11A - X12A);
* Townsend (2018), arXiv:1802.08226, public table
  ``find_resistance_scalars/scalars_general_resistance.txt`` of
  github.com/Pecnut/stokesian-dynamics (lambda = 1 rows), 9 significant
  digits: mid-field values from Wilson's (2013) Lamb's-method code, near-field
  rows (s - 2 <= 0.01) from the JO lubrication asymptotic forms;
* the lubrication asymptotics of physics.md 3.3 (constants printed to 4 digits).
"""
from __future__ import annotations

import importlib
import math
import os
import sys
import warnings
from fractions import Fraction

import numpy as np
import pytest

from fluidbed_mpi.errors import InputError

# the package re-exports the function `resistance_functions`, which shadows the
# submodule attribute: fetch the module itself
rf = importlib.import_module("fluidbed_mpi.nearfield.two_sphere")

# --------------------------------------------------------------------------
# references
# --------------------------------------------------------------------------
TABLE_3_1_X = [1, 3, 9, 19, 93, 387, 1197, 5331, 19821, 76115, 320173, 1178451]
TABLE_3_1_Y = ["1", "3/2", "9/4", "59/8", "465/16", "2259/32", "14745/64", "89643/128",
               "570017/256", "4451395/512", "33678825/1024", "266862875/2048"]

# Townsend (2018) table, lambda = 1: s, X11A, Y11A, X12A, Y12A
TOWNSEND = np.array([
    [2.00001, 2.50035858e+04, 2.91713802e+00, -2.50029406e+04, -2.19247292e+00],
    [2.00002, 1.25034299e+04, 2.80161349e+00, -1.25027846e+04, -2.07694839e+00],
    [2.00005, 5.00322372e+03, 2.64889837e+00, -5.00257845e+03, -1.92423327e+00],
    [2.0001, 2.50306777e+03, 2.53337384e+00, -2.50242250e+03, -1.80870874e+00],
    [2.025, 1.18308730e+01, 1.61590039e+00, -1.11842820e+01, -8.89093248e-01],
    [2.05, 6.67965088e+00, 1.50311680e+00, -6.03161686e+00, -7.74182446e-01],
    [2.1, 4.03209762e+00, 1.39300628e+00, -3.38119748e+00, -6.59875260e-01],
    [2.2, 2.64104859e+00, 1.28803765e+00, -1.98449420e+00, -5.46750955e-01],
    [2.3, 2.14662002e+00, 1.23065676e+00, -1.48451322e+00, -4.81539733e-01],
    [2.4, 1.88607530e+00, 1.19255411e+00, -1.21851553e+00, -4.35937314e-01],
    [2.5, 1.72266708e+00, 1.16486469e+00, -1.04975157e+00, -4.01078913e-01],
    [2.7, 1.52605113e+00, 1.12680241e+00, -8.42707119e-01, -3.49650591e-01],
    [3.0, 1.36847960e+00, 1.09210175e+00, -6.70175041e-01, -2.97175858e-01],
    [3.3, 1.27876898e+00, 1.07069114e+00, -5.66311738e-01, -2.60398095e-01],
    [3.6, 1.22076987e+00, 1.05630194e+00, -4.94983353e-01, -2.32672599e-01],
    [4.0, 1.16947014e+00, 1.04330302e+00, -4.27211856e-01, -2.04476858e-01],
    [4.5, 1.12811192e+00, 1.03270416e+00, -3.67308186e-01, -1.78152677e-01],
])


def bispherical_X(xi: float) -> tuple[float, float]:
    """Exact (X11A + X12A, X11A - X12A) for equal spheres at gap xi = s - 2.

    Stimson & Jeffery (1926) and Maude (1961), with s = 2 cosh(alpha):

        lambda = (4/3) sinh(alpha) sum_{n>=1} n(n+1)/((2n-1)(2n+3)) * bracket_n

    SJ bracket: 1 - (4 sinh^2((n+1/2)a) - (2n+1)^2 sinh^2 a) / (2 sinh((2n+1)a) + (2n+1) sinh 2a)
    Maude bracket: (4 cosh^2((n+1/2)a) + (2n+1)^2 sinh^2 a) / (2 sinh((2n+1)a) - (2n+1) sinh 2a) - 1
    rewritten with E = exp(-(2n+1)a) so nothing overflows; the Maude
    denominator 2 sinh(k a) - k sinh(2a) cancels for small k a, so there it is
    summed as its (positive-term) Taylor series.  Terms decay like exp(-k a):
    k up to 100/a.
    """
    a = 2.0 * math.asinh(math.sqrt(xi) / 2.0)          # accurate for small xi
    nmax = int(50.0 / a) + 20
    sh, s2 = math.sinh(a), math.sinh(2.0 * a)
    tot_sj = tot_m = 0.0
    for n0 in range(1, nmax + 1, 500000):
        n = np.arange(n0, min(nmax, n0 + 499999) + 1, dtype=float)
        k = 2.0 * n + 1.0
        x = k * a
        E = np.exp(-x)
        om = -np.expm1(-x)
        pref = n * (n + 1.0) / ((2.0 * n - 1.0) * (2.0 * n + 3.0))
        tot_sj += np.sum(pref * E * (2.0 * om + k * s2 + k * k * sh * sh)
                         / (om * (1.0 + E) + k * E * s2))
        ser = np.zeros_like(x)
        for j in range(1, 16):
            ser += 2.0 * k * a ** (2 * j + 1) * (k ** (2 * j) - 4.0 ** j) / float(math.factorial(2 * j + 1))
        den = np.where(x < 0.5, E * ser, om * (1.0 + E) - k * E * s2)
        tot_m += np.sum(pref * E * (2.0 + 2.0 * E + k * k * sh * sh + k * s2) / den)
    return 4.0 / 3.0 * sh * tot_sj, 4.0 / 3.0 * sh * tot_m


def rpy_block(s: float, e: np.ndarray) -> np.ndarray:
    """Free-space RPY pair tensor M(r) (physics.md 3.1), a = 1, r = s e."""
    ee = np.outer(e, e)
    return (0.75 / s + 0.5 / s ** 3) * np.eye(3) + (0.75 / s - 1.5 / s ** 3) * ee


def pair_matrix(a11, a12, b11, b12, e):
    """6x6 [[A11, A12], [A12, A11]] from X/Y-type scalars, A = a ee + b (I - ee)."""
    ee = np.outer(e, e)
    P = np.eye(3) - ee
    A11 = a11 * ee + b11 * P
    A12 = a12 * ee + b12 * P
    return np.block([[A11, A12], [A12, A11]])


def compiled_table_remainders(tab, x):
    """The six tabulated remainders (6, n) at x = ln(s - 2), by the module's compiled
    Chebyshev evaluation (the one its kernels use), one x at a time."""
    out = np.empty((6, x.size))
    row = np.empty(6)
    for i, v in enumerate(x):
        rf._cheb_rows(tab.cheb, float(v), tab.h, 0, 6, row)
        out[:, i] = row
    return out


def compiled_far_form(coef, s):
    """(X11, X12, Y11, Y12) at one s from the module's compiled far-field series."""
    t = 2.0 / s
    R = np.empty(4)
    rf._far_series(coef, t, R)
    return R[0], -t * R[1], R[2], -t * R[3]


def _rpy_inverse_series(c1, c3, n):
    """Exact Taylor coefficients (orders 0..n in t = 2/s) of 1/(1 - x^2) and x/(1 - x^2) for
    x = c1 t + c3 t^3: the RPY two-body inverse along (c1, c3 = 3/4, -1/8) or across
    (3/8, 1/16) e, thesis 3.88-3.96."""
    x = [Fraction(0)] * (n + 1)
    x[1], x[3] = Fraction(c1), Fraction(c3)
    x2 = [sum(x[i] * x[k - i] for i in range(k + 1)) for k in range(n + 1)]
    inv = [Fraction(1)] + [Fraction(0)] * n          # 1/(1 - q) = 1 + q/(1 - q), q = x^2
    for k in range(1, n + 1):
        inv[k] = sum(x2[i] * inv[k - i] for i in range(1, k + 1))
    return inv, [sum(x[i] * inv[k - i] for i in range(k + 1)) for k in range(n + 1)]


def lubrication_reference(s, pair_sums=False):
    """Lubrication correction R_2B - (M_2B_inf)^-1 (X11, X12, Y11, Y12; with ``pair_sums``
    X11 + X12, Y11 + Y12), written from the published forms independently of the module's
    evaluation (only its shipped coefficients and its direct remainder sums are used):

    * s < S_FAR: the near-contact form of Jeffrey & Onishi (thesis 3.70-3.73) with the
      remainders R summed over all coefficients (`_Tables.series_remainders`, no table),
      minus the RPY two-body inverse in closed form;
    * s >= S_FAR: sum_k (f_k / 4^k - r_k) t^k with the exact rational f_k and the exact Taylor
      coefficients r_k of the RPY inverse, 60 terms (t <= 1/4: the omitted ones are < 1e-36).
    """
    s = np.asarray(s, dtype=float)
    g1, g2, g3, g2y = 0.25, 9 / 40, 3 / 112, 1 / 6
    out = np.empty((2 if pair_sums else 4, s.size))
    near = s < rf.S_FAR
    sn = s[near]
    t = 2.0 / sn
    xi = sn - 2.0
    u = xi * (sn + 2.0) / sn ** 2
    R = rf._tables().series_remainders(xi)
    x = 1.5 / sn - 1.0 / sn ** 3
    y = 0.75 / sn + 0.5 / sn ** 3
    if pair_sums:
        l1t = np.log1p(t)
        out[0, near] = (g1 / (1 + t) - 2 * g2 * l1t - 2 * g3 * u * l1t - 2 * g3 * t + 1 - g1
                        + R[4] - 1.0 / (1.0 + x))
        out[1, near] = -2 * g2y * l1t + 1 + R[5] - 1.0 / (1.0 + y)
    else:
        L = np.log((sn + 2.0) / xi)
        out[0, near] = g1 / u - g2 * np.log(u) - g3 * u * np.log(u) + 1 - g1 + R[0] - 1 / (1 - x * x)
        out[1, near] = -(g1 * t / u + g2 * L + g3 * u * L + 2 * g3 * t + R[1]) + x / (1 - x * x)
        out[2, near] = -g2y * np.log(u) + 1 + R[2] - 1 / (1 - y * y)
        out[3, near] = -(g2y * L + R[3]) + y / (1 - y * y)
    n = 60
    fx, fy = rf.JO_COEFFICIENTS.fX_exact, rf.JO_COEFFICIENTS.fY_exact
    tf = 2.0 / s[~near]
    tk = tf[None, :] ** np.arange(n + 1)[:, None]                    # (n + 1, m)
    cols = []
    for f, (c1, c3) in ((fx, (Fraction(3, 4), Fraction(-1, 8))),
                        (fy, (Fraction(3, 8), Fraction(1, 16)))):
        inv, xinv = _rpy_inverse_series(c1, c3, n)
        even = np.array([float(f[k] / 4 ** k - inv[k]) if k % 2 == 0 else 0.0 for k in range(n + 1)])
        odd = np.array([float(f[k] / 4 ** k - xinv[k]) if k % 2 else 0.0 for k in range(n + 1)])
        cols += [even @ tk, -(odd @ tk)]
    if pair_sums:
        out[0, ~near], out[1, ~near] = cols[0] + cols[1], cols[2] + cols[3]
    else:
        for i in range(4):
            out[i, ~near] = cols[i]
    return tuple(out)


# --------------------------------------------------------------------------
# coefficients
# --------------------------------------------------------------------------
def test_coefficients_reproduce_table_3_1_exactly():
    fx = rf.JO_COEFFICIENTS.fX_exact
    fy = rf.JO_COEFFICIENTS.fY_exact
    assert fx[:12] == [Fraction(v) for v in TABLE_3_1_X]
    assert fy[:12] == [Fraction(v) for v in TABLE_3_1_Y]
    # the float columns are the correctly rounded exact values where exact ones exist
    hx = rf.JO_COEFFICIENTS.fX_over_4k
    hy = rf.JO_COEFFICIENTS.fY_over_4k
    kex = rf.JO_COEFFICIENTS.k_exact_max
    assert kex >= 150 and rf.JO_COEFFICIENTS.k_max >= kex
    for k in (0, 1, 5, 11, 50, 150, kex):
        assert hx[k] == float(fx[k] / Fraction(4) ** k)
        assert hy[k] == float(fy[k] / Fraction(4) ** k)


def test_coefficients_load_lazily():
    c = rf.JOCoefficients()
    assert "not loaded" in repr(c)
    assert c.k_max == rf.JO_COEFFICIENTS.k_max
    assert "not loaded" not in repr(c)
    with pytest.raises(ValueError):
        c.fX_over_4k[0] = 2.0           # read-only view


def test_shipped_coefficients_match_generator():
    """The JSON was produced by scripts/generate_jo_coefficients.py: recompute k <= 40."""
    here = os.path.dirname(os.path.abspath(__file__))
    sys.path.insert(0, os.path.join(here, "..", "scripts"))
    try:
        import generate_jo_coefficients as gen
    finally:
        sys.path.pop(0)
    fx, fy = gen.exact_coefficients(40)
    assert fx == rf.JO_COEFFICIENTS.fX_exact[:41]
    assert fy == rf.JO_COEFFICIENTS.fY_exact[:41]
    # float part: stated agreement with the exact part
    meta = rf.JO_COEFFICIENTS.meta
    assert meta["float_part_max_rel_diff_vs_exact"]["X"] < 1e-13
    assert meta["float_part_max_rel_diff_vs_exact"]["Y"] < 1e-13


def test_far_field_coefficients_approach_singular_limit():
    # f_k^X / 4^k -> g1 = 1/4 (the 1/xi singularity); f_k^Y / 4^k -> 0 like 1/(3k)
    hx = rf.JO_COEFFICIENTS.fX_over_4k
    hy = rf.JO_COEFFICIENTS.fY_over_4k
    k = hx.size - 1
    assert abs(hx[k] - 0.25 - 2 * (9 / 40) / k) < 1e-6
    assert abs(hy[k] - 2 * (1 / 6) / k) < 1e-6


# --------------------------------------------------------------------------
# values
# --------------------------------------------------------------------------
@pytest.mark.parametrize("s, ref", [
    (2.1, (4.0320989, -3.3811987, 1.3930063, -0.6598753)),
    (3.0, (1.3684796, -0.6701750, 1.0921018, -0.2971759)),
])
def test_physics_md_example_values(s, ref):
    # printed with 7 decimals: rounding <= 5e-8 absolute (that is up to 1.7e-7
    # relative for Y12A = -0.2971759, so the bound is absolute, not 1e-7 relative)
    got = rf.resistance_functions(s)
    np.testing.assert_allclose(got, ref, rtol=0, atol=5.0e-8 * (1 + 1e-9))


@pytest.mark.parametrize("s", [2.0001, 2.001, 2.01, 2.05, 2.1, 2.3, 2.5, 3.0, 4.0, 6.0, 7.99, 8.0, 12.0])
def test_X_against_exact_bispherical_solution(s):
    """Stimson-Jeffery / Maude exact series (independent method).

    Required: 1e-10 relative (the module's promise); asserted 1e-12 relative
    and 1e-12 absolute for the pair sum (measured <= 9e-14 and <= 5e-13)."""
    xs, xd = bispherical_X(s - 2.0)
    X11, X12, _, _ = rf.resistance_functions(s)
    assert abs(X11 / (0.5 * (xs + xd)) - 1) < 1e-12
    assert abs(X12 / (0.5 * (xs - xd)) - 1) < 1e-12
    Xsum, _ = rf.pair_sum_functions(s)
    assert abs(Xsum - xs) < 1e-12


def test_X_pair_sum_at_contact_against_stimson_jeffery():
    # SJ at xi = 1e-9 differs from its contact value by ~ 2.5e-3 xi ln(1/xi) ~ 5e-11
    xs, _ = bispherical_X(1e-9)
    x0, _ = rf.resistance_sums_at_contact()
    assert abs(x0 - xs) < 1e-10
    assert abs(rf.pair_sum_functions(2.0)[0] - x0) < 1e-13


def test_against_townsend_2018_table():
    s = TOWNSEND[:, 0]
    X11, X12, Y11, Y12 = rf.resistance_functions(s)
    got = np.stack([X11, Y11, X12, Y12], axis=1)
    ref = TOWNSEND[:, 1:]
    rel = np.abs(got / ref - 1)
    mid = s >= 2.025
    # Y (mid-field, Lamb's method): the 9 printed digits (rounding <= 5e-9 relative)
    assert rel[mid][:, [1, 3]].max() < 2e-8
    # X: same for s >= 2.5; below 2.5 the table's X is off by up to 7e-6 from
    # the exact bispherical solution (measured), so it is not used there
    far = s >= 2.5
    assert rel[far][:, [0, 2]].max() < 2e-8
    # near-field rows: JO lubrication asymptotics with 100-term constants and
    # no O(xi) terms: agreement to 2e-5 relative (measured 7e-6 for Y, 3e-8 for X)
    near = s <= 2.0001
    assert rel[near].max() < 2e-5


def test_lubrication_asymptotics():
    """physics.md 3.3 forms with the constants printed to 4 digits."""
    A = rf.near_contact_constants()
    assert round(A["X11A"], 4) == 0.9954
    assert round(A["Y11A"], 4) == 0.9983
    assert round(A["Y12A"], 4) == -0.2737
    for xi0 in (1e-4, 1e-5, 1e-6):
        s = 2.0 + xi0
        xi = s - 2.0            # the gap actually represented (exact subtraction)
        X11, X12, Y11, Y12 = rf.resistance_functions(s)
        L = math.log(1 / xi)
        # with our constants the remainder is O(xi): |.| < 2 xi (measured ~0.5 xi)
        assert abs(X11 - (1 / (4 * xi) + 9 / 40 * L + A["X11A"] + 3 / 112 * xi * L)) < 2 * xi
        assert abs(X12 - (-1 / (4 * xi) - 9 / 40 * L + A["X12A"] - 3 / 112 * xi * L)) < 2 * xi
        assert abs(Y11 - (L / 6 + A["Y11A"])) < 2 * xi * L
        assert abs(Y12 - (-L / 6 + A["Y12A"])) < 2 * xi * L
        # with the printed constants: their rounding (5e-5) plus the O(xi) terms
        assert abs(X11 - (1 / (4 * xi) + 9 / 40 * L + 0.9954 + 3 / 112 * xi * L)) < 5e-5 + 2 * xi
        assert abs(Y11 - (L / 6 + 0.9983)) < 5e-5 + 2 * xi * L
        assert abs(Y12 - (-L / 6 - 0.2737)) < 5e-5 + 2 * xi * L
    xs, ys = rf.resistance_sums_at_contact()
    # physics.md's 0.6452 is 0.9954 - 0.3502 (rounded constants); exact: 0.64514...
    assert abs(xs - 0.6452) < 1e-4
    assert abs(xs - (A["X11A"] + A["X12A"])) < 1e-14
    assert abs(ys - (A["Y11A"] + A["Y12A"])) < 1e-14


def _tail_corrected_contact(b: np.ndarray, parity: int, K: int) -> float:
    """sum_{m <= K, m = parity mod 2} b_m plus the c/m^3 tail (c from the last
    401 terms of the class), Euler-Maclaurin at t = 1: c (1/(4a^2) + 1/(2a^3) + 1/(2a^4))."""
    m_last = K if K % 2 == parity else K - 1
    raw = math.fsum(b[(2 if parity == 0 else 1):m_last + 1:2])
    mm = np.arange(m_last - 800, m_last + 1, 2)
    c = np.mean(b[mm] * mm.astype(float) ** 3)
    a = m_last + 2.0
    return raw + c * (1 / (4 * a * a) + 0.5 / a ** 3 + 0.5 / a ** 4)


def test_near_contact_series_converged():
    """Accuracy of the near-contact remainders at t = 1 (s = 2, the worst case).

    (a) The tail model: over the last 800 coefficients m^3 b_m is constant to
    a few percent (X: 1%, Y: 5%), so sum_{m>K} b_m ~ c/(4K^2) is 5e-9 (X),
    1e-10 (Y) and is corrected for.
    (b) Truncating at K' = 3000 instead of K = 4000 (each tail-corrected)
    changes the X remainders by < 2e-10 and the Y ones by < 2e-11 (measured
    6e-11 and 4e-12); the error at K = 4000 is smaller still.  For X this is
    confirmed against the exact solution in the tests above (X11A, X12A to
    1e-13 relative, X11A + X12A to 1e-12 absolute).
    """
    bX, bY = rf._remainder_coefficients()
    K = bX.size - 1
    assert K >= 4000
    for b, spread in ((bX, 0.02), (bY, 0.06)):
        for par in (0, 1):
            m_last = K if K % 2 == par else K - 1
            mm = np.arange(m_last - 800, m_last + 1, 2)
            v = b[mm] * mm.astype(float) ** 3
            assert (v.max() - v.min()) / abs(v.mean()) < spread
    tab = rf._tables()
    for b, cols, tol in ((bX, (0, 1), 2e-10), (bY, (2, 3), 2e-11)):
        for par, col in zip((0, 1), cols):
            full = tab.R_contact[col]
            assert abs(_tail_corrected_contact(b, par, K) - full) < 1e-15 + 1e-13 * abs(full)
            assert abs(_tail_corrected_contact(b, par, 3000) - full) < tol
    # pair-sum combinations converge faster (alternating): < 2e-11 for both
    for b, col in ((bX, 4), (bY, 5)):
        d3000 = _tail_corrected_contact(b, 0, 3000) - _tail_corrected_contact(b, 1, 3000)
        assert abs(d3000 - tab.R_contact[col]) < 2e-11


def test_table_matches_series():
    tab = rf._tables()
    rng = np.random.default_rng(1)
    xi = np.concatenate([10 ** rng.uniform(-15, math.log10(rf.S_FAR - 2), 300),
                         [1e-15, 1e-3, 0.5, rf.S_FAR - 2 - 1e-12]])
    direct = tab.series_remainders(xi)
    table = compiled_table_remainders(tab, np.log(xi))
    assert np.abs(direct - table).max() < 1e-14


def test_continuity_at_switch_over():
    """Both forms agree where both converge, and the switch is seamless.

    (a) Near-contact form (with directly summed remainders) vs the full
    4001-term far-field series for 3 <= s <= 20, where both converge: 1e-13.
    (b) The run-time pieces at the switch S_FAR: near-contact form with the
    tabulated remainders vs the truncated far-field series: 1e-13; and the
    public functions just below / at S_FAR: 1e-10 (the brief's bound).
    """
    tab = rf._tables()
    hx = rf.JO_COEFFICIENTS.fX_over_4k
    hy = rf.JO_COEFFICIENTS.fY_over_4k
    s = np.array([3.0, 3.5, 4.0, 5.0, 6.0, 7.0, 8.0, 10.0, 14.0, 20.0])
    t = 2.0 / s
    k = np.arange(hx.size)
    tk = t[:, None] ** k[None, :]
    far_full = np.array([((hx * (k % 2 == 0)) * tk).sum(1), -((hx * (k % 2 == 1)) * tk).sum(1),
                         ((hy * (k % 2 == 0)) * tk).sum(1), -((hy * (k % 2 == 1)) * tk).sum(1)])
    RXe, RXo, RYe, RYo = tab.series_remainders(s - 2.0)[:4]
    xi = s - 2.0
    u = xi * (s + 2.0) / s ** 2
    L = np.log((s + 2.0) / xi)
    g1, g2, g3, g2y = 0.25, 9 / 40, 3 / 112, 1 / 6
    near_direct = np.array([g1 / u - g2 * np.log(u) - g3 * u * np.log(u) + 1 - g1 + RXe,
                            -(g1 * t / u + g2 * L + g3 * u * L + 2 * g3 * t + RXo),
                            -g2y * np.log(u) + 1 + RYe,
                            -(g2y * L + RYo)])
    assert np.abs(near_direct / far_full - 1).max() < 1e-13
    # (b) run-time pieces at and just below the switch
    sw = np.array([7.5, 7.9, rf.S_FAR - 1e-9, rf.S_FAR])
    # the module's two forms, each evaluated at the switch (the kernels pick one by s)
    near = np.array([rf._near_resistance(v, tab.cheb, tab.h, np.empty(4)) for v in sw]).T
    far = np.array([compiled_far_form(tab.far, v) for v in sw]).T
    assert np.abs(near / far - 1).max() < 1e-13
    eps = 1e-13
    for f in (rf.resistance_functions, rf.lubrication_functions, rf.pair_sum_functions,
              rf.lubrication_pair_sum_functions):
        lo = np.array(f(rf.S_FAR - eps))
        hi = np.array(f(rf.S_FAR))
        assert np.abs(lo / hi - 1).max() < 1e-10


def test_far_field_limits():
    assert rf.resistance_functions(np.inf) == (1.0, 0.0, 1.0, 0.0)
    for s in (1e2, 1e3, 1e4):
        X11, X12, Y11, Y12 = rf.resistance_functions(s)
        # next terms: X12A + 3/(2s) ~ -19/(8 s^3), Y12A + 3/(4s) ~ -59/(64 s^3)
        assert abs(X12 * s + 1.5) < 3 / s ** 2
        assert abs(Y12 * s + 0.75) < 1 / s ** 2
        # next even terms: 93/(16 s^4) and (465/16)/(16 s^4)
        assert abs(X11 - 1 - 9 / (4 * s ** 2)) < 10 / s ** 4
        assert abs(Y11 - 1 - 9 / (16 * s ** 2)) < 10 / s ** 4


def test_rpy_inverse_times_rpy_mobility_is_identity():
    rng = np.random.default_rng(2)
    for s in (2.0, 2.001, 2.5, 3.7, 10.0, 100.0):
        e = rng.normal(size=3)
        e /= np.linalg.norm(e)
        Mr = rpy_block(s, e)
        M = np.block([[np.eye(3), Mr], [Mr, np.eye(3)]])
        R = pair_matrix(*rf.rpy_two_body_resistance(s), e)
        np.testing.assert_allclose(R @ M, np.eye(6), atol=1e-13)


def test_lubrication_decays_like_s_minus_4():
    s = np.array([20.0, 50.0, 100.0, 1000.0])
    X11, X12, Y11, Y12 = rf.lubrication_functions(s)
    # leading terms (f_4 - RPY Taylor coefficient): X11 ~ 15/(4 s^4), Y11 ~ 3/(4 s^4)
    assert np.all(np.abs(X11 * s ** 4 / (15 / 4) - 1) < 20 / s ** 2)
    assert np.all(np.abs(Y11 * s ** 4 / (3 / 4) - 1) < 20 / s ** 2)
    # 12-parts start one order later (the RPY inverse is exact to t^3):
    # X12 ~ -(45/128)(2/s)^5 = -45/(4 s^5), Y12 ~ -(9/256)(2/s)^5 = -9/(8 s^5)
    assert np.all(np.abs(X12 * s ** 5 / (-45 / 4) - 1) < 20 / s ** 2)
    assert np.all(np.abs(Y12 * s ** 5 / (-9 / 8) - 1) < 20 / s ** 2)
    # and at moderate s the correction is already small: |X11| < 1e-3 at s = 8
    assert abs(rf.lubrication_functions(8.0)[0]) < 1e-3
    # definition check against the two pieces
    for s0 in (2.05, 3.0, 5.0):
        full = np.array(rf.resistance_functions(s0))
        rpy = np.array(rf.rpy_two_body_resistance(s0))
        np.testing.assert_allclose(rf.lubrication_functions(s0), full - rpy, rtol=0, atol=1e-14)


def test_pair_sums_finite_and_continuous_at_contact():
    with warnings.catch_warnings():
        warnings.simplefilter("error")          # no divide-by-zero / invalid warnings
        at = np.array(rf.pair_sum_functions(2.0))
        near = np.array(rf.pair_sum_functions(2.0 + 1e-12))
        lub_at = np.array(rf.lubrication_pair_sum_functions(2.0))
        lub_near = np.array(rf.lubrication_pair_sum_functions(2.0 + 1e-12))
        mob_at = np.array(rf.two_sphere_mobility(2.0))
    assert np.all(np.isfinite(at)) and np.all(np.isfinite(lub_at)) and np.all(np.isfinite(mob_at))
    np.testing.assert_allclose(at, rf.resistance_sums_at_contact(), atol=1e-14)
    assert np.abs(at - near).max() < 1e-10
    assert np.abs(lub_at - lub_near).max() < 1e-10
    # the RPY pair sum at contact is 1/(1 + x) = 8/13 along e (x = 5/8) and
    # 1/(1 + y) = 16/23 across e (y = 7/16)
    np.testing.assert_allclose(at - lub_at, [8 / 13, 16 / 23], rtol=1e-14)
    # consistency with the separate functions where both are accurate
    for s in (2.01, 2.3, 3.0, 9.0):
        X11, X12, Y11, Y12 = rf.resistance_functions(s)
        np.testing.assert_allclose(rf.pair_sum_functions(s), (X11 + X12, Y11 + Y12),
                                   rtol=0, atol=1e-12 * max(1.0, abs(X11)))


def test_two_sphere_mobility():
    # far field: x11a, y11a -> 1; x12a ~ 3/(2s), y12a ~ 3/(4s)  (RPY: + O(s^-3))
    for s in (100.0, 1000.0):
        x11, x12, y11, y12 = rf.two_sphere_mobility(s)
        assert abs(x11 - 1) < 10 / s ** 4 and abs(y11 - 1) < 10 / s ** 4
        assert abs(x12 * s - 1.5) < 2 / s ** 2
        assert abs(y12 * s - 0.75) < 2 / s ** 2
    # contact: relative approach mobility x11a - x12a = 1/(X11A - X12A) ~ 2 xi
    for xi in (1e-4, 1e-6, 1e-8):
        x11, x12, y11, y12 = rf.two_sphere_mobility(2.0 + xi)
        assert abs((x11 - x12) / (2 * xi) - 1) < 5 * xi * math.log(1 / xi) + 1e-6
        assert y11 - y12 > 0.1          # tangential relative motion stays mobile
    x11, x12, y11, y12 = rf.two_sphere_mobility(2.0)
    assert x11 == x12
    # mobility is the inverse of the resistance, per direction
    rng = np.random.default_rng(3)
    for s in (2.0005, 2.2, 3.0, 7.0, 15.0):
        e = rng.normal(size=3)
        e /= np.linalg.norm(e)
        R = pair_matrix(*rf.resistance_functions(s), e)
        Mb = pair_matrix(*rf.two_sphere_mobility(s), e)
        np.testing.assert_allclose(R @ Mb, np.eye(6), atol=1e-11)


def test_shapes_and_types():
    out = rf.resistance_functions(3.0)
    assert all(isinstance(v, np.float64) for v in out)
    s = np.linspace(2.01, 30.0, 24).reshape(2, 3, 4)
    for f in (rf.resistance_functions, rf.lubrication_functions, rf.two_sphere_mobility,
              rf.rpy_two_body_resistance):
        vals = f(s)
        assert len(vals) == 4 and all(v.shape == s.shape and v.dtype == np.float64 for v in vals)
    for f in (rf.pair_sum_functions, rf.lubrication_pair_sum_functions):
        vals = f(s)
        assert len(vals) == 2 and all(v.shape == s.shape for v in vals)
    # element-wise: the same values whatever the array mix (near/far split)
    flat = s.ravel()
    one_by_one = np.array([rf.resistance_functions(v) for v in flat]).T
    np.testing.assert_array_equal(np.array(rf.resistance_functions(flat)), one_by_one)
    assert rf.resistance_functions(np.array([]))[0].shape == (0,)


@pytest.mark.parametrize("bad", [2.0, 1.5, -np.inf, np.nan, [3.0, np.nan], [3.0, 2.0]])
def test_bad_input_raises(bad):
    for f in (rf.resistance_functions, rf.lubrication_functions):
        with pytest.raises(ValueError, match=r"\bs\b.*s > 2"):
            f(bad)


@pytest.mark.parametrize("bad", [1.999, np.nan, -1.0])
def test_bad_input_raises_contact_allowed(bad):
    for f in (rf.pair_sum_functions, rf.lubrication_pair_sum_functions, rf.two_sphere_mobility,
              rf.rpy_two_body_resistance):
        with pytest.raises(InputError, match=r"\bs\b.*s >= 2"):
            f(bad)


def test_compiled_lubrication_kernel_matches_numpy_path():
    """The compiled kernels (the R_lub assembly path) against `lubrication_reference`, a
    plain NumPy evaluation of the published forms written here: near contact the closed-form
    singular terms with the remainders summed directly over all coefficients (no Chebyshev
    table), beyond S_FAR the exact rational series minus the RPY inverse's Taylor series.
    Below S_FAR the correction is a difference of O(1) terms (X11A - X11inf), whose
    cancellation the module docstring bounds by 4e-12 relative; the assertion allows 1e-11.
    Covers contact-close gaps, the switch-over at S_FAR, large s and s = inf (pair sums also
    s = 2 exactly)."""
    s = np.concatenate([2.0 + np.geomspace(1e-15, 0.1, 400), np.linspace(2.1, rf.S_FAR, 600),
                        [rf.S_FAR, np.nextafter(rf.S_FAR, 0.0), 1e6, np.inf],
                        np.linspace(rf.S_FAR, 40.0, 300)])
    fast = rf.lubrication_functions(s)
    ref = lubrication_reference(s)
    for a, b in zip(fast, ref):
        scale = np.maximum(np.abs(b), 1e-300)
        assert np.all(np.isfinite(a))
        assert np.max(np.abs(a - b) / scale) < 1e-11
    s2 = np.concatenate([[2.0], s])
    fast = rf.lubrication_pair_sum_functions(s2)
    ref = lubrication_reference(s2, pair_sums=True)
    for a, b in zip(fast, ref):
        assert np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-300)) < 1e-11
