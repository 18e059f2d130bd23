"""Reciprocal-space part of the periodic RPY mobility, matrix-free by FFT.

    U_a = (1/V) sum_{k != 0} Mrecip(k) exp(i k.(x_a - x_b)) F_b,
    Mrecip(k) = m(k) (I - kk/k^2),  m(k) = 6 pi (1 - k^2/3)(1 + k^2/4xi^2 + k^4/8xi^4) exp(-k^2/4xi^2)/k^2

evaluated by the spectral Ewald method (Lindbo & Tornberg 2010):

1. spread each force onto a uniform grid with a window of P points per axis
   (`windows`): either the Gaussian g(r) = (2 xi^2/(pi eta))^{3/2}
   exp(-2 xi^2 r^2/eta) (Fourier transform exp(-eta k^2 / 8 xi^2)), or the
   "exponential of semicircle" (ES) tensor product psi_0(x) psi_1(y) psi_2(z),
   psi_i(s) = exp(beta (sqrt(1 - (s/w_i)^2) - 1)), w_i = P h_i / 2
   (Fourier transform by quadrature, per axis);
2. FFT (FFTW; real grid distributed in slabs along x, `farfield.fft`);
3. multiply by m(k) divided by the two windows' transforms ("deconvolution")
   and project with (I - kk/k^2); drop k = 0.  Gaussian: the factor is
   m(k) exp(+eta k^2 / 4 xi^2) on every grid mode.  ES: the factor is
   m(k) / (psi_hat_0 psi_hat_1 psi_hat_2)^2 for |k| <= k_max and 0 beyond (the
   grid oversamples k_max by the upsampling factor, so the deconvolution never
   divides by a small transform);
4. inverse FFT;
5. interpolate back to the spheres with the same window (quadrature h^3 sum).

Steps 1 and 5 touch grid planes owned by neighbouring ranks; they are done on
an extended local buffer whose extra planes are summed onto (spreading) or
copied from (interpolation) their owners with one Alltoallv each, so any slab
thickness and any number of ranks work.  Parameters (window, grid per axis,
P, eta or beta, k_max) come from `farfield.parameters.choose_parameters`.

Units: lengths in a, forces in 6 pi mu a U0, velocities in U0.
"""
from __future__ import annotations

import numba
import numpy as np
from mpi4py import MPI

from .parameters import EwaldParameters
from ..profiling import profiled
from .fft import make_fft
from .windows import es_fourier

#: window kinds as passed to the compiled kernels
_GAUSSIAN, _ES = 0, 1


class AxisWindows:
    """The spreading window of a parameter set, axis by axis (shared by the 3-D and planar operators).

    Parameters: params (EwaldParameters), h (3,) grid spacings (a), PP (3,) points per axis.
    Attributes: ``kind`` (_ES or _GAUSSIAN, as the kernels take it), ``beta`` (ES shape, 0 for
    the Gaussian), ``shape`` (3,) (ES: 1 / half-width P h / 2; Gaussian: 2 xi^2 / eta) and
    ``norm`` (3,), the factor that gives axis d's 1-D window unit integral (its transform is 1
    at k = 0).  `transform(d, k)` is axis d's normalised transform at wave numbers k (1/a).
    The ES window is a tensor product with half-width P_d h_d / 2 per axis, so it need not be
    isotropic: its transform is deconvolved axis by axis.
    """

    def __init__(self, params: EwaldParameters, h: np.ndarray, PP: np.ndarray):
        self.params = params
        if params.window == "es":
            self.kind = _ES
            self.beta = float(params.beta)
            self.half_width = 0.5 * PP * h
            self.shape = 1.0 / self.half_width
            self._hat0 = np.array([es_fourier(np.zeros(1), w, self.beta)[0] for w in self.half_width])
            self.norm = 1.0 / self._hat0
        else:
            c = 2.0 * params.xi * params.xi / params.eta
            self.kind = _GAUSSIAN
            self.beta = 0.0
            self.shape = np.full(3, c)
            self.norm = np.full(3, np.sqrt(c / np.pi))

    def transform(self, d: int, k: np.ndarray) -> np.ndarray:
        """psi_hat_d(k) / psi_hat_d(0), of k's shape."""
        if self.kind == _ES:
            return es_fourier(k, self.half_width[d], self.beta) / self._hat0[d]
        xi = self.params.xi
        return np.exp(-self.params.eta * k * k / (8 * xi * xi))


def window_starts(x: np.ndarray, h: np.ndarray, PP: np.ndarray) -> np.ndarray:
    """First (unwrapped) grid index of each sphere's window per axis, (n, 3) int64.

    Computed once in NumPy and passed to both kernels, so spreading, gathering
    and the extent of the ghost buffer agree to the last bit.
    """
    return np.ceil(x / h - 0.5 * PP).astype(np.int64)


def _spread_bits(v: np.ndarray) -> np.ndarray:
    """The low 21 bits of v (uint64) moved to every third bit (bit b -> bit 3 b)."""
    v = v & np.uint64(0x1FFFFF)
    v = (v | (v << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
    v = (v | (v << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
    v = (v | (v << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
    v = (v | (v << np.uint64(2))) & np.uint64(0x1249249249249249)
    return v


def morton_key(st: np.ndarray) -> np.ndarray:
    """Z-order (Morton) key of integer grid points st (n, 3), uint64 (n,).

    Spreading and interpolation visit the spheres in this order.  A sphere's window touches
    P^3 grid points, and ~10 other spheres touch each of them; in Z order those spheres come
    close together at every scale, so the grid rows stay in cache between them.  Sorted by
    (x, y, z) instead, the spheres of one x plane sweep a 9-plane slab of the whole grid
    (8 MB per rank at 192^3) before the next plane re-reads it: at N = 1e5, tol 1e-5 that
    made spreading 3x slower per grid update than at N = 1e4 (measured 3.5 vs 1.1 ns).
    """
    u = (st - st.min(axis=0)).astype(np.uint64)
    return _spread_bits(u[:, 0]) << np.uint64(2) | _spread_bits(u[:, 1]) << np.uint64(1) | _spread_bits(u[:, 2])


@numba.njit(cache=True, fastmath=True)
def _window_1d(x, s, h, P, kind, shape, beta, w):
    """Fill w[:P] with the window weights along one axis for a window starting at grid index s.

    kind _GAUSSIAN: exp(-shape d^2) (shape = 2 xi^2 / eta);
    kind _ES: exp(beta (sqrt(1 - (shape d)^2) - 1)) (shape = 1 / half-width).
    d = (s + q) h - x is the distance of grid point q from the sphere centre;
    the window starts are chosen so that |d| <= P h / 2 for all q.  The
    caller's buffer avoids an allocation per sphere and axis.
    """
    if kind == _GAUSSIAN:
        for q in range(P):
            d = (s + q) * h - x
            w[q] = np.exp(-shape * d * d)
    else:
        for q in range(P):
            z = ((s + q) * h - x) * shape
            t = 1.0 - z * z
            w[q] = np.exp(beta * (np.sqrt(t) - 1.0)) if t > 0.0 else 0.0


@numba.njit(cache=True, fastmath=True)
def _window_weights(x, st, h, PP, kind, shape, beta):
    """Window weights of every sphere and axis, (n, 3, max P) (axis d uses [:PP[d]]).

    Computed once per configuration (`ReciprocalEwald.set_positions`) and read
    by both kernels, which then evaluate no exp / sqrt (at N = 1e5, P = 8:
    19 MB, 10-15 % of the spreading time saved).
    """
    n = x.shape[0]
    Pm = max(PP[0], max(PP[1], PP[2]))
    W = np.zeros((n, 3, Pm))
    for p in range(n):
        for d in range(3):
            _window_1d(x[p, d], st[p, d], h[d], PP[d], kind, shape[d], beta, W[p, d])
    return W


@numba.njit(cache=True)
def _axis_points(w, s, P, M, idx, wt):
    """Grid indices and weights of one axis' window, folded onto the grid.

    A window longer than the periodic grid (P > M, e.g. Ly = 2 in the thesis
    cell) visits some grid points more than once; summing its weights per grid
    point first does the same work with M points instead of P.  Returns the
    number of points filled into idx, wt.
    """
    if P <= M:
        for q in range(P):
            idx[q] = (s + q) % M
            wt[q] = w[q]
        return P
    for j in range(M):
        idx[j] = j
        wt[j] = 0.0
    for q in range(P):
        wt[(s + q) % M] += w[q]
    return M


@numba.njit(cache=True, fastmath=True, boundscheck=False)
def _spread(st, W, f, M, PP, norm, ext_start, out):
    """out[i0 - ext_start, i1 mod M1, i2 mod M2, c] += norm f_c w0 w1 w2 for every sphere.

    st (n, 3) window starts of the sorted spheres, W (n, 3, P) their window
    weights (`_window_weights`), f (n, 3) forces,
    out (n_ext, M1, M2, 3) extended grid buffer (summed into).  The innermost
    loop runs over the 3 P2 contiguous values (z, component) of one grid row,
    an axpy the compiler vectorises; a window that wraps around the z axis or
    is folded (P2 > M2) takes the indexed path.
    """
    n = st.shape[0]
    M1 = M[1]
    M2 = M[2]
    P0 = PP[0]
    P1 = PP[1]
    P2 = PP[2]
    i1 = np.empty(max(P1, M1), np.int64)
    i2 = np.empty(max(P2, M2), np.int64)
    v1 = np.empty(max(P1, M1))
    v2 = np.empty(max(P2, M2))
    fw = np.empty(3 * max(P2, M2))
    flat = out.reshape((out.shape[0], M1, 3 * M2))
    for p in range(n):
        s0 = st[p, 0]
        s1 = st[p, 1]
        s2 = st[p, 2]
        n1 = _axis_points(W[p, 1], s1, P1, M1, i1, v1)
        n2 = _axis_points(W[p, 2], s2, P2, M2, i2, v2)
        f0 = norm * f[p, 0]
        f1 = norm * f[p, 1]
        f2 = norm * f[p, 2]
        for c in range(n2):
            fw[3 * c] = f0 * v2[c]
            fw[3 * c + 1] = f1 * v2[c]
            fw[3 * c + 2] = f2 * v2[c]
        base = 3 * i2[0]
        contiguous = P2 <= M2 and i2[0] + P2 <= M2
        m3 = 3 * n2
        um3 = np.uint64(m3)
        ubase = np.uint64(base)
        for a in range(P0):
            ia = s0 + a - ext_start
            for b in range(n1):
                wab = W[p, 0, a] * v1[b]
                row = flat[ia, i1[b]]
                if contiguous:
                    # unsigned indices: no negative-index wrap-around test, so
                    # LLVM vectorises the loop
                    for q in range(um3):
                        row[ubase + q] += wab * fw[q]
                else:
                    for c in range(n2):
                        kc = 3 * i2[c]
                        row[kc] += wab * fw[3 * c]
                        row[kc + 1] += wab * fw[3 * c + 1]
                        row[kc + 2] += wab * fw[3 * c + 2]


@numba.njit(cache=True, fastmath=True, boundscheck=False)
def _gather(st, W, grid, M, PP, norm, ext_start, u):
    """u[p, c] = norm * sum over the window of grid[..., c] w0 w1 w2.

    Arguments as `_spread`, grid (n_ext, M1, M2, 3) read only, u (n, 3)
    output.  The window's rows are accumulated into a 3 P2 vector first (a
    vectorised loop over contiguous memory), then weighted along z.
    """
    n = st.shape[0]
    M1 = M[1]
    M2 = M[2]
    P0 = PP[0]
    P1 = PP[1]
    P2 = PP[2]
    i1 = np.empty(max(P1, M1), np.int64)
    i2 = np.empty(max(P2, M2), np.int64)
    v1 = np.empty(max(P1, M1))
    v2 = np.empty(max(P2, M2))
    acc = np.empty(3 * max(P2, M2))
    flat = grid.reshape((grid.shape[0], M1, 3 * M2))
    for p in range(n):
        s0 = st[p, 0]
        s1 = st[p, 1]
        s2 = st[p, 2]
        n1 = _axis_points(W[p, 1], s1, P1, M1, i1, v1)
        n2 = _axis_points(W[p, 2], s2, P2, M2, i2, v2)
        base = 3 * i2[0]
        contiguous = P2 <= M2 and i2[0] + P2 <= M2
        m3 = 3 * n2
        um3 = np.uint64(m3)
        ubase = np.uint64(base)
        for q in range(m3):
            acc[q] = 0.0
        for a in range(P0):
            ia = s0 + a - ext_start
            for b in range(n1):
                wab = W[p, 0, a] * v1[b]
                row = flat[ia, i1[b]]
                if contiguous:
                    for q in range(um3):
                        acc[q] += wab * row[ubase + q]
                else:
                    for c in range(n2):
                        kc = 3 * i2[c]
                        acc[3 * c] += wab * row[kc]
                        acc[3 * c + 1] += wab * row[kc + 1]
                        acc[3 * c + 2] += wab * row[kc + 2]
        u0 = 0.0
        u1 = 0.0
        u2 = 0.0
        for c in range(n2):
            u0 += acc[3 * c] * v2[c]
            u1 += acc[3 * c + 1] * v2[c]
            u2 += acc[3 * c + 2] * v2[c]
        u[p, 0] = norm * u0
        u[p, 1] = norm * u1
        u[p, 2] = norm * u2


@numba.njit(cache=True)
def _zero(a):
    a[...] = 0.0


@numba.njit(cache=True)
def _zero3(R0, R1, R2):
    R0[...] = 0.0
    R1[...] = 0.0
    R2[...] = 0.0


@numba.njit(cache=True)
def _add_planes(src, src_idx, dst_idx, R0, R1, R2):
    """R_c[dst_idx[q]] += src[src_idx[q], :, :, c] (planes may repeat when windows wrap)."""
    n1 = R0.shape[1]
    n2 = R0.shape[2]
    for q in range(src_idx.shape[0]):
        a = src_idx[q]
        b = dst_idx[q]
        for j in range(n1):
            for k in range(n2):
                R0[b, j, k] += src[a, j, k, 0]
                R1[b, j, k] += src[a, j, k, 1]
                R2[b, j, k] += src[a, j, k, 2]


@numba.njit(cache=True)
def _copy_planes(R0, R1, R2, src_idx, dst, dst_idx):
    """dst[dst_idx[q], :, :, c] = R_c[src_idx[q]]."""
    n1 = R0.shape[1]
    n2 = R0.shape[2]
    for q in range(src_idx.shape[0]):
        a = src_idx[q]
        b = dst_idx[q]
        for j in range(n1):
            for k in range(n2):
                dst[b, j, k, 0] = R0[a, j, k]
                dst[b, j, k, 1] = R1[a, j, k]
                dst[b, j, k, 2] = R2[a, j, k]


@numba.njit(cache=True, fastmath=True)
def _project_scale(H0, H1, H2, kx, ky, kz, scale):
    """H <- scale (I - kk/k^2) H, in place, on the local spectral slab.

    kx, ky, kz: the slab's wave numbers per axis (1D); the unit vectors are
    formed on the fly instead of being stored as three more slab-sized arrays.
    Where scale is 0 (k = 0; ES: |k| > k_max) H is just zeroed.
    """
    n0, n1, n2 = H0.shape
    for i in range(n0):
        a = kx[i]
        for j in range(n1):
            b = ky[j]
            for k in range(n2):
                s = scale[i, j, k]
                if s == 0.0:
                    H0[i, j, k] = 0.0
                    H1[i, j, k] = 0.0
                    H2[i, j, k] = 0.0
                    continue
                c = kz[k]
                d = (a * H0[i, j, k] + b * H1[i, j, k] + c * H2[i, j, k]) / (a * a + b * b + c * c)
                H0[i, j, k] = s * (H0[i, j, k] - a * d)
                H1[i, j, k] = s * (H1[i, j, k] - b * d)
                H2[i, j, k] = s * (H2[i, j, k] - c * d)


class ReciprocalEwald:
    """Matrix-free reciprocal Ewald operator on a slab-distributed FFT grid.

    Parameters
    ----------
    comm : petsc4py Comm or mpi4py Comm (all ranks of the operator)
    box_lengths : (3,) side lengths (a)
    params : EwaldParameters (uses window, xi, grid, support, eta or beta, k_max, precision:
        "single" keeps the grids, FFTs and ghost planes in float32, which halves the memory
        traffic of a memory-bound apply; the forces, window weights and results stay float64)

    Call `set_positions(x_local)` once per configuration and then
    `apply(f_local)` collectively: positions and forces (n_local, 3) of the
    spheres this rank owns; returns their reciprocal-space velocities
    (n_local, 3).  Free the FFT plans with `destroy()`.
    """

    @profiled("FBFarRecipSetUp")
    def __init__(self, comm, box_lengths, params: EwaldParameters):
        self.mpi = comm.tompi4py() if hasattr(comm, "tompi4py") else comm
        self.L = np.asarray(box_lengths, dtype=float)
        self.params = params
        self.M = np.array(params.grid, dtype=np.int64)
        self.h = self.L / self.M
        self.PP = np.array(params.support_axes, dtype=np.int64)
        self.windows = AxisWindows(params, self.h, self.PP)
        self.kind, self.beta, self.shape = self.windows.kind, self.windows.beta, self.windows.shape
        self.wnorm = float(np.prod(self.windows.norm))
        self._stage_hook = None     # bench/profile_reciprocal.py times the stages through it
        self.dtype = np.dtype(np.float32 if params.precision == "single" else np.float64)
        self._mpi_real = MPI.FLOAT if self.dtype == np.float32 else MPI.DOUBLE
        self.fft = make_fft(self.mpi, self.M, self.dtype)
        self.plane_start, self.plane_end = self.fft.real_planes
        # who owns each x-plane of the real-space grid
        ranges = self.mpi.allgather((self.plane_start, self.plane_end))
        self.plane_owner = np.empty(self.M[0], dtype=np.int64)
        for r, (a, b) in enumerate(ranges):
            self.plane_owner[a:b] = r
        self._real_v = self.fft.real
        self._spec_v = self.fft.spec
        # touch every FFT array once now: their first use in an apply otherwise pays the page
        # faults (measured at N = 1e5, 192^3, 2 ranks: the first apply took 1.2 s against
        # 0.46 s for the next ones); the arrays live as long as the operator (reused by the
        # next configurations through `recip=`), so this is a set-up cost
        for a in list(self._real_v) + list(self._spec_v) + list(self.fft.buffers):
            a.fill(0)
        self._ext_buf = np.empty(0, self.dtype)   # extended-slab buffer, grown as needed
        self._build_multiplier()

    def _axis_wavenumbers(self):
        """Local spectral slab's wave numbers (1/a) per axis, broadcastable to its shape."""
        ks = self.fft.spec_slices
        kx = 2 * np.pi * np.fft.fftfreq(self.M[0], d=1.0 / self.M[0]) / self.L[0]
        ky = 2 * np.pi * np.fft.fftfreq(self.M[1], d=1.0 / self.M[1]) / self.L[1]
        kz = 2 * np.pi * np.arange(self.M[2] // 2 + 1) / self.L[2]
        return kx[ks[0]][:, None, None], ky[ks[1]][None, :, None], kz[ks[2]][None, None, :]

    def _build_multiplier(self):
        """scale(k): m(k) divided by both windows' transforms (local slab); k_axes: its wave numbers."""
        xi = self.params.xi
        kx, ky, kz = self._axis_wavenumbers()
        k2 = kx * kx + ky * ky + kz * kz
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            q = k2 / (4 * xi * xi)
            if self.kind == _GAUSSIAN:
                m = 6 * np.pi * (1 - k2 / 3) * (1 + q + 2 * q * q) * np.exp(-q) / k2
                # divide out the two Gaussian windows, exp(-eta k^2/8xi^2) each
                scale = m * np.exp(self.params.eta * q)
            else:
                kmax = self.params.k_max
                inside = k2 <= kmax * kmax
                m = 6 * np.pi * (1 - k2 / 3) * (1 + q + 2 * q * q) * np.exp(-q) / k2
                # normalised 1D transforms (1 at k = 0), one per axis, computed
                # once for this axis' grid wave numbers; squared because spreading
                # and interpolation both apply the window
                hat = [self.windows.transform(d, kk) for d, kk in enumerate((kx, ky, kz))]
                deconv = (hat[0] * hat[1] * hat[2]) ** 2
                # modes beyond k_max are dropped: there the transform is small and
                # dividing by it would amplify aliasing; the truncation error of
                # dropping them is est_recip
                scale = np.where(inside, m / np.where(inside, deconv, 1.0), 0.0)
            scale[k2 == 0] = 0.0          # k = 0 excluded: zero mean fluid velocity
        # in the grids' precision: read on every apply
        self.scale = np.ascontiguousarray(scale, dtype=self.dtype)
        self.k_axes = [np.ascontiguousarray(kk.reshape(-1)) for kk in (kx, ky, kz)]

    # -- ghost-plane exchange ----------------------------------------------------
    def _plan_exchange(self, ext_start: int, n_ext: int):
        """Who owns each plane of the extended buffer; what travels to and from each rank.

        Only planes owned by other ranks (the ghost planes, P - 1 or so per
        side) are sent; planes this rank owns are added / copied in place.
        """
        g = (ext_start + np.arange(n_ext)) % self.M[0]
        owner = self.plane_owner[g]
        size = self.mpi.Get_size()
        rank = self.mpi.Get_rank()
        mine = owner == rank
        ghost = np.flatnonzero(~mine)
        order = ghost[np.argsort(owner[ghost], kind="stable")]   # ghost planes grouped by owner
        counts = np.bincount(owner[ghost], minlength=size).astype(np.int64)
        recv_counts = np.array(self.mpi.alltoall([int(c) for c in counts]), dtype=np.int64)
        sdispl = np.concatenate([[0], np.cumsum(counts)[:-1]])
        rdispl = np.concatenate([[0], np.cumsum(recv_counts)[:-1]])
        recv_planes = np.empty(int(recv_counts.sum()), dtype=np.int64)
        self.mpi.Alltoallv([np.ascontiguousarray(g[order]), counts, sdispl, MPI.INT64_T],
                           [recv_planes, recv_counts, rdispl, MPI.INT64_T])
        remote = bool(self.mpi.allreduce(int(ghost.size), op=MPI.SUM) > 0)
        return dict(order=order, counts=counts, sdispl=sdispl, recv_counts=recv_counts,
                    rdispl=rdispl, recv_loc=recv_planes - self.plane_start, remote=remote,
                    self_ext=np.flatnonzero(mine), self_loc=g[mine] - self.plane_start)

    def _fold(self, ext, plan):
        """Sum the extended buffer (n_ext, M1, M2, 3) onto the owned planes (self._real_v).

        Planes this rank owns are added in place (compiled loop); only the
        ghost planes travel, with one Alltoallv.
        """
        R0, R1, R2 = self._real_v
        _zero3(R0, R1, R2)
        _add_planes(ext, plan["self_ext"], plan["self_loc"], R0, R1, R2)
        if plan["remote"]:
            per = 3 * int(self.M[1] * self.M[2])
            sendbuf = np.ascontiguousarray(ext[plan["order"]])
            recvbuf = np.empty((plan["recv_loc"].size, self.M[1], self.M[2], 3), self.dtype)
            dt = self._mpi_real
            self.mpi.Alltoallv([sendbuf, plan["counts"] * per, plan["sdispl"] * per, dt],
                               [recvbuf, plan["recv_counts"] * per, plan["rdispl"] * per, dt])
            _add_planes(recvbuf, np.arange(plan["recv_loc"].size), plan["recv_loc"], R0, R1, R2)

    def _unfold(self, plan, ext):
        """Copy the owned planes of the result and the ghost planes from their owners into ext."""
        R0, R1, R2 = self._real_v
        _copy_planes(R0, R1, R2, plan["self_loc"], ext, plan["self_ext"])
        if plan["remote"]:
            per = 3 * int(self.M[1] * self.M[2])
            n_send = plan["recv_loc"].size
            sendbuf = np.empty((n_send, self.M[1], self.M[2], 3), self.dtype)
            _copy_planes(R0, R1, R2, plan["recv_loc"], sendbuf, np.arange(n_send))
            recvbuf = np.empty((plan["order"].size, self.M[1], self.M[2], 3), self.dtype)
            dt = self._mpi_real
            self.mpi.Alltoallv([sendbuf, plan["recv_counts"] * per, plan["rdispl"] * per, dt],
                               [recvbuf, plan["counts"] * per, plan["sdispl"] * per, dt])
            ext[plan["order"]] = recvbuf

    # -- the operator ---------------------------------------------------------------
    @profiled("FBFarRecipSetUp")
    def set_positions(self, x_local: np.ndarray):
        """Prepare for the owned spheres' positions (n_local, 3) (collective).

        Sorts the spheres by grid location (so spreading walks memory in order:
        at N = 1e5 this is 5-10x faster than random order), computes every
        window start and weight and plans the ghost-plane exchange once per configuration.
        """
        x = np.ascontiguousarray(x_local, dtype=np.float64)
        st = window_starts(x, self.h, self.PP)
        if x.shape[0]:
            self._order = np.argsort(morton_key(st), kind="stable")
            x = np.ascontiguousarray(x[self._order])
            self._st = np.ascontiguousarray(st[self._order])
            self._ext_start = int(st[:, 0].min())
            self._n_ext = int(st[:, 0].max()) + int(self.PP[0]) - self._ext_start
        else:
            self._order = np.zeros(0, np.int64)
            self._st = st
            self._ext_start, self._n_ext = 0, 0
        self._n = x.shape[0]
        # (n, 3, P) weights, 24 doubles a sphere at P = 8, instead of 24 exp and
        # sqrt per sphere in each of spreading and interpolation
        self._W = _window_weights(x, self._st, self.h, self.PP, self.kind, self.shape, self.beta)
        self._plan = self._plan_exchange(self._ext_start, self._n_ext)
        # one extended buffer, reused by spreading and interpolation and kept across
        # configurations (grown when a thicker slab needs it): a fresh 100+ MB array costs
        # its page faults on first use (0.3 s at N = 1e5)
        size = self._n_ext * int(self.M[1] * self.M[2]) * 3
        if self._ext_buf.size < size:
            self._ext_buf = None
            self._ext_buf = np.empty(int(1.1 * size), self.dtype)
            self._ext_buf.fill(0)                 # touched now (np.zeros would defer the faults)
        self._ext = self._ext_buf[:size].reshape(self._n_ext, self.M[1], self.M[2], 3)

    @profiled("FBFarRecipApply")
    def apply(self, f_local: np.ndarray) -> np.ndarray:
        """Reciprocal-space velocities (n_local, 3) of the owned spheres (collective).

        `set_positions` must have been called for the current configuration.
        """
        hook = self._stage_hook
        t = hook("start", 0.0) if hook else 0.0
        f = np.ascontiguousarray(np.asarray(f_local, dtype=np.float64)[self._order])
        n, st, W = self._n, self._st, self._W
        ext = self._ext
        _zero(ext)
        if n:
            _spread(st, W, f, self.M, self.PP, self.wnorm, self._ext_start, ext)
        t = hook("spread", t) if hook else t
        self._fold(ext, self._plan)
        t = hook("fold", t) if hook else t
        self.fft.forward()
        t = hook("fft", t) if hook else t
        H0, H1, H2 = self._spec_v
        _project_scale(H0, H1, H2, self.k_axes[0], self.k_axes[1], self.k_axes[2], self.scale)
        t = hook("scale", t) if hook else t
        self.fft.backward()
        t = hook("ifft", t) if hook else t
        self._unfold(self._plan, ext)
        t = hook("unfold", t) if hook else t
        u_sorted = np.zeros((n, 3))
        if n:
            _gather(st, W, ext, self.M, self.PP, self.wnorm * float(np.prod(self.h)), self._ext_start,
                    u_sorted)
        u = np.empty_like(u_sorted)
        u[self._order] = u_sorted
        if hook:
            hook("gather", t)
        return u

    def destroy(self):
        self.fft.destroy()
        self._real_v = self._spec_v = self._ext = self._ext_buf = self._W = None
