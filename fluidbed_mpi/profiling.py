"""PETSc log events and stages of fluidbed_mpi: what ``-log_view`` shows of our own code.

Every event is a PETSc log event of the log class ``fluidbed`` (registered once per process,
on first use), so ``-log_view`` lists it beside PETSc's own events, which nest inside ours
(``KSPSolve``, ``PCApply``, ``MatLUFactorNum``, ``MatMult`` ...).  PETSc's times are inclusive:
an event's time contains that of the events nested in it (FBSolverSetUp contains FBPairSearch,
FBFarRealAsm and FBLubAsm; ``MatMult`` of the mobility-form operator contains FBFarRealMult and
FBFarRecipApply).  Names are at most 16 characters, the width of the event column of the table.

==================  ========================================================================
event               code it covers
==================  ========================================================================
FBStep              ``simulation.Simulation.step``: one time step (its sub-steps, solves,
                    collision passes, and the trajectory frame / checkpoint written in it)
FBSettle            ``initial_conditions.settle_bed``: the whole settling stage (a cache hit
                    counts as one short occurrence)
FBSolverSetUp       ``TerminalVelocitySolver.__init__`` and ``.update``: one configuration's
                    operators: Ewald parameters, pair search, M_real, the reciprocal operator's
                    positions, R_lub, K, the KSPs (one per solve, every sub-step)
FBSolve             ``TerminalVelocitySolver.solve``: right-hand side, the Krylov solve(s)
                    (``KSPSolve``), the recovery ladder, the answer's true residual
FBRecovery          the recovery ladder of one solve (``solver.recovery.RecoveryLadder.solve``:
                    refine, zero guess, exact_pc, dense rungs), counted only when a solve
                    missed its target
FBNearPCSetUp       the near-field preconditioner K: its matrix
                    (``solver.preconditioners.near_field.assemble_near_field_matrix``) and the
                    KSP set-up with the ASM subdomain factorisation (``RecoveryLadder._set_up``:
                    ``MatLUFactorNum``, or ILU above 1000 spheres), also K's set-up inside the
                    long-wave correction
FBPairSearch        ``geometry.image_pairs`` and ``image_pair_counts``: the compiled cell-list
                    searches (operators' neighbour lists, and inside FBCollide / FBOverlapProj);
                    the search of ``short_range.assemble_short_range`` (up to 2000 spheres)
FBLubAsm            ``lubrication.assemble_lubrication``: the Jeffrey-Onishi pair sums and the
                    MATMPIBAIJ R_lub; in ``assemble_short_range`` R_lub and K's R_lub
FBFarRealAsm        ``farfield.real.assemble_real_space``: the real-space Ewald blocks and
                    their MATMPI(S)BAIJ; in ``assemble_short_range`` each M_real
FBFarRealMult       the real-space SpMV ``M_real x`` inside one M_inf apply
                    (``farfield.mobility._MobilityShell.mult``)
FBFarRecipSetUp     the reciprocal operator's construction (FFT plans, k-space multiplier) and
                    ``set_positions`` (window weights), 3-D and planar
FBFarRecipApply     ``farfield.reciprocal.ReciprocalEwald.apply`` (3-D: spread, FFT, multiply,
                    inverse FFT, gather)
FBFarPlanarApply    ``farfield.reciprocal_planar.PlanarReciprocalEwald.apply`` (monolayer:
                    exact k_y sum, 2-D FFTs; the thesis cell's reciprocal part)
FBLongWaveSetUp     ``solver.long_wave.LongWaveCorrection.setUp`` (K^-1 Q, B^T Q, E^-1;
                    K's own set-up nested as FBNearPCSetUp)
FBLongWaveApply     ``LongWaveCorrection.apply`` (K^-1 r and the Woodbury correction)
FBCollide           ``collisions.resolve_collisions``: the collision pass of a (stage) move
FBOverlapProj       ``collisions.project_overlaps``: the non-overlap projection (St = 0,
                    settling, the fallback of a jammed elastic sub-step)
FBOutput            ``output.TrajectoryWriter.write_step``: gather and write one frame
FBCheckpoint        ``output.TrajectoryWriter.write_checkpoint``: gather, write, fsync, rename
==================  ========================================================================

Stages split the table: ``FB Settle`` (the settling stage, `settle_bed`) and ``FB Step`` (every
`Simulation.step` outside it); the set-up before the first step (scene, initial positions, the
first solve, frame 0) stays in PETSc's ``Main Stage``.  The outermost fluidbed stage wins: the
steps of the settling simulation count in ``FB Settle``, not in ``FB Step``.

Cost (measured, petsc4py 3.18.5, docs/profiling.md): a decorated call costs 0.16 us more than
a plain one with logging off (no ``-log_view``: PETSc returns at once), 0.30 us with logging on;
a ``with event(...)`` block 0.31 / 0.48 us.  A thesis-cell step passes ~60 of them (most are
the far-field events of the ~25 operator applies): ~25 us of a ~50 ms step.

Usage::

    from .profiling import event, profiled, stage

    @profiled("FBLubAsm")
    def assemble_lubrication(...): ...

    with event("FBFarRealMult"):
        op.m_real.mult(x, y)

``event_info(names, stage)`` reads the counts and times back (``PETSc.LogEvent.getPerfInfo``;
logging must be on: ``PETSc.Log.begin()`` or ``-log_view``), as ``bench/bench_thesis_step.py``
does.  The registry below is per process, as PETSc's own event ids are (static in C): the class, all
events and both stages are registered together, in a fixed order, on the first use of any, so
their ids are the same on every rank whichever instrumented code a rank reaches first.
"""
from __future__ import annotations

import functools
from typing import Callable, Iterable

from petsc4py import PETSc

__all__ = ["EVENTS", "STAGES", "LOG_CLASS", "event", "profiled", "stage", "event_info",
           "stage_id"]

LOG_CLASS = "fluidbed"

#: the events (name -> one line on what they cover; the module docstring has the details)
EVENTS: dict[str, str] = {
    "FBStep": "Simulation.step: one time step",
    "FBSettle": "initial_conditions.settle_bed: the settling stage",
    "FBSolverSetUp": "TerminalVelocitySolver.__init__ and .update: one configuration's operators",
    "FBSolve": "TerminalVelocitySolver.solve: rhs, Krylov solve, recovery, true residual",
    "FBRecovery": "the recovery ladder of a solve that missed its target",
    "FBNearPCSetUp": "near-field preconditioner K: matrix and ASM set-up (subdomain LU/ILU)",
    "FBPairSearch": "geometry.image_pairs / image_pair_counts",
    "FBLubAsm": "lubrication.assemble_lubrication",
    "FBFarRealAsm": "farfield.real.assemble_real_space",
    "FBFarRealMult": "M_real x inside an M_inf apply",
    "FBFarRecipSetUp": "reciprocal operator: FFT plans, multiplier, set_positions",
    "FBFarRecipApply": "ReciprocalEwald.apply (3-D)",
    "FBFarPlanarApply": "PlanarReciprocalEwald.apply (monolayer)",
    "FBLongWaveSetUp": "LongWaveCorrection.setUp",
    "FBLongWaveApply": "LongWaveCorrection.apply",
    "FBCollide": "collisions.resolve_collisions",
    "FBOverlapProj": "collisions.project_overlaps",
    "FBOutput": "TrajectoryWriter.write_step",
    "FBCheckpoint": "TrajectoryWriter.write_checkpoint",
}

#: the stages
STAGES: dict[str, str] = {
    "FB Settle": "initial_conditions.settle_bed (its steps included)",
    "FB Step": "Simulation.step outside the settling",
}

# per-process registry (PETSc keeps its own event ids in C statics the same way)
_registry: dict[str, PETSc.LogEvent] = {}
_stages: dict[str, PETSc.LogStage] = {}
_active_stage: list[str] = []         # the fluidbed stage pushed, if any (at most one)


def _register() -> None:
    """Register the class, every event and every stage, in the order of EVENTS / STAGES, on the
    first use of any: the ids are then the same on every rank whatever code path comes first."""
    klass = PETSc.Log.Class(LOG_CLASS)
    for n in EVENTS:
        _registry[n] = PETSc.Log.Event(n, klass=klass)
    for n in STAGES:
        _stages[n] = PETSc.Log.Stage(n)


def _event(name: str) -> PETSc.LogEvent:
    ev = _registry.get(name)
    if ev is None:
        if not _registry:
            _register()
        ev = _registry.get(name)
        if ev is None:
            raise KeyError(f"profiling event {name!r}: not one of {sorted(EVENTS)} (add it to "
                           "profiling.EVENTS with a line on what it covers)")
    return ev


def event(name: str) -> PETSc.LogEvent:
    """The PETSc log event ``name`` (one of `EVENTS`), a context manager: ``with event(n):``
    begins and ends it (ends it also when the block raises)."""
    return _event(name)


def profiled(name: str) -> Callable:
    """Decorator: every call of the function is one occurrence of event ``name``.

    The events are registered on the first call (not at import), once per process."""
    if name not in EVENTS:
        raise KeyError(f"profiling event {name!r}: not one of {sorted(EVENTS)}")

    def deco(func: Callable) -> Callable:
        @functools.wraps(func)
        def wrapped(*args, **kwargs):
            ev = _registry.get(name) or _event(name)
            ev.begin()
            try:
                return func(*args, **kwargs)
            finally:
                ev.end()
        return wrapped
    return deco


class stage:
    """Context manager (and decorator) pushing the PETSc log stage ``name`` (one of `STAGES`)
    unless a fluidbed stage is active already (the outermost one wins)."""

    def __init__(self, name: str):
        if name not in STAGES:
            raise KeyError(f"profiling stage {name!r}: not one of {sorted(STAGES)}")
        self.name = name
        self._pushed: list[bool] = []

    def __enter__(self) -> "stage":
        push = not _active_stage
        if push:
            if not _registry:
                _register()
            _stages[self.name].push()
            _active_stage.append(self.name)
        self._pushed.append(push)
        return self

    def __exit__(self, *exc) -> None:
        if self._pushed.pop():
            _active_stage.pop()
            _stages[self.name].pop()

    def __call__(self, func: Callable) -> Callable:
        @functools.wraps(func)
        def wrapped(*args, **kwargs):
            with self:
                return func(*args, **kwargs)
        return wrapped


def stage_id(name: str) -> int:
    """PETSc's id of stage ``name`` (registered if needed): ``getPerfInfo(stage=...)``."""
    if name not in STAGES:
        raise KeyError(f"profiling stage {name!r}: not one of {sorted(STAGES)}")
    if not _registry:
        _register()
    return _stages[name].id


def event_info(names: Iterable[str] | None = None, stage: str | None = None) -> dict[str, dict]:
    """``{name: {"count": int, "time": s, ...}}`` of this rank for events ``names`` (default:
    every fluidbed event), in ``stage`` (a `STAGES` name, or None: PETSc's current stage).

    A name outside `EVENTS` is looked up as a PETSc event (``"MatMult"``, ``"KSPSolve"`` ...;
    PETSc returns the existing id of a registered name).  Needs logging on (``-log_view`` or
    ``PETSc.Log.begin()``); PETSc raises otherwise.
    """
    names = list(EVENTS) if names is None else list(names)
    sid = None if stage is None else stage_id(stage)
    out = {}
    for n in names:
        ev = _event(n) if n in EVENTS else PETSc.Log.Event(n)
        out[n] = dict(ev.getPerfInfo(stage=sid))
    return out
