"""The near-field preconditioner K^-1 of the mobility form, a petsc4py PC python context.

K is A = P_m + M_inf B with M_inf ~ c I on the lubrication forces and c_f I on the fixed
spheres' forces (B = R_lub P_m - P_f; physics.md §5),

    K = (I + c R_lub) P_m - c_f P_f     (mobility form),    K = I + R_lub    (nested form),

sparse (MATMPIBAIJ), with R_lub cut at PC_LUB_CUTOFF.  Lubrication makes R ~ 1/gap; K carries
exactly those stiff terms, so iteration counts stay flat as gaps close.  K^-1 is applied by a
PETSc PC under the solver's prefix (``-fb_pc_asm_overlap``, ``-fb_sub_pc_type``,
``-fb_sub_pc_factor_levels``, ``-fb_redundant_pc_type`` reach it; ``-fb_pc_type`` replaces the
whole preconditioner): below EXACT_PC_MAX_N spheres K factored whole on every rank
(PCREDUNDANT, LU in a quotient-minimum-degree ordering); else additive Schwarz with overlap 2,
its subdomains factored by ILU(0) (and by LU below EXACT_PC_MAX_N spheres when the user asks for
subdomains with ``-fb_sub_pc_type``; always ILU(0) inside the two-level
solve and under the long-wave correction).

The solver facade (`solver.terminal`) assembles K (`assemble_near_field_matrix`) once per
configuration, owns and destroys it, and hands it to each `NearFieldPreconditioner` with
`update`.  Why the constants have their values: docs/solver_benchmarks.md, the section named at
each.
"""
from __future__ import annotations

import numpy as np
from petsc4py import PETSc

from ...errors import InputError
from ...profiling import profiled
from ..options import option_defaults

#: c of K: M_inf's relative mobility of a near-contact pair in a crowd, less than the self
#: mobility 1 (c = 1 needed up to 2.8x the iterations, growing with N; docs/solver_benchmarks.md
#: §6a)
PC_MOBILITY_SCALE = 0.05
#: c_f of K: with many fixed spheres a small c alone slows GMRES; a smaller c_f restores it
#: (docs/solver_benchmarks.md §6a)
PC_FIXED_SCALE = 0.2
#: R_lub in K only for pairs closer than this (centre distance, a; capped at lub_cutoff): the far
#: tail (~s^-4) leaves the iterations unchanged but fills the factorisation
#: (docs/solver_benchmarks.md §12)
PC_LUB_CUTOFF = 4.0
#: below this many spheres K's subdomains are factored exactly (LU): at gaps of 1e-10 a, ILU(0)
#: of K turns indefinite and GMRES breaks down (tests/data/breakdown_thesis_cell.npz;
#: docs/solver_benchmarks.md §10b); on several ranks K is factored
#: whole on every rank instead (`k_whole_on_every_rank`)
EXACT_PC_MAX_N = 1000
#: ASM overlap (in K's graph): the slab partition cuts near-contact clusters; block Jacobi needed
#: 101 iterations on 2 ranks in the thesis cell, overlap 2 49 (1 rank: 46)
ASM_OVERLAP = 2


def k_whole_on_every_rank(n_global: int) -> bool:
    """Whether K is factored whole on every rank (PCREDUNDANT, LU) instead of by ASM subdomains:
    below EXACT_PC_MAX_N spheres.  Why, on several ranks: ASM's subdomains (overlap 2 in K's
    graph) cut the stiff near-contact clusters at the slab boundary once K holds R_lub only to
    PC_LUB_CUTOFF; the stored breakdown states (tests/test_solver_recovery.py) then broke down
    on 2 ranks (400 iterations; 57-60 with the whole K).  On one rank ASM's one subdomain is K
    itself: the same LU without ASM's index sets and sub-matrix copy (thesis cell: K's set-up
    and factorisation 1.02 -> 0.89 ms, docs/solver_benchmarks.md §24)."""
    return n_global < EXACT_PC_MAX_N


#: fill-reducing ordering of K's whole LU (``-<prefix>redundant_pc_factor_mat_ordering_type``
#: changes it): quotient minimum degree leaves 30 % less fill than PETSc's nested-dissection
#: default in the thesis cell (38.2k against 54.5k block entries' worth of nonzeros) and halves
#: the numeric factorisation (0.77 -> 0.35 ms; docs/solver_benchmarks.md §24)
WHOLE_K_ORDERING = "qmd"


def near_field_scales(prefix: str, formulation: str) -> tuple[float, float]:
    """(c, c_f) of K: PC_MOBILITY_SCALE, PC_FIXED_SCALE, or ``-<prefix>pc_mobility_scale`` /
    ``-<prefix>pc_fixed_scale``; (1, 1) for the nested form (K = I + R_lub)."""
    if formulation != "mobility":
        return 1.0, 1.0
    opts = PETSc.Options(prefix)
    c_m = opts.getReal("pc_mobility_scale", PC_MOBILITY_SCALE)
    c_f = opts.getReal("pc_fixed_scale", PC_FIXED_SCALE)
    if not (np.isfinite(c_m) and c_m > 0 and np.isfinite(c_f) and c_f > 0):
        raise InputError(f"-{prefix}pc_mobility_scale = {c_m}, -{prefix}pc_fixed_scale = "
                         f"{c_f}: both must be > 0")
    return c_m, c_f


@profiled("FBNearPCSetUp")
def assemble_near_field_matrix(layout, rlub, mask_m, mask_f, scales, formulation):
    """K = (I + c R_lub) P_m - c_f P_f (mobility form) or I + R_lub (nested), a new Mat.

    layout : `ParticleLayout`; rlub : K's R_lub (MATMPIBAIJ, not changed) or None (no
    lubrication: K = P_m - c_f P_f); mask_m, mask_f : Vecs, 1 in the rows of mobile / fixed
    spheres; scales : (c, c_f) (`near_field_scales`).  The caller owns (destroys) the result.
    """
    c_m, c_f = scales
    if rlub is not None:
        K = rlub.copy()
        K.scale(c_m)
    else:
        from ...block_sparse import assemble_block_matrix
        e = np.zeros(0)
        K = assemble_block_matrix(layout, np.zeros(0, np.int64), np.zeros(0, np.int64),
                                  np.zeros((0, 3)), e, e, e, e)
    K.shift(1.0)
    if formulation == "mobility":
        K.diagonalScale(None, mask_m)
        d = mask_f.copy()
        d.scale(-c_f)
        K.setDiagonal(d, addv=PETSc.InsertMode.ADD_VALUES)
        d.destroy()
    return K


def pc_text(pc) -> str:
    """A PETSc PC as describe() reports it: its type, ASM with its subdomain PC's type."""
    t = pc.getType()
    if t == PETSc.PC.Type.ASM:
        try:
            subs = pc.getASMSubKSP()
        except PETSc.Error:          # not set up yet
            subs = []
        sub = subs[0].getPC().getType() if subs else "?"
        return f"asm(sub {sub})"
    return str(t)


def describe_pc(pc) -> str:
    """What a PC applies, for describe(): our python contexts say it themselves (their
    ``describe``), PETSc's own PCs by `pc_text`."""
    if pc.getType() == PETSc.PC.Type.PYTHON:
        ctx = pc.getPythonContext()
        if hasattr(ctx, "describe"):
            return ctx.describe()
    return pc_text(pc)


def pc_type(pc) -> str:
    """The PETSc type of the PC that applies the preconditioner: through a
    `NearFieldPreconditioner` context to the PC it wraps."""
    if pc.getType() == PETSc.PC.Type.PYTHON:
        ctx = pc.getPythonContext()
        if isinstance(ctx, NearFieldPreconditioner) and ctx.pc is not None:
            return ctx.pc.getType()
    return pc.getType()


class NearFieldPreconditioner:
    """y = K^-1 x: a PC python context owning the PETSc PC that applies K^-1 (collective).

    Parameters
    ----------
    comm : PETSc communicator (the solver's)
    K : the near-field matrix (`assemble_near_field_matrix`; not owned: see `update`)
    prefix : options prefix of the PC (the solver's ``fb_``, or ``fb_inner_`` inside the
        two-level solve)
    n_global : number of spheres (chooses the PC, see the module docstring)
    exact : factor ASM subdomains exactly below EXACT_PC_MAX_N spheres (and PCREDUNDANT there
        on several ranks); False inside the two-level solve and under the long-wave correction
        (ILU(0) subdomains, as measured there)

    The KSP's own PC is of type python with this context (`attach`), so ``-<prefix>ksp_view``
    prints `view`; the wrapped PC (`pc`) carries the prefix, so ``-<prefix>pc_asm_overlap`` and
    ``-<prefix>sub_*`` reach it.  The LU default for the subdomains is put into PETSc's options
    database only while the PC sets up (the ASM subdomain solvers read their options there) and
    unless the user gave ``-<prefix>sub_pc_type`` or ``-<prefix>sub_pc_factor_levels``; it
    depends on N, so it must not stay for later solvers.
    """

    def __init__(self, comm, K, prefix: str, n_global: int, *, exact: bool = True):
        self.prefix = prefix
        # asking for a subdomain PC (-<prefix>sub_pc_type, -<prefix>sub_pc_factor_levels) asks
        # for ASM's subdomains: then they are kept even where K would be factored whole
        opts = PETSc.Options()
        asks_subdomains = (opts.hasName(prefix + "sub_pc_type")
                           or opts.hasName(prefix + "sub_pc_factor_levels"))
        self.whole = exact and k_whole_on_every_rank(n_global) and not asks_subdomains
        if self.whole:
            self.setup_defaults = {prefix + "redundant_pc_factor_mat_ordering_type":
                                   WHOLE_K_ORDERING}
        elif exact and n_global < EXACT_PC_MAX_N:
            self.setup_defaults = {prefix + "sub_pc_type": "lu"}
        else:
            self.setup_defaults = {}
        pc = PETSc.PC().create(comm=comm)
        pc.setOptionsPrefix(prefix)
        pc.setOperators(K, K)
        if self.whole:
            # K factored whole and exactly on every rank (-<prefix>redundant_pc_type changes it)
            pc.setType(PETSc.PC.Type.REDUNDANT)
        else:
            pc.setType(PETSc.PC.Type.ASM)
            # through the API before setFromOptions: -<prefix>pc_asm_overlap still wins and
            # nothing is left in the global options database
            pc.setASMOverlap(ASM_OVERLAP)
        self.pc = pc

    def attach(self, ksp) -> None:
        """Make this context ``ksp``'s preconditioner (its PC of type python)."""
        outer = ksp.getPC()
        outer.setType(PETSc.PC.Type.PYTHON)
        outer.setPythonContext(self)

    def update(self, K) -> None:
        """The next configuration's K: the PC is reset (PCASM would otherwise keep its first
        overlapping subdomains, i.e. the first step's neighbour graph) and factors K afresh at
        its next set-up.  (Nothing to do once a ``-<prefix>pc_type`` replaced this context.)"""
        if self.pc is None:
            return
        self.pc.reset()
        self.pc.setOperators(K, K)

    # -- the PC python protocol ------------------------------------------------------------

    def setFromOptions(self, pc=None) -> None:
        self.pc.setFromOptions()

    def setUp(self, pc=None) -> None:
        """Set up (factor) the wrapped PC, with the N-dependent defaults for the set-up only."""
        with option_defaults(self.setup_defaults, factor_levels_keeps_ilu=True):
            self.pc.setUp()
            self.pc.setUpOnBlocks()     # the subdomain factorisation now, not in the first apply

    def apply(self, pc, x, y) -> None:
        self.pc.apply(x, y)

    def view(self, pc, viewer) -> None:
        viewer.printfASCII(f"near-field preconditioner K^-1, K = (I + c R_lub) P_m - c_f P_f "
                           f"({'whole on every rank' if self.whole else 'additive Schwarz'}, "
                           f"prefix {self.prefix}):\n")
        self.pc.view(viewer)

    def describe(self) -> str:
        """The PC as set up: "redundant", "asm(sub lu)", "asm(sub ilu)", ... ("?" before)."""
        return "replaced" if self.pc is None else pc_text(self.pc)

    def destroy(self, pc=None) -> None:
        if self.pc is not None:
            self.pc.destroy()
            self.pc = None
