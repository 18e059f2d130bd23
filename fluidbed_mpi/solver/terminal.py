"""The terminal-velocity solve R (V - u_inf) = F with R = M_inf^-1 + R_lub: the solver facade.

Unknowns, in the lab frame (fixed spheres at rest, V_f = 0), with U the uniform inflow velocity
u_inf on every sphere: V_m of the mobile spheres (given F_m, gravity by default) and F_f, the
force that holds the fixed ones.  R (V - U) = F gives R V = F + R U.  Fast path: the mobility
form (physics.md §5), multiplied through by M_inf so that M_inf^-1 is never needed,

    A z = P_m z + M_inf (R_lub P_m z - P_f z) = M_inf (F_m + R_lub U) + U =: b,

z holding V_m in the mobile and F_f in the fixed slots of one vector (PETSc layout of
`ParticleLayout`), solved by right-preconditioned GMRES under the options prefix ``fb_``.  The
alternative nested formulation (CG on M^-1 + R_lub with an inner CG for M^-1, Sierou & Brady
2001) is ``formulation="nested"``.

`TerminalVelocitySolver` builds and owns the pieces, each in its own module:

``operators``                    A (`MobilityFormOperator`), the nested (M^-1 + R_lub)
                                 (`ResistanceOperator`): MatPython contexts
``preconditioners/near_field``   K^-1, K = (I + c R_lub) P_m - c_f P_f: PCREDUNDANT / ASM, exact
                                 subdomain LU below EXACT_PC_MAX_N spheres, ILU(0) above
``preconditioners/two_level``    from TWO_LEVEL_MIN_N spheres: an inner GMRES (``fb_inner_``) on
                                 A with a rough far field (``inner_far_tol``) and K's R_lub
                                 (``inner_rlub_full``: all of it), outer FGMRES
``long_wave``                    from LONG_WAVE_MIN_N spheres: K + Q S Q^T B, the longest Fourier
                                 modes of M_inf added to K (Woodbury)
``recovery``                     the true-residual check and the recovery ladder (refine,
                                 zero_guess, exact_pc, dense)
``dense``                        the dense direct solve: the test oracle and the last rung
``settings``                     SolverSettings: every knob, validated

PETSc options under the prefix override at set-up (``-fb_two_level``, ``-fb_inner_far_tol``,
``-fb_inner_rlub_full``,
``-fb_pc_long_wave_modes``, ``-fb_pc_lub_cutoff``, ``-fb_pc_mobility_scale``,
``-fb_pc_fixed_scale``, ``-fb_recovery``, ``-fb_ksp_*``, ``-fb_pc_*``, ``-fb_sub_*``,
``-fb_inner_*``, ``-fb_recovery_*``); ``-fb_ksp_view`` prints the preconditioners' own `view`;
`TerminalVelocitySolver.describe` records what was used.  The constants' values are measured in
docs/solver_benchmarks.md (the section named at each).
"""
from __future__ import annotations

import atexit
import time
import weakref

import numpy as np
from petsc4py import PETSc

from ..distribution import ParticleLayout
from ..errors import InputError, SolverError
from ..farfield.parameters import MAX_TOL, choose_parameters
from ..farfield.mobility import FarFieldMobility, _check_tol, _resolve_comm
from ..geometry import Box, as_box, validate_positions, validate_vectors
from ..nearfield.lubrication import DEFAULT_LUB_CUTOFF
from ..profiling import profiled
from .dense import dense_terminal_velocity, dense_unknowns
from .long_wave import LONG_WAVE_MODES, LongWaveCorrection, lubrication_times_modes
from .operators import MobilityFormOperator, ResistanceOperator, python_mat
from .preconditioners.near_field import (EXACT_PC_MAX_N, PC_FIXED_SCALE, PC_LUB_CUTOFF,
                                         PC_MOBILITY_SCALE, NearFieldPreconditioner,
                                         assemble_near_field_matrix, describe_pc,
                                         near_field_scales, pc_type)
from .preconditioners.two_level import (INNER_FAR_TOL, INNER_MAX_IT, INNER_RTOL, TWO_LEVEL_MIN_N,
                                        TwoLevelPreconditioner)
from .preconditioners.two_level import reason_name as _reason_name
from .recovery import (DENSE_RECOVERY_MAX_N, EXACT_RECOVERY_MAX_N, RECOVERY_RESTART,
                       RECOVERY_RUNGS, REFINE_GAIN, REFINE_MAX_ROUNDS, RecoveryLadder)
from .settings import METHODS, SolverSettings
from .short_range import assemble_short_range

__all__ = ["TerminalVelocitySolver", "terminal_velocity", "dense_terminal_velocity",
           "derived_tolerances", "choose_preconditioner"]
# re-exported (their home modules above), so `from fluidbed_mpi.solver.terminal import X` works
_REEXPORTED = (DEFAULT_LUB_CUTOFF, LONG_WAVE_MODES, EXACT_PC_MAX_N, PC_FIXED_SCALE, PC_LUB_CUTOFF,
               PC_MOBILITY_SCALE, INNER_FAR_TOL, INNER_MAX_IT, INNER_RTOL, TWO_LEVEL_MIN_N,
               DENSE_RECOVERY_MAX_N, EXACT_RECOVERY_MAX_N, RECOVERY_RESTART, RECOVERY_RUNGS,
               REFINE_GAIN, REFINE_MAX_ROUNDS)

#: `method="auto"` uses the dense direct path up to this many spheres: the fast path is faster
#: at every N measured (2-80 spheres; docs/solver_benchmarks.md §1), so never
AUTO_DIRECT_MAX_N = 0
#: the far field is asked for FAR_TOL_FACTOR * tol, GMRES for a relative residual
#: SOLVER_TOL_FACTOR * tol: both errors are amplified in V by the lubrication stiffness; at
#: tol/10 the error of V stays <= 0.67 tol (docs/solver_benchmarks.md §6a)
FAR_TOL_FACTOR = 0.1
SOLVER_TOL_FACTOR = 0.1
#: the long-wave correction is on by default from this many spheres (with K alone and in the
#: two-level solve): below, its set-up eats the iterations it saves (docs/solver_benchmarks.md
#: §8c, §9)
LONG_WAVE_MIN_N = 50000
#: up to this many spheres one neighbour search serves R_lub and the real-space far fields
#: (`short_range`); beyond, each operator searches on its own and M_real is assembled in chunks
#: as SBAIJ, cheaper there (docs/solver_benchmarks.md §9a)
SHARED_PAIRS_MAX_N = 2000
#: the outer GMRES restart (vectors are allocated as needed)
GMRES_RESTART = 200


#: the two-level inner operator takes K's R_lub (to pc_lub_cutoff) instead of the full R_lub:
#: False.  True: the full R_lub (``-<prefix>inner_rlub_full``)
INNER_RLUB_FULL = False


def derived_tolerances(tol: float, solver_tol: float | None = None) -> tuple[float, float]:
    """(far-field tolerance, Krylov relative tolerance) that a solve at ``tol`` uses;
    ``solver_tol`` (if > 0) replaces the derived Krylov tolerance."""
    far = max(1e-12, FAR_TOL_FACTOR * float(tol))
    return far, (float(solver_tol) if solver_tol else SOLVER_TOL_FACTOR * float(tol))


def choose_preconditioner(settings: SolverSettings, n_global: int, box: Box, *, far_tol: float,
                          lubrication: bool):
    """The preconditioner a solve of ``n_global`` spheres uses: (two_level, inner_far_tol,
    long_wave_modes, inner_params) -- the two-level solve or K alone, the inner far field's
    tolerance (None without two-level) and Ewald parameters, and n2 of the long-wave correction
    (0.0: off).  From the settings ("auto": two-level from TWO_LEVEL_MIN_N spheres, where the
    inner far field is cheaper than the accurate one at ``far_tol``; the correction from
    LONG_WAVE_MIN_N); ``-<prefix>two_level 0|1``, ``-<prefix>inner_far_tol`` and
    ``-<prefix>pc_long_wave_modes`` override them.  ``lubrication``: R_lub is in the solve."""
    st = settings
    mobility = st.formulation == "mobility"
    opts = PETSc.Options(st.prefix)
    t = INNER_FAR_TOL if st.inner_far_tol is None else float(st.inner_far_tol)
    t = opts.getReal("inner_far_tol", t)
    if not (np.isfinite(t) and 1e-12 <= t <= MAX_TOL):
        raise InputError(f"inner_far_tol = {t}: must be in [1e-12, {MAX_TOL}]")
    if st.preconditioner == "auto":
        # the cheap operator must be cheaper: looser than the accurate one
        on = mobility and lubrication and t > far_tol and n_global >= TWO_LEVEL_MIN_N
    else:
        on = st.preconditioner == "two_level"
    if opts.hasName("two_level"):
        on = opts.getBool("two_level")
    if on and not (mobility and lubrication):
        raise InputError("preconditioner = 'two_level' needs formulation = 'mobility' and "
                         "lubrication (hydrodynamics 'full')")
    n2 = st.long_wave_modes
    if n2 is None:
        n2 = LONG_WAVE_MODES if (n_global >= LONG_WAVE_MIN_N and mobility) else 0
    n2 = opts.getReal("pc_long_wave_modes", n2)
    if not (np.isfinite(n2) and n2 >= 0):
        raise InputError(f"long_wave_modes = {n2}: must be >= 0 (0: off)")
    if n2 > 0 and not mobility:
        raise InputError("long_wave_modes > 0 needs formulation = 'mobility'")
    # the inner far field is derived from its own tolerance; a precision set by hand applies
    # to it too
    inner_params = (choose_parameters(box.L, n_global, max(t, far_tol),
                                      precision=st.ewald_overrides.get("precision"))
                    if on else None)
    return bool(on), (t if on else None), float(n2), inner_params


#: the solvers not yet destroyed: freed at interpreter exit, before PETSc finalizes (atexit runs
#: its handlers last-registered first, and petsc4py registered its own when it was imported
#: above).  A script that ends without `Simulation.close` or `destroy` would otherwise have its
#: PETSc objects and FFT plans collected after PetscFinalize, which ends the process with a
#: segmentation fault after all its work is done.
_LIVE_SOLVERS: "weakref.WeakSet" = weakref.WeakSet()


@atexit.register
def _destroy_live_solvers() -> None:
    for solver in list(_LIVE_SOLVERS):
        try:
            solver.destroy()
        except Exception:      # noqa: BLE001 -- at exit nothing can be done about it
            pass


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
        options under the prefix override at set-up (see the module docstring); `describe`
        says what was used
    recip : optional ReciprocalEwald of an earlier solver on the same comm and box (see
        `take_reciprocal`): reused when its parameters equal this solve's, which saves the FFT
        planning and the k-space multiplier (~3 ms a solve in the thesis cell)
    inner_recip : like ``recip``, for the two-level preconditioner's cheap far field
        (`take_inner_reciprocal`)

    A solver is built once and moved to new positions with `update` (what a run does).  It owns
    every PETSc object it uses: the masks, R_lub and K (``rlub``, ``pcmat``; one configuration),
    the far fields (``far``, ``far_inner``), the operators (``op``, ``op_inner`` with their
    contexts ``mobility``, ``mobility_inner``, or ``nested``), the preconditioner contexts
    (``near_pcs``, ``two_level_pc``, ``long_wave``), the KSP (``ksp``) and the recovery ladder
    (``ladder``, with its own KSP); `destroy` frees them.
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
        self.settings = st = settings
        t0 = time.perf_counter()
        _LIVE_SOLVERS.add(self)
        # what `update` needs to rebuild this solver on a new layout
        self._init_args = ((comm, None, box, fixed), dict(settings=settings))
        self.updates = 0                         # `update` calls
        self.rebuilds = 0                        # ... of which rebuilt the solver on a new layout
        self.comm = comm = _resolve_comm(comm)   # a PETSc Comm (an mpi4py one is wrapped)
        self.box = box
        N = positions.shape[0]
        self.fixed = np.zeros(N, bool) if fixed is None else np.asarray(fixed, bool)
        self.prefix = st.prefix
        self.lubrication = bool(st.lubrication) and st.hydrodynamics == "full"
        if st.formulation == "nested" and self.fixed.any():
            raise InputError("formulation = 'nested' supports mobile spheres only (fixed = None); "
                             "use formulation = 'mobility' with fixed spheres")
        self.lub_cutoff = float(st.lub_cutoff)
        self.pc_lub_cutoff = self._resolve_pc_lub_cutoff()
        self.far_tol, self.solver_tol = derived_tolerances(st.tol, st.solver_tol)
        self.layout = lay = ParticleLayout.from_positions(comm, positions, box.L)
        opts = PETSc.Options(self.prefix)
        self.recovery = opts.getBool("recovery", bool(st.recovery))
        self.dense_recovery_max_n = int(DENSE_RECOVERY_MAX_N if st.dense_recovery_max_n is None
                                        else st.dense_recovery_max_n)
        # set below where the hydrodynamics has them
        self.params = self.inner_params = None
        self.far = self.far_inner = None
        self.rlub = self.pcmat = self._rlub_pc = None
        self.mask_m = self.mask_f = None
        self.op = self.op_inner = None
        self.mobility = self.mobility_inner = self.nested = None
        self.ksp = None
        self.ladder = None
        self.two_level_pc = None
        self.long_wave = None
        self.near_pcs: list[NearFieldPreconditioner] = []
        self.two_level = False
        self.inner_far_tol = None
        self.long_wave_modes = 0.0
        self.pc_scales = (None, None)            # (c, c_f) of K, once it is built
        self.inner_rlub_full = INNER_RLUB_FULL
        self._rlub_rows = self._positions = None   # R_lub's block rows, kept for `_bt_modes`
        self._x_global = positions               # every rank holds them: the dense rung's input
        if st.hydrodynamics == "stokes_drag":
            self.setup_time = time.perf_counter() - t0
            self._info = self._static_info()
            return
        self.params = choose_parameters(box.L, N, self.far_tol, **st.ewald_overrides)
        (self.two_level, self.inner_far_tol, self.long_wave_modes,
         self.inner_params) = choose_preconditioner(st, N, box, far_tol=self.far_tol,
                                                    lubrication=self.lubrication)
        self.pc_scales = near_field_scales(self.prefix, st.formulation)
        # the two-level inner operator's R_lub: K's (cut at pc_lub_cutoff) unless
        # -<prefix>inner_rlub_full (see `inner_rlub`)
        self.inner_rlub_full = PETSc.Options(self.prefix).getBool(
            "inner_rlub_full", INNER_RLUB_FULL)
        # P_m, P_f as vectors (kept by `update`, refilled in place when the order changes)
        self.mask_f, self.mask_m = lay.create_vec(), lay.create_vec()
        self._fill_masks()
        self._assemble(positions, recip=recip, inner_recip=inner_recip)
        self._build_krylov()
        self.setup_time = time.perf_counter() - t0
        self._info = self._static_info()

    def _resolve_pc_lub_cutoff(self) -> float:
        """K's R_lub cut-off: PC_LUB_CUTOFF, the settings' or ``-fb_pc_lub_cutoff``, capped at
        lub_cutoff (K never has more pairs than R_lub); the nested form's K holds all of R_lub."""
        st = self.settings
        pcc = PC_LUB_CUTOFF if st.pc_lub_cutoff is None else float(st.pc_lub_cutoff)
        pcc = PETSc.Options(self.prefix).getReal("pc_lub_cutoff", pcc)
        if not (np.isfinite(pcc) and pcc > 2.0):
            raise InputError(f"pc_lub_cutoff = {pcc}: must be > 2 (a centre distance in a; "
                             f"the near-field preconditioner's lubrication cut-off)")
        return min(pcc, self.lub_cutoff) if st.formulation == "mobility" else self.lub_cutoff

    def _build_krylov(self) -> None:
        """The operator, its preconditioner and the KSP under the prefix, and the recovery
        ladder; once per layout (`update` re-sets their matrices)."""
        comm, lay, prefix, st = self.comm, self.layout, self.prefix, self.settings
        if st.formulation == "mobility":
            self.mobility = MobilityFormOperator(lay, self.mask_m, self.mask_f)
            self.mobility.update(self.far.mat, self.rlub)
            self.op = python_mat(comm, lay, self.mobility)
            if self.two_level:
                self.mobility_inner = MobilityFormOperator(lay, self.mask_m, self.mask_f)
                self.mobility_inner.update(self.far_inner.mat, self.inner_rlub)
                self.op_inner = python_mat(comm, lay, self.mobility_inner)
                self.two_level_pc = TwoLevelPreconditioner(
                    comm, self.op_inner, self.pcmat, prefix + "inner_",
                    lambda inner: self._attach_near_field(inner, prefix + "inner_"))
            ksp = PETSc.KSP().create(comm=comm)
            ksp.setOptionsPrefix(prefix)
            # the two-level preconditioner changes from apply to apply (an inner Krylov
            # solve): flexible GMRES
            ksp.setType(PETSc.KSP.Type.FGMRES if self.two_level else PETSc.KSP.Type.GMRES)
            ksp.setGMRESRestart(GMRES_RESTART)
            ksp.setPCSide(PETSc.PC.Side.RIGHT)
            if self.two_level:
                self.two_level_pc.attach(ksp)
            else:
                self._attach_near_field(ksp, prefix)
        else:
            # the inner CG for M^-1 to a tenth of the outer tolerance: its error enters W
            self.nested = ResistanceOperator(comm, prefix + "inner_", self.solver_tol * 0.1,
                                             st.max_iterations)
            self.nested.update(self.far.mat, self.rlub)
            self.op = python_mat(comm, lay, self.nested)
            ksp = PETSc.KSP().create(comm=comm)
            ksp.setOptionsPrefix(prefix)
            ksp.setType(PETSc.KSP.Type.CG)
            ksp.getPC().setType(PETSc.PC.Type.BJACOBI)
        ksp.setOperators(self.op, self.pcmat)
        ksp.setTolerances(rtol=self.solver_tol, atol=1e-50, max_it=int(st.max_iterations))
        ksp.setFromOptions()
        if (st.formulation == "nested" and ksp.getPC().getType() == PETSc.PC.Type.ASM
                and not PETSc.Options().hasName(prefix + "pc_asm_overlap")):
            # as before session 4: a -fb_pc_type asm given by hand gets overlap 2 (the code's
            # defaults go through the API, never into the global options database)
            ksp.getPC().setASMOverlap(2)
        self.ksp = ksp
        self.ksp_rtol = ksp.getTolerances()[0]       # -fb_ksp_rtol wins over solver_tol
        # the near-field PC's set-up defaults also hold while the ladder sets the KSP up, so
        # that they reach a PC that -fb_pc_type asm put in the context's place
        own = [n for n in self.near_pcs if n.prefix == prefix]
        self.ladder = RecoveryLadder(comm, self.op, ksp, self.pcmat, prefix, rtol=self.ksp_rtol,
                                     max_iterations=int(st.max_iterations),
                                     n_global=lay.n_global, enabled=self.recovery,
                                     dense_max_n=self.dense_recovery_max_n,
                                     setup_defaults=own[0].setup_defaults if own else {})

    def _attach_near_field(self, ksp, prefix) -> None:
        """Give ``ksp`` the near-field preconditioner K^-1 (options ``prefix``), with the
        long-wave correction (`solver.long_wave`) when ``long_wave_modes`` > 0.

        Without the correction the KSP's PC is the `NearFieldPreconditioner` context (exact
        subdomain factors where it chooses them, not inside the two-level solve); with it the
        PC is the `LongWaveCorrection` context around the near-field PC (ILU(0) subdomains),
        which reads its options here.  Either way ``-<prefix>pc_asm_overlap`` and
        ``-<prefix>sub_pc_factor_levels`` reach K^-1; ``-<prefix>pc_type`` replaces the whole
        preconditioner (correction included).
        """
        lw = self.long_wave_modes > 0
        near = NearFieldPreconditioner(self.comm, self.pcmat, prefix, self.layout.n_global,
                                       exact=not (self.two_level or lw))
        self.near_pcs.append(near)
        if not lw:
            near.attach(ksp)
            return
        near.setFromOptions()
        self.long_wave = LongWaveCorrection(self.comm, self.far.x_local, self.box.L, near.pc,
                                            self.mobility.bt_mult, self.long_wave_modes,
                                            bt_modes=self._bt_modes if self._rlub_rows else None)
        pc = ksp.getPC()
        pc.setType(PETSc.PC.Type.PYTHON)
        pc.setPythonContext(self.long_wave)

    def _assemble(self, positions, recip=None, inner_recip=None):
        """The position-dependent operators: one pair search, the far field(s) (`FarFieldMobility`,
        new or `update_positions`), R_lub and the near-field preconditioner matrix K.

        Called by the constructor and by `update`; the layout, the masks, the Krylov solvers
        and the FFT plans are not touched.  Sets ``far``, ``far_inner``, ``rlub`` and ``pcmat``
        (K, `preconditioners.near_field.assemble_near_field_matrix`).
        """
        lay, box = self.layout, self.box
        N = positions.shape[0]
        self._x_global = positions
        m_real = [None, None]
        for name in ("rlub", "_rlub_pc", "pcmat"):
            old = getattr(self, name, None)
            if old is not None:
                old.destroy()
            setattr(self, name, None)
        keep_rows = self.long_wave_modes > 0
        if self.lubrication:
            # one compiled pass builds R_lub and K's R_lub (`short_range`: each pair from one
            # end, each distinct distance evaluated once); while the pair list is small
            # (SHARED_PAIRS_MAX_N spheres) the same search serves the real-space far fields,
            # beyond it they get their own storage (`farfield.real.assemble_real_operator`: the
            # pair list, or the chunked SBAIJ).  For R_lub alone the pass is 2x faster than the
            # per-operator assembly it replaced there (N = 1e5, lub_cutoff 6 and K's 4: 0.66
            # against 1.50 s on 1 rank, 0.42-0.60 against 0.79 s on 2; docs/solver_benchmarks.md
            # §21)
            shared = N <= SHARED_PAIRS_MAX_N
            params = ([self.params] + ([self.inner_params] if self.two_level else [])) if shared else []
            prefixes = [self.prefix + "minf_real_", self.prefix + "inner_minf_real_"]
            ops = assemble_short_range(lay, positions, box, self.lub_cutoff,
                                       pc_lub_cutoff=self.pc_lub_cutoff, fixed=self.fixed,
                                       params=params, lub_prefix=self.prefix + "rlub_",
                                       real_prefixes=prefixes, return_csr=keep_rows)
            m_real[:len(ops.m_real)] = ops.m_real
            self.rlub, self._rlub_pc = ops.rlub, ops.rlub_pc
            if keep_rows:
                self._rlub_rows, self._positions = ops.rlub_csr, positions
            del ops
        # FarFieldMobility uses `recip` only if it fits (same parameters, same planar or 3-D kind)
        if self.far is None:
            self.far = FarFieldMobility(lay, positions, box, self.params, prefix=self.prefix + "minf_",
                                        recip=recip, m_real=m_real[0])
        else:
            self.far.update_positions(positions, m_real=m_real[0])
        if self.two_level:
            if self.far_inner is None:
                self.far_inner = FarFieldMobility(lay, positions, box, self.inner_params,
                                                  prefix=self.prefix + "inner_minf_",
                                                  recip=inner_recip, m_real=m_real[1])
            else:
                self.far_inner.update_positions(positions, m_real=m_real[1])
        self.pcmat = assemble_near_field_matrix(
            lay, self._rlub_pc if self._rlub_pc is not None else self.rlub, self.mask_m,
            self.mask_f, self.pc_scales, self.settings.formulation)
        # K's R_lub is kept only where the two-level inner operator multiplies by it
        # (`inner_rlub`)
        inner_takes_it = self.two_level and not self.inner_rlub_full
        if self._rlub_pc is not None and not inner_takes_it:
            self._rlub_pc.destroy()
            self._rlub_pc = None

    @property
    def inner_rlub(self):
        """R_lub of the two-level preconditioner's inner operator A_c: K's, cut at
        pc_lub_cutoff (PC_LUB_CUTOFF = 4 a), where that is shorter than lub_cutoff, else R_lub.
        A_c is a preconditioner only (the outer operator keeps all of R_lub, so the answer is
        the same to the solver tolerance); in a packed bed with lub_cutoff 6 a sphere has ~3x the
        pairs within 6 a that it has within 4, and the inner R_lub products were a large part of
        the ~60 inner applies a step (docs/solver_benchmarks.md §23).  ``-<prefix>inner_rlub_full``
        gives A_c the full R_lub."""
        return self._rlub_pc if self._rlub_pc is not None else self.rlub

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
        if self.settings.hydrodynamics == "stokes_drag":
            self._x_global = x
            self._info = self._static_info()
            return
        lay = ParticleLayout.from_positions(self.comm, x, self.box.L)
        if not np.array_equal(lay.offsets, self.layout.offsets):
            self._rebuild(x)
            self.setup_time = time.perf_counter() - t0
            self._info = self._static_info()
            return
        self._set_layout(lay)
        self._assemble(x)
        self._rebind_operators()
        self.setup_time = time.perf_counter() - t0
        self._info = self._static_info()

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
        """After `_assemble`: hand the new far fields and R_lub to the operators and the new K
        to every KSP and PC that uses it, and reset them so that they factor it afresh on the
        next solve (PCASM keeps its overlapping subdomains across a plain operator change,
        which would freeze the first step's neighbour graph)."""
        for ctx, far, rlub in ((self.mobility, self.far, self.rlub),
                               (self.mobility_inner, self.far_inner, self.inner_rlub),
                               (self.nested, self.far, self.rlub)):
            if ctx is not None:
                ctx.update(far.mat, rlub)
        self.ksp.getPC().reset()
        self.ksp.setOperators(self.op, self.pcmat)
        if self.two_level_pc is not None:
            self.two_level_pc.update(self.pcmat)
        self.ladder.update(self.pcmat)
        for near in self.near_pcs:
            near.update(self.pcmat)
        if self.long_wave is not None:
            self.long_wave.update_positions(self.far.x_local,
                                            bt_modes=self._bt_modes if self._rlub_rows else None)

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


    def _static_info(self) -> dict:
        """The entries of `solve`'s info dict that are fixed for one set-up (computed by the
        constructor and `update`, not by every solve)."""
        st = self.settings
        info = dict(hydrodynamics=st.hydrodynamics, lubrication=self.lubrication,
                    lub_cutoff=self.lub_cutoff if self.lubrication else None,
                    tol=float(st.tol), solver_tol=self.solver_tol, formulation=st.formulation,
                    parameters=None if self.params is None else self.params.to_dict(),
                    pc_mobility_scale=self.pc_scales[0], pc_fixed_scale=self.pc_scales[1],
                    preconditioner="two_level" if self.two_level else "near_field",
                    inner_far_tol=self.inner_far_tol, long_wave_modes=self.long_wave_modes,
                    long_wave_columns=0 if self.long_wave is None else self.long_wave.n_modes,
                    inner_parameters=None if self.inner_params is None else self.inner_params.to_dict(),
                    pc_lub_cutoff=self.pc_lub_cutoff if self.lubrication else None,
                    updates=self.updates, rebuilds=self.rebuilds)
        if self.ksp is not None:
            info.update(ksp_type=self.ksp.getType(), pc_type=pc_type(self.ksp.getPC()))
        info["inner_lub_cutoff"] = self._inner_lub_cutoff()
        return info

    def _inner_lub_cutoff(self):
        """The two-level inner operator's lubrication cut-off (a), None without it."""
        if not (self.two_level and self.lubrication):
            return None
        return self.lub_cutoff if self.inner_rlub is self.rlub else self.pc_lub_cutoff

    def _inner_iterations(self) -> int:
        ctx = self.two_level_pc or self.nested
        return 0 if ctx is None else ctx.iterations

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
        info = dict(self._info)
        if self.settings.hydrodynamics == "stokes_drag":
            # R = I: every sphere on its own (free draining)
            Wf = np.zeros((N, 3))
            Wf[self.fixed] = -np.asarray(u_inf, float)
            info.update(iterations=0, residual=0.0, reason="EXACT", fixed_forces=Wf[self.fixed],
                        solve_time=time.perf_counter() - t0)
            return F[mob] + np.asarray(u_inf, float), info
        lay = self.layout
        mobility = self.settings.formulation == "mobility"
        b = lay.create_vec()
        z = lay.create_vec()
        try:
            self._rhs(b, F, u_inf)
            for ctx in (self.two_level_pc, self.nested):
                if ctx is not None:
                    ctx.reset_count()
            if mobility:
                g = None if guess is None else \
                    lay.local_from_global(np.asarray(guess, float)).reshape(-1)
                reason, its, res, extra = self.ladder.solve(
                    b, z, g, lambda zv: self._dense_rung(zv, F, u_inf))
                info.update(extra)
            else:
                reason, its, res = self._solve_nested(b, z)
            zg = lay.global_from_vec(z)
        finally:
            b.destroy()
            z.destroy()
        V = zg if mobility else zg + np.asarray(u_inf, float)
        info.update(iterations=its, residual=float(res),
                    reason=reason if isinstance(reason, str) else _reason_name(reason), solution=zg,
                    inner_iterations=self._inner_iterations(), fixed_forces=zg[self.fixed],
                    solve_time=time.perf_counter() - t0, setup_time=self.setup_time)
        return V[mob], info

    def _rhs(self, b, F, u_inf) -> None:
        """b = M_inf (F + R_lub U) + U (mobility form) or F (nested); F (N, 3) global."""
        lay = self.layout
        if self.settings.formulation != "mobility":
            b.getArray()[:] = lay.local_from_global(F).reshape(-1)
            return
        # lab frame: unknowns V_m and F_f, with V_f = 0 exactly.  In the frame of the inflow
        # the fixed spheres move at -u_inf and the right-hand side carries R_lub W_f ~
        # u_inf/gap, which swamps the solution near contact; here only R_lub U (uniform U), a
        # sum of finite pair sums R11 + R12, appears.
        fv, uv = lay.create_vec(), lay.create_vec()
        fv.getArray()[:] = lay.local_from_global(F).reshape(-1)
        uv.getArray()[:] = np.tile(np.asarray(u_inf, float), lay.n_local)
        if self.rlub is not None:
            t = lay.create_vec()
            self.rlub.mult(uv, t)
            fv.axpy(1.0, t)
            t.destroy()
        self.minf.mult(fv, b)
        b.axpy(1.0, uv)
        fv.destroy()
        uv.destroy()

    @property
    def minf(self):
        """M_inf, the accurate far field's Mat (None for free draining)."""
        return None if self.far is None else self.far.mat

    def _dense_rung(self, z, F, u_inf):
        """The ladder's dense rung: the dense direct solve (`solver.dense`) into z; returns
        (reason, relative residual of R_mm V = rhs)."""
        reason, zg, rel = dense_unknowns(
            self.comm, self._x_global, self.box, F[~self.fixed], self.fixed, u_inf,
            lubrication=self.lubrication, hydrodynamics=self.settings.hydrodynamics,
            lub_cutoff=self.lub_cutoff)
        if zg is not None:
            z.getArray()[:] = self.layout.local_from_global(zg).reshape(-1)
        return reason, rel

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
                f"-{self.prefix}ksp_max_it, -{self.prefix}pc_type lu, or a larger tol",
                _reason_name(reason), its, res)
        return reason, its, res

    def describe(self) -> dict:
        """What this solver uses, read from its own PETSc objects (JSON-serialisable; the same on
        every rank): Krylov and preconditioner types as set up (so options given on the command
        line show), tolerances, the near-field matrix's constants, the far-field parameters.
        Recorded in the trajectory by `fluidbed run` and printed by `fluidbed info`."""
        st = self.settings
        out: dict = dict(hydrodynamics=st.hydrodynamics, formulation=st.formulation,
                         lubrication=self.lubrication, prefix=self.prefix, tol=float(st.tol),
                         n_spheres=self.layout.n_global, n_fixed=int(self.fixed.sum()),
                         ranks=self.comm.getSize(), updates=self.updates, rebuilds=self.rebuilds)
        if self.ksp is None:
            return out
        ksp = self.ksp
        # ksp_rtol: the target relative to ||b|| (each solve's KSP gets the target relative to
        # its initial residual, see `recovery.RecoveryLadder.krylov`)
        out.update(ksp_type=ksp.getType(), ksp_rtol=self.ksp_rtol,
                   max_iterations=int(ksp.getTolerances()[3]),
                   far_field_tol=self.far_tol, recovery=self.recovery,
                   lub_cutoff=self.lub_cutoff if self.lubrication else None,
                   pc_lub_cutoff=self.pc_lub_cutoff if self.lubrication else None,
                   pc_mobility_scale=self.pc_scales[0], pc_fixed_scale=self.pc_scales[1],
                   preconditioner="two_level" if self.two_level else "near_field",
                   long_wave_modes=self.long_wave_modes,
                   parameters=None if self.params is None else self.params.to_dict())
        # each preconditioner context says what it is (`describe_pc`)
        out["pc"] = describe_pc(ksp.getPC())
        if self.two_level:
            out.update(inner_far_tol=self.inner_far_tol,
                       inner_parameters=self.inner_params.to_dict(),
                       inner_lub_cutoff=self._inner_lub_cutoff())
        if self.far is not None:
            out["reciprocal"] = type(self.far.recip).__name__
            out["real_storage"] = self.far.real_storage
        if self.far_inner is not None:
            out["inner_real_storage"] = self.far_inner.real_storage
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
        """Free every PETSc object of the solver (collective); the contexts' own objects (inner
        KSPs, wrapped PCs, work vectors) go with them."""
        _LIVE_SOLVERS.discard(self)
        for obj in ([self.ksp, self.ladder, self.two_level_pc, self.op, self.op_inner,
                     self.mobility, self.mobility_inner, self.nested, self.pcmat, self.rlub,
                     self._rlub_pc, self.mask_m, self.mask_f] + self.near_pcs):
            if obj is not None:
                obj.destroy()
        for far in (self.far, self.far_inner):
            if far is not None:
                far.destroy()
        self.ksp = self.ladder = self.two_level_pc = self.op = self.op_inner = None
        self.mobility = self.mobility_inner = self.nested = None
        self.pcmat = self.rlub = self._rlub_pc = self.mask_m = self.mask_f = None
        self.near_pcs = []
        self._rlub_rows = self._positions = None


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
