#!/usr/bin/env python3
"""Generate the Jeffrey-Onishi far-field coefficients f_k^X, f_k^Y (lambda = 1).

Writes ``fluidbed_mpi/data/jo_coefficients.json``, which is committed; this
script is run once by hand, never at run time:

    cd /work/main && /usr/bin/python3 scripts/generate_jo_coefficients.py

(measured on a loaded 2-core Xeon: 5 min for the exact part, 0.5 min for the
binomial table, 4.5 min for the float part; numba is needed for the float
part.)

What is computed
----------------
Jeffrey & Onishi (1984, J. Fluid Mech. 139, 261), eqs (3.9)-(3.10) for X^A and
(4.6)-(4.11) for Y^A (thesis eqs 3.64-3.74, Table 3.1), for equal spheres
(size ratio lambda = 1), with s = r/a:

    X11A =   sum_{k even} f_k^X / (2s)^k,   X12A = - sum_{k odd} f_k^X / (2s)^k
    Y11A =   sum_{k even} f_k^Y / (2s)^k,   Y12A = - sum_{k odd} f_k^Y / (2s)^k

    f_k(lambda) = 2^k sum_{q=0}^{k} P_{1(k-q)q} lambda^q

X^A recurrences (P_{100} = V_{100} = 1, P = V = 0 for other (p,q) = (0,0) and
for any negative index):

    P_npq = sum_{s=1}^{q} C(n+s, n) [ n(2n+1)(2ns-n-s+2) / (2(n+1)(2s-1)(n+s)) P_{s,q-s,p-n+1}
                                     - n(2n-1)/(2(n+1)) P_{s,q-s,p-n-1}
                                     - n(4n^2-1)/(2(n+1)(2s+1)) V_{s,q-s-2,p-n+1} ]
    V_npq = P_npq - 2n/((n+1)(2n+3)) sum_{s=1}^{q} C(n+s, n) P_{s,q-s,p-n-1}

Y^A recurrences (P_{100} = V_{100} = 1, Q_{100} = 0):

    P_npq = sum_{s=1}^{q} C(n+s, n+1) [ (2n+1)/(2(n+1)) (3(n+s) - (ns+1)(2ns-s-n+2)) / (s(n+s)(2s-1)) P_{s,q-s,p-n+1}
                                       + n(2n-1)/(2(n+1)) P_{s,q-s,p-n-1}
                                       + n(4n^2-1)/(2(n+1)(2s+1)) V_{s,q-s-2,p-n+1}
                                       - 2(4n^2-1)/(3(n+1)) Q_{s,q-s-1,p-n+1} ]
    V_npq = P_npq + 2n/((n+1)(2n+3)) sum_{s=1}^{q} C(n+s, n+1) P_{s,q-s,p-n-1}
    Q_npq = sum_{s=1}^{q} C(n+s, n+1) [ s/(n+1) Q_{s,q-s-1,p-n} - 3/(2ns(n+1)) P_{s,q-s,p-n} ]

Collapse at lambda = 1
----------------------
At lambda = 1 only S_n(N) = sum_{p+q=N} P_npq is needed (f_k = 2^k S_1(k)).
Every child term above has index sum p'+q' = N - n - s + 1 (or - 1, or 0 for
the Q terms) with coefficients that depend on n and s only, and the range
s <= q is enforced automatically by the vanishing of negative indices, so the
recurrences close on S_n(N), V_n(N), Q_n(N): one index pair instead of three,
which makes k ~ 4000 affordable.  The collapsed recursion is checked against
thesis Table 3.1 (k <= 11) and the float part against the exact part (k <= 300).

Two parts
---------
* k = 0..K_EXACT (300): exact rationals (fractions.Fraction).  Stored as exact
  "numerator/denominator" strings and as correctly rounded float64 of f_k/4^k.
* k = K_EXACT+1..K_FLOAT (4000): the same collapsed recursion in float64
  (numba), with the scaled unknowns S_n(N)/2^N and scaled binomials so nothing
  overflows.  On k <= 300 it agrees with the exact values to the relative
  difference stored in the JSON (4.9e-15 for X, 1.6e-15 for Y); variants of
  the floating-point arrangement agree with each other to 2e-12 in the
  near-contact remainder sums at k = 1000.  These extra terms are needed only
  near contact: the remainder series there converge like m^-3 (with an
  oscillating part that dies out by m ~ 2000), and with 4001 terms plus a
  c/m^3 tail the module reproduces the exact bispherical solution for X^A
  to 1e-13 relative (150 terms: 3e-7; 1000 terms: 2e-10).

What is stored: ``fX_over_4k[k] = f_k^X / 4^k`` and ``fY_over_4k[k]`` (the
coefficients of (2/s)^k; f_k itself overflows float64 for k > ~510), for
k = 0..K_FLOAT, plus the exact strings for k <= K_EXACT.
"""
from __future__ import annotations

import datetime
import json
import os
import sys
import time
from fractions import Fraction
from math import comb

import numpy as np

K_EXACT = 300
K_FLOAT = 4000

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "..", "fluidbed_mpi", "data", "jo_coefficients.json")

#: thesis Table 3.1 (K. Ichiki 1996), from Jeffrey & Onishi (1984)
TABLE_3_1_X = [1, 3, 9, 19, 93, 387, 1197, 5331, 19821, 76115, 320173, 1178451]
TABLE_3_1_Y = [Fraction(1), Fraction(3, 2), Fraction(9, 4), Fraction(59, 8),
               Fraction(465, 16), Fraction(2259, 32), Fraction(14745, 64),
               Fraction(89643, 128), Fraction(570017, 256),
               Fraction(4451395, 512), Fraction(33678825, 1024),
               Fraction(266862875, 2048)]


def exact_coefficients(K: int) -> tuple[list[Fraction], list[Fraction]]:
    """Exact f_k^X, f_k^Y (k = 0..K) from the lambda = 1 collapsed recurrences.

    S[(n, N)] holds sum_{p+q=N} P_npq (likewise V, Q).  The loops run over
    increasing N, so every child (index sum < N) is already known.
    """
    zero, one = Fraction(0), Fraction(1)

    def get(d, n, N):
        return d.get((n, N), zero) if N >= 0 else zero

    # ---- X^A: P, V
    P: dict = {}
    V: dict = {}
    for N in range(K + 1):
        for n in range(1, N + 2):
            if N == 0:
                P[(n, 0)] = V[(n, 0)] = one if n == 1 else zero
                continue
            acc = zero
            accv = zero
            for s in range(1, N + 2):
                M1, M2 = N - n - s + 1, N - n - s - 1
                if M1 < 0:
                    break
                c = comb(n + s, n)
                t = Fraction(n * (2 * n + 1) * (2 * n * s - n - s + 2),
                             2 * (n + 1) * (2 * s - 1) * (n + s)) * get(P, s, M1)
                if M2 >= 0:
                    t -= Fraction(n * (2 * n - 1), 2 * (n + 1)) * get(P, s, M2)
                    t -= Fraction(n * (4 * n * n - 1), 2 * (n + 1) * (2 * s + 1)) * get(V, s, M2)
                    accv += c * get(P, s, M2)
                acc += c * t
            P[(n, N)] = acc
            V[(n, N)] = acc - Fraction(2 * n, (n + 1) * (2 * n + 3)) * accv
    fX = [2 ** k * P[(1, k)] for k in range(K + 1)]

    # ---- Y^A: P, V, Q
    P, V, Q = {}, {}, {}
    for N in range(K + 1):
        for n in range(1, N + 2):
            if N == 0:
                P[(n, 0)] = V[(n, 0)] = one if n == 1 else zero
                Q[(n, 0)] = zero
                continue
            acc = zero
            accv = zero
            accq = zero
            for s in range(1, N + 2):
                M1, M0, M2 = N - n - s + 1, N - n - s, N - n - s - 1
                if M1 < 0:
                    break
                c = comb(n + s, n + 1)
                t = (Fraction(2 * n + 1, 2 * (n + 1))
                     * Fraction(3 * (n + s) - (n * s + 1) * (2 * n * s - s - n + 2),
                                s * (n + s) * (2 * s - 1)) * get(P, s, M1))
                if M0 >= 0:
                    t -= Fraction(2 * (4 * n * n - 1), 3 * (n + 1)) * get(Q, s, M0)
                    accq -= c * Fraction(3, 2 * n * s * (n + 1)) * get(P, s, M0)
                if M2 >= 0:
                    t += Fraction(n * (2 * n - 1), 2 * (n + 1)) * get(P, s, M2)
                    t += Fraction(n * (4 * n * n - 1), 2 * (n + 1) * (2 * s + 1)) * get(V, s, M2)
                    accv += c * get(P, s, M2)
                    accq += c * Fraction(s, n + 1) * get(Q, s, M2)
                acc += c * t
            P[(n, N)] = acc
            V[(n, N)] = acc + Fraction(2 * n, (n + 1) * (2 * n + 3)) * accv
            Q[(n, N)] = accq
    fY = [2 ** k * P[(1, k)] for k in range(K + 1)]
    return fX, fY


def scaled_binomials(K: int) -> np.ndarray:
    """B[n, s] = C(n+s, n) / 2^(n+s-1) for n, s >= 1, n + s <= K + 2, correctly rounded.

    Exact integer binomials, then one correctly rounded division (Python int
    true division); about 30 s for K = 4000.  Entries below ~1e-308 underflow
    to 0: they multiply O(1) unknowns and do not matter.
    """
    B = np.zeros((K + 3, K + 3))
    for n in range(1, K + 2):
        c = n + 1                       # C(n+1, n)
        row = B[n]
        for s in range(1, K + 3 - n):
            if s > 1:
                c = c * (n + s) // s    # C(n+s, n), exact
            row[s] = c / (1 << (n + s - 1))
    return B


def float_coefficients(K: int) -> tuple[np.ndarray, np.ndarray]:
    """f_k^X/4^k and f_k^Y/4^k (k = 0..K) from the collapsed recurrences in float64.

    * Unknowns are scaled, P~_n(N) = P_n(N) / 2^N, so f_k/4^k = P~_1(k) is O(1)
      and nothing overflows; binomials enter as C(n+s, n) 2^-(n+s-1)
      (`scaled_binomials`); a child with index sum two (one) lower carries an
      extra factor 1/4 (1/2).
    * Storage is A[D, s] with D = s + N: every child of (n, N) has
      D = N - n + 1, N - n or N - n - 1, so the inner loop over s reads
      contiguous rows; the s range is split so the loop has no branches and
      vectorises (sums reassociated across SIMD lanes, i.e. partly pairwise).
    * Each coefficient is one ratio of exact integers (held exactly in float64,
      or rounded once), divided per (n, s).  Rounding-pattern variants were
      measured against the exact values for k <= 300: hoisting n-only factors
      out of the s loop, or rounded reciprocal tables, bias every use the same
      way and the X^A recursion amplifies that (errors growing like k^2, up to
      8e-14 at k = 300); this form stays at ~5e-15 with no growth seen.
    """
    import numba as nb

    B = scaled_binomials(K)
    FM = {"reassoc", "contract"}        # allow SIMD reductions and FMA, nothing else

    @nb.njit(fastmath=FM, cache=False)
    def run(K, B):
        D = 2 * K + 4
        PX = np.zeros((D, K + 3))
        VX = np.zeros((D, K + 3))
        PY = np.zeros((D, K + 3))
        VY = np.zeros((D, K + 3))
        QY = np.zeros((D, K + 3))
        PX[1, 1] = VX[1, 1] = PY[1, 1] = VY[1, 1] = 1.0   # (n=1, N=0) -> D = 1
        for N in range(1, K + 1):
            for n in range(1, N + 2):
                d1 = N - n + 1      # D of the children with index sum N-n-s+1
                d0 = N - n          # ... N-n-s   (Q terms of Y)
                d2 = N - n - 1      # ... N-n-s-1
                fn = float(n)
                ax = 0.0
                avx = 0.0
                ay = 0.0
                avy = 0.0
                aqy = 0.0
                rPX1 = PX[d1]
                rPY1 = PY[d1]
                rB = B[n]
                if d2 >= 1:                         # s in [1, d2]: all terms present
                    rPX2 = PX[d2]
                    rVX2 = VX[d2]
                    rPY2 = PY[d2]
                    rVY2 = VY[d2]
                    rQY2 = QY[d2]
                    rPY0 = PY[d0]
                    rQY0 = QY[d0]
                    for s in range(1, d2 + 1):
                        fs = float(s)
                        cb = rB[s]
                        ax += cb * ((fn * (2.0 * fn + 1.0) * (2.0 * fn * fs - fn - fs + 2.0))
                                    / (2.0 * (fn + 1.0) * (2.0 * fs - 1.0) * (fn + fs)) * rPX1[s]
                                    - (fn * (2.0 * fn - 1.0)) / (8.0 * (fn + 1.0)) * rPX2[s]
                                    - (fn * (4.0 * fn * fn - 1.0))
                                    / (8.0 * (fn + 1.0) * (2.0 * fs + 1.0)) * rVX2[s])
                        avx += cb * rPX2[s]
                        ay += cb * (((2.0 * fn + 1.0) * (3.0 * (fn + fs) - (fn * fs + 1.0)
                                                         * (2.0 * fn * fs - fs - fn + 2.0)))
                                    / (2.0 * (fn + 1.0) * (fn + 1.0) * (fn + fs) * (2.0 * fs - 1.0)) * rPY1[s]
                                    - (fs * (4.0 * fn * fn - 1.0)) / (3.0 * (fn + 1.0) * (fn + 1.0)) * rQY0[s]
                                    + (fs * fn * (2.0 * fn - 1.0)) / (8.0 * (fn + 1.0) * (fn + 1.0)) * rPY2[s]
                                    + (fs * fn * (4.0 * fn * fn - 1.0))
                                    / (8.0 * (fn + 1.0) * (fn + 1.0) * (2.0 * fs + 1.0)) * rVY2[s])
                        avy += cb * fs * rPY2[s]
                        aqy += cb * (fs * fs / (4.0 * (fn + 1.0) * (fn + 1.0)) * rQY2[s]
                                     - 3.0 / (4.0 * fn * (fn + 1.0) * (fn + 1.0)) * rPY0[s])
                if d0 >= 1:                         # s = d0: index-sum N-n-s-1 < 0
                    fs = float(d0)
                    cb = rB[d0]
                    ax += cb * (fn * (2.0 * fn + 1.0) * (2.0 * fn * fs - fn - fs + 2.0)) \
                        / (2.0 * (fn + 1.0) * (2.0 * fs - 1.0) * (fn + fs)) * rPX1[d0]
                    ay += cb * (((2.0 * fn + 1.0) * (3.0 * (fn + fs) - (fn * fs + 1.0)
                                                     * (2.0 * fn * fs - fs - fn + 2.0)))
                                / (2.0 * (fn + 1.0) * (fn + 1.0) * (fn + fs) * (2.0 * fs - 1.0)) * rPY1[d0]
                                - (fs * (4.0 * fn * fn - 1.0)) / (3.0 * (fn + 1.0) * (fn + 1.0)) * QY[d0, d0])
                    aqy -= cb * 3.0 / (4.0 * fn * (fn + 1.0) * (fn + 1.0)) * PY[d0, d0]
                fs = float(d1)                      # s = d1: only the index-sum N-n-s+1 child
                cb = rB[d1]
                ax += cb * (fn * (2.0 * fn + 1.0) * (2.0 * fn * fs - fn - fs + 2.0)) \
                    / (2.0 * (fn + 1.0) * (2.0 * fs - 1.0) * (fn + fs)) * rPX1[d1]
                ay += cb * ((2.0 * fn + 1.0) * (3.0 * (fn + fs) - (fn * fs + 1.0)
                                                * (2.0 * fn * fs - fs - fn + 2.0))) \
                    / (2.0 * (fn + 1.0) * (fn + 1.0) * (fn + fs) * (2.0 * fs - 1.0)) * rPY1[d1]
                dd = n + N
                cv = 2.0 * fn / ((fn + 1.0) * (2.0 * fn + 3.0))
                PX[dd, n] = ax
                VX[dd, n] = ax - cv * 0.25 * avx
                PY[dd, n] = ay
                VY[dd, n] = ay + cv * avy / (4.0 * (fn + 1.0))
                QY[dd, n] = aqy
        hx = np.empty(K + 1)
        hy = np.empty(K + 1)
        for k in range(K + 1):
            hx[k] = PX[k + 1, 1]        # (n=1, N=k) -> D = k + 1
            hy[k] = PY[k + 1, 1]
        return hx, hy

    return run(K, B)


def main() -> None:
    t0 = time.time()
    fX, fY = exact_coefficients(K_EXACT)
    t_exact = time.time() - t0
    # the collapsed recursion must reproduce thesis Table 3.1 exactly
    assert fX[:12] == [Fraction(v) for v in TABLE_3_1_X], fX[:12]
    assert fY[:12] == TABLE_3_1_Y, fY[:12]
    print(f"exact k<={K_EXACT}: {t_exact:.1f} s, Table 3.1 reproduced")

    t0 = time.time()
    hX, hY = float_coefficients(K_FLOAT)
    t_float = time.time() - t0
    eX = np.array([float(f / Fraction(4) ** k) for k, f in enumerate(fX)])
    eY = np.array([float(f / Fraction(4) ** k) for k, f in enumerate(fY)])
    dX = float(np.max(np.abs(hX[:K_EXACT + 1] / eX - 1)))
    dY = float(np.max(np.abs(hY[:K_EXACT + 1] / eY - 1)))
    print(f"float k<={K_FLOAT}: {t_float:.1f} s; max rel diff to exact on k<={K_EXACT}: "
          f"X {dX:.2e}, Y {dY:.2e}")
    if max(dX, dY) > 1e-12:
        sys.exit("float recursion disagrees with the exact one: not writing")

    # exact values where we have them, float recursion beyond
    outX = np.concatenate([eX, hX[K_EXACT + 1:]])
    outY = np.concatenate([eY, hY[K_EXACT + 1:]])
    data = {
        "description": (
            "Jeffrey & Onishi (1984) far-field coefficients for two equal spheres "
            "(lambda = 1), translation (A) functions. X11A = sum_{k even} f_k^X/(2s)^k, "
            "X12A = -sum_{k odd} f_k^X/(2s)^k, same for Y with f_k^Y; s = r/a; force in "
            "units of 6 pi mu a U. Stored: f_k/4^k (coefficient of (2/s)^k)."),
        "generator": "scripts/generate_jo_coefficients.py",
        "generated": datetime.date.today().isoformat(),
        "lambda": 1,
        "k_exact_max": K_EXACT,
        "k_max": K_FLOAT,
        "float_part_max_rel_diff_vs_exact": {"X": dX, "Y": dY},
        "fX_over_4k": [float(v) for v in outX],
        "fY_over_4k": [float(v) for v in outY],
        "fX_exact": [f"{f.numerator}/{f.denominator}" for f in fX],
        "fY_exact": [f"{f.numerator}/{f.denominator}" for f in fY],
    }
    os.makedirs(os.path.dirname(OUT), exist_ok=True)
    with open(OUT, "w") as fh:
        json.dump(data, fh, indent=0)
        fh.write("\n")
    print(f"wrote {os.path.normpath(OUT)}")


if __name__ == "__main__":
    main()
