"""Placement of a scene's spheres: the fixed layer and the mobile spheres' starting centres
(physics.md §1, §4), with no dynamics (`settling` moves them; `initial_conditions` puts the two
together).

Everything is computed from the scene alone (random numbers from ``particles.seed``, serially,
in global index order), so every rank gets bit-identical arrays whatever ``comm.size`` is.

Fixed layer (``fixed_layer``)
    ``"line"``: ``count[0]`` spheres at ``x = (k + 1/2) Lx/count[0]``, ``y = Ly/2``,
    ``z = fixed_layer.z`` (thesis cell: x = 1.7 + 3.4 k, k = 0..9).
    ``"lattice"``: ``x = (i + 1/2) Lx/count[0]``, ``y = (j + 1/2) Ly/count[1]``, same z.

Mobile spheres (``particles.init``)
    ``"random"`` (and the start of ``"settled"``): `packing.random_hard_spheres` (equilibrium
    hard spheres) with centres in ``particles.region_z`` (default: the whole height clear of the
    layer, ``|z - z_layer| >= 2`` periodically), at ``y = Ly/2`` for quasi-2D motion; when
    ``region_z`` reaches the layer, overlaps with it are then removed by push-apart moves of the
    mobile spheres only.
    ``"lattice"``: a simple cubic (quasi-2D: square, at ``y = Ly/2``) lattice filled x first,
    then y, then upwards from the bottom of the placement range, horizontal spacing
    ``L/floor(L/2.2)``, vertical spacing ``LATTICE_SPACING`` = 2.2.
    ``"file"``: a ``.npy`` array ``(n_mobile, 3)`` (mobile spheres only) or ``(n_total, 3)``
    (the fixed rows must then match the layer built from the scene); wrapped into the box.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..config import Scene
from ..errors import InputError
from ..geometry import Box, image_pairs, wrap
from .packing import random_hard_spheres

__all__ = ["fixed_layer_positions", "placed_mobile_positions", "placed_positions",
           "check_no_overlap", "LATTICE_SPACING"]

#: centre spacing of the "lattice" initial placement (a): a gap of 0.2 a between neighbours
LATTICE_SPACING = 2.2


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


def placed_mobile_positions(scene: Scene) -> np.ndarray:
    """The mobile spheres' placed centres ``(n_mobile, 3)`` float64 (module docstring); for
    ``init = "settled"`` the random placement the settling run starts from."""
    xf = fixed_layer_positions(scene)
    init = scene.particles.init
    if init in ("random", "settled"):
        return _random(scene, xf)
    if init == "lattice":
        return _lattice(scene)
    if init == "file":
        return _from_file(scene, xf)
    raise InputError(f"particles.init = \"{init}\": allowed values are random, settled, lattice, "
                     "file")


def placed_positions(scene: Scene, x_mobile: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """``(positions (N_total, 3) float64, fixed (N_total,) bool)``, mobile first, then the fixed
    layer, wrapped and checked for overlaps (InputError naming the field); ``x_mobile`` (e.g.
    settled centres) replaces the placement of the mobile spheres."""
    xf = fixed_layer_positions(scene)
    xm = placed_mobile_positions(scene) if x_mobile is None else np.asarray(x_mobile, float)
    x = np.ascontiguousarray(np.vstack([xm, xf]), dtype=np.float64)
    fixed = np.r_[np.zeros(xm.shape[0], bool), np.ones(xf.shape[0], bool)]
    box = Box(scene.box.size)
    x = wrap(x, box)
    check_no_overlap(x, fixed, box, scene)
    return x, fixed


def check_no_overlap(x: np.ndarray, fixed: np.ndarray, box: Box, scene: Scene) -> None:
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


