"""The settling stage: a scene's mobile spheres settled onto the fixed layer by the model itself
(u_inf = 0, St = 0, pure Stokesian dynamics), as the thesis prepared its beds, or free draining
(``particles.settle_hydrodynamics = "stokes_drag"``); its outcome (`SettleResult`) and the
settled-bed cache.

``particles.init = "settled"``: the random placement (`placement`) is settled until the mean
drift speed of the constrained motion's ``SETTLE_WINDOW``-step mean positions is below
``SETTLE_TOL`` or ``particles.settle_steps`` steps are done (a bounded cost; how it ended is
logged and recorded); cached per scene (`settle_cache_dir`).
``particles.settle_hydrodynamics`` says how the spheres move meanwhile:
``"model"`` (default) the scene's own hydrodynamics, ``"stokes_drag"`` free draining (``V = F``
for each sphere, no solve: the collision pass is the whole cost, what makes 1e4-1e5 spheres
affordable; the end state is again a frictionless packed bed at rest on the fixed layer).
A `Simulation` drives it, so this module sits above `simulation` (and `simulation` never
imports it).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import time
from pathlib import Path

import numpy as np

from ..config import Scene
from ..geometry import Box, wrap
from ..profiling import profiled, stage
from .placement import placed_mobile_positions
from .simulation import Simulation, State

__all__ = ["settle", "settle_bed", "cached_settled_bed", "SettleResult", "settle_cache_dir", "settle_key",
           "SETTLE_TOL", "SETTLE_WINDOW", "SETTLE_MAX_STEPS", "SETTLE_DT",
           "SETTLE_MAX_DISPLACEMENT"]

log = logging.getLogger(__name__)

#: "settled": stop when the mean drift speed of the spheres' time-averaged positions (mean over
#: the last SETTLE_WINDOW steps against the mean over the SETTLE_WINDOW before, `_drift_speed`)
#: drops below this (U0)
SETTLE_TOL = 1e-3
#: "settled": the averaging window (steps of SETTLE_DT).  Why averaged positions: a frictionless
#: bed at rest under the non-overlap constraint need not reach a per-step speed of SETTLE_TOL.
#: Each step the spheres are moved into their contacts (by up to 1 a free draining) and
#: projected back (`collisions.project_overlaps`), which can leave them ~0.01-0.1 a from where
#: they were without any net motion (measured before the constraint's contact impulses were
#: warm-started (SETTLE_VERSION 5), 32 spheres on a 4 x 4 lattice: the per-step speed stayed at
#: 0.03-0.13 U0 free draining, 0.01 U0 with the model, for 200 steps after the height stopped
#: changing; 0.01-0.06 U0 for bed3d and bed3d_1e4.  Since then the model's beds come to rest,
#: one step's speed 5e-8 U0 for the 32 spheres, 1e-5 thesis_cell, 1e-3 bed3d, while free
#: draining still jiggles at ~0.05 U0).  That jiggle averages out over a
#: window, while a bed still compacting (or a sphere still falling) moves its mean position by
#: its speed times the window and is not stopped.  Measured on that bed (tol 0, 300 steps): the
#: drift settles at 2-4e-4 U0 with the model (converged at step 109) and at 0.6-1.3e-3 U0 free
#: draining (the jiggle's residual is at SETTLE_TOL there, with bursts of 6e-3 when a sphere
#: slips into a lower seat: converged at step 140); the end-to-end displacement over 20 steps,
#: tried first, left 2-7e-3 U0 free draining.
SETTLE_WINDOW = 25
#: "settled": at most this many settling steps of SETTLE_DT (the bound on its cost)
SETTLE_MAX_STEPS = 500
#: "settled": step (a/U0) and largest move per sub-step (a) of the settling run; collisions
#: are exact at any step, and only the end state (a packed bed) matters, so both are coarse
SETTLE_DT = 1.0
SETTLE_MAX_DISPLACEMENT = 0.5
#: "settled": version of the settling algorithm, part of the cache key (bump when the
#: settled bed of a scene changes: 2 = the non-overlap constraint replaced elastic bounces,
#: 3 = the criterion is the constrained motion's speed, 4 = the drift of its SETTLE_WINDOW-step
#: mean positions, 5 = the constraint's contact impulses warm-started from sub-step to sub-step:
#: the beds come to rest without the jiggle that compacted them, ~0.2 a higher, in fewer steps)
SETTLE_VERSION = 5
#: modules whose source is part of the cache key
#: (paths relative to the package folder fluidbed_mpi/)
_SETTLE_CODE = ("dynamics/settling.py", "dynamics/placement.py", "dynamics/packing.py",
                "dynamics/collisions.py", "dynamics/simulation.py", "dynamics/integrator.py",
                "nearfield/lubrication.py", "nearfield/two_sphere.py", "solver/terminal.py",
                "solver/operators.py", "solver/recovery.py", "solver/dense.py",
                "solver/options.py",
                "solver/preconditioners/near_field.py", "solver/preconditioners/two_level.py")
_PACKAGE_DIR = Path(__file__).resolve().parents[1]
#: "settled": the far-field tolerance of the settling run is at least this (cheaper solves)
SETTLE_MIN_TOL = 1e-3


@dataclasses.dataclass
class SettleResult:
    """How a settling run ended (recorded in the trajectory's ``run_info_json``).

    Attributes
    ----------
    positions : (N_mobile, 3) float64 -- settled centres (a)
    status : str -- why it stopped (``converged: ...`` or ``step budget reached: ...``)
    converged : bool -- the drift speed (``mean_speed``) below the target
    steps : int -- settling steps of ``SETTLE_DT`` (0 when read from the cache)
    t : float -- settling time (a/U0)
    mean_speed : float -- final mean drift speed of the time-averaged positions (`_drift_speed`
        over the last 2 W steps, W = ``window``; U0; before the first step: (1/N) sum |V_a|);
        the criterion
    step_speed : float -- the same over the last step alone (includes the constraint's jiggle
        at the CONTACT_GAP scale; NaN before the first step)
    hydrodynamics : str -- ``particles.settle_hydrodynamics`` of the settling run ("model":
        the scene's physics.hydrodynamics; "stokes_drag": free draining)
    tol : float -- its target (U0)
    height : float -- final mean height of the mobile spheres above the fixed layer (a)
    solves : int -- resistance solves
    wall_time : float -- seconds (of the run that settled it, also when cached)
    cache_file : str -- where the settled bed is cached ("" when caching is off)
    from_cache : bool -- this run read the bed from the cache instead of settling it
    """

    positions: np.ndarray
    status: str
    converged: bool
    steps: int
    t: float
    mean_speed: float
    tol: float
    height: float
    solves: int
    wall_time: float
    cache_file: str = ""
    from_cache: bool = False
    hydrodynamics: str = "model"
    step_speed: float = float("nan")
    window: int = SETTLE_WINDOW

    def record(self) -> dict:
        """The JSON-serialisable outcome (everything but the positions)."""
        d = dataclasses.asdict(self)
        d.pop("positions")
        return d


def settle_cache_dir() -> Path | None:
    """Folder of the settled-bed cache: ``$FLUIDBED_CACHE_DIR`` if set (``""`` or ``"off"``
    turns caching off), else ``$XDG_CACHE_HOME/fluidbed_mpi/settled`` (``~/.cache/...``)."""
    env = os.environ.get("FLUIDBED_CACHE_DIR")
    if env is not None:
        return None if env.strip() in ("", "off", "0") else Path(env) / "settled"
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "fluidbed_mpi" / "settled"


def settle_key(scene: Scene, max_steps: int, tol: float) -> str:
    """Hash of everything the settled bed depends on (and nothing it does not: u_inf, St, the
    time section and the output are not used by the settling run)."""
    d = scene.to_dict()
    # (particles.settle_hydrodynamics is in the particles section, so in the key)
    keyed = {"version": SETTLE_VERSION, "box": d["box"], "fixed_layer": d["fixed_layer"],
             "particles": {k: v for k, v in d["particles"].items() if k not in ("init", "file")},
             "physics": {k: d["physics"][k] for k in ("hydrodynamics", "lubrication", "motion",
                                                      "gravity")},
             "accuracy": d["accuracy"], "solver_method": d["solver"]["method"],
             "settle": [SETTLE_DT, SETTLE_MAX_DISPLACEMENT, SETTLE_MIN_TOL, int(max_steps),
                        float(tol)]}
    if scene.particles.settle_hydrodynamics == "stokes_drag":
        # free draining solves nothing: the scene's hydrodynamics, accuracy and solver do not
        # reach the settled bed (a run of bed3d_1e5 with another Ewald split must not settle
        # its 1e5 spheres again)
        for k in ("accuracy", "solver_method"):
            del keyed[k]
        for k in ("hydrodynamics", "lubrication"):
            del keyed["physics"][k]
    # and the code that moves the spheres: an edit of these modules settles anew
    h = hashlib.sha256(json.dumps(keyed, sort_keys=True, default=str).encode())
    for mod in _SETTLE_CODE:
        h.update((_PACKAGE_DIR / mod).read_bytes())
    return h.hexdigest()[:24]


def _read_cache(path: Path, nm: int):
    try:
        with np.load(path, allow_pickle=False) as z:
            x = np.array(z["positions"], np.float64)
            rec = json.loads(str(z["record"]))
        if x.shape == (nm, 3) and np.all(np.isfinite(x)):
            return x, rec
    except Exception as exc:   # a damaged cache entry is settled again, never trusted
        log.warning("settled-bed cache %s unreadable (%s): settling again", path, exc)
    return None


def _write_cache(path: Path, res: "SettleResult") -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        with open(tmp, "wb") as fh:
            np.savez(fh, positions=res.positions, record=json.dumps(res.record()))
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:     # a cache is a convenience: a read-only home costs a re-settle
        log.warning("settled-bed cache %s not written: %s", path, exc)


def _comms(comm):
    """(petsc4py or mpi4py comm as given, default PETSc.COMM_WORLD; its mpi4py communicator)."""
    if comm is None:
        from petsc4py import PETSc
        comm = PETSc.COMM_WORLD
    return comm, (comm.tompi4py() if hasattr(comm, "tompi4py") else comm)


def cached_settled_bed(scene: Scene, comm=None, max_steps: int = SETTLE_MAX_STEPS,
                       tol: float = SETTLE_TOL) -> "SettleResult | None":
    """The `settle_bed` result of ``scene`` from the cache (rank 0 reads it, every rank gets its
    bytes; collective), or None when caching is off or the cache has no valid entry."""
    comm, mcomm = _comms(comm)
    rank0 = mcomm.Get_rank() == 0
    folder = settle_cache_dir()
    if folder is None:
        return None
    path = folder / f"{settle_key(scene, max_steps, tol)}.npz"
    hit = _read_cache(path, scene.particles.n_mobile) if (rank0 and path.exists()) else None
    hit = mcomm.bcast(hit, root=0)
    if hit is None:
        return None
    x, rec = hit
    rec = dict(rec, cache_file=str(path), from_cache=True)
    res = SettleResult(positions=x, **{k: rec[k] for k in rec if k != "positions"})
    if rank0:
        log.info("settled initial bed read from the cache %s (%s after %d steps)", path,
                 res.status, res.steps)
    return res


def _drift_speed(track: list, dt: float) -> float:
    """Mean drift speed (U0) of the spheres' time-averaged positions: ``track`` holds the last
    ``n`` unwrapped configurations ((N, 3) each, one per step of ``dt``); the mean over its
    newer half minus the mean over its older half, per sphere, over the time between the two
    halves' centres (n/2 steps), averaged over the spheres.  With fewer than two configurations
    in each half: the end-to-end displacement over the track instead."""
    n = len(track)
    if n < 4:
        return float(np.mean(np.linalg.norm(track[-1] - track[0], axis=1))) / ((n - 1) * dt)
    h = n // 2
    older = np.mean(track[n - 2 * h:n - h], axis=0)
    newer = np.mean(track[n - h:], axis=0)
    return float(np.mean(np.linalg.norm(newer - older, axis=1))) / (h * dt)


@stage("FB Settle")
@profiled("FBSettle")
def settle_bed(scene: Scene, x_mobile: np.ndarray | None, x_fixed: np.ndarray, comm=None,
               max_steps: int = SETTLE_MAX_STEPS, tol: float = SETTLE_TOL,
               progress=None, cache: bool = True) -> SettleResult:
    """Let the mobile spheres settle under gravity with the model itself (u_inf = 0, St = 0).

    Pure Stokesian dynamics (exp1, U = V) with the scene's hydrodynamics, or with
    ``particles.settle_hydrodynamics = "stokes_drag"`` free draining (``V = F``: every sphere
    falls at U0 until it rests on others; no hydrodynamic solve, the collision pass is the
    whole cost; the same constraint, steps and criterion); the hard core is the
    non-overlap constraint of overdamped motion (`collisions.project_overlaps`: spheres come
    to rest on each other, no bounces); steps of ``SETTLE_DT`` split so that no sphere moves
    more than ``SETTLE_MAX_DISPLACEMENT`` per sub-step.  The criterion: after at least
    2 W steps (W = SETTLE_WINDOW), the mean drift speed of the time-averaged positions
    (`_drift_speed`: the mean over the last W steps minus the mean over the W before, per sphere,
    over W dt) below ``tol`` (converged; why averaged: see SETTLE_WINDOW), else the step budget
    ``max_steps`` ends it (status says so, ``converged`` False, a warning is logged).
    Deterministic, so all ranks stop together.

    ``progress(dict)``, if given, is called on rank 0 after every step with ``step``,
    ``max_steps``, ``t``, ``mean_speed`` (the drift speed, over the steps so far while fewer
    than 2 W), ``step_speed`` (the last step's), ``tol``, ``height``.  With ``cache`` the settled
    bed is kept in `settle_cache_dir` under `settle_key` (rank 0 reads and writes it; every rank
    gets rank 0's bytes), so the next run of the same scene does not settle again.
    ``x_mobile = None``: the scene's placement (`placement.placed_mobile_positions`), made only
    when the bed is not read from the cache (~0.4 s of hard-sphere Monte Carlo in the thesis
    cell).
    """
    comm, mcomm = _comms(comm)
    rank0 = mcomm.Get_rank() == 0
    s = scene
    if cache:
        res = cached_settled_bed(s, comm, max_steps, tol)
        if res is not None:
            return res
    if x_mobile is None:
        x_mobile = placed_mobile_positions(s)
    nm = x_mobile.shape[0]
    folder = settle_cache_dir() if cache else None
    path = None if folder is None else folder / f"{settle_key(s, max_steps, tol)}.npz"
    t_start = time.perf_counter()
    # St = 0: the hard core is the non-overlap constraint, which has no bounce gap
    settle_phys = dataclasses.replace(s.physics, u_inf=0.0, stokes=0.0, collisions=True,
                                      collision_gap=0.0)
    if s.particles.settle_hydrodynamics == "stokes_drag":
        # free draining: the solver's own R = I path (V = F + u_inf, u_inf = 0 here)
        settle_phys = dataclasses.replace(settle_phys, hydrodynamics="stokes_drag",
                                          lubrication=False)
    settle_scene = dataclasses.replace(
        s,
        physics=settle_phys,
        accuracy=dataclasses.replace(s.accuracy, tol=max(s.accuracy.tol, SETTLE_MIN_TOL)),
        time=dataclasses.replace(s.time, scheme="exp1", dt=SETTLE_DT,
                                 t_end=max(SETTLE_DT, max_steps * SETTLE_DT),
                                 max_displacement=SETTLE_MAX_DISPLACEMENT),
        particles=dataclasses.replace(s.particles, init="random"))
    x = np.vstack([x_mobile, x_fixed])
    fixed = np.r_[np.zeros(nm, bool), np.ones(x_fixed.shape[0], bool)]
    state0 = State(step=0, t=0.0, positions=wrap(x, Box(s.box.size)), U=np.zeros((nm, 3)),
                   V=None, fixed=fixed)
    sim = Simulation(settle_scene, comm=comm, state=state0, log_steps=False)
    box = Box(s.box.size)
    try:
        # The criterion is how the spheres actually move (the constrained displacements, minimum
        # image), not |V|: a sphere resting on others under the constraint keeps a terminal
        # velocity into its contact (V ~ gap/lubrication) that the constraint cancels; and their
        # drift over windows of steps, not one step's jiggle (SETTLE_WINDOW)
        mean_v = float(np.mean(np.linalg.norm(sim.state.V, axis=1)))
        step_v = float("nan")
        steps = 0
        # the unwrapped path: each step's minimum-image move added to the previous position,
        # so a sphere crossing the periodic boundary is not counted as a jump of L
        track = [sim.state.positions[:nm].copy()]
        while (steps < 2 * SETTLE_WINDOW or mean_v >= tol) and steps < max_steps:
            x_before = sim.state.positions[:nm].copy()
            sim.step()
            steps += 1
            dx = sim.state.positions[:nm] - x_before
            dx -= box.L * np.round(dx / box.L)
            step_v = float(np.mean(np.linalg.norm(dx, axis=1))) / SETTLE_DT
            track.append(track[-1] + dx)
            if len(track) > 2 * SETTLE_WINDOW:
                track.pop(0)
            mean_v = _drift_speed(track, SETTLE_DT)
            if progress is not None and rank0:
                progress({"step": steps, "max_steps": int(max_steps), "t": sim.state.t,
                          "mean_speed": mean_v, "step_speed": step_v, "tol": float(tol),
                          "height": sim.height()})
    finally:
        sim.close()
    converged = steps >= 2 * SETTLE_WINDOW and mean_v < tol
    over = f"of the mean positions over {SETTLE_WINDOW}-step windows"
    status = (f"converged: mean drift speed {mean_v:.3g} U0 {over} below {tol:g}" if converged
              else f"step budget reached: {max_steps} steps, mean drift speed {mean_v:.3g} U0 "
                   f"{over} still above {tol:g}")
    res = SettleResult(positions=np.ascontiguousarray(sim.state.positions[:nm]), status=status,
                       converged=converged, steps=steps, t=float(sim.state.t),
                       mean_speed=mean_v, tol=float(tol), height=float(sim.height()),
                       solves=int(sim.total_solves),
                       wall_time=float(mcomm.bcast(time.perf_counter() - t_start, root=0)),
                       cache_file="" if path is None else str(path),
                       hydrodynamics=s.particles.settle_hydrodynamics, step_speed=step_v)
    if rank0:
        (log.info if converged else log.warning)(
            "settled initial bed (%s): %s after %d steps of %g a/U0 (t = %g), %d solves, mean "
            "height %.3f a, %.1f s", res.hydrodynamics, status, steps, SETTLE_DT, res.t,
            res.solves, res.height, res.wall_time)
        if path is not None:
            _write_cache(path, res)
    return res


def settle(scene: Scene, x_mobile: np.ndarray, x_fixed: np.ndarray, comm=None,
           max_steps: int = SETTLE_MAX_STEPS, tol: float = SETTLE_TOL) -> np.ndarray:
    """The settled centres ``(N_mobile, 3)`` of `settle_bed` (uncached)."""
    return settle_bed(scene, x_mobile, x_fixed, comm, max_steps, tol, cache=False).positions
