"""The dense direct solve of R (V - u_inf) = F: the test oracle and the recovery ladder's last
rung.

Dense Ewald M_inf (`farfield.direct.ewald_mobility_matrix`), dense R_lub
(`nearfield.lubrication.dense_lubrication`), R = M_inf^-1 + R_lub, Cholesky of R_mm.  O(N^2)
memory and O(N^3) time (26 s at N = 266 on this machine, dominated by the dense Ewald sums):
small systems only.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg as sla

from ..errors import SolverError
from ..farfield.direct import ewald_mobility_matrix
from ..geometry import Box
from ..nearfield.lubrication import DEFAULT_LUB_CUTOFF, dense_lubrication


def dense_terminal_velocity(positions, box: Box, forces_mobile, fixed, u_inf, *, lubrication=True,
                            hydrodynamics="full", lub_cutoff=DEFAULT_LUB_CUTOFF,
                            return_residual=False):
    """Dense direct solve (the oracle): R = M^-1 + R_lub, Cholesky of R_mm.

    positions : (N, 3) float64 centres (a); box : Box; forces_mobile : (N_m, 3) (6 pi mu a U0);
    fixed : (N,) bool or None; u_inf : (3,) (U0).  Returns (V_m (N_m, 3), F_f (N_f, 3)), and
    with ``return_residual`` also the relative residual ||R_mm V_m - rhs|| / ||rhs|| of the
    Cholesky solve (round-off x condition).  SolverError ("CHOLESKY_FAILED") if R_mm is not
    positive definite to round-off.
    """
    N = positions.shape[0]
    fixed = np.zeros(N, bool) if fixed is None else np.asarray(fixed, bool)
    u = np.asarray(u_inf, float)
    if hydrodynamics == "stokes_drag":
        R = np.eye(3 * N)
    else:
        M = ewald_mobility_matrix(positions, box)
        R = np.linalg.inv(M)
        R = 0.5 * (R + R.T)
        if lubrication and hydrodynamics == "full":
            R += dense_lubrication(positions, box, lub_cutoff, fixed)
    R = 0.5 * (R + R.T)                      # Cholesky reads one triangle only
    m = np.repeat(~fixed, 3)
    f = np.repeat(fixed, 3)
    RU = R @ np.tile(u, N)                   # lab frame: R V = F + R U, V_f = 0
    rhs = np.asarray(forces_mobile, float).reshape(-1) + RU[m]
    try:
        Vm = sla.cho_solve(sla.cho_factor(R[np.ix_(m, m)]), rhs)
    except np.linalg.LinAlgError as e:
        raise SolverError(f"dense direct solve: R_mm is not positive definite to round-off ({e}); "
                          "gaps this small need method='fast'", "CHOLESKY_FAILED", 0) from e
    Ff = R[np.ix_(f, m)] @ Vm - RU[f]
    if return_residual:
        rel = float(np.linalg.norm(R[np.ix_(m, m)] @ Vm - rhs) / max(np.linalg.norm(rhs), 1e-300))
        return Vm.reshape(-1, 3), Ff.reshape(-1, 3), rel
    return Vm.reshape(-1, 3), Ff.reshape(-1, 3)


def dense_unknowns(comm, positions, box: Box, forces_mobile, fixed, u_inf, *, lubrication,
                   hydrodynamics, lub_cutoff):
    """The dense solve as the fast path's unknown vector (collective): (reason, zg, rel) with
    zg (N, 3) (V at the mobile spheres, F at the fixed ones) or None, and the relative residual
    of R_mm V = rhs.  Computed on rank 0 and broadcast, so every rank holds the same bits;
    reason "DENSE", or the SolverError's reason (inf residual) when Cholesky fails.

    comm : PETSc communicator; fixed : (N,) bool; the rest as `dense_terminal_velocity`.
    """
    mpi = comm.tompi4py()
    out = None
    if mpi.Get_rank() == 0:
        try:
            Vm, Ff, rel = dense_terminal_velocity(
                positions, box, forces_mobile, fixed, u_inf, lubrication=lubrication,
                hydrodynamics=hydrodynamics, lub_cutoff=lub_cutoff, return_residual=True)
            zg = np.zeros((positions.shape[0], 3))
            zg[~fixed] = Vm
            zg[fixed] = Ff
            out = ("DENSE", zg, rel)
        except SolverError as e:
            out = (e.reason or "DENSE_FAILED", None, float("inf"))
    return mpi.bcast(out, root=0)
