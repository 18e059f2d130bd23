"""Reciprocal-space Ewald sum for a monolayer: every sphere centre in one plane y = y0.

In the thesis's quasi-2D cell every centre stays at y = Ly/2.  Then
exp(i k.(x_a - x_b)) does not depend on k_y and the 3-D reciprocal sum of
`farfield.reciprocal` collapses exactly to a 2-D one over q = (k_x, k_z):

    U_a = (1/V) sum_q exp(i q.(rho_a - rho_b)) G(q) F_b,       rho = (x, z),
    G(q) = sum_{k_y = 2 pi n / Ly} m(k) (I - k k / k^2),        k = (k_x, k_y, k_z) != 0,

with m(k) the RPY reciprocal factor (`farfield.parameters.reciprocal_scalar`).
The xy and yz entries of G are odd in k_y and cancel between +k_y and -k_y,
so the y component decouples: U_y = G_yy * F_y.  G is tabulated once per box
and parameter set; note that q = 0 keeps its k_y != 0 terms (only k = 0 is
excluded), which carry the flow modulated along y.

Evaluated by 2-D spectral Ewald with the 3-D parameter set's x and z axes
(window, grid points M_x, M_z, support, ES beta), so the x-z spreading and
aliasing errors are those of the 3-D path; the y axis has no grid and no
window, its sum is exact up to the same truncation (ES: |k| <= k_max;
Gaussian: the |k_y| the 3-D grid resolves), so the error is at most the 3-D
estimate (the tests check it against the direct Ewald sum):

1. spread: g_c(x_i, z_j) = norm sum_b F_bc psi_x(x_i - x_b) psi_z(z_j - z_b);
2. 2-D real-to-complex FFT of the three components (one batched plan);
3. multiply by S(q) = G(q) / (Ly psi_hat_x(k_x)^2 psi_hat_z(k_z)^2) (the
   window deconvolution; with the normalisation of steps 1, 4, 5 this gives
   exactly the 1/V of the sum);
4. inverse FFT (normalised by 1/(M_x M_z));
5. gather: U_bc = norm h_x h_z sum_ij u_c(x_i, z_j) psi_x psi_z.

Cost per apply: 2-D FFTs of M_x M_z points instead of 3-D of M_x M_y M_z,
and P^2 instead of P^3 window points per sphere (thesis cell at tol 1e-5:
50 x 147 instead of 50 x 4 x 147 and 49 instead of 343 points).

Distribution: the plane's grid is small (thesis cell: 3 x 50 x 147 doubles),
so every rank holds all of it: each rank spreads its own spheres, one
Allreduce sums the partial grids, every rank transforms the whole grid and
interpolates its own spheres.  Memory and traffic per apply are
3 M_x M_z doubles per rank, independent of N; fine up to ~10^7 grid points
(a monolayer of ~10^6 spheres); beyond that the grid would have to be
distributed like the 3-D one.

Units: lengths in a, forces in 6 pi mu a U0, velocities in U0.
"""
from __future__ import annotations

import numba
import numpy as np
from mpi4py import MPI
from mpi4py_fft import fftw

from ..errors import InputError
from .parameters import EwaldParameters, reciprocal_scalar
from .reciprocal import AxisWindows, _axis_points, _window_1d, window_starts
from ..profiling import profiled

#: centres whose y differ by at most this (a) count as one plane.  Ignoring a
#: y offset dy changes the result by O(k_max dy) relative, < 1e-12 here.
PLANE_TOL = 1e-13

_FLAGS = (fftw.FFTW_ESTIMATE,)      # deterministic plans (bit-identical restarts), as farfield.fft


def common_plane(y: np.ndarray, Ly: float) -> float | None:
    """The common y of all centres y (N,) if they lie in one plane (to PLANE_TOL * max(1, Ly)), else None."""
    y = np.asarray(y, dtype=float)
    if y.size == 0:
        return None
    if float(y.max() - y.min()) <= PLANE_TOL * max(1.0, float(Ly)):
        return float(y[0])
    return None


@numba.njit(cache=True, fastmath=True)
def _plane_weights(x, st, h, M, PP, kind, shape, beta, idx0, wt0, idx2, wt2):
    """Window grid indices and weights per sphere on the x and z axes (once per configuration).

    x (n, 3) positions (a; y unused), st (n, 3) window starts; fills
    idx0/wt0 (n, W0) and idx2/wt2 (n, W2), W = max(P, M) (windows longer than
    the periodic axis are folded, `_axis_points`); returns the counts (n, 2).
    The exponentials dominate a spread, so they are evaluated here once and
    not in every apply.
    """
    n = x.shape[0]
    w0 = np.empty(PP[0])
    w2 = np.empty(PP[2])
    cnt = np.empty((n, 2), np.int64)
    for p in range(n):
        _window_1d(x[p, 0], st[p, 0], h[0], PP[0], kind, shape[0], beta, w0)
        _window_1d(x[p, 2], st[p, 2], h[2], PP[2], kind, shape[2], beta, w2)
        cnt[p, 0] = _axis_points(w0, st[p, 0], PP[0], M[0], idx0[p], wt0[p])
        cnt[p, 1] = _axis_points(w2, st[p, 2], PP[2], M[2], idx2[p], wt2[p])
    return cnt


@numba.njit(cache=True, fastmath=True, boundscheck=False)
def _spread_plane(cnt, idx0, wt0, idx2, wt2, f, norm, out, with_y):
    """out[c, i, j] += norm f psi_x(i) psi_z(j) over every sphere's window (summed into).

    cnt, idx*, wt*: from `_plane_weights`; f (n, 3) forces (x, y, z); out (3, Mx, Mz) holds the
    components in the order x, z, y (so that x and z are one contiguous (2, Mx, Mz) block for
    the transforms without y); ``with_y`` False: out[2] is not touched.
    """
    for p in range(cnt.shape[0]):
        f0 = norm * f[p, 0]
        f1 = norm * f[p, 1]
        f2 = norm * f[p, 2]
        for a in range(cnt[p, 0]):
            ia = idx0[p, a]
            wa = wt0[p, a]
            for b in range(cnt[p, 1]):
                ib = idx2[p, b]
                w = wa * wt2[p, b]
                out[0, ia, ib] += w * f0
                out[1, ia, ib] += w * f2
                if with_y:
                    out[2, ia, ib] += w * f1


@numba.njit(cache=True, fastmath=True, boundscheck=False)
def _gather_plane(cnt, idx0, wt0, idx2, wt2, grid, norm, u, with_y):
    """u[p, c] = norm sum over the window of grid psi_x(i) psi_z(j); u (n, 3) in x, y, z, grid
    in the order x, z, y (`_spread_plane`); ``with_y`` False: u[:, 1] = 0."""
    for p in range(cnt.shape[0]):
        u0 = 0.0
        u1 = 0.0
        u2 = 0.0
        for a in range(cnt[p, 0]):
            ia = idx0[p, a]
            s0 = 0.0
            s1 = 0.0
            s2 = 0.0
            for b in range(cnt[p, 1]):
                ib = idx2[p, b]
                w = wt2[p, b]
                s0 += w * grid[0, ia, ib]
                s2 += w * grid[1, ia, ib]
                if with_y:
                    s1 += w * grid[2, ia, ib]
            u0 += wt0[p, a] * s0
            u1 += wt0[p, a] * s1
            u2 += wt0[p, a] * s2
        u[p, 0] = norm * u0
        u[p, 1] = norm * u1
        u[p, 2] = norm * u2


@numba.njit(cache=True, fastmath=True)
def _multiply_plane(H, Sxx, Sxz, Szz, Syy, with_y):
    """H <- S H in place: (x, z) mixed by the symmetric 2 x 2 block of S(q), y scaled alone.

    H (3 or 2, Mx, Mz/2+1) complex spectra of the force components in the order x, z, y;
    S* real (Mx, Mz/2+1); ``with_y`` False: H[2] is not touched (and need not exist).
    """
    n0, n1 = Sxx.shape
    for i in range(n0):
        for j in range(n1):
            hx = H[0, i, j]
            hz = H[1, i, j]
            H[0, i, j] = Sxx[i, j] * hx + Sxz[i, j] * hz
            H[1, i, j] = Sxz[i, j] * hx + Szz[i, j] * hz
            if with_y:
                H[2, i, j] = Syy[i, j] * H[2, i, j]


def plane_multiplier(box_lengths, params: EwaldParameters):
    """G(q) / Ly on the 2-D spectral grid (Mx, Mz//2+1): (Gxx, Gxz, Gzz, Gyy), before deconvolution.

    Sums m(k) (I - kk/k^2) over k_y = 2 pi n / Ly, |n| <= n_y: ES keeps
    |k| <= k_max (as the 3-D path), the Gaussian every k_y of the 3-D grid
    (n_y = M_y // 2, symmetric).  k = 0 is left out.
    """
    L = np.asarray(box_lengths, dtype=float)
    Mx, My, Mz = (int(m) for m in params.grid)
    kx = (2 * np.pi * np.fft.fftfreq(Mx, d=1.0 / Mx) / L[0])[:, None]
    kz = (2 * np.pi * np.arange(Mz // 2 + 1) / L[2])[None, :]
    q2 = kx * kx + kz * kz
    if params.window == "es":
        kmax2 = float(params.k_max) ** 2
        n_y = int(np.floor(params.k_max * L[1] / (2 * np.pi)))
    else:
        kmax2 = np.inf
        n_y = My // 2
    G = [np.zeros(q2.shape) for _ in range(4)]
    for n in range(-n_y, n_y + 1):
        ky = 2 * np.pi * n / L[1]
        k2 = q2 + ky * ky
        keep = (k2 > 0) & (k2 <= kmax2)
        with np.errstate(divide="ignore", invalid="ignore"):
            m = np.where(keep, reciprocal_scalar(np.where(keep, k2, 1.0), params.xi), 0.0)
            inv = np.where(keep, 1.0 / np.where(keep, k2, 1.0), 0.0)
        G[0] += m * (1.0 - kx * kx * inv)
        G[1] -= m * kx * kz * inv
        G[2] += m * (1.0 - kz * kz * inv)
        G[3] += m * (1.0 - ky * ky * inv)
    return tuple(g / L[1] for g in G)


class PlanarReciprocalEwald:
    """Reciprocal Ewald operator for spheres whose centres all lie in one plane y = y0.

    Same interface as `farfield.reciprocal.ReciprocalEwald` (``set_positions``,
    ``apply``, ``destroy``, ``params``), so `FarFieldMobility` and the solvers
    use either.

    Parameters
    ----------
    comm : petsc4py or mpi4py communicator (all ranks of the operator)
    box_lengths : (3,) side lengths (a)
    params : EwaldParameters of the 3-D path (its x and z grid axes, window, support are used)
    y0 : the plane's y (a); `set_positions` refuses centres off it
    """

    planar = True

    @profiled("FBFarRecipSetUp")
    def __init__(self, comm, box_lengths, params: EwaldParameters, y0: float):
        self.mpi = comm.tompi4py() if hasattr(comm, "tompi4py") else comm
        self.L = np.asarray(box_lengths, dtype=float)
        self.params = params
        self.y0 = float(y0)
        self.M = np.array(params.grid, dtype=np.int64)
        self.h = self.L / self.M
        self.PP = np.array(params.support_axes, dtype=np.int64)
        Mx, Mz = int(self.M[0]), int(self.M[2])
        kx = 2 * np.pi * np.fft.fftfreq(Mx, d=1.0 / Mx) / self.L[0]
        kz = 2 * np.pi * np.arange(Mz // 2 + 1) / self.L[2]
        win = AxisWindows(params, self.h, self.PP)
        self.kind, self.beta, self.shape = win.kind, win.beta, win.shape
        # the window normalised to unit integral on the x and z axes only (no window along y)
        self.wnorm = float(win.norm[0] * win.norm[2])
        hat_x = win.transform(0, kx)
        hat_z = win.transform(2, kz)
        deconv = (hat_x[:, None] * hat_z[None, :]) ** 2
        G = plane_multiplier(self.L, params)
        nz = np.any(np.stack(G) != 0.0, axis=0)
        self.S = tuple(np.ascontiguousarray(np.where(nz, g / np.where(nz, deconv, 1.0), 0.0)) for g in G)
        # the grid's components in the order x, z, y: in the thesis's symmetric monolayer the
        # y forces are exactly 0 in every Krylov vector (the mirror y -> 2 y0 - y maps every
        # sphere onto itself, and the short-range blocks keep the decoupling exact:
        # `solver.short_range`), and U_y = G_yy F_y decouples, so an apply with F_y = 0 spreads,
        # transforms and gathers x and z only (plans `_fwd2`, `_bwd2` on the first two
        # components): a third less work
        self._grid = fftw.aligned((3, Mx, Mz), dtype=np.float64)
        self._fwd = fftw.rfftn(self._grid, axes=(1, 2), flags=_FLAGS)
        self._spec = self._fwd.output_array
        # c2r destroys its input: harmless, the spectrum is recomputed by every forward transform
        self._bwd = fftw.irfftn(self._spec, s=(Mx, Mz), axes=(1, 2), flags=_FLAGS,
                                output_array=self._grid)
        self._fwd2 = fftw.rfftn(self._grid[:2], axes=(1, 2), flags=_FLAGS,
                                output_array=self._spec[:2])
        self._bwd2 = fftw.irfftn(self._spec[:2], s=(Mx, Mz), axes=(1, 2), flags=_FLAGS,
                                 output_array=self._grid[:2])
        self._sum = np.empty_like(self._grid) if self.mpi.Get_size() > 1 else None
        self._n = 0

    @profiled("FBFarRecipSetUp")
    def set_positions(self, x_local: np.ndarray):
        """Prepare for the owned spheres' positions (n_local, 3); every y must equal y0."""
        x = np.ascontiguousarray(x_local, dtype=np.float64)
        bad = np.abs(x[:, 1] - self.y0) > PLANE_TOL * max(1.0, self.L[1]) if x.shape[0] else np.zeros(0, bool)
        if bool(self.mpi.allreduce(int(bad.any()), op=MPI.MAX)):
            raise InputError(f"positions[:, 1]: the planar far field needs every centre at y = {self.y0!r} "
                             f"(found y = {x[bad, 1][:3].tolist() if bad.any() else '...'}); "
                             "use the 3-D reciprocal operator for off-plane spheres")
        n = x.shape[0]
        W0 = int(max(self.PP[0], self.M[0]))
        W2 = int(max(self.PP[2], self.M[2]))
        self._idx0 = np.zeros((n, W0), np.int64)
        self._wt0 = np.zeros((n, W0))
        self._idx2 = np.zeros((n, W2), np.int64)
        self._wt2 = np.zeros((n, W2))
        st = np.ascontiguousarray(window_starts(x, self.h, self.PP))
        self._cnt = _plane_weights(x, st, self.h, self.M, self.PP, self.kind, self.shape, self.beta,
                                   self._idx0, self._wt0, self._idx2, self._wt2)
        self._n = n

    @profiled("FBFarPlanarApply")
    def apply(self, f_local: np.ndarray) -> np.ndarray:
        """Reciprocal-space velocities (n_local, 3) for forces (n_local, 3) on the owned spheres (collective)."""
        f = np.ascontiguousarray(f_local, dtype=np.float64)
        # y forces exactly 0: the y grid is 0 and U_y = G_yy * 0 = 0, so x and z only.  On
        # several ranks the decision is taken on the summed grid (the same on every rank, no
        # collective of its own): a y grid that is exactly 0 gives U_y = 0 whatever the forces
        with_y = bool(f.shape[0]) and bool(np.any(f[:, 1]))
        g = self._grid
        if self._sum is not None or with_y:
            g[...] = 0.0
        else:
            g[:2] = 0.0
        if self._n:
            _spread_plane(self._cnt, self._idx0, self._wt0, self._idx2, self._wt2, f, self.wnorm,
                          g, with_y)
        if self._sum is not None:
            self.mpi.Allreduce(g, self._sum, op=MPI.SUM)
            g[...] = self._sum
            with_y = bool(np.any(g[2]))
        (self._fwd if with_y else self._fwd2)()
        _multiply_plane(self._spec, *self.S, with_y)
        (self._bwd if with_y else self._bwd2)(normalize=True)
        u = np.zeros((self._n, 3))
        if self._n:
            _gather_plane(self._cnt, self._idx0, self._wt0, self._idx2, self._wt2, g,
                          self.wnorm * self.h[0] * self.h[2], u, with_y)
        return u

    def destroy(self):
        self._fwd = self._bwd = self._fwd2 = self._bwd2 = None
        self._grid = self._spec = self._sum = None
