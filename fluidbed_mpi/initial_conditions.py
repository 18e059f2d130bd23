"""Initial positions of a scene: the fixed layer and the mobile spheres (physics.md §1, §4).

`initial_positions(scene, comm)` returns ``(positions, fixed)``: positions ``(N_total, 3)``
float64 in a, inside the box, mobile spheres first (``0..n_mobile-1``) then the fixed layer,
and the ``(N_total,)`` bool mask of the fixed spheres.  Everything is computed from the scene
alone (random numbers from ``particles.seed``, serially, in global index order), so every rank
gets bit-identical arrays whatever ``comm.size`` is.

Fixed layer (``fixed_layer``)
    ``"line"``: ``count[0]`` spheres at ``x = (k + 1/2) Lx/count[0]``, ``y = Ly/2``,
    ``z = fixed_layer.z`` (thesis cell: x = 1.7 + 3.4 k, k = 0..9).
    ``"lattice"``: ``x = (i + 1/2) Lx/count[0]``, ``y = (j + 1/2) Ly/count[1]``, same z.

Mobile spheres (``particles.init``)
    ``"random"``: `packing.random_hard_spheres` (equilibrium hard spheres) with centres in
    ``particles.region_z`` (default: the whole height clear of the layer, ``|z - z_layer| >= 2``
    periodically), at ``y = Ly/2`` for quasi-2D motion; when ``region_z`` reaches the layer,
    overlaps with it are then removed by push-apart moves of the mobile spheres only.
    ``"lattice"``: a simple cubic (quasi-2D: square, at ``y = Ly/2``) lattice filled x first,
    then y, then upwards from the bottom of the placement range, horizontal spacing
    ``L/floor(L/2.2)``, vertical spacing ``LATTICE_SPACING`` = 2.2.
    ``"file"``: a ``.npy`` array ``(n_mobile, 3)`` (mobile spheres only) or ``(n_total, 3)``
    (the fixed rows must then match the layer built from the scene); wrapped into the box.
    ``"settled"``: ``"random"``, then settled by the model itself at ``u_inf = 0`` and St = 0
    (pure Stokesian dynamics, `settle_bed`), as in the thesis, until the mean terminal speed is
    below ``SETTLE_TOL`` or ``SETTLE_MAX_STEPS`` steps are done (a bounded cost; how it ended
    is logged and recorded); cached per scene (`settle_cache_dir`).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
import time
from pathlib import Path

import numpy as np

from .config import Scene
from .errors import InputError
from .geometry import Box, image_pairs, wrap
from .packing import random_hard_spheres

__all__ = ["initial_positions", "fixed_layer_positions", "mobile_positions", "settle",
           "settle_bed", "cached_settled_bed", "SettleResult", "settle_cache_dir", "settle_key",
           "LATTICE_SPACING", "SETTLE_TOL", "SETTLE_MAX_STEPS", "SETTLE_DT",
           "SETTLE_MAX_DISPLACEMENT"]

log = logging.getLogger(__name__)

#: centre spacing of the "lattice" initial placement (a): a gap of 0.2 a between neighbours
LATTICE_SPACING = 2.2
#: "settled": stop when the mean speed (1/N) sum |dx_a|/dt of a step drops below this (U0)
SETTLE_TOL = 1e-3
#: "settled": at most this many settling steps of SETTLE_DT (the bound on its cost)
SETTLE_MAX_STEPS = 500
#: "settled": step (a/U0) and largest move per sub-step (a) of the settling run; collisions
#: are exact at any step, and only the end state (a packed bed) matters, so both are coarse
SETTLE_DT = 1.0
SETTLE_MAX_DISPLACEMENT = 0.5
#: "settled": version of the settling algorithm, part of the cache key (bump when the
#: settled bed of a scene changes: 2 = the non-overlap constraint replaced elastic bounces,
#: 3 = the criterion is the constrained motion's speed)
SETTLE_VERSION = 3
#: modules whose source is part of the cache key
_SETTLE_CODE = ("initial_conditions.py", "packing.py", "collisions.py", "simulation.py", "integrator.py",
                "lubrication.py", "resistance_functions.py", "resistance_solve.py")
#: "settled": the far-field tolerance of the settling run is at least this (cheaper solves)
SETTLE_MIN_TOL = 1e-3


def _rank0(comm) -> bool:
    if comm is None:
        return True
    mpi = comm.tompi4py() if hasattr(comm, "tompi4py") else comm
    return mpi.Get_rank() == 0


def fixed_layer_positions(scene: Scene) -> np.ndarray:
    """Centres of the fixed layer, ``(n_fixed, 3)`` float64 (empty when disabled)."""
    fl = scene.fixed_layer
    if not fl.enabled:
        return np.zeros((0, 3))
    Lx, Ly, _ = scene.box.size
    nx, ny = fl.count
    if fl.arrangement == "line":
        x = (np.arange(nx) + 0.5) * (Lx / nx)
        return np.column_stack([x, np.full(nx, 0.5 * Ly), np.full(nx, fl.z)])
    ix, iy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    return np.column_stack([(ix.ravel() + 0.5) * (Lx / nx), (iy.ravel() + 0.5) * (Ly / ny),
                            np.full(nx * ny, fl.z)])


def _placement_range(scene: Scene) -> tuple[float, float]:
    """(zmin, zmax) of the mobile centres: region_z, or the height clear of the fixed layer."""
    Lz = scene.box.size[2]
    if scene.particles.region_z is not None:
        return tuple(float(v) for v in scene.particles.region_z)
    if scene.n_fixed == 0:
        return 0.0, Lz
    zf = scene.fixed_layer.z
    lo, hi = zf + 2.0, zf + Lz - 2.0
    if hi <= lo:
        raise InputError(f"box.size[2] = {Lz!r}: too low to place mobile spheres clear of the "
                         f"fixed layer at fixed_layer.z = {zf!r} (needs Lz > 4)")
    return lo, hi


def _push_off_fixed(xm: np.ndarray, xf: np.ndarray, box: Box, quasi2d: bool,
                    z_range: tuple[float, float], max_sweeps: int = 5000) -> np.ndarray:
    """Remove overlaps of mobile spheres with each other and with fixed spheres (vectorised
    push-apart; fixed spheres do not move, so a mobile sphere takes the whole overlap)."""
    nm = xm.shape[0]
    if xf.shape[0] == 0 or nm == 0:
        return xm
    fixed = np.r_[np.zeros(nm, bool), np.ones(xf.shape[0], bool)]
    x = xm.copy()
    target = 2.0 * 1.002
    for _ in range(max_sweeps):
        xa = np.vstack([x, xf])
        pi, pj, r = image_pairs(xa, box, target, rows=np.arange(nm, dtype=np.int64))
        keep = pi != pj
        if quasi2d:
            keep &= np.abs(r[:, 1]) < 1e-9
        pi, pj, r = pi[keep], pj[keep], r[keep]
        d = np.sqrt(np.einsum("ij,ij->i", r, r))
        if pi.size == 0 or d.min() >= 2.0:
            return x
        d = np.maximum(d, 1e-9)
        share = np.where(fixed[pj], 1.0, 0.5)
        push = (share * (target - d))[:, None] * r / d[:, None]
        dx = np.zeros_like(x)
        np.add.at(dx, pi, -push)
        if quasi2d:
            dx[:, 1] = 0.0
        x = wrap(x + dx, box)
        lo, hi = z_range
        if hi - lo < box.L[2]:
            np.clip(x[:, 2], lo, min(hi, np.nextafter(box.L[2], 0.0)), out=x[:, 2])
    raise InputError(f"particles.region_z = {list(z_range)}: could not place "
                     f"{nm} mobile spheres clear of the fixed layer; widen region_z or lower "
                     "particles.n_mobile")


def _random(scene: Scene, xf: np.ndarray) -> np.ndarray:
    p = scene.particles
    box = Box(scene.box.size)
    Lz = scene.box.size[2]
    quasi2d = scene.physics.motion == "quasi2d"
    top = float(np.nextafter(Lz, 0.0))
    if p.region_z is None and scene.n_fixed:
        # clear of the layer, |z - z_layer| >= 2 periodically: place in [2, Lz - 2] and shift
        # by the layer height (a translation is a symmetry of the periodic cell)
        z_range, offset = (2.0, Lz - 2.0), scene.fixed_layer.z
    elif p.region_z is None:
        z_range, offset = None, 0.0
    else:
        z_range, offset = (float(p.region_z[0]), min(float(p.region_z[1]), top)), 0.0
    try:
        xm = random_hard_spheres(p.n_mobile, box, seed=p.seed, quasi2d=quasi2d, z_range=z_range)
    except InputError as exc:
        raise InputError(f"particles.n_mobile = {p.n_mobile} (particles.init = "
                         f"\"{p.init}\"): {exc}") from None
    if offset:
        xm[:, 2] += offset
        xm = wrap(xm, box)
    if p.region_z is not None:
        xm = _push_off_fixed(xm, xf, box, quasi2d, z_range)
    return xm


def _lattice(scene: Scene) -> np.ndarray:
    p = scene.particles
    Lx, Ly, Lz = scene.box.size
    quasi2d = scene.physics.motion == "quasi2d"
    nx = max(1, math.floor(Lx / LATTICE_SPACING))
    ny = 1 if quasi2d else max(1, math.floor(Ly / LATTICE_SPACING))
    lo, hi = _placement_range(scene)
    if scene.particles.region_z is None and scene.n_fixed:
        lo += LATTICE_SPACING - 2.0         # the same 0.2 a gap above the fixed layer
    per_layer = nx * ny
    nz = math.ceil(p.n_mobile / per_layer) if p.n_mobile else 0
    top = lo + (nz - 1) * LATTICE_SPACING
    if nz and top > hi:
        raise InputError(
            f"particles.n_mobile = {p.n_mobile} with particles.init = \"lattice\": {nz} layers of "
            f"{per_layer} spheres, spacing {LATTICE_SPACING} a, reach z = {top:.4g} above the "
            f"placement range [{lo:.4g}, {hi:.4g}] (particles.region_z / box.size)")
    k = np.arange(p.n_mobile)
    ix, iy, iz = k % nx, (k // nx) % ny, k // per_layer
    y = np.full(p.n_mobile, 0.5 * Ly) if quasi2d else (iy + 0.5) * (Ly / ny)
    return np.column_stack([(ix + 0.5) * (Lx / nx), y, lo + iz * LATTICE_SPACING])


def _from_file(scene: Scene, xf: np.ndarray) -> np.ndarray:
    p = scene.particles
    path = Path(p.file)
    if path.suffix.lower() != ".npy":
        raise InputError(f"particles.file = \"{p.file}\": initial positions are read from a .npy "
                         "(N, 3) array here; to continue from an HDF5 output file, restart from "
                         "its checkpoint (Simulation(scene, state=...))")
    if not path.is_file():
        raise InputError(f"particles.file = \"{p.file}\": no such file")
    try:
        a = np.load(path, allow_pickle=False)
    except Exception as exc:                      # noqa: BLE001 - any unreadable file
        raise InputError(f"particles.file = \"{p.file}\": cannot read a .npy array ({exc})") from None
    nm, nt = p.n_mobile, scene.n_total
    if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] not in (nm, nt):
        raise InputError(f"particles.file = \"{p.file}\": array of shape {a.shape}; expected "
                         f"({nm}, 3) (particles.n_mobile mobile spheres) or ({nt}, 3) (mobile, "
                         "then the fixed layer)")
    if not np.issubdtype(a.dtype, np.number) or not np.all(np.isfinite(a)):
        raise InputError(f"particles.file = \"{p.file}\": positions must be finite numbers")
    a = np.asarray(a, dtype=np.float64)
    box = Box(scene.box.size)
    if a.shape[0] == nt and nt != nm:
        if not np.allclose(wrap(a[nm:], box), xf, rtol=0.0, atol=1e-9):
            raise InputError(f"particles.file = \"{p.file}\": rows {nm}..{nt - 1} must be the fixed "
                             "layer of the scene (fixed_layer), but they differ from it")
        a = a[:nm]
    if scene.physics.motion == "quasi2d" and nm and np.any(np.abs(a[:, 1] - 0.5 * box.L[1]) > 1e-9):
        i = int(np.flatnonzero(np.abs(a[:, 1] - 0.5 * box.L[1]) > 1e-9)[0])
        raise InputError(f"particles.file = \"{p.file}\": row {i} has y = {a[i, 1]!r}; with "
                         f"physics.motion = \"quasi2d\" every mobile sphere must be at y = Ly/2 = "
                         f"{0.5 * box.L[1]!r}")
    return wrap(a, box)


def mobile_positions(scene: Scene, comm=None, *, progress=None, settle_record=None
                     ) -> np.ndarray:
    """Initial centres of the mobile spheres, ``(n_mobile, 3)`` float64 (see module doc).

    ``init = "settled"``: ``progress`` is passed to `settle_bed`; ``settle_record`` (a dict),
    if given, receives `SettleResult.record`.
    """
    xf = fixed_layer_positions(scene)
    init = scene.particles.init
    if init == "settled" and scene.particles.n_mobile:
        # the cache first: on a hit the random placement the settling starts from is not needed
        # (it costs ~0.4 s of hard-sphere Monte Carlo in the thesis cell)
        res = cached_settled_bed(scene, comm, max_steps=scene.particles.settle_steps)
        if res is None:
            res = settle_bed(scene, _random(scene, xf), xf, comm,
                             max_steps=scene.particles.settle_steps, progress=progress)
        if settle_record is not None:
            settle_record.update(res.record())
        return res.positions
    if init == "random" or init == "settled":
        return _random(scene, xf)
    if init == "lattice":
        return _lattice(scene)
    if init == "file":
        return _from_file(scene, xf)
    raise InputError(f"particles.init = \"{init}\": allowed values are random, settled, lattice, "
                     "file")


def initial_positions(scene: Scene, comm=None, *, progress=None, settle_record=None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """``(positions (N_total, 3) float64, fixed (N_total,) bool)``: mobile first, then fixed.

    Identical on every rank; ``comm`` is only used (collectively) by ``init = "settled"``
    (``progress`` and ``settle_record`` as in `mobile_positions`).
    Raises `InputError` naming the field when the placement is impossible or overlaps.
    """
    xf = fixed_layer_positions(scene)
    xm = mobile_positions(scene, comm, progress=progress, settle_record=settle_record)
    x = np.ascontiguousarray(np.vstack([xm, xf]), dtype=np.float64)
    fixed = np.r_[np.zeros(xm.shape[0], bool), np.ones(xf.shape[0], bool)]
    box = Box(scene.box.size)
    x = wrap(x, box)
    _check_no_overlap(x, fixed, box, scene)
    return x, fixed


def _check_no_overlap(x: np.ndarray, fixed: np.ndarray, box: Box, scene: Scene) -> None:
    """InputError if two spheres overlap (own images and fixed-fixed pairs excepted)."""
    pi, pj, r = image_pairs(x, box, 2.0 * (1.0 - 1e-12))
    keep = (pi != pj) & ~(fixed[pi] & fixed[pj])
    if keep.any():
        k = int(np.flatnonzero(keep)[0])
        i, j = int(pi[k]), int(pj[k])
        d = float(np.linalg.norm(r[k]))
        what = "fixed layer" if fixed[j] or fixed[i] else "another mobile sphere"
        raise InputError(f"particles.init = \"{scene.particles.init}\": sphere {i} overlaps "
                         f"{what} (sphere {j}, centre distance {d:.6g} < 2)"
                         + (f"; check particles.file = \"{scene.particles.file}\""
                            if scene.particles.init == "file" else ""))


@dataclasses.dataclass
class SettleResult:
    """How a settling run ended (recorded in the trajectory's ``run_info_json``).

    Attributes
    ----------
    positions : (N_mobile, 3) float64 -- settled centres (a)
    status : str -- why it stopped (``converged: ...`` or ``step budget reached: ...``)
    converged : bool -- mean terminal speed below the target
    steps : int -- settling steps of ``SETTLE_DT`` (0 when read from the cache)
    t : float -- settling time (a/U0)
    mean_speed : float -- final mean speed (1/N) sum |dx_a| / dt of the constrained motion over
        the last step (U0; before the first step: (1/N) sum |V_a|)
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
    keyed = {"version": SETTLE_VERSION, "box": d["box"], "fixed_layer": d["fixed_layer"],
             "particles": {k: v for k, v in d["particles"].items() if k not in ("init", "file")},
             "physics": {k: d["physics"][k] for k in ("hydrodynamics", "lubrication", "motion",
                                                      "gravity")},
             "accuracy": d["accuracy"], "solver_method": d["solver"]["method"],
             "settle": [SETTLE_DT, SETTLE_MAX_DISPLACEMENT, SETTLE_MIN_TOL, int(max_steps),
                        float(tol)]}
    # and the code that moves the spheres: an edit of these modules settles anew
    h = hashlib.sha256(json.dumps(keyed, sort_keys=True, default=str).encode())
    for mod in _SETTLE_CODE:
        h.update(Path(__file__).with_name(mod).read_bytes())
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


def settle_bed(scene: Scene, x_mobile: np.ndarray, x_fixed: np.ndarray, comm=None,
               max_steps: int = SETTLE_MAX_STEPS, tol: float = SETTLE_TOL,
               progress=None, cache: bool = True) -> SettleResult:
    """Let the mobile spheres settle under gravity with the model itself (u_inf = 0, St = 0).

    Pure Stokesian dynamics (exp1, U = V) with the scene's hydrodynamics; the hard core is the
    non-overlap constraint of overdamped motion (`collisions.project_overlaps`: spheres come
    to rest on each other, no bounces); steps of ``SETTLE_DT`` split so that no sphere moves
    more than ``SETTLE_MAX_DISPLACEMENT`` per sub-step.  The criterion: the mean terminal speed
    ``(1/N) sum_a |V_a|`` below ``tol`` (converged), else the step budget ``max_steps`` ends it
    (status says so, ``converged`` False, a warning is logged).  Deterministic, so all ranks
    stop together.

    ``progress(dict)``, if given, is called on rank 0 after every step with ``step``,
    ``max_steps``, ``t``, ``mean_speed``, ``tol``, ``height``.  With ``cache`` the settled bed
    is kept in `settle_cache_dir` under `settle_key` (rank 0 reads and writes it; every rank
    gets rank 0's bytes), so the next run of the same scene does not settle again.
    """
    from .simulation import Simulation, State   # the dynamics drives the settling

    comm, mcomm = _comms(comm)
    rank0 = mcomm.Get_rank() == 0
    s = scene
    nm = x_mobile.shape[0]
    if cache:
        res = cached_settled_bed(s, comm, max_steps, tol)
        if res is not None:
            return res
    folder = settle_cache_dir() if cache else None
    path = None if folder is None else folder / f"{settle_key(s, max_steps, tol)}.npz"
    t_start = time.perf_counter()
    settle_scene = dataclasses.replace(
        s,
        physics=dataclasses.replace(s.physics, u_inf=0.0, stokes=0.0, collisions=True),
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
        # The criterion is the speed the spheres actually move at, (1/N) sum |dx_a| / dt over a
        # step (minimum image), not |V|: a sphere resting on others under the constraint keeps a
        # terminal velocity into its contact (V ~ gap/lubrication) that the constraint cancels.
        mean_v = float(np.mean(np.linalg.norm(sim.state.V, axis=1)))
        steps = 0
        while mean_v >= tol and steps < max_steps:
            x_before = sim.state.positions[:nm].copy()
            sim.step()
            steps += 1
            dx = sim.state.positions[:nm] - x_before
            dx -= box.L * np.round(dx / box.L)
            mean_v = float(np.mean(np.linalg.norm(dx, axis=1))) / SETTLE_DT
            if progress is not None and rank0:
                progress({"step": steps, "max_steps": int(max_steps), "t": sim.state.t,
                          "mean_speed": mean_v, "tol": float(tol), "height": sim.height()})
    finally:
        sim.close()
    converged = mean_v < tol
    status = (f"converged: mean speed {mean_v:.3g} U0 below {tol:g}" if converged else
              f"step budget reached: {max_steps} steps, mean speed {mean_v:.3g} U0 still above "
              f"{tol:g}")
    res = SettleResult(positions=np.ascontiguousarray(sim.state.positions[:nm]), status=status,
                       converged=converged, steps=steps, t=float(sim.state.t),
                       mean_speed=mean_v, tol=float(tol), height=float(sim.height()),
                       solves=int(sim.total_solves),
                       wall_time=float(mcomm.bcast(time.perf_counter() - t_start, root=0)),
                       cache_file="" if path is None else str(path))
    if rank0:
        (log.info if converged else log.warning)(
            "settled initial bed: %s after %d steps of %g a/U0 (t = %g), %d solves, mean height "
            "%.3f a, %.1f s", status, steps, SETTLE_DT, res.t, res.solves, res.height,
            res.wall_time)
        if path is not None:
            _write_cache(path, res)
    return res


def settle(scene: Scene, x_mobile: np.ndarray, x_fixed: np.ndarray, comm=None,
           max_steps: int = SETTLE_MAX_STEPS, tol: float = SETTLE_TOL) -> np.ndarray:
    """The settled centres ``(N_mobile, 3)`` of `settle_bed` (uncached)."""
    return settle_bed(scene, x_mobile, x_fixed, comm, max_steps, tol, cache=False).positions
