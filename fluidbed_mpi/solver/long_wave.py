"""Long-wave correction of the near-field preconditioner (a coarse space of Fourier modes).

The near-field preconditioner K = (I + c R_lub) P_m - c_f P_f of the mobility form

    A = P_m + M_inf B,    B = R_lub P_m - P_f        (solver/operators.py)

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
length >= L_max / sqrt(n2) (n2 = `modes`, LONG_WAVE_MODES = 3 by default: n_c = 52 in a cube).

Measured (bench/bench_solve.py configuration, phi 0.3, tol 1e-4, 2 ranks, GMRES iterations
without / with the correction at n2 = 4): N = 1e4: 32 / 29; N = 1e5: 51 / 32.  Inside the
two-level solve (inner iterations): N = 1e4 39 / 33, N = 1e5 63 / 38, solve 19-21 s / 17.5-18.7 s
in one run (docs/solver_benchmarks.md §8c).
"""
from __future__ import annotations

import time

import numba
import numpy as np

from ..errors import InputError
from ..profiling import event, profiled
from .preconditioners.near_field import pc_text

#: default n2: the modes of wave length >= L_max / sqrt(3) (52 columns in a cube): the fastest
#: N = 1e5 solve of n2 = 2, 3, 4 (docs/solver_benchmarks.md §9a)
LONG_WAVE_MODES = 3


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


def _mode_basis(box_lengths, n2: float):
    """Wave vectors k (n_k, 3), the two polarisations e1, e2 (n_k, 3) normal to each, and the
    diagonal of S (4 n_k,), in the column order of `long_wave_modes`."""
    L = np.asarray(box_lengths, float)
    V = float(np.prod(L))
    k = long_wave_vectors(L, n2)
    e1s, e2s, s = [], [], []
    for kv in k:                                  # n_k <= ~100: a loop over modes, not spheres
        kn = np.linalg.norm(kv)
        kh = kv / kn
        helper = np.array([1.0, 0.0, 0.0]) if abs(kh[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = np.cross(kh, helper)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(kh, e1)
        g = 6.0 * np.pi / kn ** 2 * (np.sin(kn) / kn) ** 2
        e1s.append(e1)
        e2s.append(e2)
        s += [2.0 * g / V] * 4
    return (k.reshape(-1, 3), np.array(e1s).reshape(-1, 3), np.array(e2s).reshape(-1, 3),
            np.array(s))


@numba.njit(cache=True, fastmath=True)
def _fill_mode_rows(x, k, e1, e2, out):
    """out[3 p + c, 4 j + 2 t + u] = trig_t(k_j . x_p) e_u[j, c], trig_0 = cos, trig_1 = sin."""
    for p in range(x.shape[0]):
        for j in range(k.shape[0]):
            ph = x[p, 0] * k[j, 0] + x[p, 1] * k[j, 1] + x[p, 2] * k[j, 2]
            cs = np.cos(ph)
            sn = np.sin(ph)
            for c in range(3):
                out[3 * p + c, 4 * j] = cs * e1[j, c]
                out[3 * p + c, 4 * j + 1] = cs * e2[j, c]
                out[3 * p + c, 4 * j + 2] = sn * e1[j, c]
                out[3 * p + c, 4 * j + 3] = sn * e2[j, c]


def long_wave_mode_rows(x: np.ndarray, box_lengths, n2: float):
    """(Q, s) as `long_wave_modes`, with Q row-major (3 n, n_c): the modes of one sphere
    component contiguous (for `block_csr_times_rows`)."""
    k, e1, e2, s = _mode_basis(box_lengths, n2)
    x = np.ascontiguousarray(x, dtype=np.float64).reshape(-1, 3)
    out = np.empty((3 * x.shape[0], 4 * k.shape[0]))
    _fill_mode_rows(x, k, e1, e2, out)
    return out, s


def long_wave_modes(x_local: np.ndarray, box_lengths, n2: float):
    """(Q, s): Q (3 n_local, n_c) the real Fourier modes at the owned centres x_local (n_local, 3)
    in PETSc order (column-major), s (n_c,) the diagonal of S (M_inf restricted to the modes).

    Columns: for each wave vector k (`long_wave_vectors`), cos(k.x) e1, cos(k.x) e2,
    sin(k.x) e1, sin(k.x) e2 with e1, e2 unit vectors normal to k and to each other."""
    Q, s = long_wave_mode_rows(x_local, box_lengths, n2)
    # column-major: one mode per contiguous column (the set-up applies K^-1 column by
    # column; strided columns of a row-major array made that 2x slower at N = 1e5)
    return np.asfortranarray(Q), s


#: rows per block of `transposed_product`: two (BLOCK_ROWS, 64) float64 blocks stay in L1/L2
BLOCK_ROWS = 64


@numba.njit(cache=True, fastmath=True)
def transposed_product(W, Z):
    """W^T Z for tall thin W (n, m) and Z (n, m2) of any memory order (column-major from the
    set-up): out (m, m2) float64.

    Rows are taken BLOCK_ROWS at a time into small row-major buffers (no copy of the whole
    arrays: 77 MB each at N = 1e5), then four rows at a time, so each pass over the (m, m2)
    result (in L1 cache) does four multiply-adds per element; measured at n = 1.5e5,
    m = m2 = 64: 0.27 s with whole-array row-major copies first, against 0.9-1.0 s for numpy's
    matmul on the reference BLAS these machines use.
    """
    n, m = W.shape
    m2 = Z.shape[1]
    out = np.zeros((m, m2))
    wb = np.empty((BLOCK_ROWS, m))
    zb = np.empty((BLOCK_ROWS, m2))
    for i0 in range(0, n, BLOCK_ROWS):
        nb = min(BLOCK_ROWS, n - i0)
        for a in range(m):
            for i in range(nb):
                wb[i, a] = W[i0 + i, a]
        for b in range(m2):
            for i in range(nb):
                zb[i, b] = Z[i0 + i, b]
        i = 0
        while i + 4 <= nb:
            for a in range(m):
                w0 = wb[i, a]
                w1 = wb[i + 1, a]
                w2 = wb[i + 2, a]
                w3 = wb[i + 3, a]
                for b in range(m2):
                    out[a, b] += w0 * zb[i, b] + w1 * zb[i + 1, b] + w2 * zb[i + 2, b] + w3 * zb[i + 3, b]
            i += 4
        while i < nb:
            for a in range(m):
                w = wb[i, a]
                for b in range(m2):
                    out[a, b] += w * zb[i, b]
            i += 1
    return out


#: entries per block of `modes_dot` / `subtract_modes`: the block of y (16 kB) stays in L1
#: while all the modes pass over it (y itself, 1.2 MB a rank at N = 1e5, does not)
VECTOR_BLOCK = 2048


@numba.njit(cache=True, fastmath=True)
def modes_dot(WT, y):
    """t = WT y for WT (m, n) row-major (one mode per row) of any float type and y (n,)
    float64, summed in float64 (a fixed linear map whatever WT's storage precision).

    Four modes per pass over a block of y: one mode at a time did not vectorise (13.5 ms
    against 3.9 ms at n = 1.5e5, m = 64, float32 WT; numpy's float64 product: 10 ms)."""
    m, n = WT.shape
    t = np.zeros(m)
    m4 = m - m % 4
    for i0 in range(0, n, VECTOR_BLOCK):
        i1 = min(n, i0 + VECTOR_BLOCK)
        for a in range(0, m4, 4):
            r0 = WT[a]
            r1 = WT[a + 1]
            r2 = WT[a + 2]
            r3 = WT[a + 3]
            s0 = 0.0
            s1 = 0.0
            s2 = 0.0
            s3 = 0.0
            for i in range(i0, i1):
                yi = y[i]
                s0 += r0[i] * yi
                s1 += r1[i] * yi
                s2 += r2[i] * yi
                s3 += r3[i] * yi
            t[a] += s0
            t[a + 1] += s1
            t[a + 2] += s2
            t[a + 3] += s3
        for a in range(m4, m):
            r0 = WT[a]
            s0 = 0.0
            for i in range(i0, i1):
                s0 += r0[i] * y[i]
            t[a] += s0
    return t


@numba.njit(cache=True, fastmath=True)
def subtract_modes(ZT, c, y):
    """y -= ZT^T c in place, ZT (m, n) row-major of any float type, c (m,), y (n,) float64
    (four modes per pass over a block of y, as `modes_dot`)."""
    m, n = ZT.shape
    m4 = m - m % 4
    for i0 in range(0, n, VECTOR_BLOCK):
        i1 = min(n, i0 + VECTOR_BLOCK)
        for a in range(0, m4, 4):
            r0 = ZT[a]
            r1 = ZT[a + 1]
            r2 = ZT[a + 2]
            r3 = ZT[a + 3]
            c0 = c[a]
            c1 = c[a + 1]
            c2 = c[a + 2]
            c3 = c[a + 3]
            for i in range(i0, i1):
                y[i] -= r0[i] * c0 + r1[i] * c1 + r2[i] * c2 + r3[i] * c3
        for a in range(m4, m):
            r0 = ZT[a]
            c0 = c[a]
            for i in range(i0, i1):
                y[i] -= r0[i] * c0


@numba.njit(cache=True, fastmath=True, boundscheck=False)
def block_csr_times_rows(indptr, cols, values, X):
    """Y = A X for a block-CSR A (rows (n_rows + 1,) indptr, compact block columns cols
    (nnz,) into X's blocks, values (nnz, 3, 3)) and a row-major X (3 n_cols, m): Y (3 n_rows, m)
    row-major.  All m columns in one pass over the matrix (a sparse product per column reads
    it m times: 64 x 16 ms at N = 1e5); per block the three rows of X are read once and the
    nine multiply-adds per column vectorise (4x faster than a loop over the block's entries:
    0.34 against 1.28 s for 2e6 blocks, 64 columns, one process)."""
    n_rows = indptr.shape[0] - 1
    m = X.shape[1]
    Y = np.zeros((3 * n_rows, m))
    for r in range(n_rows):
        y0 = Y[3 * r]
        y1 = Y[3 * r + 1]
        y2 = Y[3 * r + 2]
        for p in range(indptr[r], indptr[r + 1]):
            c = cols[p]
            x0 = X[3 * c]
            x1 = X[3 * c + 1]
            x2 = X[3 * c + 2]
            v = values[p]
            v00, v01, v02 = v[0, 0], v[0, 1], v[0, 2]
            v10, v11, v12 = v[1, 0], v[1, 1], v[1, 2]
            v20, v21, v22 = v[2, 0], v[2, 1], v[2, 2]
            for q in range(m):
                a = x0[q]
                b = x1[q]
                d = x2[q]
                y0[q] += v00 * a + v01 * b + v02 * d
                y1[q] += v10 * a + v11 * b + v12 * d
                y2[q] += v20 * a + v21 * b + v22 * d
    return Y


def lubrication_times_modes(csr, positions, perm, box_lengths, n2):
    """R_lub Q on the owned rows, (3 n_local, n_c) row-major, from R_lub's owned block rows
    ``csr`` (`lubrication.assemble_lubrication(..., return_csr=True)`: global PETSc block
    columns) and the analytic modes at every sphere the rows reach (positions (N, 3) global,
    perm: PETSc block index -> sphere).  Needs no communication: each rank evaluates the
    modes at its rows' partner spheres, owned or not (`long_wave_mode_rows` at their centres)."""
    indptr, indices, values = csr
    ucols, cols = np.unique(indices, return_inverse=True)
    Xu, _ = long_wave_mode_rows(np.asarray(positions, float)[perm[ucols]], box_lengths, n2)
    Y = block_csr_times_rows(np.ascontiguousarray(indptr, dtype=np.int64),
                             np.ascontiguousarray(cols.reshape(-1), dtype=np.int64),
                             np.ascontiguousarray(values, dtype=np.float64), Xu)
    return Y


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
    bt_modes : optional callable(Q) -> B^T Q (3 n_local, n_c) (any memory order), all columns at
        once (the solver's: from R_lub's block rows, `lubrication_times_modes`); without it
        B^T Q takes one ``bt_mult`` per column
    storage : dtype in which Z and W are kept for the applies (float32 by default: half the
        memory traffic; the products sum in float64, see `modes_dot`)
    """

    def __init__(self, comm, x_local, box_lengths, near_pc, bt_mult, n2=LONG_WAVE_MODES,
                 storage=np.float32, bt_modes=None):
        if not (np.isfinite(n2) and n2 > 0):
            raise InputError(f"long-wave modes n2 = {n2}: must be > 0")
        self.mpi = comm.tompi4py()
        self.near_pc = near_pc
        self.bt_mult = bt_mult
        self.bt_modes = bt_modes
        self.box_lengths = box_lengths
        self.n2 = n2
        self._x = np.asarray(x_local, float)
        self._Q, self.s = long_wave_modes(self._x, box_lengths, n2)
        self.n_modes = self._Q.shape[1]
        self.storage = np.dtype(storage)
        self.ZT = None                   # (K^-1 Q)^T, (n_c, 3 n_local) in `storage`
        self.WT = None                   # (B^T Q)^T, (n_c, 3 n_local) in `storage`
        self.Einv = None
        self.setup_time = 0.0            # seconds of the set-up beyond K's own (setUp)
        self.setup_times = {}

    @property
    def Q(self) -> np.ndarray:
        """The modes (3 n_local, n_c) at the owned centres.  Dropped once the set-up has made Z
        and W from them (at N = 1e6 on 2 ranks they are 1.2 GB, half of the correction's memory:
        docs/solver_benchmarks.md §21) and evaluated again when asked for."""
        if self._Q is None:
            self._Q, self.s = long_wave_modes(self._x, self.box_lengths, self.n2)
        return self._Q

    def update_positions(self, x_local, bt_modes=None):
        """New owned centres (n_local, 3), same ranks and modes: the modes are re-evaluated and
        the set-up is redone on the next apply (the caller resets ``near_pc`` with the new K)."""
        self._x = np.asarray(x_local, float)
        self._Q, self.s = long_wave_modes(self._x, self.box_lengths, self.n2)
        self.n_modes = self._Q.shape[1]
        self.bt_modes = bt_modes
        self.ZT = self.WT = self.Einv = None

    def setUp(self, pc=None):
        """Z = K^-1 Q, W = B^T Q and E^-1 = (S^-1 + W^T Z)^-1; once per configuration."""
        if self.ZT is None:
            self._build()

    @profiled("FBLongWaveSetUp")
    def _build(self):
        t0 = time.perf_counter()
        with event("FBNearPCSetUp"):
            self.near_pc.setUp()                 # K's factorisation: not the correction's cost
        t1 = time.perf_counter()
        Q = self.Q
        x, y = self.near_pc.getOperators()[1].createVecs()
        # one K^-1 apply per column: measured cheaper than one PCMatApply of all columns
        # (2 ranks, n_c = 64: N = 1e4 0.09 vs 0.14 s, N = 1e5 0.8 vs 1.8 s)
        Z = apply_to_columns(self.near_pc.apply, Q, x, y)
        t2 = time.perf_counter()
        if self.bt_modes is not None:
            W = self.bt_modes(Q)
            self.bt_modes = None                 # may hold the block rows: drop them
        else:
            W = apply_to_columns(self.bt_mult, Q, x, y)
        x.destroy()
        y.destroy()
        t3 = time.perf_counter()
        E = self.mpi.allreduce(transposed_product(W, Z))
        E += np.diag(1.0 / self.s)
        # kept in float32 for the applies: they read W and Z once each (2 x 77 MB a rank at
        # N = 1e5 in float64), memory-bound; the products still sum in float64, so the
        # preconditioner stays one fixed linear map (K_2 with Q, B^T Q rounded to float32)
        # (stored transposed, one mode per contiguous row, as `modes_dot` reads them)
        self.ZT = np.ascontiguousarray(Z.T, dtype=self.storage)
        self.WT = np.ascontiguousarray(W.T, dtype=self.storage)
        del Z, W, Q
        self._Q = None                           # the applies need Z and W only
        self.Einv = np.linalg.inv(E) if self.n_modes else np.zeros((0, 0))
        t4 = time.perf_counter()
        #: seconds of the set-up's parts (K's own factorisation, K^-1 Q, B^T Q, E^-1)
        self.setup_times = dict(near_setup=t1 - t0, z=t2 - t1, w=t3 - t2, e=t4 - t3)
        self.setup_time = t4 - t1

    @profiled("FBLongWaveApply")
    def apply(self, pc, r, y):
        self.setUp()
        self.near_pc.apply(r, y)
        if not self.n_modes:
            return
        t = self.mpi.allreduce(modes_dot(self.WT, y.getArray(readonly=True)))
        with y as ya:                            # the context restores y (its state changes)
            subtract_modes(self.ZT, self.Einv @ t, ya)

    def view(self, pc, viewer):
        viewer.printfASCII(f"long-wave correction K_2^-1 = K^-1 - Z E^-1 W^T K^-1 (Woodbury): "
                           f"n2 = {self.n2:g}, {self.n_modes} modes, Z and W in "
                           f"{self.storage.name}; K^-1:\n")
        self.near_pc.view(viewer)

    def describe(self) -> str:
        """For the solver's describe(): "long-wave correction of <K^-1's PC>"."""
        return "long-wave correction of " + pc_text(self.near_pc)

    def destroy(self, pc=None):
        self.ZT = self._Q = self.WT = self.Einv = None
