"""The periodic far-field mobility M_inf as one distributed PETSc operator.

    M_inf = M_real (sparse MATMPISBAIJ, symmetric storage, with the Ewald self term)
          + M_recip (matrix-free spectral Ewald, FFT)

`FarFieldMobility` owns both pieces for one configuration and exposes them as
a PETSc ``Mat`` of type python (MatPython protocol: ``mult(self, A, x, y)``),
usable by any KSP, in the vector layout of a `ParticleLayout` (block size 3).
It also offers `apply_local` on plain arrays and `to_dense` for checks.

Public helpers `mobility_matrix` and `apply_mobility` (re-exported by the
package) take global arrays on every rank and return global results.
"""
from __future__ import annotations

import time

import numpy as np
from petsc4py import PETSc

from ..distribution import ParticleLayout
from ..errors import InputError
from .parameters import EwaldParameters, choose_parameters
from .direct import ewald_mobility_matrix
from .real import assemble_real_operator as assemble_real_space   # spatially ordered SpMV
from .real_pairs import RealSpacePairs
from .reciprocal import ReciprocalEwald
from .reciprocal_planar import PlanarReciprocalEwald, common_plane
from ..geometry import Box, as_box, validate_positions, validate_vectors
from ..profiling import event

#: up to this many spheres `method="auto"` uses the dense direct Ewald sum.
#: Measured (1 rank, phi 0.2, tol 1e-6, one apply including the parameter
#: choice): ewald / fast seconds N=20: 0.052/0.112, N=40: 0.121/0.118,
#: N=80: 0.447/0.135
AUTO_DIRECT_MAX_N = 40

METHODS = ("ewald", "fast", "auto")
PLANAR_CHOICES = ("auto", "off")


def _plane(positions: np.ndarray, box: Box, planar: str) -> float | None:
    """The y of the plane holding every centre, if the planar operator applies, else None."""
    if planar not in PLANAR_CHOICES:
        raise InputError(f"planar = {planar!r}: allowed values are {PLANAR_CHOICES}")
    return common_plane(positions[:, 1], box.L[1]) if planar == "auto" else None


def reciprocal_operator(comm, box: Box, params: EwaldParameters, positions: np.ndarray,
                        planar: str = "auto"):
    """The reciprocal-space operator for these global positions (N, 3) (collective).

    `PlanarReciprocalEwald` (2-D FFTs, exact along y) when every centre lies in one plane
    y = const and ``planar == "auto"``; the 3-D `ReciprocalEwald` otherwise.
    """
    y0 = _plane(positions, box, planar)
    if y0 is not None:
        return PlanarReciprocalEwald(comm, box.L, params, y0)
    return ReciprocalEwald(comm, box.L, params)


def reciprocal_fits(recip, params: EwaldParameters, positions: np.ndarray, box: Box,
                    planar: str = "auto") -> bool:
    """Whether an existing reciprocal operator serves these positions: same parameters, and
    planar exactly when `reciprocal_operator` would choose planar (same plane)."""
    if recip is None or recip.params != params:
        return False
    y0 = _plane(positions, box, planar)
    if getattr(recip, "planar", False):
        return y0 is not None and common_plane(np.array([y0, recip.y0]), box.L[1]) is not None
    return y0 is None


class _MobilityShell:
    """MatPython context: y = (M_real + M_recip) x."""

    def __init__(self, op: "FarFieldMobility"):
        self.op = op

    def mult(self, A, x, y):
        op = self.op
        with event("FBFarRealMult"):
            op.m_real.mult(x, y)
        u = op.recip.apply(x.getArray(readonly=True).reshape(-1, 3))
        with y as ya:
            ya += u.reshape(-1)
        op.n_applies += 1

    def multTranspose(self, A, x, y):   # symmetric
        self.mult(A, x, y)


class FarFieldMobility:
    """M_inf for one configuration, distributed over ``layout``.

    Parameters
    ----------
    layout : ParticleLayout
    positions : (N, 3) float64 global centres (a), validated
    box : Box
    params : EwaldParameters
    prefix : PETSc options prefix of the operator
    pairs : optional owned-row `image_pairs` result with cut-off >= params.real_cutoff
    m_real : optional M_real of these positions and parameters, assembled by the caller
        (`short_range.assemble_short_range`); this object takes it over (destroys it)
    recip : optional reciprocal operator of an earlier configuration (FFT plans), used if it
        fits (`reciprocal_fits`), else a new one is made (and owned by this object)
    planar : "auto" (a monolayer y = const uses `PlanarReciprocalEwald`) or "off" (always
        3-D); the PETSc option ``-<prefix>planar 0|1`` overrides it

    Attributes
    ----------
    mat : PETSc Mat (python) of global size 3N x 3N, block size 3
    m_real : PETSc Mat, real-space part with the self term (`farfield.real.assemble_real_operator`)
    recip : ReciprocalEwald
    setup_time : float, seconds spent assembling (real space) and planning FFTs
    """

    def __init__(self, layout: ParticleLayout, positions: np.ndarray, box: Box,
                 params: EwaldParameters, prefix: str = "fb_minf_", recip: ReciprocalEwald | None = None,
                 pairs=None, planar: str = "auto", m_real=None):
        t0 = time.perf_counter()
        self.layout = layout
        self.box = box
        self.params = params
        self.comm = layout.comm
        self.x_local = layout.local_from_global(positions)
        self.m_real = m_real if m_real is not None else assemble_real_space(
            layout, positions, box, params, prefix=prefix + "real_", pairs=pairs)
        opt = PETSc.Options(prefix)
        if opt.hasName("planar"):
            planar = "auto" if opt.getBool("planar") else "off"
        self.planar = planar
        if not reciprocal_fits(recip, params, positions, box, planar):
            recip = None
        self._own_recip = recip is None
        self.recip = recip if recip is not None else reciprocal_operator(layout.comm, box, params,
                                                                          positions, planar)
        self.recip.set_positions(self.x_local)
        self.n_applies = 0
        n = 3 * layout.n_global
        nl = 3 * layout.n_local
        self.mat = PETSc.Mat().createPython(((nl, n), (nl, n)), context=_MobilityShell(self),
                                            comm=layout.comm)
        self.mat.setBlockSize(3)
        self.mat.setOptionsPrefix(prefix)
        self.mat.setUp()
        self.setup_time = time.perf_counter() - t0

    def update_positions(self, positions: np.ndarray, pairs=None, m_real=None):
        """Re-assemble for new positions (N, 3) with the same layout and parameters: the
        real-space matrix anew, the reciprocal operator's spreading moved (its FFT plans and
        k-space multiplier kept); ``mat`` stays the same object.  ``pairs``, ``m_real`` as in
        the constructor."""
        self.m_real.destroy()
        self.x_local = self.layout.local_from_global(positions)
        if not reciprocal_fits(self.recip, self.params, positions, self.box, self.planar):
            # e.g. spheres that started in one plane (the planar operator) and left it
            if self._own_recip:
                self.recip.destroy()
            self.recip = reciprocal_operator(self.layout.comm, self.box, self.params, positions,
                                             self.planar)
            self._own_recip = True
        self.recip.set_positions(self.x_local)
        self.m_real = m_real if m_real is not None else assemble_real_space(
            self.layout, positions, self.box, self.params,
            prefix=(self.mat.getOptionsPrefix() or "") + "real_", pairs=pairs)

    def apply_local(self, f_local: np.ndarray) -> np.ndarray:
        """Velocities (n_local, 3) for forces (n_local, 3) on the owned spheres (collective)."""
        x = self.layout.create_vec()
        y = self.layout.create_vec()
        x.getArray()[:] = np.asarray(f_local, dtype=float).reshape(-1)
        self.mat.mult(x, y)
        out = y.getArray(readonly=True).reshape(-1, 3).copy()
        x.destroy()
        y.destroy()
        return out

    def apply_global(self, forces: np.ndarray) -> np.ndarray:
        """Global (N, 3) velocities for global (N, 3) forces, on every rank (collective)."""
        u = self.apply_local(self.layout.local_from_global(forces))
        return self.layout.global_from_local(u)

    def to_dense(self) -> np.ndarray:
        """Dense (3N, 3N) matrix in global sphere order by 3N applies (small N only)."""
        N = self.layout.n_global
        M = np.empty((3 * N, 3 * N))
        for col in range(3 * N):
            f = np.zeros((N, 3))
            f[col // 3, col % 3] = 1.0
            M[:, col] = self.apply_global(f).reshape(-1)
        return M

    @property
    def real_storage(self) -> str:
        """How M_real is held: "pairs" (`farfield.real_pairs`), "matrix" (assembled BAIJ/SBAIJ)."""
        m = self.m_real
        if m.getType() == "python" and isinstance(m.getPythonContext(), RealSpacePairs):
            return "pairs"
        return "matrix"

    def release_recip(self) -> ReciprocalEwald:
        """Hand the reciprocal operator (FFT plans) to the caller, who destroys it; `destroy`
        then leaves it alone."""
        self._own_recip = False
        return self.recip

    def destroy(self):
        self.mat.destroy()
        self.m_real.destroy()
        if self._own_recip:
            self.recip.destroy()


# -----------------------------------------------------------------------------
# public functions
# -----------------------------------------------------------------------------

def _check_method(method: str):
    if method not in METHODS:
        raise InputError(f"method = {method!r}: allowed values are {METHODS}")


def _resolve_comm(comm):
    if comm is None:
        return PETSc.COMM_WORLD
    if isinstance(comm, PETSc.Comm):
        return comm
    return PETSc.Comm(comm)


def _check_tol(tol):
    if not (isinstance(tol, (int, float)) and np.isfinite(tol) and 1e-12 <= tol <= 1e-1):
        raise InputError(f"tol = {tol}: must be a number in [1e-12, 1e-1] (relative far-field accuracy)")


def far_field_parameters(positions: np.ndarray, box, tol: float = 1e-6, **overrides) -> EwaldParameters:
    """Parameters the fast path would use for this system (see `choose_parameters`)."""
    b = as_box(box)
    return choose_parameters(b.L, np.asarray(positions).shape[0], tol, **overrides)


def mobility_matrix(positions, box, *, tol: float = 1e-8, method: str = "auto",
                    comm=None) -> np.ndarray:
    """Dense periodic far-field mobility M_inf, (3N, 3N) float64, on every rank.

    Parameters
    ----------
    positions : (N, 3) float64 centres inside the box (a), non-overlapping
    box : scalar (cube side) or (Lx, Ly, Lz) (a), each >= 2
    tol : relative accuracy for ``method="fast"`` (the direct sum is exact to round-off)
    method : "ewald" (direct dense sum), "fast" (sparse real space + FFT,
        applied to unit vectors), or "auto" (direct up to a few thousand spheres)
    """
    _check_method(method)
    _check_tol(tol)
    b = as_box(box)
    x = validate_positions(positions, b)
    if method == "auto":
        method = "ewald" if x.shape[0] <= 2000 else "fast"
    if method == "ewald":
        return ewald_mobility_matrix(x, b)
    comm = _resolve_comm(comm)
    layout = ParticleLayout.from_positions(comm, x, b.L)
    op = FarFieldMobility(layout, x, b, choose_parameters(b.L, x.shape[0], tol))
    try:
        return op.to_dense()
    finally:
        op.destroy()


def apply_mobility(positions, box, forces, *, tol: float = 1e-6, method: str = "auto",
                   comm=None, return_info: bool = False):
    """Far-field velocities U = M_inf . F, global (N, 3) float64 on every rank.

    Parameters
    ----------
    positions : (N, 3) float64 centres (a), inside the box, non-overlapping
    box : scalar or (Lx, Ly, Lz) (a)
    forces : (N, 3) float64 forces (6 pi mu a U0)
    tol : requested relative accuracy, 1e-12..1e-1 (sets every Ewald knob)
    method : "ewald" (dense direct sum, O(N^2)), "fast" (distributed sparse + FFT),
        "auto" (direct below AUTO_DIRECT_MAX_N spheres)
    comm : MPI communicator (mpi4py or petsc4py); default PETSc.COMM_WORLD
    return_info : also return a dict with the method and parameters used

    The work is distributed over ``comm`` for the fast path; inputs must be
    identical on every rank and the result is identical on every rank.
    """
    _check_method(method)
    _check_tol(tol)
    b = as_box(box)
    x = validate_positions(positions, b)
    F = validate_vectors(forces, x.shape[0], "forces")
    if method == "auto":
        method = "ewald" if x.shape[0] <= AUTO_DIRECT_MAX_N else "fast"
    info = {"method": method}
    if method == "ewald":
        U = (ewald_mobility_matrix(x, b) @ F.reshape(-1)).reshape(-1, 3)
    else:
        comm = _resolve_comm(comm)
        layout = ParticleLayout.from_positions(comm, x, b.L)
        params = choose_parameters(b.L, x.shape[0], tol)
        op = FarFieldMobility(layout, x, b, params)
        try:
            U = op.apply_global(F)
        finally:
            op.destroy()
        info["parameters"] = params.to_dict()
    return (U, info) if return_info else U
