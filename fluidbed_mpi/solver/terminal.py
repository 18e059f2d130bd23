"""The terminal-velocity solve: R (V - u_inf) = F with R = M_inf^-1 + R_lub.

Unknowns, in the lab frame (fixed spheres at rest, V_f = 0), with U the
uniform inflow velocity u_inf on every sphere:

    mobile spheres m:  V_m (given F_m, gravity by default)
    fixed spheres f:   F_f (the force that holds them)

R (V - U) = F gives R V = F + R U.  Fast path: the mobility form
(physics.md §5), multiplied through by M_inf so that M_inf^-1 is never needed:

    A z = P_m z + M_inf (R_lub P_m z - P_f z) = M_inf (F_m + R_lub U) + U =: b

where z holds V_m in the mobile slots and F_f in the fixed slots of one
vector (PETSc layout of `ParticleLayout`), P_m / P_f are the masks.  It is
solved with right-preconditioned GMRES (prefix ``fb_``); the near-field
preconditioner is the sparse matrix that A becomes with M_inf ~ c I in the
lubrication term,

    K = (I + c R_lub) P_m - c_f P_f,   c = 0.05, c_f = 0.2 (-fb_pc_mobility_scale, -fb_pc_fixed_scale),

(c is about the relative mobility M_inf gives near-contact pairs in a crowd;
c = c_f = 1 needed up to 2x the iterations and let them grow with N, see PC_MOBILITY_SCALE)

factored per subdomain (additive Schwarz, overlap 2: exactly (LU) below EXACT_PC_MAX_N spheres, where
on several ranks K is instead factored whole on every rank (PCREDUNDANT),
ILU(0) above; `-fb_pc_type`, `-fb_pc_asm_overlap`, `-fb_sub_pc_type`, `-fb_sub_pc_factor_levels`
change it; see EXACT_PC_MAX_N for why ILU(0) is not enough at gaps of 1e-10).  Lubrication makes R ~ 1/gap; K carries exactly those stiff
terms, so iteration counts stay flat as gaps close.  The alternative nested
formulation (CG on M^-1 + R_lub with an inner CG for M^-1, Sierou & Brady
2001) is `formulation="nested"`; bench/bench_solve.py compares them.

Larger N (``preconditioner="auto"``):

* two-level (from TWO_LEVEL_MIN_N = 1000 spheres; ``preconditioner="two_level"``,
  ``-fb_two_level 0|1``): the outer KSP is flexible GMRES on A; its preconditioner an inner
  GMRES (prefix ``fb_inner_``: ``-fb_inner_ksp_rtol``, ``-fb_inner_ksp_max_it``,
  ``-fb_inner_pc_asm_overlap``, ...) on A_c, A with a rough far field (``inner_far_tol``,
  ``-fb_inner_far_tol``, default 0.5: error ~4e-2), preconditioned by K.  Most Krylov
  iterations then use a far field that costs a fraction of the accurate one; the outer residual
  is that of the accurate A, so the answer's accuracy is unchanged.
* long-wave correction (`solver.long_wave`, ``-fb_pc_long_wave_modes n2``, 0 = off; by
  default on from LONG_WAVE_MIN_N spheres, for K alone and inside the two-level solve): K + Q S
  Q^T B, the longest Fourier modes of M_inf added to K and inverted by Woodbury.  The iterations
  grew with N because K misses M_inf's 1/k^2 growth on long waves (K alone: 51 at N = 1e5
  against 32 at 1e4, with the correction 32; two-level inner iterations 63 -> 38).

Recovery ladder (`TerminalVelocitySolver.solve`, mobility form; ``-fb_recovery 0`` turns it
off): an answer is accepted only if its *true* residual ||b - A z|| (one extra apply of A)
meets the target rtol ||b||.  Otherwise, in order, each rung counted in
``info["recoveries"]`` and logged (warning, rank 0) with the reason:

  "refine"      the same KSP once more from its answer (only when the KSP reported convergence
                but the true residual missed the target: GMRES's recursive residual drifts from
                the true one by ~eps ||A|| ||z||, and R_lub ~ 1/gap makes ||A|| ~ 1e10 at gaps
                of 1e-11, measured: 2.2e-3 true against 2.0e-4 target after 69 iterations,
                whatever the Gram-Schmidt variant; 4-11 more iterations close it)
  "zero_guess"  the same KSP from z = 0 (only when a warm-start guess was used and the KSP failed)
  "exact_pc"    GMRES (prefix ``fb_recovery_``) from the best z so far, restart RECOVERY_RESTART,
                Gram-Schmidt refined where needed, ASM with exact subdomain LU of K (ILU(2)
                above EXACT_RECOVERY_MAX_N spheres)
  "dense"       the dense direct solve (`dense_terminal_velocity`) up to DENSE_RECOVERY_MAX_N
                spheres, accepted if Cholesky succeeds and R_mm V = rhs holds to rtol

If every rung fails, SolverError carries the last KSP reason, the iterations of all attempts
and the true residual.

Dense direct path (small N, test oracle): dense Ewald M_inf, dense R_lub,
R = M^-1 + R_lub, Cholesky of R_mm.
"""
from __future__ import annotations

import logging
import time

import numpy as np
import scipy.linalg as sla
from petsc4py import PETSc

from ..distribution import ParticleLayout
from ..errors import InputError, SolverError
from ..farfield.parameters import MAX_TOL, choose_parameters
from ..farfield.mobility import FarFieldMobility, _check_tol, _resolve_comm
from ..farfield.direct import ewald_mobility_matrix
from ..geometry import Box, as_box, image_pairs, validate_positions, validate_vectors
from ..nearfield.lubrication import DEFAULT_LUB_CUTOFF, assemble_lubrication, dense_lubrication
from .settings import METHODS, PRECONDITIONERS, SolverSettings
from .long_wave import LONG_WAVE_MODES, LongWaveCorrection, lubrication_times_modes
from ..profiling import event, profiled
from .short_range import assemble_short_range

log = logging.getLogger(__name__)

#: `method="auto"` uses the dense direct path up to this many spheres.
#: Measured (1 rank, phi 0.2, tol 1e-6): direct / fast seconds per solve
#: N=2: 0.023/0.004, N=10: 0.044/0.008, N=40: 0.178/0.024, N=80: 0.58/0.045 --
#: the fast path wins at every N, so "auto" always takes it.
AUTO_DIRECT_MAX_N = 0
#: The mobility-form preconditioner is A with M_inf ~ c I in the lubrication term and
#: c_f I on the fixed spheres' forces, K = (I + c R_lub) P_m - c_f P_f.  The stiff modes of A
#: are relative motions of near-contact pairs, on which M_inf acts as the pair's relative
#: mobility (RPY at contact: 0.375 along the line of centres, 0.56 across) and less in a crowd;
#: c = 1 (M ~ I, the self mobility) overstates it.  Measured GMRES iterations at tol 1e-4
#: (-fb_pc_mobility_scale c, -fb_pc_fixed_scale c_f; "-": not measured):
#:   (c, c_f)                        (1,1) (0.3,1) (0.1,1) (0.05,1) (0.03,1) (0.1,0.3) (0.05,0.2) (0.03,0.15)
#:   N=1e3 phi 0.3, 1 rank             45     35      29      -       30       -        -          -
#:   N=1e4 phi 0.3, 1 rank             76      -      37      -       31       -        -          -
#:   N=1e4, 2 ranks                    76      -       -     32        -       -        -          -
#:   N=1e5, 2 ranks                   141      -       -      -        -      61       51         46
#:   thesis cell, colliding (in-run) 35.6     -     21.4    21.1     21.7     22.4     22.7         -
#:   thesis cell, bed at rest          42     -     33.9    30.3      -        -        -          -
#:   min gap 1e-8, N=1e3 (1e-4 tol)    25    18      16      -        -        -        -          -
#:   every 10th sphere fixed, N=150    36    32       -      55       -       28       31         35
#:   every 10th sphere fixed, N=400    35    34       -      58       -       29       32         36
#: (the mobile-only rows do not depend on c_f).  Small c alone slows problems with many fixed
#: spheres (55 vs 36); a smaller c_f restores them.  Smaller c keeps helping as N grows (1e5:
#: 61 / 51 / 46 iterations at c = 0.1 / 0.05 / 0.03).  c = 0.05, c_f = 0.2 is a compromise: never
#: worse than c = 1 here, within 1-3 iterations of the best in the thesis cell and with
#: fixed spheres, and 2.8x fewer iterations than c = 1 at N = 1e5.
PC_MOBILITY_SCALE = 0.05
PC_FIXED_SCALE = 0.2
#: the far field is asked for FAR_TOL_FACTOR * tol, GMRES for a relative residual
#: SOLVER_TOL_FACTOR * tol (both errors are amplified in V by the lubrication stiffness;
#: measured in the comments where they are used)
FAR_TOL_FACTOR = 0.1
SOLVER_TOL_FACTOR = 0.1


def derived_tolerances(tol: float, solver_tol: float | None = None) -> tuple[float, float]:
    """(far-field tolerance, Krylov relative tolerance) that a solve at ``tol`` uses;
    ``solver_tol`` (if > 0) replaces the derived Krylov tolerance."""
    far = max(1e-12, FAR_TOL_FACTOR * float(tol))
    return far, (float(solver_tol) if solver_tol else SOLVER_TOL_FACTOR * float(tol))
#: Two-level preconditioner (PRECONDITIONERS "two_level"): the inner solve uses the far field at
#: INNER_FAR_TOL and stops at INNER_RTOL or INNER_MAX_IT iterations.  Measured (2 ranks, phi 0.3,
#: tol 1e-4, docs/solver_benchmarks.md §7): the inner far field's tolerance hardly changes the
#: counts -- N = 1e4: 5 outer and 38-39 inner iterations for every inner tolerance from 0.003 to
#: 0.5 (actual far-field error 3.7e-2 at 0.5); N = 1e5 (long-wave correction on): 5 (39) at 0.1,
#: 0.3 and 0.5 -- while its cost falls: N = 1e5 solve 26.0 / 19.5 / 19.8 s at 0.1 / 0.3 / 0.5
#: (session 4, the correction's older, dearer apply).  Inner rtol 0.3 / 0.1 / 0.03 gave 8 (37) / 5 (38) /
#: 4 (44) iterations at N = 1e4.
INNER_FAR_TOL = 0.5
INNER_RTOL = 0.1
INNER_MAX_IT = 100
#: "auto" uses the two-level preconditioner from TWO_LEVEL_MIN_N spheres on.  Measured (2 ranks,
#: inner far field 0.5): thesis cell (266 spheres) 54 ms per step two-level, 53 ms with K alone
#: (bench_thesis_step.py); 3-D bed of 2144 spheres 0.41 / 0.52 s per warm-started step
#: two-level / K alone, of 10400 spheres 2.18 / 2.62 s (bench_dynamics.py --parts B); cold
#: solves: N = 1e3 0.21 / 0.28 s, 1e4 1.6 / 3.0 s, 1e5 16.9 / 51 s.
TWO_LEVEL_MIN_N = 1000
#: ... and the long-wave correction (solver.long_wave, n2 = LONG_WAVE_MODES) from
#: LONG_WAVE_MIN_N spheres on, with K alone and in the two-level solve.  Measured (2 ranks, phi 0.3,
#: tol 1e-4, bench/bench_solve.py configuration, session 5 with the correction's apply free of B
#: products): two-level outer (inner) iterations and first-solve seconds, without / with --
#: N = 1e4 5 (39) 0.88-1.10 s / 5 (33) 0.78-1.12 s; N = 3e4 5 (45) 2.92-3.02 s / 5 (38)
#: 3.14-3.66 s (its set-up, 0.8 s, eats the gain); N = 1e5 5 (63) 14.8-15.6 s / 5 (38)
#: 10.9 s (set-up 2.6 s).  K alone at N = 1e5: 51 -> 32 iterations.  With n2 = 1 / 2 (12 / 36
#: modes) at N = 1e5: 5 (49) 14.4 s / 5 (43) 11.7 s.  (Those were n2 = 4; session 6 made n2 = 3
#: the default, see LONG_WAVE_MODES.)
LONG_WAVE_MIN_N = 50000
#: up to this many spheres one neighbour search (to the largest cut-off) serves R_lub and the
#: real-space far fields (full-row MATMPIBAIJ from the shared list); beyond, each operator
#: searches on its own and the far fields are assembled chunk by chunk as symmetric MATMPISBAIJ.
#: Measured at N = 1e5 (phi 0.3, tol 1e-4, 2 ranks, accurate rc 8.3): shared list search 1.8 s
#: + BAIJ assembly 6.1 s, SpMV 0.20 s; own chunked SBAIJ assembly 3.6 s, SpMV 0.10 s.
SHARED_PAIRS_MAX_N = 2000
#: The near-field preconditioner K holds R_lub only for pairs closer than PC_LUB_CUTOFF (centre
#: distance, a; capped at lub_cutoff): K is there for the stiff ~1/gap near-contact terms, and
#: the far tail of R_lub (~s^-4) does not change the iterations but fills K's factorisation.
#: Measured (thesis cell, lub_cutoff 10, colliding bed from random placement, 1 rank, 50 steps,
#: bench_thesis_step.py): GMRES iterations per solve 22.7 with K from every R_lub pair (88k
#: nonzeros, exact-LU fill 260k) and 22.6 / 22.7 / 22.7 / 22.7 with K cut at 2.5 / 3 / 4 / 6;
#: the LU factorisation was 12 ms of the 47 ms step.  4 = DEFAULT_LUB_CUTOFF leaves the
#: large-N figures (lub_cutoff 4) unchanged.
PC_LUB_CUTOFF = 4.0
#: Below this many spheres (and without the two-level preconditioner or the long-wave
#: correction) K's ASM subdomains are factored exactly (LU) instead of by ILU(0).  Why: at the
#: gaps a settled or channelling thesis cell reaches (1e-10 - 1e-8 a, K entries up to 1e8)
#: ILU(0) drops fill of the size of the lubrication stiffness.  Measured on the state that broke
#: down (St = 0.3, u_inf = 0.3, t = 19.8, min gap 1.06e-10; tests/data/breakdown_thesis_cell.npz):
#: eigenvalues of P^-1 K with P = ASM/ILU(0) from 0.013 to 121, 3 of them with negative real
#: part (||P^-1 K - I|| = 1.4e3); ILU(1) 0.27-1.77; ILU(2) 0.99-1.01; LU 1.  GMRES iterations
#: ILU(0) / ILU(1) / ILU(2) / LU: breakdown at 200-600 / 85 / 64 / 63 (1 and 2 ranks alike).
#: On the issue-16 state (St = 1, t = 36.1, min gap 5.6e-8; factored in the layout order of
#: that time) ILU(0) 0.14-3.0, breakdown at 400; LU 60 iterations.  On beds where ILU(0) works
#: LU needs the same iterations (cli-settled bed 71 / 70, settled_thesis_cell 57 / 57) at the same
#: cost per solve (0.08-0.19 s, noise of the shared machine).  Beyond this size the fill of an
#: exact factorisation is not measured here; ILU(0) stays, and the ladder's "exact_pc" covers it.
EXACT_PC_MAX_N = 1000
#: recovery ladder (see the module docstring): the "exact_pc" rung's GMRES restart (vectors are
#: allocated as needed), LU subdomains up to EXACT_RECOVERY_MAX_N spheres (ILU(2) above), and
#: the dense rung up to DENSE_RECOVERY_MAX_N spheres (the thesis cells, 260-276 spheres; the dense
#: Ewald oracle costs 26 s per solve at N = 266 on this machine, ~N^2 beyond: a last resort)
RECOVERY_RESTART = 500
EXACT_RECOVERY_MAX_N = 20000
DENSE_RECOVERY_MAX_N = 300
RECOVERY_RUNGS = ("refine", "zero_guess", "exact_pc", "dense")
#: the "refine" rung is repeated (iterative refinement with the KSP of the attempt before) while
#: a round cuts the best true residual by REFINE_GAIN, at most REFINE_MAX_ROUNDS times a solve
REFINE_GAIN = 0.5
REFINE_MAX_ROUNDS = 4


def _reason_name(reason: int) -> str:
    for k, v in PETSc.KSP.ConvergedReason.__dict__.items():
        if isinstance(v, int) and v == reason and not k.startswith("_"):
            return k
    return str(reason)


class _MobilityFormOperator:
    """MatPython: z -> P_m z + M (R_lub P_m z - P_f z), with M the solver's accurate far field
    or, for the inner solve of the two-level preconditioner, its cheap one (``minf``)."""

    def __init__(self, solver, which="accurate"):
        self.s = solver
        self.which = which                       # "accurate" or "inner" (the cheap far field)

    def mult(self, A, z, y):
        s = self.s
        # looked up at every apply: `TerminalVelocitySolver.update` may replace the far field
        minf = s.far_inner.mat if self.which == "inner" else s.minf
        s._b_mult(z, s.t)                        # t = B z; leaves w = P_m z
        minf.mult(s.t, y)
        y.axpy(1.0, s.w)


class _TwoLevelPreconditioner:
    """PCShell context: y ~ A^-1 x by an inner Krylov solve of the cheap operator A_c.

    A_c is the mobility form with the far field at a loose tolerance (``inner_far_tol``, 0.5 by
    default: error ~4e-2), whose apply costs a fraction of the accurate one; the inner KSP (prefix
    ``fb_inner_``, GMRES with the near-field preconditioner K) stops at a loose relative
    residual.  The outer flexible GMRES then needs only a few applies of the accurate A.
    """

    def __init__(self, solver):
        self.s = solver

    def apply(self, pc, x, y):
        s = self.s
        s.inner.solve(x, y)
        r = s.inner.getConvergedReason()
        # the inner solve is a preconditioner: stopping at max_it is fine, a breakdown is not
        if r < 0 and r != PETSc.KSP.ConvergedReason.DIVERGED_MAX_IT:
            raise SolverError(f"inner solve of the two-level preconditioner failed: {_reason_name(r)} "
                              f"after {s.inner.getIterationNumber()} iterations", _reason_name(r),
                              s.inner.getIterationNumber())
        s.inner_its += s.inner.getIterationNumber()


class _ResistanceOperator:
    """MatPython for the nested formulation: W -> (M^-1 + R_lub) W (mobile problem)."""

    def __init__(self, solver):
        self.s = solver

    def mult(self, A, w, y):
        s = self.s
        s.inner.solve(w, y)                      # y = M^-1 w
        r = s.inner.getConvergedReason()
        if r < 0:
            raise SolverError(f"inner M_inf solve failed: {_reason_name(r)}", _reason_name(r),
                              s.inner.getIterationNumber())
        s.inner_its += s.inner.getIterationNumber()
        if s.rlub is not None:
            s.rlub.multAdd(w, y, y)


class TerminalVelocitySolver:
    """Solve for the terminal velocities of one configuration (collective).

    Parameters
    ----------
    comm : communicator (petsc4py or mpi4py)
    positions : (N, 3) float64, validated centres (a)
    box : Box
    fixed : (N,) bool mask of fixed spheres (None: none)
    settings : `solver.settings.SolverSettings`, every knob (tolerance, cut-offs, formulation,
        preconditioner, long-wave modes, inner tolerance, recovery, PETSc prefix); keyword
        arguments with the names of its fields build one or change the given one.  PETSc
        options under the prefix override at set-up (``-fb_two_level``, ``-fb_inner_far_tol``,
        ``-fb_pc_long_wave_modes``, ``-fb_pc_lub_cutoff``, ``-fb_recovery``, ``-fb_ksp_*``,
        ``-fb_pc_*``, ``-fb_sub_*``); `describe` says what was used
    recip : optional ReciprocalEwald of an earlier solver on the same comm and box (see
        `take_reciprocal`): reused when its parameters equal this solve's, which saves the FFT
        planning and the k-space multiplier (~3 ms a solve in the thesis cell)
    inner_recip : like ``recip``, for the two-level preconditioner's cheap far field
        (`take_inner_reciprocal`)

    A solver is built once and moved to new positions with `update` (what a run does).
    """

    @profiled("FBSolverSetUp")
    def __init__(self, comm, positions, box: Box, fixed=None, settings: SolverSettings | None = None,
                 *, recip=None, inner_recip=None, **changes):
        # one typed, validated object holds every knob (InputError naming the field); keyword
        # arguments (the SolverSettings fields) build it or change a given one
        if settings is None:
            settings = SolverSettings(**changes)
        elif not isinstance(settings, SolverSettings):
            raise InputError(f"settings: expected a SolverSettings, got {type(settings).__name__}")
        elif changes:
            settings = settings.replace(**changes)
        self.settings = settings
        st = settings
        lubrication, hydrodynamics, lub_cutoff = st.lubrication, st.hydrodynamics, st.lub_cutoff
        tol, solver_tol, max_iterations = st.tol, st.solver_tol, st.max_iterations
        formulation, prefix, ewald_overrides = st.formulation, st.prefix, st.ewald_overrides
        preconditioner, inner_far_tol = st.preconditioner, st.inner_far_tol
        long_wave_modes, recovery = st.long_wave_modes, st.recovery
        dense_recovery_max_n, pc_lub_cutoff = st.dense_recovery_max_n, st.pc_lub_cutoff
        t0 = time.perf_counter()
        # what `update` needs to rebuild this solver on a new layout
        self._init_args = ((comm, None, box, fixed), dict(settings=settings))
        self.updates = 0                         # `update` calls
        self.rebuilds = 0                        # ... of which rebuilt the solver on a new layout
        self.comm = _resolve_comm(comm)          # a PETSc Comm (an mpi4py one is wrapped)
        comm = self.comm
        self.box = box
        N = positions.shape[0]
        self.fixed = np.zeros(N, bool) if fixed is None else np.asarray(fixed, bool)
        self.hydrodynamics = hydrodynamics
        self.lubrication = bool(lubrication) and hydrodynamics == "full"
        self.formulation = formulation
        self.ksp_prefix = prefix
        self.pc_scales = (None, None)         # (c, c_f) of the preconditioner, once it is built
        if formulation == "nested" and self.fixed.any():
            raise InputError("formulation = 'nested' supports mobile spheres only (fixed = None); "
                             "use formulation = 'mobility' with fixed spheres")
        self.lub_cutoff = float(lub_cutoff)
        pcc = PC_LUB_CUTOFF if pc_lub_cutoff is None else float(pc_lub_cutoff)
        pcc = PETSc.Options(prefix).getReal("pc_lub_cutoff", pcc)
        if not (np.isfinite(pcc) and pcc > 2.0):
            raise InputError(f"pc_lub_cutoff = {pcc}: must be > 2 (a centre distance in a; "
                             f"the near-field preconditioner's lubrication cut-off)")
        # only the mobility form's K; capped at lub_cutoff (K never has more pairs than R_lub)
        self.pc_lub_cutoff = min(pcc, self.lub_cutoff) if formulation == "mobility" else self.lub_cutoff
        self.tol = float(tol)
        # the velocity error is ~ (condition of the preconditioned operator) x
        # the residual.  Measured error of V / tol against the dense solve (N = 40,
        # phi 0.1-0.5, with and without fixed spheres and inflow, tol 1e-4 and 1e-6)
        # at a residual target of tol/10: <= 0.35; against a tol 1e-8 solve of the
        # thesis cell (random and settled, u_inf 0 and 0.3): <= 0.46.  tol/100 cut
        # that error by only ~2x at 15-40 % more iterations.  Re-measured with the
        # session-3 preconditioner (c = 0.05, c_f = 0.2; tol 1e-4, 1e-6): N = 40 phi
        # 0.1-0.5 and N = 150 clustered, with and without fixed spheres and inflow:
        # <= 0.20; thesis cell, colliding and at rest, u_inf 0 and 0.3, tol 1e-3 and
        # 1e-4: <= 0.67.  With c = 0.1, c_f = 0.3 a far-field share of 0.3 tol instead
        # of 0.1 raised these from 0.15 / 0.60 to 0.48 / 0.71 (and 1 tol to 1.5 tol),
        # so FAR_TOL_FACTOR stays 0.1.
        self.far_tol, self.solver_tol = derived_tolerances(tol, solver_tol)
        self.layout = ParticleLayout.from_positions(comm, positions, box.L)
        lay = self.layout
        self.params = None
        self.minf = None
        self.rlub = None
        self.ksp = None
        self.inner = None
        self.far = None
        self.far_inner = None
        self.op_inner = None
        self.pcmat = None
        self._rlub_pc = None
        self.two_level = False
        self.inner_far_tol = None
        self.inner_params = None
        self.long_wave_modes = 0.0
        self.long_wave = None
        self.near_pcs = []
        self.vecs = []
        self.inner_its = 0
        self._rlub_rows = self._positions = None   # R_lub's block rows, kept for `_bt_modes`
        # recovery ladder: the global positions (every rank holds them) for the dense rung, its
        # own KSP built on first need, and the PETSc option defaults applied at KSP set-up
        self._x_global = positions
        self.max_iterations = int(max_iterations)
        opts = PETSc.Options(prefix)
        self.recovery = opts.getBool("recovery", bool(recovery))
        self.dense_recovery_max_n = int(DENSE_RECOVERY_MAX_N if dense_recovery_max_n is None
                                        else dense_recovery_max_n)
        self._rksp = None
        self._ksp_ready = False
        self._setup_defaults = {}
        if hydrodynamics == "stokes_drag":
            self.setup_time = time.perf_counter() - t0
            return
        # far-field errors are amplified by the lubrication stiffness in V:
        # ask the far field for tol/10 (measured: tests/test_resistance_solve.py)
        self._ewald_overrides = dict(ewald_overrides or {})
        self.params = choose_parameters(box.L, N, self.far_tol, **self._ewald_overrides)
        self._choose_preconditioner(preconditioner, inner_far_tol, long_wave_modes, N, box)
        # masks and work vectors (sized by the layout; kept by `update`)
        self.mask_f = lay.create_vec()
        self.mask_m = lay.create_vec()
        self._fill_masks()
        self.w, self.g, self.t = lay.create_vec(), lay.create_vec(), lay.create_vec()
        self.vecs = [self.mask_f, self.mask_m, self.w, self.g, self.t]
        self._assemble(positions, recip=recip, inner_recip=inner_recip)
        n, nl = 3 * N, 3 * lay.n_local
        if formulation == "mobility":
            self.op = PETSc.Mat().createPython(((nl, n), (nl, n)), context=_MobilityFormOperator(self),
                                               comm=comm)
            self.op.setUp()
            if self.two_level:
                # inner: GMRES on the cheap operator A_c, preconditioned by K (ASM/ILU as below)
                self.op_inner = PETSc.Mat().createPython(
                    ((nl, n), (nl, n)), context=_MobilityFormOperator(self, "inner"), comm=comm)
                self.op_inner.setUp()
                inner = PETSc.KSP().create(comm=comm)
                inner.setOptionsPrefix(prefix + "inner_")
                inner.setType(PETSc.KSP.Type.GMRES)
                inner.setGMRESRestart(200)
                inner.setPCSide(PETSc.PC.Side.RIGHT)
                inner.setOperators(self.op_inner, self.pcmat)
                self._attach_near_field_preconditioner(inner, prefix + "inner_")
                inner.setTolerances(rtol=INNER_RTOL, atol=1e-50, max_it=INNER_MAX_IT)
                inner.setFromOptions()
                self.inner = inner
            ksp = PETSc.KSP().create(comm=comm)
            ksp.setOptionsPrefix(prefix)
            # the two-level preconditioner changes from apply to apply (an inner Krylov
            # solve): flexible GMRES
            ksp.setType(PETSc.KSP.Type.FGMRES if self.two_level else PETSc.KSP.Type.GMRES)
            ksp.setGMRESRestart(200)
            ksp.setPCSide(PETSc.PC.Side.RIGHT)
            if self.two_level:
                pc = ksp.getPC()
                pc.setType(PETSc.PC.Type.PYTHON)
                pc.setPythonContext(_TwoLevelPreconditioner(self))
            else:
                self._attach_near_field_preconditioner(ksp, prefix)
        else:
            self.op = PETSc.Mat().createPython(((nl, n), (nl, n)), context=_ResistanceOperator(self),
                                               comm=comm)
            self.op.setUp()
            inner = PETSc.KSP().create(comm=comm)
            inner.setOptionsPrefix(prefix + "inner_")
            inner.setType(PETSc.KSP.Type.CG)
            inner.getPC().setType(PETSc.PC.Type.NONE)   # M_inf ~ I + smooth: CG converges fast
            inner.setOperators(self.minf)
            inner.setTolerances(rtol=self.solver_tol * 0.1, max_it=max_iterations)
            inner.setFromOptions()
            self.inner = inner
            ksp = PETSc.KSP().create(comm=comm)
            ksp.setOptionsPrefix(prefix)
            ksp.setType(PETSc.KSP.Type.CG)
            ksp.getPC().setType(PETSc.PC.Type.BJACOBI)
        ksp.setOperators(self.op, self.pcmat)
        ksp.setTolerances(rtol=self.solver_tol, atol=1e-50, max_it=int(max_iterations))
        ksp.setFromOptions()
        if (formulation == "nested" and ksp.getPC().getType() == PETSc.PC.Type.ASM
                and not PETSc.Options().hasName(prefix + "pc_asm_overlap")):
            # as before session 4: a -fb_pc_type asm given by hand gets overlap 2 (the code's
            # defaults go through the API, never into the global options database)
            ksp.getPC().setASMOverlap(2)
        self.ksp = ksp
        self.ksp_rtol = ksp.getTolerances()[0]       # -fb_ksp_rtol wins over solver_tol
        self.setup_time = time.perf_counter() - t0

    def _assemble(self, positions, recip=None, inner_recip=None):
        """The position-dependent operators: one pair search, the far field(s) (`FarFieldMobility`,
        new or `update_positions`), R_lub and the near-field preconditioner matrix K.

        Called by the constructor and by `update`; the layout, the masks, the Krylov solvers
        and the FFT plans are not touched.
        """
        lay, box = self.layout, self.box
        N = positions.shape[0]
        self._x_global = positions
        pairs = None
        m_real = [None, None]
        for name in ("rlub", "_rlub_pc", "pcmat"):
            old = getattr(self, name, None)
            if old is not None:
                old.destroy()
            setattr(self, name, None)
        keep_rows = self.long_wave_modes > 0
        if self.lubrication and N <= SHARED_PAIRS_MAX_N:
            # one neighbour search serves all short-ranged operators while the pair list is
            # small, and one compiled pass builds them (`short_range`: each pair from one end,
            # each distinct distance evaluated once); beyond SHARED_PAIRS_MAX_N spheres R_lub
            # gets its own search to lub_cutoff and the real-space far fields their chunked,
            # symmetric (SBAIJ) assembly
            params = [self.params] + ([self.inner_params] if self.two_level else [])
            prefixes = [self.ksp_prefix + "minf_real_", self.ksp_prefix + "inner_minf_real_"]
            ops = assemble_short_range(lay, positions, box, self.lub_cutoff,
                                       pc_lub_cutoff=self.pc_lub_cutoff, fixed=self.fixed,
                                       params=params, lub_prefix=self.ksp_prefix + "rlub_",
                                       real_prefixes=prefixes, return_csr=keep_rows)
            m_real[:len(ops.m_real)] = ops.m_real
            self.rlub, self._rlub_pc = ops.rlub, ops.rlub_pc
            if keep_rows:
                self._rlub_rows, self._positions = ops.rlub_csr, positions
            del ops
        elif self.lubrication:
            pairs = image_pairs(positions, box, self.lub_cutoff, rows=lay.owned)
        # FarFieldMobility uses `recip` only if it fits (same parameters, same planar or 3-D kind)
        if self.far is None:
            self.far = FarFieldMobility(lay, positions, box, self.params, prefix=self.ksp_prefix + "minf_",
                                        recip=recip, m_real=m_real[0])
        else:
            self.far.update_positions(positions, m_real=m_real[0])
        self.minf = self.far.mat
        if self.two_level:
            if self.far_inner is None:
                self.far_inner = FarFieldMobility(lay, positions, box, self.inner_params,
                                                  prefix=self.ksp_prefix + "inner_minf_",
                                                  recip=inner_recip, m_real=m_real[1])
            else:
                self.far_inner.update_positions(positions, m_real=m_real[1])
        if pairs is not None:
            # with the long-wave correction R_lub's block rows are kept until its set-up, which
            # multiplies them with all the modes at once (`_bt_modes`)
            out = assemble_lubrication(lay, positions, box, self.lub_cutoff, self.fixed,
                                       prefix=self.ksp_prefix + "rlub_", pairs=pairs,
                                       return_csr=keep_rows)
            if keep_rows:
                self.rlub, self._rlub_rows = out
                self._positions = positions
            else:
                self.rlub = out
            if self.pc_lub_cutoff < self.lub_cutoff:
                # K's own, shorter-ranged R_lub (PC_LUB_CUTOFF): the stiff near-contact pairs
                # that K is there for, at a fraction of the fill
                self._rlub_pc = assemble_lubrication(lay, positions, box, self.pc_lub_cutoff,
                                                     self.fixed, prefix=None, pairs=pairs)
        del pairs
        self.pcmat = self._near_field_preconditioner_matrix()
        if self._rlub_pc is not None:
            self._rlub_pc.destroy()
            self._rlub_pc = None

    @profiled("FBSolverSetUp")
    def update(self, positions) -> None:
        """Move the spheres to ``positions`` (N, 3), validated, same spheres and fixed set
        (collective): the next `solve` is that of the new configuration.

        Re-assembles what depends on the positions (pair list, real-space far field, the
        reciprocal operator's spreading, R_lub, K) and resets the preconditioners, which set
        up again on the next solve; keeps the layout, the work vectors, the Krylov solvers and
        their options, and the FFT plans.  The answer is that of a new solver at ``positions``
        to the solver tolerance (tests/test_solver_update.py); what it saves per step is
        measured in docs/solver_benchmarks.md ("One solver per run").

        The layout (which rank owns which sphere, in which order) is the one a new solver would
        choose (`ParticleLayout.from_positions`), so that the answer is bit for bit a new
        solver's and a run restarted from a checkpoint continues bit-identically: while every
        rank owns as many spheres as before, the new order is taken over in place (masks
        refilled; vectors and Krylov solvers keep their sizes); when a sphere changes slab (2 or
        more ranks) the solver is rebuilt on the new layout, only the FFT plans kept.
        ``self.updates`` counts the calls, ``self.rebuilds`` those rebuilds.
        """
        x = np.asarray(positions, dtype=np.float64)
        if x.shape != (self.layout.n_global, 3):
            raise InputError(f"positions: expected shape ({self.layout.n_global}, 3), got {x.shape}")
        t0 = time.perf_counter()
        self.updates += 1
        if self.hydrodynamics == "stokes_drag":
            self._x_global = x
            return
        lay = ParticleLayout.from_positions(self.comm, x, self.box.L)
        if not np.array_equal(lay.offsets, self.layout.offsets):
            self._rebuild(x)
            self.setup_time = time.perf_counter() - t0
            return
        self._set_layout(lay)
        self._assemble(x)
        self._rebind_operators()
        self.setup_time = time.perf_counter() - t0

    def _set_layout(self, lay: ParticleLayout) -> None:
        """Take over a layout with the same ownership ranges (sphere order within the ranks may
        differ): the far fields follow it, the masks are refilled in its order."""
        self.layout = lay
        for far in (self.far, self.far_inner):
            if far is not None:
                far.layout = lay
        self._fill_masks()

    def _fill_masks(self) -> None:
        """P_f and P_m as vectors (1 in the rows of fixed / mobile spheres) in the layout's
        order."""
        fm = np.repeat(self.fixed[self.layout.owned], 3).astype(float)
        self.mask_f.getArray()[:] = fm
        self.mask_m.getArray()[:] = 1.0 - fm

    def _rebind_operators(self):
        """After `_assemble`: hand the new K to every KSP and PC that uses it, and reset them so
        that they factor it afresh on the next solve (PCASM keeps its overlapping subdomains
        across a plain operator change, which would freeze the first step's neighbour graph)."""
        for k, op in ((self.ksp, self.op), (self.inner if self.two_level else None, self.op_inner),
                      (self._rksp, self.op)):
            if k is None:
                continue
            k.getPC().reset()
            k.setOperators(op, self.pcmat)
        for near in self.near_pcs:
            near.reset()
            near.setOperators(self.pcmat, self.pcmat)
        if self.long_wave is not None:
            self.long_wave.update_positions(self.far.x_local,
                                            bt_modes=self._bt_modes if self._rlub_rows else None)
        self._ksp_ready = False

    def _rebuild(self, positions):
        """A new solver on a new layout in place of this one (the FFT plans reused)."""
        recip, inner_recip = self.take_reciprocal(), self.take_inner_reciprocal()
        args, kwargs = self._init_args
        updates, rebuilds = self.updates, self.rebuilds
        self.destroy()
        self.__init__(args[0], positions, *args[2:], **dict(kwargs, recip=recip, inner_recip=inner_recip))
        self.adopt_reciprocals(recip, inner_recip)
        self.updates, self.rebuilds = updates, rebuilds + 1

    def adopt_reciprocals(self, *handed) -> None:
        """Take over reciprocal operators handed to this solver (``recip=``, ``inner_recip=``,
        from an earlier solver's `take_reciprocal`): the ones its far fields use are theirs to
        destroy from now on, the others (they did not fit) are destroyed here."""
        users = {id(f.recip): f for f in (self.far, self.far_inner) if f is not None}
        for r in handed:
            if r is None:
                continue
            far = users.get(id(r))
            if far is not None:
                far._own_recip = True
            else:
                r.destroy()

    def _choose_preconditioner(self, preconditioner, inner_far_tol, long_wave_modes, N, box):
        """Near-field K alone, or the two-level preconditioner (sets ``two_level``,
        ``inner_far_tol``, ``inner_params``).  ``-fb_two_level 0|1`` and ``-fb_inner_far_tol``
        override the arguments."""
        if preconditioner not in PRECONDITIONERS:
            raise InputError(f"preconditioner = {preconditioner!r}: allowed {PRECONDITIONERS}")
        opts = PETSc.Options(self.ksp_prefix)
        t = INNER_FAR_TOL if inner_far_tol is None else float(inner_far_tol)
        t = opts.getReal("inner_far_tol", t)
        if not (np.isfinite(t) and 1e-12 <= t <= MAX_TOL):
            raise InputError(f"inner_far_tol = {t}: must be in [1e-12, {MAX_TOL}]")
        # the cheap operator must be cheaper: looser than the accurate one
        useful = (self.formulation == "mobility" and self.lubrication and t > self.far_tol)
        if preconditioner == "auto":
            on = useful and N >= TWO_LEVEL_MIN_N
        else:
            on = preconditioner == "two_level"
        if opts.hasName("two_level"):
            on = opts.getBool("two_level")
        if on and not (self.formulation == "mobility" and self.lubrication):
            raise InputError("preconditioner = 'two_level' needs formulation = 'mobility' and "
                             "lubrication (hydrodynamics 'full')")
        self.two_level = bool(on)
        self.inner_far_tol = t if on else None
        n2 = long_wave_modes
        if n2 is None:
            # on by default from LONG_WAVE_MIN_N spheres, with K alone and in the two-level
            # solve (measured there: see LONG_WAVE_MIN_N)
            n2 = LONG_WAVE_MODES if (N >= LONG_WAVE_MIN_N and self.formulation == "mobility") else 0
        n2 = opts.getReal("pc_long_wave_modes", n2)
        if not (np.isfinite(n2) and n2 >= 0):
            raise InputError(f"long_wave_modes = {n2}: must be >= 0 (0: off)")
        if n2 > 0 and self.formulation != "mobility":
            raise InputError("long_wave_modes > 0 needs formulation = 'mobility'")
        self.long_wave_modes = float(n2)
        # the inner far field is derived from its own tolerance; a precision set by hand
        # applies to it too
        self.inner_params = (choose_parameters(box.L, N, max(t, self.far_tol),
                                               precision=self._ewald_overrides.get("precision"))
                             if on else None)

    def _k_whole_on_every_rank(self) -> bool:
        """Whether K is factored whole on every rank (PCREDUNDANT) instead of by ASM subdomains:
        below EXACT_PC_MAX_N spheres on several ranks (why: `_attach_near_field_preconditioner`)."""
        return self.layout.n_global < EXACT_PC_MAX_N and self.comm.getSize() > 1

    def _attach_near_field_preconditioner(self, ksp, prefix):
        """Give ``ksp`` the near-field preconditioner K^-1 (ASM, options ``prefix``), with the
        long-wave correction (`solver.long_wave`) when ``long_wave_modes`` > 0.

        With the correction the KSP's PC is of type python and K^-1 a separate PC with the same
        prefix, so ``-<prefix>pc_asm_overlap`` and ``-<prefix>sub_pc_factor_levels`` reach it
        either way; ``-<prefix>pc_type`` replaces the whole preconditioner (correction included).
        """
        # additive Schwarz with overlap 2: the slab partition cuts through
        # near-contact clusters; block Jacobi then needs 101 iterations on
        # 2 ranks for the thesis cell, ASM(2) 49 (1 rank: 46).
        # ILU(0) on each subdomain.  ILU(2) (or an exact LU) saves ~25 % of the
        # iterations on one rank (thesis cell: 46 vs 63), but on 2 ranks a
        # settled thesis-cell bed made GMRES break down with it (stagnation at
        # 3e-3 after 400 iterations) while ILU(0) converged (measured); a
        # default only: -fb_sub_pc_factor_levels on the command line wins
        # (set through the API before setFromOptions, so -<prefix>pc_asm_overlap still wins and
        # nothing is left in the global options database for later solvers)
        if self.long_wave_modes <= 0:
            if not self.two_level and self._k_whole_on_every_rank():
                # small systems on several ranks: K factored whole and exactly on every rank
                # (PCREDUNDANT, LU; -<prefix>redundant_pc_type changes it), the preconditioner
                # of one rank.  ASM's subdomains (overlap 2 in K's graph) cut the stiff
                # near-contact clusters at the slab boundary once K holds R_lub only to
                # PC_LUB_CUTOFF: the stored breakdown states (tests/test_solver_recovery.py)
                # then broke down on 2 ranks (400 iterations; 57-60 with the whole K).  With
                # all of R_lub in K (10 a) overlap 2 had reached every sphere of the thesis
                # cell, i.e. the same whole factorisation, by accident
                ksp.getPC().setType(PETSc.PC.Type.REDUNDANT)
                return
            ksp.getPC().setType(PETSc.PC.Type.ASM)
            ksp.getPC().setASMOverlap(2)
            if not self.two_level and self.layout.n_global < EXACT_PC_MAX_N:
                # exact subdomain factorisation (EXACT_PC_MAX_N: ILU(0) of K turns indefinite
                # at gaps ~1e-10); applied at set-up unless -<prefix>sub_pc_type is given
                self._setup_defaults = {prefix + "sub_pc_type": "lu"}
            return
        near = PETSc.PC().create(comm=self.comm)
        near.setOptionsPrefix(prefix)
        near.setOperators(self.pcmat, self.pcmat)
        near.setType(PETSc.PC.Type.ASM)
        near.setASMOverlap(2)
        near.setFromOptions()
        self.near_pcs.append(near)
        self.long_wave = LongWaveCorrection(self.comm, self.far.x_local, self.box.L, near,
                                            self._bt_mult, self.long_wave_modes,
                                            bt_modes=self._bt_modes if self._rlub_rows else None)
        pc = ksp.getPC()
        pc.setType(PETSc.PC.Type.PYTHON)
        pc.setPythonContext(self.long_wave)

    def _b_mult(self, x, y):
        """y = B x = (R_lub P_m - P_f) x, the force part of the mobility form (A = P_m + M B);
        leaves the work vectors w = P_m x and g = P_f x (the operator adds w)."""
        self.w.pointwiseMult(x, self.mask_m)
        self.g.pointwiseMult(x, self.mask_f)
        if self.rlub is not None:
            self.rlub.mult(self.w, y)
            y.axpy(-1.0, self.g)
        else:
            self.g.copy(y)                       # y = P_f x (petsc4py: x.copy(y) sets y = x)
            y.scale(-1.0)

    def _bt_mult(self, x, y):
        """y = B^T x = (P_m R_lub - P_f) x (R_lub is symmetric); uses the work vector g."""
        self.g.pointwiseMult(x, self.mask_f)
        if self.rlub is not None:
            self.rlub.mult(x, y)
            y.pointwiseMult(y, self.mask_m)
            y.axpy(-1.0, self.g)
        else:
            self.g.copy(y)
            y.scale(-1.0)

    def _bt_modes(self, Q):
        """B^T Q = P_m R_lub Q - P_f Q for the long-wave modes Q (3 n_local, n_c), row-major:
        one compiled pass over R_lub's kept block rows for all columns
        (`solver.long_wave.lubrication_times_modes`), then the rows are dropped.
        Measured at N = 1e5, 64 columns, 2 ranks: 0.5-0.7 s against 1.1-1.7 s for 64 products."""
        W = lubrication_times_modes(self._rlub_rows, self._positions, self.layout.perm,
                                    self.box.L, self.long_wave_modes)
        self._rlub_rows = self._positions = None
        fixed_rows = np.repeat(self.fixed[self.layout.owned], 3)
        W[fixed_rows] = -Q[fixed_rows]
        return W

    @profiled("FBNearPCSetUp")
    def _near_field_preconditioner_matrix(self):
        """K = (I + c R_lub) P_m - c_f P_f (mobility form) or I + R_lub (nested), sparse.

        c = PC_MOBILITY_SCALE (``-fb_pc_mobility_scale``), c_f = PC_FIXED_SCALE
        (``-fb_pc_fixed_scale``): K is A with M_inf replaced by c I on the lubrication forces
        and by c_f I on the fixed spheres' forces (see PC_MOBILITY_SCALE).
        """
        lay = self.layout
        opts = PETSc.Options(self.ksp_prefix)
        c_m, c_f = 1.0, 1.0
        if self.formulation == "mobility":
            c_m = opts.getReal("pc_mobility_scale", PC_MOBILITY_SCALE)
            c_f = opts.getReal("pc_fixed_scale", PC_FIXED_SCALE)
            if not (np.isfinite(c_m) and c_m > 0 and np.isfinite(c_f) and c_f > 0):
                raise InputError(f"-{self.ksp_prefix}pc_mobility_scale = {c_m}, -{self.ksp_prefix}pc_fixed_scale = "
                                 f"{c_f}: both must be > 0")
        self.pc_scales = (c_m, c_f)
        if self._rlub_pc is not None:
            K = self._rlub_pc.copy()
            K.scale(c_m)
        elif self.rlub is not None:
            K = self.rlub.copy()
            K.scale(c_m)
        else:
            from ..block_sparse import assemble_block_matrix
            e = np.zeros(0)
            K = assemble_block_matrix(lay, np.zeros(0, np.int64), np.zeros(0, np.int64),
                                      np.zeros((0, 3)), e, e, e, e)
        K.shift(1.0)
        if self.formulation == "mobility":
            K.diagonalScale(None, self.mask_m)
            d = self.mask_f.copy()
            d.scale(-c_f)
            K.setDiagonal(d, addv=PETSc.InsertMode.ADD_VALUES)
            d.destroy()
        return K

    @profiled("FBSolve")
    def solve(self, forces_mobile: np.ndarray, u_inf: np.ndarray, guess: np.ndarray | None = None):
        """V of the mobile spheres (N_m, 3) and info dict (collective).

        forces_mobile : (N_m, 3) forces on the mobile spheres, in mobile order
        u_inf : (3,) uniform inflow velocity (U0)
        guess : optional (N, 3) initial guess of the unknown vector (V at the mobile
            spheres, F at the fixed ones), e.g. ``info["solution"]`` of the previous
            time step; the converged answer is the same to the solver tolerance.
        """
        t0 = time.perf_counter()
        N = self.layout.n_global
        mob = ~self.fixed
        F = np.zeros((N, 3))
        F[mob] = forces_mobile
        Wf = np.zeros((N, 3))
        Wf[self.fixed] = -np.asarray(u_inf, float)
        info = dict(hydrodynamics=self.hydrodynamics, lubrication=self.lubrication,
                    lub_cutoff=self.lub_cutoff if self.lubrication else None,
                    tol=self.tol, solver_tol=self.solver_tol, formulation=self.formulation,
                    parameters=None if self.params is None else self.params.to_dict(),
                    pc_mobility_scale=self.pc_scales[0], pc_fixed_scale=self.pc_scales[1],
                    preconditioner="two_level" if self.two_level else "near_field",
                    inner_far_tol=self.inner_far_tol, long_wave_modes=self.long_wave_modes,
                    long_wave_columns=0 if self.long_wave is None else self.long_wave.n_modes,
                    inner_parameters=None if self.inner_params is None else self.inner_params.to_dict(),
                    pc_lub_cutoff=self.pc_lub_cutoff if self.lubrication else None,
                    updates=self.updates, rebuilds=self.rebuilds)
        if self.hydrodynamics == "stokes_drag":
            # R = I: every sphere on its own (free draining)
            W = F.copy()
            Ff = Wf[self.fixed]
            info.update(iterations=0, residual=0.0, reason="EXACT", fixed_forces=Ff,
                        solve_time=time.perf_counter() - t0)
            return W[mob] + np.asarray(u_inf, float), info
        lay = self.layout
        b = lay.create_vec()
        z = lay.create_vec()
        try:
            if self.formulation == "mobility":
                # lab frame: unknowns V_m and F_f, with V_f = 0 exactly.  In the
                # frame of the inflow the fixed spheres move at -u_inf and the
                # right-hand side carries R_lub W_f ~ u_inf/gap, which swamps
                # the solution near contact; here only R_lub U (uniform U), a
                # sum of finite pair sums R11 + R12, appears.
                fv = lay.create_vec()
                uv = lay.create_vec()
                fv.getArray()[:] = lay.local_from_global(F).reshape(-1)
                uv.getArray()[:] = np.tile(np.asarray(u_inf, float), lay.n_local)
                if self.rlub is not None:
                    self.rlub.mult(uv, self.t)
                    fv.axpy(1.0, self.t)
                self.minf.mult(fv, b)
                b.axpy(1.0, uv)
                fv.destroy()
                uv.destroy()
            else:
                b.getArray()[:] = lay.local_from_global(F).reshape(-1)
            self.inner_its = 0
            if self.formulation == "mobility":
                reason, its, res, extra = self._solve_mobility(b, z, guess, F, u_inf)
                info.update(extra)
            else:
                reason, its, res = self._solve_nested(b, z)
            zg = lay.global_from_vec(z)
        finally:
            b.destroy()
            z.destroy()
        if self.formulation == "mobility":
            V = zg
        else:
            V = zg + np.asarray(u_inf, float)
        info.update(iterations=its, residual=float(res),
                    reason=reason if isinstance(reason, str) else _reason_name(reason), solution=zg,
                    inner_iterations=self.inner_its, fixed_forces=zg[self.fixed],
                    ksp_type=self.ksp.getType(), pc_type=self.ksp.getPC().getType(),
                    solve_time=time.perf_counter() - t0, setup_time=self.setup_time)
        return V[mob], info

    # -- the Krylov solve and its recovery ladder -----------------------------------------

    @profiled("FBNearPCSetUp")
    def _set_up(self, ksp, defaults):
        """``ksp.setUp()`` with ``defaults`` ({option: value}) in the PETSc options database for
        the set-up only (the ASM subdomain solvers read their options there), each unless the
        user gave it; an explicit ``-<prefix>sub_pc_factor_levels`` also keeps ILU.  The defaults
        depend on N, so they must not stay in the database for later solvers."""
        opts = PETSc.Options()
        added = []
        for k, v in defaults.items():
            if opts.hasName(k) or (k.endswith("sub_pc_type") and
                                   opts.hasName(k[:-len("type")] + "factor_levels")):
                continue
            opts.setValue(k, v)
            added.append(k)
        try:
            ksp.setUp()
            ksp.setUpOnBlocks()   # the subdomain factorisation now (KSPSolve would do it), in FBNearPCSetUp
        finally:
            for k in added:
                opts.delValue(k)

    def _true_residual(self, b, z, r):
        """r = b - A z (work vector r); returns ||r|| (collective, the same on every rank)."""
        self.op.mult(z, r)
        r.aypx(-1.0, b)
        return r.norm()

    def _krylov(self, ksp, b, z, target, r0=None):
        """Improve z in place by one KSP solve of the correction, A d = b - A z, to the absolute
        target ||b - A (z + d)|| <= target.  Returns (reason, iterations, true residual of the new
        z).  Solving for the correction keeps the target that of the full problem: near contact a
        guess a little off in V has a residual ~1e5 ||b|| (R_lub ~ 1/gap), and PETSc's divergence
        test would stop a solve from it at iteration 0 (DIVERGED_DTOL).  ``r0``: (vector b - A z,
        its norm) when the caller has it (saves an apply of A); the vector is taken over."""
        d = z.duplicate()
        if r0 is None:
            r = z.duplicate()
            rn = self._true_residual(b, z, r)
        else:
            r, rn = r0
        try:
            if rn <= target:
                return "CONVERGED_GUESS", 0, rn
            if not self._ksp_ready and ksp is self.ksp:
                self._set_up(ksp, self._setup_defaults)
                self._ksp_ready = True
            ksp.setTolerances(rtol=target / rn)
            ksp.setInitialGuessNonzero(False)
            ksp.solve(r, d)
            reason, its = ksp.getConvergedReason(), ksp.getIterationNumber()
            z.axpy(1.0, d)
            # the answer's own residual: GMRES's recursive estimate drifts from it by ~eps ||A||
            # ||z|| (R_lub ~ 1/gap; PETSc's restart check calls a large drift a breakdown)
            rt = self._true_residual(b, z, r)
            return reason, its, rt
        finally:
            r.destroy()
            d.destroy()

    def _recovery_ksp(self):
        """The "exact_pc" rung's KSP (prefix ``<prefix>recovery_``), built on first need: GMRES
        on A with restart RECOVERY_RESTART, classical Gram-Schmidt refined where needed, ASM
        (overlap 2) of K with exact LU subdomains (ILU(2) above EXACT_RECOVERY_MAX_N spheres)."""
        if self._rksp is None:
            pre = self.ksp_prefix + "recovery_"
            ksp = PETSc.KSP().create(comm=self.comm)
            ksp.setOptionsPrefix(pre)
            ksp.setType(PETSc.KSP.Type.GMRES)
            ksp.setGMRESRestart(min(RECOVERY_RESTART, self.max_iterations))
            ksp.setPCSide(PETSc.PC.Side.RIGHT)
            ksp.setOperators(self.op, self.pcmat)
            ksp.setTolerances(rtol=self.ksp_rtol, atol=1e-50, max_it=self.max_iterations)
            defaults = {pre + "ksp_gmres_cgs_refinement_type": "refine_ifneeded"}
            if self._k_whole_on_every_rank():
                # K whole on every rank (as the default solve there)
                ksp.getPC().setType(PETSc.PC.Type.REDUNDANT)
            else:
                ksp.getPC().setType(PETSc.PC.Type.ASM)
                defaults[pre + "pc_asm_overlap"] = 2
                if self.layout.n_global <= EXACT_RECOVERY_MAX_N:
                    defaults[pre + "sub_pc_type"] = "lu"
                else:
                    defaults[pre + "sub_pc_factor_levels"] = 2
            opts = PETSc.Options()
            added = [k for k in defaults if not opts.hasName(k)]
            for k in added:
                opts.setValue(k, defaults[k])
            try:
                ksp.setFromOptions()
                ksp.setUp()
            finally:
                for k in added:
                    opts.delValue(k)
            self._rksp = ksp
        return self._rksp

    def _dense_rung(self, b, z, F, u_inf):
        """The dense direct solve into z; returns (reason, relative residual of R_mm V = rhs).
        Computed on rank 0 and broadcast, so every rank holds the same bits."""
        mpi = self.comm.tompi4py()
        out = None
        if mpi.Get_rank() == 0:
            try:
                Vm, Ff, rel = dense_terminal_velocity(
                    self._x_global, self.box, F[~self.fixed], self.fixed, u_inf,
                    lubrication=self.lubrication, hydrodynamics=self.hydrodynamics,
                    lub_cutoff=self.lub_cutoff, return_residual=True)
                zg = np.zeros((self.layout.n_global, 3))
                zg[~self.fixed] = Vm
                zg[self.fixed] = Ff
                out = ("DENSE", zg, rel)
            except SolverError as e:
                out = (e.reason or "DENSE_FAILED", None, float("inf"))
        reason, zg, rel = mpi.bcast(out, root=0)
        if zg is not None:
            z.getArray()[:] = self.layout.local_from_global(zg).reshape(-1)
        return reason, rel

    def _solve_mobility(self, b, z, guess, F, u_inf):
        """z = A^-1 b to the true residual rtol ||b||, from ``guess`` (N, 3) or zero, with the
        recovery ladder.  Returns (reason, iterations of all attempts, true residual, extra info)."""
        lay = self.layout
        bn = b.norm()
        target = self.ksp_rtol * bn
        used_guess = False
        r0 = None
        if guess is not None:
            z.getArray()[:] = lay.local_from_global(np.asarray(guess, float)).reshape(-1)
            r = z.duplicate()
            rn = self._true_residual(b, z, r)
            if rn < bn:
                used_guess = True
                r0 = (r, rn)
            else:
                r.destroy()
                z.set(0.0)                  # a guess no better than zero is dropped
        if r0 is None:
            r = b.copy()                    # z = 0: the residual is b itself
            r0 = (r, bn)
        attempts = []

        def record(rung, reason, its, res):
            name = reason if isinstance(reason, str) else _reason_name(reason)
            ok = (np.isfinite(res) and res <= target and
                  (isinstance(reason, str) or reason > 0))
            attempts.append(dict(rung=rung, reason=name, iterations=int(its), residual=float(res),
                                 accepted=bool(ok)))
            return ok

        reason, its, res = self._krylov(self.ksp, b, z, target, r0)
        ok = record("default", reason, its, res)
        total_its = its
        krylov_reason = reason
        recoveries = {}
        if not ok and self.recovery:
            event("FBRecovery").begin()   # ended after the ladder (not on an exception from it)
            best = z.copy() if np.isfinite(res) and res < bn else None
            best_res = res if best is not None else bn
            rungs = []                      # (rung, its KSP or None), in order
            converged = isinstance(reason, str) or reason > 0
            if converged and np.isfinite(res):
                # GMRES's recursive residual met the target, the true one did not: the two
                # decouple by ~eps ||A|| ||z|| (R_lub ~ 1/gap: gaps of 1e-11 put that near the
                # target); a correction solve from the answer, with its true residual, closes it
                rungs.append(("refine", self.ksp))
            if used_guess and not converged:
                rungs.append(("zero_guess", self.ksp))
            rungs.append(("exact_pc", None))
            if 0 < lay.n_global <= self.dense_recovery_max_n:
                rungs.append(("dense", None))
            while rungs:
                rung, rksp = rungs.pop(0)
                prev = attempts[-1]
                if self.comm.getRank() == 0:
                    log.warning("terminal-velocity solve: %s attempt failed (%s after %d iterations, "
                                "true residual %.3e, target %.3e); recovery: %s", prev["rung"],
                                prev["reason"], prev["iterations"], prev["residual"], target, rung)
                recoveries[rung] = recoveries.get(rung, 0) + 1
                if rung == "refine":
                    reason, its, res = self._krylov(rksp, b, z, target)
                elif rung == "zero_guess":
                    z.set(0.0)
                    reason, its, res = self._krylov(rksp, b, z, target)
                elif rung == "exact_pc":
                    if best is not None:
                        best.copy(z)
                    else:
                        z.set(0.0)
                    rksp = self._recovery_ksp()
                    reason, its, res = self._krylov(rksp, b, z, target)
                else:
                    reason, rel = self._dense_rung(b, z, F, u_inf)
                    its = 0
                    if reason == "DENSE":
                        # accepted on the dense system's own residual; the fast operator's
                        # residual of the exact answer is ~ its far-field error, recorded
                        r = z.duplicate()
                        res = self._true_residual(b, z, r)
                        r.destroy()
                        ok = rel <= self.ksp_rtol
                        attempts.append(dict(rung=rung, reason=reason, iterations=0,
                                             residual=float(res), dense_residual=float(rel),
                                             accepted=bool(ok)))
                        if ok:
                            reason = "CONVERGED_DENSE"
                            break
                    else:
                        attempts.append(dict(rung=rung, reason=reason, iterations=0,
                                             residual=float("inf"), accepted=False))
                    continue
                total_its += its
                krylov_reason = reason
                ok = record(rung, reason, its, res)
                if ok:
                    break
                gained = np.isfinite(res) and res < REFINE_GAIN * best_res
                if np.isfinite(res) and res < best_res:
                    if best is None:
                        best = z.copy()
                    else:
                        z.copy(best)
                    best_res = res
                if ((isinstance(reason, str) or reason > 0) and gained
                        and recoveries.get("refine", 0) < REFINE_MAX_ROUNDS):
                    # iterative refinement: each correction solve cut the true residual by
                    # 20-100x at gaps of 1e-14 (4.3 -> 0.23 -> 2.7e-3, measured); go on with the
                    # same KSP while it pays, before a stronger (dearer) rung
                    rungs.insert(0, ("refine", rksp))
            if best is not None:
                best.destroy()
            event("FBRecovery").end()
        if not ok:
            tried = "; ".join(f"{a['rung']}: {a['reason']} after {a['iterations']} iterations, "
                              f"true residual {a['residual']:.3e}" for a in attempts)
            name = krylov_reason if isinstance(krylov_reason, str) else _reason_name(krylov_reason)
            raise SolverError(
                f"terminal-velocity solve did not converge: reason {name} after {total_its} "
                f"iterations (true residual {attempts[-1]['residual']:.3e}, target {target:.3e} = "
                f"rtol {self.ksp_rtol:.1e} x ||b||); attempts: {tried}; try -fb_ksp_max_it, "
                "-fb_pc_type lu, or a larger tol", name, int(total_its), attempts[-1]["residual"])
        return reason, total_its, res, dict(recoveries=recoveries, attempts=attempts,
                                            guess_used=used_guess,
                                            true_residual=float(res), residual_target=float(target))

    def _solve_nested(self, b, z):
        """The nested formulation (CG on M^-1 + R_lub; no recovery ladder)."""
        self.ksp.setTolerances(rtol=self.ksp_rtol)
        self.ksp.setInitialGuessNonzero(False)
        self.ksp.solve(b, z)
        reason = self.ksp.getConvergedReason()
        its = self.ksp.getIterationNumber()
        res = self.ksp.getResidualNorm()
        if reason < 0:
            raise SolverError(
                f"terminal-velocity solve did not converge: reason {_reason_name(reason)} after "
                f"{its} iterations (residual {res:.3e}, rtol {self.solver_tol:.1e}); try "
                "-fb_ksp_max_it, -fb_pc_type lu, or a larger tol", _reason_name(reason), its, res)
        return reason, its, res

    def describe(self) -> dict:
        """What this solver uses, read from its own PETSc objects (JSON-serialisable; the same on
        every rank): Krylov and preconditioner types as set up (so options given on the command
        line show), tolerances, the near-field matrix's constants, the far-field parameters.
        Recorded in the trajectory by `fluidbed run` and printed by `fluidbed info`."""

        def pc_text(pc) -> str:
            t = pc.getType()
            if t == PETSc.PC.Type.ASM:
                try:
                    subs = pc.getASMSubKSP()
                except PETSc.Error:          # not set up yet
                    subs = []
                sub = subs[0].getPC().getType() if subs else "?"
                return f"asm(sub {sub})"
            return str(t)

        out: dict = dict(hydrodynamics=self.hydrodynamics, formulation=self.formulation,
                         lubrication=self.lubrication, prefix=self.ksp_prefix, tol=self.tol,
                         n_spheres=self.layout.n_global, n_fixed=int(self.fixed.sum()),
                         ranks=self.comm.getSize(), updates=self.updates, rebuilds=self.rebuilds)
        if self.ksp is None:
            return out
        ksp = self.ksp
        max_it = ksp.getTolerances()[3]
        # ksp_rtol: the target relative to ||b|| (each solve's KSP gets the target relative to
        # its initial residual, see `_krylov`)
        out.update(ksp_type=ksp.getType(), ksp_rtol=self.ksp_rtol, max_iterations=int(max_it),
                   far_field_tol=self.far_tol, recovery=self.recovery,
                   lub_cutoff=self.lub_cutoff if self.lubrication else None,
                   pc_lub_cutoff=self.pc_lub_cutoff if self.lubrication else None,
                   pc_mobility_scale=self.pc_scales[0], pc_fixed_scale=self.pc_scales[1],
                   preconditioner="two_level" if self.two_level else "near_field",
                   long_wave_modes=self.long_wave_modes,
                   parameters=None if self.params is None else self.params.to_dict())
        pc = ksp.getPC()
        if self.two_level:
            out["pc"] = "two-level: inner " + self.inner.getType() + " on A_c, " + (
                "long-wave correction of " + pc_text(self.near_pcs[0]) if self.long_wave is not None
                else pc_text(self.inner.getPC()))
            out.update(inner_far_tol=self.inner_far_tol,
                       inner_parameters=self.inner_params.to_dict())
        elif self.long_wave is not None and pc.getType() == PETSc.PC.Type.PYTHON:
            out["pc"] = "long-wave correction of " + pc_text(self.near_pcs[0])
        else:
            out["pc"] = pc_text(pc)
        if self.far is not None:
            out["reciprocal"] = type(self.far.recip).__name__
        return out

    def take_reciprocal(self):
        """Hand the reciprocal-space operator (FFT plans) to the caller, who destroys it, for
        reuse by the next solver (``recip=``); None if this solver has no far field."""
        return None if self.far is None else self.far.release_recip()

    def take_inner_reciprocal(self):
        """The same for the two-level preconditioner's cheap far field (``inner_recip=``); None
        without the two-level preconditioner."""
        return None if self.far_inner is None else self.far_inner.release_recip()

    def destroy(self):
        for obj in [self.ksp, getattr(self, "_rksp", None), self.inner, getattr(self, "op", None),
                    self.op_inner,
                    getattr(self, "pcmat", None), self.rlub] + self.near_pcs + self.vecs:
            if obj is not None:
                obj.destroy()
        for far in (self.far, self.far_inner):
            if far is not None:
                far.destroy()
        self.vecs = []
        self._rksp = None
        self._rlub_rows = self._positions = None


def dense_terminal_velocity(positions, box: Box, forces_mobile, fixed, u_inf, *, lubrication=True,
                            hydrodynamics="full", lub_cutoff=DEFAULT_LUB_CUTOFF,
                            return_residual=False):
    """Dense direct solve (the oracle): R = M^-1 + R_lub, Cholesky of R_mm.

    Returns (V_m (N_m, 3), F_f (N_f, 3)), and with ``return_residual`` also the relative
    residual ||R_mm V_m - rhs|| / ||rhs|| of the Cholesky solve (round-off x condition).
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


def terminal_velocity(positions, box, *, forces=None, fixed=None, u_inf=(0.0, 0.0, 0.0),
                      lubrication=True, lub_cutoff=None, tol=1e-6, method="auto", comm=None,
                      return_info=False, hydrodynamics="full", formulation="mobility",
                      solver_tol=None, max_iterations=1000, recovery=True):
    """Terminal (Stokesian) velocities V of the mobile spheres, (N_mobile, 3) float64.

    Parameters
    ----------
    positions : (N, 3) float64 centres (a), inside the box, non-overlapping
    box : scalar or (Lx, Ly, Lz) (a)
    forces : (N_mobile, 3) or (N, 3) forces on the mobile spheres (6 pi mu a U0);
        default gravity (0, 0, -1) on every mobile sphere
    fixed : (N,) bool mask of fixed spheres (velocity 0), default none
    u_inf : (3,) uniform inflow velocity (U0), e.g. (0, 0, 0.3)
    lubrication : include R_lub (Jeffrey-Onishi pair lubrication)
    lub_cutoff : lubrication cut-off, centre distance (a), > 2; default 4
    tol : requested relative accuracy (far field and Krylov tolerance)
    method : "fast" (distributed Krylov), "direct" (dense Cholesky), "auto"
    comm : MPI communicator (mpi4py or petsc4py), default PETSc.COMM_WORLD
    return_info : also return a dict: iterations, residual, reason, parameters,
        ``fixed_forces`` (N_fixed, 3): the forces that hold the fixed spheres, ``recoveries``
    recovery : climb the recovery ladder when the Krylov solve fails (`TerminalVelocitySolver`)

    Global arrays in on every rank, the global result on every rank.
    """
    if method not in METHODS:
        raise InputError(f"method = {method!r}: allowed values are {METHODS}")
    _check_tol(tol)
    b = as_box(box)
    x = validate_positions(positions, b)
    N = x.shape[0]
    if fixed is None:
        fixed_mask = np.zeros(N, bool)
    else:
        fixed_mask = np.asarray(fixed)
        if fixed_mask.shape != (N,) or fixed_mask.dtype != bool:
            raise InputError(f"fixed: expected a boolean mask of shape ({N},), got "
                             f"{fixed_mask.shape} {fixed_mask.dtype}")
    n_mob = int((~fixed_mask).sum())
    if n_mob == 0:
        raise InputError("fixed: every sphere is fixed; need at least one mobile sphere")
    if forces is None:
        Fm = np.tile([0.0, 0.0, -1.0], (n_mob, 1))
    else:
        fa = np.asarray(forces)
        if fa.shape == (N, 3) and n_mob != N:
            fa = fa[~fixed_mask]
        Fm = validate_vectors(fa, n_mob, "forces")
    u = np.asarray(u_inf, dtype=float).reshape(-1)
    if u.shape == (1,):
        u = np.array([0.0, 0.0, u[0]])
    if u.shape != (3,) or not np.all(np.isfinite(u)):
        raise InputError(f"u_inf = {u_inf}: must be a finite 3-vector (U0)")
    if lub_cutoff is None:
        lub_cutoff = DEFAULT_LUB_CUTOFF
    if not (np.isfinite(lub_cutoff) and lub_cutoff > 2.0):
        raise InputError(f"lub_cutoff = {lub_cutoff}: must be > 2 (centre distance, a)")
    if method == "auto":
        method = "direct" if N <= AUTO_DIRECT_MAX_N else "fast"
    if method == "direct":
        V, Ff = dense_terminal_velocity(x, b, Fm, fixed_mask, u, lubrication=lubrication,
                                        hydrodynamics=hydrodynamics, lub_cutoff=lub_cutoff)
        info = dict(method="direct", iterations=0, residual=0.0, reason="DIRECT", fixed_forces=Ff,
                    lub_cutoff=lub_cutoff, tol=tol)
        return (V, info) if return_info else V
    comm = _resolve_comm(comm)
    s = TerminalVelocitySolver(comm, x, b, fixed_mask, lubrication=lubrication,
                               hydrodynamics=hydrodynamics, lub_cutoff=lub_cutoff, tol=tol,
                               solver_tol=solver_tol, max_iterations=max_iterations,
                               formulation=formulation, recovery=recovery)
    try:
        V, info = s.solve(Fm, u)
    finally:
        s.destroy()
    info["method"] = "fast"
    return (V, info) if return_info else V
