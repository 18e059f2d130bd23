"""Reciprocal-space part of the periodic RPY mobility, matrix-free by FFT.

    U_a = (1/V) sum_{k != 0} Mrecip(k) exp(i k.(x_a - x_b)) F_b,
    Mrecip(k) = m(k) (I - kk/k^2),  m(k) = 6 pi (1 - k^2/3)(1 + k^2/4xi^2 + k^4/8xi^4) exp(-k^2/4xi^2)/k^2

evaluated by the spectral Ewald method (Lindbo & Tornberg 2010):

1. spread each force onto a uniform grid with the Gaussian
   g(r) = (2 xi^2/(pi eta))^{3/2} exp(-2 xi^2 r^2/eta), truncated to P points
   per axis (its Fourier transform is exp(-eta k^2 / 8 xi^2));
2. FFT (FFTW through mpi4py-fft, grid distributed in slabs along x);
3. multiply by m(k) exp(+eta k^2 / 4 xi^2) (the two windows' transforms are
   divided out: "deconvolution") and project with (I - kk/k^2); drop k = 0;
4. inverse FFT;
5. interpolate back to the spheres with the same Gaussian (quadrature h^3 sum).

Steps 1 and 5 touch grid planes owned by neighbouring ranks; they are done on
an extended local buffer whose extra planes are summed onto (spreading) or
copied from (interpolation) their owners with one Alltoallv each, so any slab
thickness and any number of ranks work.  Parameters (grid per axis, P, eta)
come from `ewald_parameters.choose_parameters`.

Units: lengths in a, forces in 6 pi mu a U0, velocities in U0.
"""
from __future__ import annotations

import numba
import numpy as np
from mpi4py import MPI
from mpi4py_fft import PFFT, newDistArray

from .ewald_parameters import EwaldParameters


def window_starts(x: np.ndarray, h: np.ndarray, PP: np.ndarray) -> np.ndarray:
    """First (unwrapped) grid index of each sphere's window per axis, (n, 3) int64.

    Computed once in NumPy and passed to both kernels, so spreading, gathering
    and the extent of the ghost buffer agree to the last bit.
    """
    return np.ceil(x / h - 0.5 * PP).astype(np.int64)


@numba.njit(cache=True)
def _window_1d(x, s, h, P, alpha):
    """The P Gaussian weights along one axis for a window starting at index s."""
    w = np.empty(P)
    for q in range(P):
        d = (s + q) * h - x
        w[q] = np.exp(-alpha * d * d)
    return w


@numba.njit(cache=True, fastmath=True, boundscheck=False)
def _spread(x, st, f, h, M, PP, alpha, norm, ext_start, out):
    """out[i0 - ext_start, i1 mod M1, i2 mod M2, c] += norm f_c g0 g1 g2 for every sphere."""
    n = x.shape[0]
    M1 = M[1]
    M2 = M[2]
    P0 = PP[0]
    P1 = PP[1]
    P2 = PP[2]
    i1 = np.empty(P1, np.int64)
    i2 = np.empty(P2, np.int64)
    for p in range(n):
        s0 = st[p, 0]
        s1 = st[p, 1]
        s2 = st[p, 2]
        w0 = _window_1d(x[p, 0], s0, h[0], P0, alpha)
        w1 = _window_1d(x[p, 1], s1, h[1], P1, alpha)
        w2 = _window_1d(x[p, 2], s2, h[2], P2, alpha)
        for q in range(P1):
            i1[q] = (s1 + q) % M1
        for q in range(P2):
            i2[q] = (s2 + q) % M2
        f0 = norm * f[p, 0]
        f1 = norm * f[p, 1]
        f2 = norm * f[p, 2]
        for a in range(P0):
            ia = s0 + a - ext_start
            for b in range(P1):
                wab = w0[a] * w1[b]
                jb = i1[b]
                row = out[ia, jb]
                for c in range(P2):
                    w = wab * w2[c]
                    kc = i2[c]
                    row[kc, 0] += f0 * w
                    row[kc, 1] += f1 * w
                    row[kc, 2] += f2 * w


@numba.njit(cache=True, fastmath=True, boundscheck=False)
def _gather(x, st, grid, h, M, PP, alpha, norm, ext_start, u):
    """u[p, c] = norm * sum over the window of grid[..., c] g0 g1 g2."""
    n = x.shape[0]
    M1 = M[1]
    M2 = M[2]
    P0 = PP[0]
    P1 = PP[1]
    P2 = PP[2]
    i1 = np.empty(P1, np.int64)
    i2 = np.empty(P2, np.int64)
    for p in range(n):
        s0 = st[p, 0]
        s1 = st[p, 1]
        s2 = st[p, 2]
        w0 = _window_1d(x[p, 0], s0, h[0], P0, alpha)
        w1 = _window_1d(x[p, 1], s1, h[1], P1, alpha)
        w2 = _window_1d(x[p, 2], s2, h[2], P2, alpha)
        for q in range(P1):
            i1[q] = (s1 + q) % M1
        for q in range(P2):
            i2[q] = (s2 + q) % M2
        u0 = 0.0
        u1 = 0.0
        u2 = 0.0
        for a in range(P0):
            ia = s0 + a - ext_start
            for b in range(P1):
                wab = w0[a] * w1[b]
                jb = i1[b]
                row = grid[ia, jb]
                for c in range(P2):
                    w = wab * w2[c]
                    kc = i2[c]
                    u0 += row[kc, 0] * w
                    u1 += row[kc, 1] * w
                    u2 += row[kc, 2] * w
        u[p, 0] = norm * u0
        u[p, 1] = norm * u1
        u[p, 2] = norm * u2


class ReciprocalEwald:
    """Matrix-free reciprocal Ewald operator on a slab-distributed FFT grid.

    Parameters
    ----------
    comm : petsc4py Comm or mpi4py Comm (all ranks of the operator)
    box_lengths : (3,) side lengths (a)
    params : EwaldParameters (uses xi, grid, support, eta)

    Call `apply(x_local, f_local)` collectively: positions (n_local, 3) and
    forces (n_local, 3) of the spheres this rank owns, returns their
    reciprocal-space velocities (n_local, 3).  Free the FFT plans with
    `destroy()`.
    """

    def __init__(self, comm, box_lengths, params: EwaldParameters):
        self.mpi = comm.tompi4py() if hasattr(comm, "tompi4py") else comm
        self.L = np.asarray(box_lengths, dtype=float)
        self.params = params
        self.M = np.array(params.grid, dtype=np.int64)
        self.h = self.L / self.M
        self.P = int(params.support)
        self.PP = np.array(params.support_axes, dtype=np.int64)
        xi, eta = params.xi, params.eta
        self.alpha = 2.0 * xi * xi / eta
        self.gnorm = (2.0 * xi * xi / (np.pi * eta)) ** 1.5
        self.fft = PFFT(self.mpi, tuple(int(m) for m in self.M), axes=(0, 1, 2), dtype=np.float64,
                        grid=(-1, 1, 1), backend="fftw")
        rs = self.fft.local_slice(False)
        self.plane_start, self.plane_end = rs[0].start, rs[0].stop
        # who owns each x-plane of the real-space grid
        ranges = self.mpi.allgather((self.plane_start, self.plane_end))
        self.plane_owner = np.empty(self.M[0], dtype=np.int64)
        for r, (a, b) in enumerate(ranges):
            self.plane_owner[a:b] = r
        self._real = [newDistArray(self.fft, False) for _ in range(3)]
        self._spec = [newDistArray(self.fft, True) for _ in range(3)]
        # plain ndarray views for indexing (DistArray indexing is restricted)
        self._real_v = [np.asarray(a) for a in self._real]
        self._spec_v = [np.asarray(a) for a in self._spec]
        self._build_multiplier()

    def _build_multiplier(self):
        xi, eta = self.params.xi, self.params.eta
        ks = self.fft.local_slice(True)
        kx = 2 * np.pi * np.fft.fftfreq(self.M[0], d=1.0 / self.M[0]) / self.L[0]
        ky = 2 * np.pi * np.fft.fftfreq(self.M[1], d=1.0 / self.M[1]) / self.L[1]
        kz = 2 * np.pi * np.arange(self.M[2] // 2 + 1) / self.L[2]
        kx = kx[ks[0]][:, None, None]
        ky = ky[ks[1]][None, :, None]
        kz = kz[ks[2]][None, None, :]
        k2 = kx * kx + ky * ky + kz * kz
        with np.errstate(divide="ignore", invalid="ignore"):
            q = k2 / (4 * xi * xi)
            m = 6 * np.pi * (1 - k2 / 3) * (1 + q + 2 * q * q) * np.exp(-q) / k2
            # divide out the two Gaussian windows, exp(-eta k^2/8xi^2) each
            scale = m * np.exp(eta * q)
            scale[k2 == 0] = 0.0          # k = 0 excluded: zero mean fluid velocity
            inv_k = np.where(k2 > 0, 1.0 / np.sqrt(k2), 0.0)
        self.scale = np.ascontiguousarray(scale)
        self.khat = [np.ascontiguousarray(np.broadcast_to(kk * inv_k, k2.shape)) for kk in (kx, ky, kz)]

    # -- ghost-plane exchange ----------------------------------------------------
    def _plan_exchange(self, ext_start: int, n_ext: int):
        """For each extended plane, its wrapped index and owner; send lists per rank."""
        g = (ext_start + np.arange(n_ext)) % self.M[0]
        owner = self.plane_owner[g]
        size = self.mpi.Get_size()
        order = np.argsort(owner, kind="stable")
        counts = np.bincount(owner, minlength=size)
        send_planes = g[order]                       # wrapped plane ids, grouped by owner
        recv_counts = np.array(self.mpi.alltoall(list(counts)), dtype=np.int64)
        rdispl = np.concatenate([[0], np.cumsum(recv_counts)[:-1]])
        sdispl = np.concatenate([[0], np.cumsum(counts)[:-1]])
        recv_planes = np.empty(int(recv_counts.sum()), dtype=np.int64)
        self.mpi.Alltoallv([send_planes, counts, sdispl, MPI.INT64_T],
                           [recv_planes, recv_counts, rdispl, MPI.INT64_T])
        return dict(order=order, counts=counts, sdispl=sdispl, recv_counts=recv_counts,
                    rdispl=rdispl, recv_planes=recv_planes)

    def _fold(self, ext, plan):
        """Sum the extended buffer (n_ext, M1, M2, 3) onto the owned planes (self._real)."""
        per = 3 * int(self.M[1] * self.M[2])
        sendbuf = np.ascontiguousarray(ext[plan["order"]])
        recvbuf = np.empty((plan["recv_planes"].size, self.M[1], self.M[2], 3))
        self.mpi.Alltoallv([sendbuf, plan["counts"] * per, plan["sdispl"] * per, MPI.DOUBLE],
                           [recvbuf, plan["recv_counts"] * per, plan["rdispl"] * per, MPI.DOUBLE])
        loc = plan["recv_planes"] - self.plane_start
        acc = np.zeros((self.plane_end - self.plane_start, self.M[1], self.M[2], 3))
        # a loop over grid planes (tens), not particles: the same plane can
        # arrive several times when windows wrap around a thin slab
        for q in range(loc.size):
            acc[loc[q]] += recvbuf[q]
        for c in range(3):
            self._real_v[c][...] = acc[..., c]

    def _unfold(self, plan, n_ext):
        """Copy owned planes of the result back into an extended buffer (n_ext, M1, M2, 3)."""
        per = 3 * int(self.M[1] * self.M[2])
        loc = plan["recv_planes"] - self.plane_start
        own = np.stack(self._real_v, axis=-1)
        sendbuf = np.ascontiguousarray(own[loc])
        recvbuf = np.empty((n_ext, self.M[1], self.M[2], 3))
        self.mpi.Alltoallv([sendbuf, plan["recv_counts"] * per, plan["rdispl"] * per, MPI.DOUBLE],
                           [recvbuf, plan["counts"] * per, plan["sdispl"] * per, MPI.DOUBLE])
        ext = np.empty_like(recvbuf)
        ext[plan["order"]] = recvbuf
        return ext

    # -- the operator ---------------------------------------------------------------
    def apply(self, x_local: np.ndarray, f_local: np.ndarray) -> np.ndarray:
        """Reciprocal-space velocities (n_local, 3) of the owned spheres (collective)."""
        x = np.ascontiguousarray(x_local, dtype=np.float64)
        f = np.ascontiguousarray(f_local, dtype=np.float64)
        P = int(self.PP[0])
        st = window_starts(x, self.h, self.PP)
        if x.shape[0]:
            s0 = st[:, 0]
            ext_start = int(s0.min())
            n_ext = int(s0.max()) + P - ext_start
        else:
            ext_start, n_ext = 0, 0
        plan = self._plan_exchange(ext_start, n_ext)
        ext = np.zeros((n_ext, self.M[1], self.M[2], 3))
        if x.shape[0]:
            _spread(x, st, f, self.h, self.M, self.PP, self.alpha, self.gnorm, ext_start, ext)
        self._fold(ext, plan)
        for c in range(3):
            self.fft.forward(self._real[c], self._spec[c], normalize=False)
        # (I - kk) projection and scaling, in place on the spectral arrays
        H0, H1, H2 = self._spec_v
        k0, k1, k2 = self.khat
        kdotH = k0 * H0 + k1 * H1 + k2 * H2
        for Hc, kc in ((H0, k0), (H1, k1), (H2, k2)):
            Hc -= kc * kdotH
            Hc *= self.scale
        for c in range(3):
            self.fft.backward(self._spec[c], self._real[c], normalize=True)
        ext = self._unfold(plan, n_ext)
        u = np.zeros((x.shape[0], 3))
        if x.shape[0]:
            _gather(x, st, ext, self.h, self.M, self.PP, self.alpha, self.gnorm * float(np.prod(self.h)),
                    ext_start, u)
        return u

    def destroy(self):
        self.fft.destroy()
        self._real = self._spec = None
