"""The matrix-free operators of the terminal-velocity solve, petsc4py MatPython contexts.

`MobilityFormOperator`: the mobility form (physics.md §5), the system of the default
formulation,

    A z = P_m z + M_inf B z,   B = R_lub P_m - P_f,

z holding V in the mobile and F in the fixed spheres' slots (PETSc layout of `ParticleLayout`),
P_m / P_f the masks; with M_inf the accurate far field or the two-level preconditioner's cheap
one.  `ResistanceOperator`: the nested formulation's W -> (M_inf^-1 + R_lub) W (mobile spheres
only), M_inf^-1 by an inner CG.

Each receives what it needs explicitly (`update`: the far field's Mat, R_lub) and owns its work
vectors; the solver facade (`solver.terminal`) creates, updates and destroys them.
"""
from __future__ import annotations

from petsc4py import PETSc

from ..errors import SolverError
from .preconditioners.two_level import reason_name


def python_mat(comm, layout, context):
    """A square MatPython of the layout's size (3 n_local rows here, 3 N global) with
    ``context``, set up."""
    n, nl = 3 * layout.n_global, 3 * layout.n_local
    A = PETSc.Mat().createPython(((nl, n), (nl, n)), context=context, comm=comm)
    A.setUp()
    return A


class MobilityFormOperator:
    """MatPython: z -> P_m z + M (R_lub P_m z - P_f z).

    Parameters
    ----------
    layout : `ParticleLayout` (sizes the work vectors)
    mask_m, mask_f : Vecs, 1 in the rows of mobile / fixed spheres (not owned: the solver
        refills them in place when the sphere order changes)

    `update(minf, rlub)` gives the far field's Mat M and R_lub (None without lubrication) of
    the current configuration (not owned).  Work vectors: w = P_m z, g = P_f z, t = B z.
    """

    def __init__(self, layout, mask_m, mask_f):
        self.mask_m, self.mask_f = mask_m, mask_f
        self.w, self.g, self.t = layout.create_vec(), layout.create_vec(), layout.create_vec()
        self.minf = None
        self.rlub = None

    def update(self, minf, rlub) -> None:
        self.minf, self.rlub = minf, rlub

    def b_mult(self, x, y) -> None:
        """y = B x = (R_lub P_m - P_f) x, the force part of A; leaves w = P_m x, g = P_f x."""
        self.w.pointwiseMult(x, self.mask_m)
        self.g.pointwiseMult(x, self.mask_f)
        if self.rlub is not None:
            self.rlub.mult(self.w, y)
            y.axpy(-1.0, self.g)
        else:
            self.g.copy(y)                       # y = P_f x (petsc4py: x.copy(y) sets y = x)
            y.scale(-1.0)

    def bt_mult(self, x, y) -> None:
        """y = B^T x = (P_m R_lub - P_f) x (R_lub is symmetric); uses the work vector g."""
        self.g.pointwiseMult(x, self.mask_f)
        if self.rlub is not None:
            self.rlub.mult(x, y)
            y.pointwiseMult(y, self.mask_m)
            y.axpy(-1.0, self.g)
        else:
            self.g.copy(y)
            y.scale(-1.0)

    def mult(self, A, z, y) -> None:
        self.b_mult(z, self.t)                   # t = B z; leaves w = P_m z
        self.minf.mult(self.t, y)
        y.axpy(1.0, self.w)

    def destroy(self, A=None) -> None:
        for v in (self.w, self.g, self.t):
            if v is not None:
                v.destroy()
        self.w = self.g = self.t = None


class ResistanceOperator:
    """MatPython of the nested formulation: W -> (M^-1 + R_lub) W (mobile spheres only).

    Parameters
    ----------
    comm : PETSc communicator
    prefix : the inner CG's options prefix (``fb_inner_``)
    rtol, max_it : the inner CG's tolerances (the outer rtol / 10: the inner error enters W)

    `update(minf, rlub)` as `MobilityFormOperator`.  ``iterations`` sums the inner iterations
    since the last `reset_count`.
    """

    def __init__(self, comm, prefix: str, rtol: float, max_it: int):
        inner = PETSc.KSP().create(comm=comm)
        inner.setOptionsPrefix(prefix)
        inner.setType(PETSc.KSP.Type.CG)
        inner.getPC().setType(PETSc.PC.Type.NONE)   # M_inf ~ I + smooth: CG converges fast
        inner.setTolerances(rtol=rtol, max_it=max_it)
        self.ksp = inner
        self.minf = None
        self.rlub = None
        self.iterations = 0

    def update(self, minf, rlub) -> None:
        if minf is not self.minf:                   # the far field's Mat is kept by its updates
            first = self.minf is None
            self.ksp.setOperators(minf)
            if first:
                self.ksp.setFromOptions()
            self.minf = minf
        self.rlub = rlub

    def reset_count(self) -> None:
        self.iterations = 0

    def mult(self, A, w, y) -> None:
        self.ksp.solve(w, y)                        # y = M^-1 w
        r = self.ksp.getConvergedReason()
        if r < 0:
            raise SolverError(f"inner M_inf solve failed: {reason_name(r)}", reason_name(r),
                              self.ksp.getIterationNumber())
        self.iterations += self.ksp.getIterationNumber()
        if self.rlub is not None:
            self.rlub.multAdd(w, y, y)

    def destroy(self, A=None) -> None:
        if self.ksp is not None:
            self.ksp.destroy()
            self.ksp = None
