"""`SolverSettings`: every knob of the terminal-velocity solve in one typed, validated object.

`TerminalVelocitySolver(comm, positions, box, fixed, settings)` takes one; a run builds it from
its scene (`SolverSettings.from_scene`: the accuracy section's tolerance and cut-offs, the
physics section's hydrodynamics, the solver section's method-level choices), a library caller
by keyword (``SolverSettings(tol=1e-6, lub_cutoff=6.0)``, or the solver's keyword arguments).
Validation names the field and its allowed values or range (`InputError`).  PETSc options under
the settings' ``prefix`` (``-fb_pc_lub_cutoff``, ``-fb_two_level``, ...) still override at
set-up; what the solver then used is `TerminalVelocitySolver.describe`.

The choice tuples live here (no PETSc import, so the scene validation in `config` uses them
without initialising PETSc): `HYDRODYNAMICS`, `FORMULATIONS`, `PRECONDITIONERS`, `METHODS`.
Units: lengths in a (sphere radius); tolerances relative.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

from ..errors import InputError

__all__ = ["SolverSettings", "HYDRODYNAMICS", "FORMULATIONS", "PRECONDITIONERS", "METHODS",
           "DEFAULT_LUB_CUTOFF"]

#: hydrodynamic interactions: Stokesian dynamics (M_inf^-1 + R_lub), far field only
#: (R = M_inf^-1), free draining (R = I)
HYDRODYNAMICS = ("full", "farfield", "stokes_drag")
#: the linear system solved: the mobility form (GMRES, physics.md §5) or the nested form
#: (CG on M^-1 + R_lub with an inner CG, Sierou & Brady 2001)
FORMULATIONS = ("mobility", "nested")
#: "auto": near-field K below TWO_LEVEL_MIN_N spheres, the two-level solve above
PRECONDITIONERS = ("auto", "near_field", "two_level")
#: the solve: fast (distributed Krylov), direct (dense Cholesky: small N, the oracle), auto
METHODS = ("fast", "direct", "auto")

#: default lubrication cut-off (centre distance, a).  This is a model parameter:
#: the translation-only pair correction decays like s^-4, so V converges only
#: like 1/cutoff (docs/solver_benchmarks.md: cubic box 12 %, thesis cell 56 %
#: from the value at 12 when the cut-off is 4).  Scenes set it explicitly
#: (thesis cells 10, the 3D bed 6); 4 keeps the API cheap for large N.
DEFAULT_LUB_CUTOFF = 4.0


def _choice(name: str, value: Any, allowed: tuple) -> None:
    if value not in allowed:
        raise InputError(f"{name} = {value!r}: allowed values are {allowed}")


def _positive(name: str, value: Any, lo: float, *, open_lo: bool = True, hi: float | None = None,
              optional: bool = False, what: str = "") -> None:
    if value is None and optional:
        return
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} = {value!r}: expected a number{what}") from None
    ok = math.isfinite(v) and (v > lo if open_lo else v >= lo) and (hi is None or v <= hi)
    if not ok:
        rng = f"{'>' if open_lo else '>='} {lo:g}" + ("" if hi is None else f" and <= {hi:g}")
        raise InputError(f"{name} = {value!r}: must be finite and {rng}{what}")


@dataclass(frozen=True)
class SolverSettings:
    """The terminal-velocity solve's settings (see the module docstring).

    Attributes
    ----------
    tol : requested relative accuracy of V (the far field gets tol/10, GMRES tol/10 of ||b||);
        1e-12 <= tol <= 0.5
    solver_tol : the Krylov relative tolerance instead of tol/10 (None: derived), in (0, 1)
    hydrodynamics : HYDRODYNAMICS
    lubrication : add R_lub (only with hydrodynamics "full")
    lub_cutoff : R_lub's centre-distance cut-off (a), > 2
    formulation : FORMULATIONS
    max_iterations : Krylov iteration limit, >= 1
    prefix : PETSc options prefix of the solver's KSP ("fb_"); its inner and recovery solvers
        use ``prefix + "inner_"`` and ``prefix + "recovery_"``
    ewald_overrides : Ewald parameters set by hand (`farfield.parameters.choose_parameters`
        keywords: xi, real_cutoff, grid, support, window, precision)
    preconditioner : PRECONDITIONERS
    inner_far_tol : far-field tolerance of the two-level inner operator (None: INNER_FAR_TOL),
        1e-12 .. 0.5
    long_wave_modes : n2 of the long-wave correction, >= 0 (0 off; None: on from
        LONG_WAVE_MIN_N spheres)
    recovery : climb the recovery ladder when a solve misses its target
    dense_recovery_max_n : largest N of the ladder's dense rung (None: DENSE_RECOVERY_MAX_N;
        0 disables it), >= 0
    pc_lub_cutoff : R_lub cut-off inside the near-field preconditioner K (a), > 2 (None:
        PC_LUB_CUTOFF; capped at lub_cutoff); changes iterations, not the answer
    """

    tol: float = 1e-6
    solver_tol: float | None = None
    hydrodynamics: str = "full"
    lubrication: bool = True
    lub_cutoff: float = DEFAULT_LUB_CUTOFF
    formulation: str = "mobility"
    max_iterations: int = 1000
    prefix: str = "fb_"
    ewald_overrides: Mapping[str, Any] = field(default_factory=dict)
    preconditioner: str = "auto"
    inner_far_tol: float | None = None
    long_wave_modes: float | None = None
    recovery: bool = True
    dense_recovery_max_n: int | None = None
    pc_lub_cutoff: float | None = None

    def __post_init__(self):
        _positive("tol", self.tol, 1e-12, open_lo=False, hi=0.5)
        if self.solver_tol is not None:
            _positive("solver_tol", self.solver_tol, 0.0, hi=1.0)
        _choice("hydrodynamics", self.hydrodynamics, HYDRODYNAMICS)
        _choice("formulation", self.formulation, FORMULATIONS)
        _choice("preconditioner", self.preconditioner, PRECONDITIONERS)
        _positive("lub_cutoff", self.lub_cutoff, 2.0, what=" (a centre distance in a)")
        if isinstance(self.max_iterations, bool) or int(self.max_iterations) != self.max_iterations \
                or self.max_iterations < 1:
            raise InputError(f"max_iterations = {self.max_iterations!r}: must be an integer >= 1")
        if not isinstance(self.prefix, str) or not self.prefix or " " in self.prefix:
            raise InputError(f"prefix = {self.prefix!r}: must be a non-empty PETSc options "
                             "prefix without spaces (e.g. 'fb_')")
        _positive("inner_far_tol", self.inner_far_tol, 1e-12, open_lo=False, hi=0.5, optional=True)
        _positive("long_wave_modes", self.long_wave_modes, 0.0, open_lo=False, optional=True,
                  what=" (0: off)")
        if self.dense_recovery_max_n is not None and (int(self.dense_recovery_max_n) < 0):
            raise InputError(f"dense_recovery_max_n = {self.dense_recovery_max_n!r}: must be >= 0")
        _positive("pc_lub_cutoff", self.pc_lub_cutoff, 2.0, optional=True,
                  what=" (the near-field preconditioner's lubrication cut-off, a)")
        if self.formulation == "nested" and self.preconditioner == "two_level":
            raise InputError("preconditioner = 'two_level' needs formulation = 'mobility'")
        object.__setattr__(self, "ewald_overrides", dict(self.ewald_overrides or {}))

    def replace(self, **changes) -> "SolverSettings":
        """A copy with ``changes`` (validated again)."""
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_scene(cls, scene) -> "SolverSettings":
        """The settings a run of ``scene`` (`config.Scene`) solves with: accuracy.tol,
        solver_tol, lub_cutoff (0: DEFAULT_LUB_CUTOFF) and the Ewald knobs; physics.hydrodynamics
        and lubrication; solver.max_iterations, preconditioner, long_wave_modes, inner_far_tol,
        pc_lub_cutoff and recovery (0 or "auto": the solver's defaults)."""
        acc, ph, so = scene.accuracy, scene.physics, scene.solver
        return cls(tol=acc.tol, solver_tol=acc.solver_tol or None,
                   hydrodynamics=ph.hydrodynamics, lubrication=ph.lubrication,
                   lub_cutoff=acc.lub_cutoff or DEFAULT_LUB_CUTOFF,
                   max_iterations=so.max_iterations, ewald_overrides=acc.ewald_overrides(),
                   preconditioner=so.preconditioner,
                   long_wave_modes=None if so.long_wave_modes < 0 else so.long_wave_modes,
                   inner_far_tol=so.inner_far_tol or None,
                   pc_lub_cutoff=so.pc_lub_cutoff or None, recovery=so.recovery)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)
