"""The dynamics of the ideal fluidized bed: `Simulation`, `State`, `StepStats`.

One step of length ``dt = scene.time.dt`` (physics.md §2):

1. ``n`` equal sub-steps ``h = dt/n`` (`integrator.substeps`: no sphere moves more than
   ``time.max_displacement`` per sub-step; rk4 also keeps ``h/St`` stable).
2. Each sub-step: the scheme (`integrator.step`: exp1, exp2, rk4) advances (x, U) with the
   terminal velocity ``V(x)`` from a resistance solve (`TerminalVelocitySolver`, collective over
   ``comm``).  Intermediate stage positions are made collision-free by the same ballistic pass
   before they are solved for.  Then the collision pass (`collisions.resolve_collisions`) moves
   the spheres along the sub-step's chords with elastic collisions, applying each collision to U
   too; quasi-2D motion resets y to its initial value and zeroes U_y, V_y (the hydrodynamics
   stays 3D); positions are wrapped into the box; ``V(x_{n+1})`` is solved ("first same as
   last": it is the ``V0`` of the next sub-step and is stored in the state); St = 0 sets U = V.

Every rank holds the whole state and computes the same numbers from it (the solve returns the
global V on every rank), so trajectories do not depend on ranks beyond solver tolerance, and
all ranks take the same branches.  The state ``(step, t, positions, U, V)`` is everything a step
reads: ``Simulation(scene, state=s).run(k)`` continues a run bit-identically.

Observables (physics.md §6): ``E = (1/N_m) sum_a |U_a|^2`` and ``H = (1/N_m) sum_a z_a``
measured from the fixed layer (``(z_a - fixed_layer.z) mod Lz``; plain z without a layer).
Units: lengths in a, velocities in U0, time in a/U0, forces in 6 pi mu a U0.
"""
from __future__ import annotations

import logging
import math
import shlex
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
from petsc4py import PETSc

from . import integrator
from .collisions import ContactMemory, min_gap, resolve_collisions
from ..config import Scene
from ..errors import InputError, NonFiniteStateError
from ..geometry import Box, validate_positions, wrap
from .placement import placed_positions
from ..profiling import profiled, stage
from ..solver.terminal import TerminalVelocitySolver, dense_terminal_velocity
from ..solver.settings import SolverSettings

__all__ = ["State", "StepStats", "Simulation"]

log = logging.getLogger(__name__)


@dataclass
class State:
    """Everything needed to continue a run bit-identically.

    Attributes
    ----------
    step : int -- completed steps
    t : float -- time (a/U0)
    positions : (N, 3) float64 -- centres in the box (a), mobile spheres first, then fixed
    U : (N_mobile, 3) float64 -- particle velocities (U0)
    V : (N_mobile, 3) float64 or None -- terminal velocities at ``positions`` (U0); None means
        "not known yet" (the Simulation solves for it)
    fixed : (N,) bool -- mask of the fixed spheres
    solver_guess : (N, 3) float64 or None -- the last solve's unknown vector (V of the mobile,
        F of the fixed spheres), the Krylov initial guess of the next solve (part of the
        state so that a restart continues bit-identically)
    solver_guess_prev : (N, 3) float64 or None -- the unknown vector at the start of the
        previous (sub)step, ``prev_h`` before ``solver_guess``: the two are extrapolated
        linearly in time to the first solve of the next (sub)step
    V_prev : (N_mobile, 3) float64 or None -- the terminal velocities at the start of the
        previous (sub)step, ``prev_h`` before ``V`` (the history of the multistep "exp2ab")
    prev_h : float -- the length (a/U0) of the previous (sub)step (0: no history)
    contact_keys, contact_impulses : (K,) int64 sorted, (K,) float64 > 0, or None -- the
        normal impulses (U0) at the contacts of the last sub-step of the St = 0 non-overlap
        constraint (`collisions.ContactMemory`), the warm start of the next sub-step's
        velocity level (None: a cold start; elastic runs, St > 0, keep none)
    """

    step: int
    t: float
    positions: np.ndarray
    U: np.ndarray
    V: np.ndarray | None
    fixed: np.ndarray
    solver_guess: np.ndarray | None = None
    solver_guess_prev: np.ndarray | None = None
    V_prev: np.ndarray | None = None
    prev_h: float = 0.0
    contact_keys: np.ndarray | None = None
    contact_impulses: np.ndarray | None = None

    @property
    def n_mobile(self) -> int:
        return int((~np.asarray(self.fixed, bool)).sum())

    def copy(self) -> "State":
        return State(int(self.step), float(self.t), np.array(self.positions, np.float64),
                     np.array(self.U, np.float64),
                     None if self.V is None else np.array(self.V, np.float64),
                     np.array(self.fixed, bool),
                     None if self.solver_guess is None else np.array(self.solver_guess, np.float64),
                     None if self.solver_guess_prev is None
                     else np.array(self.solver_guess_prev, np.float64),
                     None if self.V_prev is None else np.array(self.V_prev, np.float64),
                     float(self.prev_h),
                     None if self.contact_keys is None else np.array(self.contact_keys, np.int64),
                     None if self.contact_impulses is None
                     else np.array(self.contact_impulses, np.float64))


@dataclass
class StepStats:
    """Diagnostics of one step.

    Attributes
    ----------
    step, t : the step number and time (a/U0) after the step
    E : (1/N_m) sum |U_a|^2 (U0^2)
    H : mean height of the mobile spheres above the fixed layer (a)
    iterations : Krylov iterations summed over the step's solves
    residual : residual norm of the last solve
    solves : resistance solves in the step
    wall_time : seconds
    collisions : collisions in the step (mobile-mobile plus mobile-fixed)
    min_gap : smallest surface gap (a) after the step (inf when no pair is within 2 a)
    substeps : sub-steps the step was split into
    collisions_fixed : the mobile-fixed part of ``collisions``
    contact_fallbacks : sub-steps whose elastic pass found a jammed cluster and fell back to
        the non-overlap constraint (`collisions.resolve_collisions`)
    contact_corrections : pair corrections of the constraint (St = 0 motion and fallbacks)
    """

    step: int
    t: float
    E: float
    H: float
    iterations: int
    residual: float
    solves: int
    wall_time: float
    collisions: int
    min_gap: float
    substeps: int = 1
    collisions_fixed: int = 0
    contact_fallbacks: int = 0
    contact_corrections: int = 0


def _mpi(comm):
    return comm.tompi4py() if hasattr(comm, "tompi4py") else comm


def _option_names(text: str) -> list[str]:
    """Option names (without the dash) in a PETSc options string ("-a 1 -b -c x" -> a, b, c);
    a token like "-1e-3" after a name is a value, not a name."""
    names = []
    for tok in shlex.split(text or ""):
        if tok.startswith("-") and len(tok) > 1:
            try:
                float(tok)
            except ValueError:
                names.append(tok.lstrip("-"))
    return names


def _insert_options(text: str) -> dict:
    """Insert a PETSc options string; returns {name: previous value or None} for
    `_restore_options`."""
    if not (text or "").strip():
        return {}
    opts = PETSc.Options()
    before = {n: (opts.getString(n) if opts.hasName(n) else None) for n in _option_names(text)}
    opts.insertString(text)
    return before


def _restore_options(before: dict) -> None:
    opts = PETSc.Options()
    for name, value in before.items():
        if value is None:
            if opts.hasName(name):
                opts.delValue(name)
        else:
            opts.setValue(name, value)


class Simulation:
    """Time stepping of a scene (collective over ``comm``).

    Parameters
    ----------
    scene : Scene -- validated scene (physics, accuracy, solver, time, output sections are used)
    comm : communicator (petsc4py or mpi4py); default ``PETSc.COMM_WORLD``
    writer : optional object with ``write_step(state, stats)`` (called every
        ``output.every`` steps) and ``write_checkpoint(state)`` (every
        ``output.checkpoint_every`` steps), on every rank (the writer decides who writes)
    state : optional `State` to start from (a checkpoint, or chosen initial velocities);
        default: the scene's placement (`placement.placed_positions`) at rest, ``U = 0``; a
        scene with ``particles.init = "settled"`` needs its state from the settling stage
        (`initial_conditions.initial_state`), InputError otherwise.  A state without V gets one solve; St = 0 sets ``U = V``; quasi-2D
        motion zeroes ``U_y`` and keeps each sphere's y
    log_steps : log a line every ``output.every`` steps (rank 0)

    Solves use ``TerminalVelocitySolver`` (PETSc options prefix ``fb_``), or the dense direct
    solve when ``solver.method = "direct"``; ``solver.options`` are inserted into the PETSc
    options database first.
    """

    def __init__(self, scene: Scene, comm=None, writer=None, state: State | None = None, *,
                 log_steps: bool = True):
        if not isinstance(scene, Scene):
            raise InputError(f"scene: expected a Scene, got {type(scene).__name__}")
        self.scene = scene
        self.comm = PETSc.COMM_WORLD if comm is None else comm
        self.rank = _mpi(self.comm).Get_rank()
        self.writer = writer
        self.log_steps = bool(log_steps)
        self.box = Box(scene.box.size)
        ph = scene.physics
        self.stokes = float(ph.stokes)
        self.quasi2d = ph.motion == "quasi2d"
        self.collisions = bool(ph.collisions)
        self.contact = "constraint" if self.stokes == 0.0 else "elastic"
        self.bounce_gap = float(ph.collision_gap)   # elastic bounce at 2 + gap (a)
        self._contact_fallbacks = 0           # elastic sub-steps resolved by the constraint
        self._contact_corrections = 0         # pair corrections of the constraint
        self.u_inf = np.array([0.0, 0.0, float(ph.u_inf)])
        self.total_solves = 0
        self.recoveries: dict[str, int] = {}  # solver recovery rungs used, summed over the run
        # the scene's PETSc options (solver.options) hold for this run only: inserted here,
        # removed (or restored to their earlier values) by `close`
        self._scene_options = _insert_options(scene.solver.options)
        if state is None:
            # the placement only: settling is its own stage, run before (it drives a Simulation
            # of its own: `initial_conditions.initial_state`, `fluidbed run`)
            if scene.particles.init == "settled" and scene.particles.n_mobile:
                raise InputError(
                    'particles.init = "settled": the settling stage runs before the Simulation; '
                    "pass state=fluidbed_mpi.initial_state(scene, comm)[0] (or use "
                    'particles.init = "random", "lattice" or "file")')
            x, fixed = placed_positions(scene)
            nm = int((~fixed).sum())
            state = State(0, 0.0, x, np.zeros((nm, 3)), None, fixed)
        self.state = self._checked_state(state)
        self.fixed = self.state.fixed
        self.mobile = ~self.fixed
        self.n_mobile = int(self.mobile.sum())
        self.x_fixed = np.ascontiguousarray(self.state.positions[self.fixed])
        self.y0 = self.state.positions[self.mobile, 1].copy()
        self.forces = np.tile(np.asarray(ph.gravity, float), (self.n_mobile, 1))
        self.z_ref = scene.fixed_layer.z if scene.n_fixed else 0.0
        self._its = 0
        self._res = float("nan")
        # one TerminalVelocitySolver for the run, created at the first solve and moved with
        # `update` (``-fb_solver_reuse 0``: a new solver for every solve, the FFT plans handed
        # on; the A/B of docs/solver_benchmarks.md and tests/test_solver_update.py)
        self._solver: TerminalVelocitySolver | None = None
        # every knob of the solve from the scene, typed and validated here (InputError naming
        # the field) rather than at the first solve
        self.solver_settings = SolverSettings.from_scene(scene)
        self.reuse_solver = PETSc.Options("fb_").getBool("solver_reuse", True)
        g = self.state.solver_guess
        self._guess = None if g is None else np.array(g, np.float64)
        g = self.state.solver_guess_prev
        self._guess_prev = None if g is None else np.array(g, np.float64)
        g = self.state.V_prev
        self._V_prev = None if g is None else np.array(g, np.float64)
        self._prev_h = float(self.state.prev_h)
        ck, ci = self.state.contact_keys, self.state.contact_impulses
        self._contacts = (None if ck is None or ci is None
                          else ContactMemory(np.array(ck, np.int64), np.array(ci, np.float64)))
        if self.state.V is None:
            self.state.V = self._solve(self.state.positions[self.mobile])
        if self.stokes == 0.0:
            # no inertia: the particle velocity is the terminal velocity
            self.state.U = self.state.V.copy()
        if self.quasi2d:
            # in-plane motion: a given U_y (e.g. random initial velocities) is dropped
            self.state.U[:, 1] = 0.0
            self.state.V[:, 1] = 0.0
        if self.rank == 0:
            log.info("simulation: %d mobile + %d fixed spheres, box %s, %s, St = %g, u_inf = %g, "
                     "hydrodynamics %s%s, scheme %s, dt = %g, collisions %s, %d rank(s)",
                     self.n_mobile, int(self.fixed.sum()), tuple(scene.box.size), ph.motion,
                     self.stokes, ph.u_inf, ph.hydrodynamics,
                     " + lubrication" if ph.lubrication else "", scene.time.scheme,
                     scene.time.dt, "on" if self.collisions else "off", _mpi(self.comm).Get_size())

    # -- input checks ---------------------------------------------------------------------

    def _checked_state(self, state: State) -> State:
        """A validated private copy of ``state`` (InputError naming the field)."""
        sc = self.scene
        if not isinstance(state, State):
            raise InputError(f"state: expected a State, got {type(state).__name__}")
        s = state.copy()
        n = sc.n_total
        if s.fixed.shape != (n,):
            raise InputError(f"state.fixed: expected shape ({n},) for the scene's {n} spheres "
                             f"(particles.n_mobile + fixed layer), got {s.fixed.shape}")
        nm = int((~s.fixed).sum())
        if nm != sc.particles.n_mobile:
            raise InputError(f"state.fixed: {nm} mobile spheres, but particles.n_mobile = "
                             f"{sc.particles.n_mobile}")
        s.positions = validate_positions(s.positions, self.box, name="state.positions")
        if s.positions.shape[0] != n:
            raise InputError(f"state.positions: expected shape ({n}, 3), got {s.positions.shape}")
        for name in ("U", "V", "V_prev"):
            a = getattr(s, name)
            if a is None:
                if name == "U":
                    raise InputError("state.U: missing (expected (N_mobile, 3) velocities, U0)")
                continue
            if a.shape != (nm, 3):
                raise InputError(f"state.{name}: expected shape ({nm}, 3), got {a.shape}")
            if not np.all(np.isfinite(a)):
                raise InputError(f"state.{name}: must be finite (no NaN/inf)")
        if not (math.isfinite(s.t) and s.step >= 0):
            raise InputError(f"state.step = {s.step}, state.t = {s.t}: need step >= 0, finite t")
        for name in ("solver_guess", "solver_guess_prev"):
            g = getattr(s, name)
            if g is not None and (g.shape != (n, 3) or not np.all(np.isfinite(g))):
                raise InputError(f"state.{name}: expected finite shape ({n}, 3) or None, got "
                                 f"{g.shape}")
        if not (math.isfinite(s.prev_h) and s.prev_h >= 0.0):
            raise InputError(f"state.prev_h = {s.prev_h}: must be finite and >= 0 (a/U0)")
        ck, ci = s.contact_keys, s.contact_impulses
        if (ck is None) != (ci is None):
            raise InputError("state.contact_keys, state.contact_impulses: give both or neither")
        if ck is not None and (ck.ndim != 1 or ci.shape != ck.shape
                               or not np.all(np.isfinite(ci)) or np.any(ci < 0.0)
                               or np.any(np.diff(ck) <= 0)):
            raise InputError(f"state.contact_keys {ck.shape}, state.contact_impulses {ci.shape}: "
                             "expected equal 1-D shapes, keys strictly increasing, impulses "
                             "finite and >= 0 (U0)")
        return s

    # -- terminal velocity ----------------------------------------------------------------

    def _full(self, xm: np.ndarray) -> np.ndarray:
        x = np.empty((self.fixed.size, 3))
        x[self.mobile] = xm
        x[self.fixed] = self.x_fixed
        return x

    def _solve(self, xm: np.ndarray) -> np.ndarray:
        """Terminal velocities V (N_m, 3) of the mobile spheres at wrapped positions ``xm``."""
        sc = self.scene
        if self.n_mobile == 0:                    # a fixed layer alone: nothing moves
            return np.zeros((0, 3))
        x = self._full(xm)
        if sc.solver.method == "direct":
            st = self.solver_settings
            V, _ = dense_terminal_velocity(x, self.box, self.forces, self.fixed, self.u_inf,
                                           lubrication=st.lubrication,
                                           hydrodynamics=st.hydrodynamics,
                                           lub_cutoff=st.lub_cutoff)
            its, res = 0, 0.0
        else:
            s = self._solver
            if s is not None and self.reuse_solver:
                # one solver for the run, moved to the new positions (its Krylov solvers, work
                # vectors and FFT plans kept: docs/solver_benchmarks.md "One solver per run")
                s.update(x)
            else:
                recip = inner_recip = None
                if s is not None:
                    # the FFT plans depend on the box, the tolerance and whether the spheres
                    # form one plane: handed on, used by the new solver if they fit
                    recip, inner_recip = s.take_reciprocal(), s.take_inner_reciprocal()
                    s.destroy()
                    self._solver = None
                s = TerminalVelocitySolver(self.comm, x, self.box, self.fixed,
                                           self.solver_settings, recip=recip,
                                           inner_recip=inner_recip)
                s.adopt_reciprocals(recip, inner_recip)
                self._solver = s
            # the previous solution is a good initial guess: positions move little per step
            V, info = s.solve(self.forces, self.u_inf, guess=self._guess)
            self._guess = info.get("solution")
            its, res = int(info["iterations"]), float(info["residual"])
            for rung, n in info.get("recoveries", {}).items():
                self.recoveries[rung] = self.recoveries.get(rung, 0) + n
        self._its += its
        self._res = res
        self.total_solves += 1
        V = np.array(V, dtype=np.float64)
        if self.quasi2d:
            V[:, 1] = 0.0
        return V

    def _extrapolated_guess(self, z0, h: float, scheme: str):
        """Krylov initial guess for the first solve of a sub-step of length ``h`` from ``x``.

        The unknowns (V of the mobile, F of the fixed spheres) are smooth in time, so the
        linear extrapolation ``z0 + c (z0 - z_prev)`` of the values at the starts of this and the
        previous sub-step, to the time of the first solve (``t + h`` for exp1/exp2, ``t + h/2``
        for rk4), starts GMRES closer than ``z0`` itself.  The answer does not depend on the
        guess beyond the solver tolerance; the history is part of `State`, so restarts stay
        bit-identical.
        """
        if z0 is None or self._guess_prev is None or not self._prev_h > 0.0:
            return z0
        c = (0.5 if scheme == "rk4" else 1.0) * h / self._prev_h
        return z0 + c * (z0 - self._guess_prev)

    def _collide(self, x0: np.ndarray, dx: np.ndarray, h: float, carried=None,
                 final: bool = False):
        # St = 0: no inertia, an elastic bounce means nothing; the hard core is a non-overlap
        # constraint on the overdamped move (resting contacts stay at rest), warm-started from
        # the contact impulses of the last sub-step's final move (a scheme's stage moves read
        # them, ``final`` (the move the step keeps) replaces them)
        constraint = self.contact == "constraint"
        res = resolve_collisions(x0, dx / h, h, self.box, self.x_fixed, quasi2d=self.quasi2d,
                                 carried=carried, contact=self.contact,
                                 memory=self._contacts if constraint else None,
                                 bounce_gap=self.bounce_gap)
        if final and constraint and res.contacts is not None:
            self._contacts = res.contacts
        self._contact_fallbacks += int(res.fallback)
        self._contact_corrections += res.corrections
        return res

    def _velocity_field(self, x0: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
        """V(x) for the scheme's stage positions, which start from the sub-step start ``x0``."""
        def field_(xs: np.ndarray) -> np.ndarray:
            xs = np.array(xs, dtype=np.float64)
            if self.quasi2d:
                xs[:, 1] = self.y0
            if self.collisions:
                xs = self._collide(x0, xs - x0, 1.0).positions
            return self._solve(wrap(xs, self.box))
        return field_

    # -- stepping -------------------------------------------------------------------------

    @stage("FB Step")
    @profiled("FBStep")
    def step(self) -> StepStats:
        """Advance one step of ``time.dt`` (collective); returns its `StepStats`."""
        t_start = time.perf_counter()
        sc = self.scene
        tm = sc.time
        st = self.state
        self._its, self._res = 0, float("nan")
        solves0 = self.total_solves
        fb0, corr0 = self._contact_fallbacks, self._contact_corrections
        x = np.ascontiguousarray(st.positions[self.mobile])
        U, V = st.U, st.V
        n = integrator.substeps(U, V, tm.dt, self.stokes, tm.max_displacement, tm.scheme)
        h = tm.dt / n
        n_mm = n_mf = 0
        for _ in range(n):
            z0 = self._guess                  # the solve's unknowns at x (start of the sub-step)
            self._guess = self._extrapolated_guess(z0, h, tm.scheme)
            x1, U1, _solves = integrator.step(tm.scheme, x, U, h, self.stokes,
                                              self._velocity_field(x), V0=V,
                                              V_prev=self._V_prev, h_prev=self._prev_h)
            V_start = V
            if self.collisions:
                res = self._collide(x, x1 - x, h, carried=None if self.stokes == 0.0 else U1,
                                    final=True)
                x1 = res.positions
                if res.carried is not None:
                    U1 = res.carried
                n_mm += res.mobile
                n_mf += res.fixed
            if self.quasi2d:
                x1[:, 1] = self.y0
                U1[:, 1] = 0.0
            x = wrap(x1, self.box)
            if self.quasi2d:
                x[:, 1] = self.y0
            V = self._solve(x)
            U = V.copy() if self.stokes == 0.0 else U1
            # the history of both the warm start and exp2ab: this sub-step's start values
            self._guess_prev, self._V_prev, self._prev_h = z0, V_start, h
        positions = self._full(x)
        if not (np.all(np.isfinite(positions)) and np.all(np.isfinite(U))
                and np.all(np.isfinite(V))):
            # every rank holds the same state, so every rank raises here together
            raise NonFiniteStateError(
                f"step {st.step + 1} (t = {(st.step + 1) * tm.dt:g}): the state became "
                "non-finite (NaN/inf); the last finite state is that of step "
                f"{st.step}; lower time.dt or time.max_displacement")
        # t from the step count: accumulating t + dt drifts (4.999999999999998 after 50 steps)
        self.state = State(st.step + 1, (st.step + 1) * tm.dt, positions, U, V, self.fixed,
                           solver_guess=self._guess, solver_guess_prev=self._guess_prev,
                           V_prev=self._V_prev, prev_h=self._prev_h,
                           contact_keys=None if self._contacts is None else self._contacts.keys,
                           contact_impulses=None if self._contacts is None
                           else self._contacts.impulses)
        stats = StepStats(
            step=self.state.step, t=self.state.t, E=self.energy(U), H=self.height(x),
            iterations=self._its, residual=self._res, solves=self.total_solves - solves0,
            wall_time=time.perf_counter() - t_start, collisions=n_mm + n_mf,
            min_gap=min_gap(positions, self.box, self.fixed, self.quasi2d), substeps=n,
            collisions_fixed=n_mf, contact_fallbacks=self._contact_fallbacks - fb0,
            contact_corrections=self._contact_corrections - corr0)
        out = sc.output
        if self.writer is not None:
            if self.state.step % out.every == 0:
                self.writer.write_step(self.state, stats)
            if self.state.step % out.checkpoint_every == 0:
                self.writer.write_checkpoint(self.state)
        if self.log_steps and self.rank == 0 and self.state.step % out.every == 0:
            log.info("step %d t %.4g E %.4g H %.4g its %d solves %d substeps %d collisions %d "
                     "contact fallbacks %d corrections %d min gap %.3g wall %.3g s", stats.step,
                     stats.t, stats.E, stats.H, stats.iterations, stats.solves, stats.substeps,
                     stats.collisions, stats.contact_fallbacks, stats.contact_corrections,
                     stats.min_gap, stats.wall_time)
        return stats

    def solver_record(self) -> dict:
        """What the run's solver uses (`TerminalVelocitySolver.describe`), after its first
        solve; {"method": "direct"} for the dense path."""
        if self._solver is None:
            return {"method": self.scene.solver.method}
        return self._solver.describe()

    def close(self) -> None:
        """Free the run's solver (its PETSc objects and FFT plans; collective; idempotent) and
        take the scene's ``solver.options`` out of the PETSc options database again."""
        if self._solver is not None:
            self._solver.destroy()
            self._solver = None
        _restore_options(self._scene_options)
        self._scene_options = {}

    def run(self, n_steps: int | None = None,
            callback: Callable[[State, StepStats], Any] | None = None) -> State:
        """Run ``n_steps`` steps (default: up to ``time.t_end``, i.e. ``time.n_steps`` in all).

        ``callback(state, stats)`` is called after every step; a truthy return stops the run.
        Returns the final `State` (also ``self.state``).
        """
        if n_steps is None:
            n_steps = max(0, self.scene.time.n_steps - self.state.step)
        if not (isinstance(n_steps, (int, np.integer)) and n_steps >= 0):
            raise InputError(f"n_steps = {n_steps!r}: must be an integer >= 0")
        for _ in range(int(n_steps)):
            stats = self.step()
            if callback is not None and callback(self.state, stats):
                break
        return self.state

    # -- observables ----------------------------------------------------------------------

    def energy(self, U: np.ndarray | None = None) -> float:
        """``E = (1/N_m) sum_a |U_a|^2`` (U0^2)."""
        U = self.state.U if U is None else U
        return float(np.einsum("ij,ij->", U, U) / max(1, U.shape[0]))

    def height(self, xm: np.ndarray | None = None) -> float:
        """``H``: mean height of the mobile spheres above the fixed layer (a)."""
        xm = self.state.positions[self.mobile] if xm is None else xm
        if xm.shape[0] == 0:
            return 0.0
        return float(np.mean(np.mod(xm[:, 2] - self.z_ref, self.box.L[2])))
