"""Direct Ewald sum of the periodic RPY mobility: the dense O(N^2) oracle.

Deliberately simple: the formulas of physics.md §3.2 written out once, summed
over explicit lattice vectors and explicit wave vectors with NumPy, building
the full (3N, 3N) matrix.  It is the reference against which the fast
(sparse + FFT) path is tested, and the method of choice for small systems.

Truncation is set far below double precision round-off: lattice images with
xi |r| < 6.5 and wave vectors with |k| / (2 xi) < 6.5 (the neglected terms are
below 1e-15 relative).  The result must not depend on ``xi`` (to round-off);
the default xi = sqrt(pi) / V^(1/3) balances the two sums for any box shape.

Units: positions in a, mobility scaled by 6 pi mu a (an isolated sphere has M = I).
Only a single rank does work here; it is O(N^2) memory (N <~ 3000).
"""
from __future__ import annotations

import numpy as np
from scipy.special import erfc

from ..geometry import Box

_T = 6.5  # truncation in units of the Gaussian width, both sums


def _lattice_vectors(L: np.ndarray, rmax: float) -> np.ndarray:
    """All n = (i Lx, j Ly, k Lz) with |n| <= rmax + diameter of the box."""
    reach = rmax + np.sqrt(np.sum(L * L))
    m = np.ceil(reach / L).astype(int)
    g = np.mgrid[-m[0]:m[0] + 1, -m[1]:m[1] + 1, -m[2]:m[2] + 1].reshape(3, -1).T
    n = g * L
    keep = np.sqrt(np.sum(n * n, axis=1)) <= reach
    return n[keep]


def _wave_vectors(L: np.ndarray, kmax: float) -> np.ndarray:
    m = np.floor(kmax * L / (2 * np.pi)).astype(int)
    g = np.mgrid[-m[0]:m[0] + 1, -m[1]:m[1] + 1, -m[2]:m[2] + 1].reshape(3, -1).T
    k = 2 * np.pi * g / L
    k2 = np.sum(k * k, axis=1)
    keep = (k2 > 0) & (k2 <= kmax * kmax)
    return k[keep]


def ewald_mobility_matrix(positions: np.ndarray, box: Box, xi: float | None = None) -> np.ndarray:
    """Dense periodic RPY mobility, (3N, 3N) float64, by the direct Ewald sum.

    Parameters
    ----------
    positions : (N, 3) float64, non-overlapping centres in the box (a).
    box : Box
    xi : splitting parameter (1/a); default sqrt(pi) / V^(1/3).

    Notes
    -----
    Blocks M[3a:3a+3, 3b:3b+3] map the force on b (6 pi mu a U0) to the
    velocity of a (U0).  The k = 0 term is excluded (zero mean fluid velocity).
    """
    x = np.asarray(positions, dtype=float)
    N = x.shape[0]
    L = box.L
    V = float(np.prod(L))
    if xi is None:
        xi = np.sqrt(np.pi) / V ** (1.0 / 3.0)
    rc = _T / xi
    kmax = 2.0 * xi * _T
    M = np.zeros((N, N, 3, 3))
    I3 = np.eye(3)

    # self term
    self_c = 1.0 - (6 * xi - 40.0 / 3.0 * xi**3) / np.sqrt(np.pi)
    for a in range(N):
        M[a, a] += self_c * I3

    # real space: loop over lattice vectors (oracle: clarity over speed)
    d = x[:, None, :] - x[None, :, :]                  # (N, N, 3), x_a - x_b
    for n in _lattice_vectors(L, rc):
        r = d + n
        rr = np.sqrt(np.sum(r * r, axis=-1))
        if not np.any(n):
            np.fill_diagonal(rr, np.inf)               # exclude a == b, n == 0
        mask = rr < rc
        if not mask.any():
            continue
        rm = np.where(mask, rr, 1.0)
        e = np.exp(-(xi * rm) ** 2) / np.sqrt(np.pi)
        c = erfc(xi * rm)
        F = c * (3 / (4 * rm) + 1 / (2 * rm**3)) + e * (
            4 * xi**7 * rm**4 + 3 * xi**3 * rm**2 - 20 * xi**5 * rm**2 - 9 * xi / 2 + 14 * xi**3 + xi / rm**2)
        G = c * (3 / (4 * rm) - 3 / (2 * rm**3)) + e * (
            -4 * xi**7 * rm**4 - 3 * xi**3 * rm**2 + 16 * xi**5 * rm**2 + 3 * xi / 2 - 2 * xi**3 - 3 * xi / rm**2)
        F = np.where(mask, F, 0.0)
        G = np.where(mask, G, 0.0)
        rhat = r / rm[..., None]
        M += F[..., None, None] * I3 + G[..., None, None] * rhat[..., :, None] * rhat[..., None, :]

    # reciprocal space: (1/V) sum_k cos(k.(x_a - x_b)) Mrecip(k)
    for k in _wave_vectors(L, kmax):
        k2 = float(k @ k)
        q = k2 / (4 * xi * xi)
        mk = 6 * np.pi * (1 - k2 / 3) * (1 + q + 2 * q * q) * np.exp(-q) / k2
        P = I3 - np.outer(k, k) / k2
        cosk = np.cos(d @ k)
        M += (mk / V) * cosk[..., None, None] * P

    return M.transpose(0, 2, 1, 3).reshape(3 * N, 3 * N)


def free_space_rpy_matrix(positions: np.ndarray) -> np.ndarray:
    """Free-space (non-periodic) RPY mobility, (3N, 3N), for separations r >= 2 (physics.md §3.1)."""
    x = np.asarray(positions, dtype=float)
    N = x.shape[0]
    d = x[:, None, :] - x[None, :, :]
    r = np.sqrt(np.sum(d * d, axis=-1))
    np.fill_diagonal(r, 1.0)
    A = 3 / (4 * r) + 1 / (2 * r**3)
    B = 3 / (4 * r) - 3 / (2 * r**3)
    rhat = d / r[..., None]
    M = A[..., None, None] * np.eye(3) + B[..., None, None] * rhat[..., :, None] * rhat[..., None, :]
    for a in range(N):
        M[a, a] = np.eye(3)
    return M.transpose(0, 2, 1, 3).reshape(3 * N, 3 * N)
