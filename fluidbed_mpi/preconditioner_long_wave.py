"""Long-wave correction of the near-field preconditioner (a coarse space of Fourier modes).

The near-field preconditioner K = (I + c R_lub) P_m - c_f P_f of the mobility form

    A = P_m + M_inf B,    B = R_lub P_m - P_f        (resistance_solve.py)

replaces M_inf by a constant.  That is right for the stiff near-contact modes, wrong for the
long waves: on a force field of wave vector k, M_inf acts as the Oseen-RPY multiplier

    G(k) = (6 pi / k^2) (I - k k / k^2) (sin k / k)^2 / V     (units a = 1, 6 pi mu a = 1)

which grows as 1/k^2, so the smallest k of a larger box give larger outlying eigenvalues of
A K^-1: the GMRES iterations grew from 32 at N = 1e4 to 51 at N = 1e5 (phi 0.3, tol 1e-4).
Here the few longest waves of M_inf are added to K,

    K_2 = K + Q S Q^T B,

with Q (3 n, n_c) the real Fourier modes cos(k.x_p) e, sin(k.x_p) e (e the two polarisations
normal to k) of every wave vector in half of k-space with 0 < |k| <= k_cut, and S the diagonal
2 G(k) / V.  K_2 is inverted exactly by the Woodbury identity,

    K_2^-1 = K^-1 - Z E^-1 Q^T B K^-1,   Z = K^-1 Q,   E = S^-1 + Q^T B Z  (n_c x n_c);

with W = B^T Q precomputed (W^T y = Q^T B y) a preconditioner apply costs one K^-1 and two
thin dense products with W and Z.  Set-up: K^-1 and B^T on the n_c columns of Q.  k_cut = 2 pi sqrt(n2) / L_max: the modes of wave
length >= L_max / sqrt(n2) (n2 = `modes`, 4 by default: n_c = 64 in a cube).

Measured (bench/bench_solve.py configuration, phi 0.3, tol 1e-4, 2 ranks, GMRES iterations
without / with the correction at n2 = 4): N = 1e4: 32 / 29; N = 1e5: 51 / 32.  Inside the
two-level solve (inner iterations): N = 1e4 39 / 33, N = 1e5 63 / 38, solve 19-21 s / 17.5-18.7 s
in one run (docs/solver_benchmarks.md §8c).
"""
from __future__ import annotations

import time

import numba
import numpy as np

from .errors import InputError

#: default n2: the modes of wave length >= L_max / 2
LONG_WAVE_MODES = 4


def long_wave_vectors(box_lengths, n2: float) -> np.ndarray:
    """Wave vectors k = 2 pi (i/Lx, j/Ly, l/Lz) with 0 < |k| <= 2 pi sqrt(n2) / L_max, one of
    each pair +-k, shape (n_k, 3) (1/a)."""
    L = np.asarray(box_lengths, float)
    kcut = 2.0 * np.pi * np.sqrt(float(n2)) / L.max()
    nmax = np.floor(kcut * L / (2.0 * np.pi) + 1e-9).astype(int)
    axes = [np.arange(-m, m + 1) for m in nmax]
    n = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    # half space: first non-zero component positive
    first = np.where(n[:, 0] != 0, n[:, 0], np.where(n[:, 1] != 0, n[:, 1], n[:, 2]))
    n = n[first > 0]
    k = 2.0 * np.pi * n / L
    kk = np.sqrt(np.einsum("ij,ij->i", k, k))
    return k[kk <= kcut * (1.0 + 1e-12)]


def long_wave_modes(x_local: np.ndarray, box_lengths, n2: float):
    """(Q, s): Q (3 n_local, n_c) the real Fourier modes at the owned centres x_local (n_local, 3)
    in PETSc order (column-major), s (n_c,) the diagonal of S (M_inf restricted to the modes)."""
    L = np.asarray(box_lengths, float)
    V = float(np.prod(L))
    k = long_wave_vectors(L, n2)
    nl = x_local.shape[0]
    cols, s = [], []
    for kv in k:                                  # n_k <= ~100: a loop over modes, not spheres
        kn = np.linalg.norm(kv)
        kh = kv / kn
        helper = np.array([1.0, 0.0, 0.0]) if abs(kh[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = np.cross(kh, helper)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(kh, e1)
        g = 6.0 * np.pi / kn ** 2 * (np.sin(kn) / kn) ** 2
        phase = x_local @ kv
        for trig in (np.cos(phase), np.sin(phase)):
            for e in (e1, e2):
                cols.append((trig[:, None] * e[None, :]).reshape(-1))
                s.append(2.0 * g / V)
    if not cols:
        return np.zeros((3 * nl, 0), order="F"), np.zeros(0)
    # column-major: one mode per contiguous column (the set-up applies K^-1 and B^T column by
    # column; strided columns of a row-major array made that 2x slower at N = 1e5)
    return np.asfortranarray(np.array(cols).T), np.array(s)


@numba.njit(cache=True, fastmath=True)
def transposed_product(W, Z):
    """W^T Z for tall thin W (n, m) and Z (n, m2), C order: out (m, m2).

    Four rows at a time, so each pass over the (m, m2) result (in L1 cache) does four
    multiply-adds per element; measured at n = 1.5e5, m = m2 = 64: 0.27 s, against 0.9-1.0 s for
    numpy's matmul on the reference BLAS these machines use.
    """
    n, m = W.shape
    m2 = Z.shape[1]
    out = np.zeros((m, m2))
    i = 0
    while i + 4 <= n:
        for a in range(m):
            w0 = W[i, a]
            w1 = W[i + 1, a]
            w2 = W[i + 2, a]
            w3 = W[i + 3, a]
            for b in range(m2):
                out[a, b] += w0 * Z[i, b] + w1 * Z[i + 1, b] + w2 * Z[i + 2, b] + w3 * Z[i + 3, b]
        i += 4
    while i < n:
        for a in range(m):
            w = W[i, a]
            for b in range(m2):
                out[a, b] += w * Z[i, b]
        i += 1
    return out


def apply_to_columns(apply, X: np.ndarray, x, y) -> np.ndarray:
    """apply(x Vec, y Vec) on every column of X (3 n_local, m), column-major out (a loop over the
    m modes, not over spheres); x, y are work vectors of the right layout.  Columns of a
    column-major X are contiguous (strided ones made the set-up 2x slower at N = 1e5)."""
    out = np.zeros(X.shape, order="F")
    for j in range(X.shape[1]):
        x.getArray()[:] = X[:, j]
        apply(x, y)
        out[:, j] = y.getArray()
    return out


class LongWaveCorrection:
    """K_2^-1 = K^-1 - Z E^-1 W^T K^-1 as a petsc4py PC python context (collective).

    W = B^T Q, so W^T y = Q^T B y: the apply needs no B product, only K^-1 and two thin dense
    products (at N = 1e5, n_c = 64, 2 ranks: 32-50 ms per apply, against 58 ms with a B product
    in every apply and 12-16 ms for K^-1 alone; W^T y and Z c are memory-bound).

    Parameters
    ----------
    comm : PETSc communicator
    x_local : (n_local, 3) owned centres in PETSc order (a)
    box_lengths : (3,) (a)
    near_pc : PETSc PC applying K^-1 (set up by this object on first use)
    bt_mult : callable(x Vec, y Vec): y = B^T x (B^T = P_m R_lub - P_f: R_lub is symmetric)
    n2 : float > 0, the modes' cut-off (see module docstring)
    """

    def __init__(self, comm, x_local, box_lengths, near_pc, bt_mult, n2=LONG_WAVE_MODES):
        if not (np.isfinite(n2) and n2 > 0):
            raise InputError(f"long-wave modes n2 = {n2}: must be > 0")
        self.mpi = comm.tompi4py()
        self.near_pc = near_pc
        self.bt_mult = bt_mult
        self.Q, self.s = long_wave_modes(np.asarray(x_local, float), box_lengths, n2)
        self.n_modes = self.Q.shape[1]
        self.Z = None                    # K^-1 Q, (3 n_local, n_c), column-major
        self.W = None                    # B^T Q, (3 n_local, n_c), column-major
        self.Einv = None
        self.setup_time = 0.0            # seconds of the set-up beyond K's own (setUp)
        self.setup_times = {}

    def setUp(self, pc=None):
        """Z = K^-1 Q, W = B^T Q and E^-1 = (S^-1 + W^T Z)^-1; once per configuration."""
        if self.Z is not None:
            return
        t0 = time.perf_counter()
        self.near_pc.setUp()                     # K's factorisation: not the correction's cost
        t1 = time.perf_counter()
        Q = self.Q
        x, y = self.near_pc.getOperators()[1].createVecs()
        # one K^-1 apply per column: measured cheaper than one PCMatApply of all columns
        # (2 ranks, n_c = 64: N = 1e4 0.09 vs 0.14 s, N = 1e5 0.8 vs 1.8 s)
        Z = apply_to_columns(self.near_pc.apply, Q, x, y)
        t2 = time.perf_counter()
        W = apply_to_columns(self.bt_mult, Q, x, y)
        x.destroy()
        y.destroy()
        t3 = time.perf_counter()
        E = self.mpi.allreduce(transposed_product(np.ascontiguousarray(W), np.ascontiguousarray(Z)))
        E += np.diag(1.0 / self.s)
        self.Z = Z
        self.W = W
        self.Einv = np.linalg.inv(E) if self.n_modes else np.zeros((0, 0))
        t4 = time.perf_counter()
        #: seconds of the set-up's parts (K's own factorisation, K^-1 Q, B^T Q, E^-1)
        self.setup_times = dict(near_setup=t1 - t0, z=t2 - t1, w=t3 - t2, e=t4 - t3)
        self.setup_time = t4 - t1

    def apply(self, pc, r, y):
        self.setUp()
        self.near_pc.apply(r, y)
        if not self.n_modes:
            return
        t = self.mpi.allreduce(self.W.T @ y.getArray(readonly=True))
        with y as ya:                            # the context restores y (its state changes)
            ya -= self.Z @ (self.Einv @ t)

    def destroy(self, pc=None):
        self.Z = self.Q = self.W = self.Einv = None
