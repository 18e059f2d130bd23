"""Bubbles as voids in the coarse-grained volume fraction, in 3D beds and quasi-2D cells.

The thesis sees a bubble as a rising low-concentration band in the horizontally averaged profile
(4.2.4; :func:`fluidbed_mpi.analysis.observables.bubble_rise_velocity`).  That profile averages
over the whole cross-section: in a 3D bed whose cross-section is wide against a bubble, a void
fills a small part of each slab and the band fades.  Its open question (sec. 5.2) -- does the
bed fluidize *uniformly* (no bubbles) when the spheres move in 3D? -- needs the voids
themselves.  This module finds them, frame by frame, and follows them in time.

Definitions (every threshold is an argument; defaults and why below):

* **local volume fraction** phi(r): the sphere centres (mobile and fixed: both occupy space)
  binned on a grid of cells of about ``spacing`` a, times the sphere volume 4 pi/3 over the cell
  volume, smoothed by a Gaussian of width ``smooth`` a (periodic in x and y, zero outside
  0 <= z < Lz);
* **bed volume fraction** phi_bed: the mean of phi over the cells where phi >= half its maximum
  (the dense part of the bed);
* **void cell**: phi < ``void_fraction`` x phi_bed;
* **bubble**: a connected set of void cells (faces shared; periodic in x and y) that does not
  reach the top of the box (that component is the freeboard above the bed) and whose volume is at
  least ``min_volume`` a^3.  A bubble erupting at the surface joins the freeboard and ends.

Units: lengths in the sphere radius a, times in a/U0, velocities in U0.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
from scipy import ndimage as _ndimage
from scipy.sparse import coo_matrix as _coo_matrix
from scipy.sparse.csgraph import connected_components as _connected_components

from ..errors import InputError
from .observables import Estimate

__all__ = ["local_volume_fraction", "find_bubbles", "bubbles_in_field", "track_bubbles", "bubble_statistics",
           "column_uniformity", "bed_volume_fraction", "VOID_FRACTION", "SMOOTH", "SPACING",
           "MIN_VOLUME", "COLUMN_FLOOR", "COLUMN_MARGIN"]

#: grid spacing (a): half a diameter resolves a void of a few diameters
SPACING = 1.0
#: Gaussian smoothing width (a).  A random bed at phi ~ 0.5 holds ~1 centre per 8 a^3; a width of
#: 1.5 a averages over ~(2 pi)^(3/2) 1.5^3 = 53 a^3, i.e. ~6-7 centres, so a missing sphere or two
#: is not a void, while a cavity of radius >= 3 a (the size a bubble must have to be one:
#: several spheres missing) still reaches phi ~ 0 at its centre.
SMOOTH = 1.5
#: void cells: phi below this fraction of the bed's volume fraction.  At 0.3 a cell is a void
#: only where about two thirds of the spheres of a dense neighbourhood are missing; in uniform
#: random (equilibrium hard-sphere) configurations at phi 0.3-0.5 no void of MIN_VOLUME occurs
#: (tests/test_voids.py checks it).  Measured on a lattice bed (phi 0.39) with a spherical
#: region of radius R free of centres (free of sphere material within R - 1): R = 4 is found with
#: an equivalent radius of 3.2 a, R = 5 with 4.1 a; R <= 3 is not found.  So a bubble here is a
#: hole of at least ~2.5 sphere diameters, in 3D and in the quasi-2D cell alike.
VOID_FRACTION = 0.3
#: smallest bubble (a^3): the volume of a sphere of radius 2 a (8 sphere volumes), so that the
#: gaps of a loose but uniform suspension are not counted as bubbles
MIN_VOLUME = 4.0 * math.pi / 3.0 * 8.0


#: column_uniformity: the bed's interior starts at this height (a) of the grid (`summarize` puts
#: the fixed layer's centres at z = 1, so one diameter above them: the lattice and the first
#: layer resting in it are a packing of their own)
COLUMN_FLOOR = 3.0
#: column_uniformity: and ends this far (a) below the bed's surface (its rough top)
COLUMN_MARGIN = 3.0


def _grid_shape(box: Sequence[float], spacing: float) -> tuple[int, int, int]:
    return tuple(max(1, int(round(float(L) / spacing))) for L in box)  # type: ignore[return-value]


def local_volume_fraction(x: Any, box: Sequence[float], *, spacing: float = SPACING,
                          smooth: float = SMOOTH) -> np.ndarray:
    """Coarse-grained volume fraction phi on a grid (dimensionless).

    x: (N, 3) sphere centres (a), any N >= 1 (mobile and fixed: both occupy space); box:
    (Lx, Ly, Lz) (a), periodic in x and y; heights outside [0, Lz) are wrapped (the simulation's
    box is periodic in z too, but a bed sits on its fixed layer at z ~ 0, so the grid starts
    there).  Returns (nx, ny, nz), cell (i, j, k) centred at ((i + 1/2) hx, ...), with
    h = L / n ~ ``spacing``.  sum(phi) hx hy hz = N 4 pi/3 up to the mass the Gaussian spreads
    below z = 0 or above Lz (the z direction is not wrapped: a bed is not periodic in height).
    """
    x = np.asarray(x, dtype=float)
    if x.ndim != 2 or x.shape[1] != 3 or x.shape[0] < 1:
        raise InputError(f"local volume fraction: positions have shape {x.shape}; expected (N, 3)")
    if not np.all(np.isfinite(x)):
        raise InputError("local volume fraction: positions hold NaN or inf")
    L = np.asarray(box, dtype=float)
    if L.shape != (3,) or not np.all(L > 0):
        raise InputError(f"local volume fraction: box = {box}; expected three lengths > 0 (a)")
    if not (spacing > 0 and smooth >= 0):
        raise InputError(f"local volume fraction: spacing = {spacing} must be > 0 and smooth = "
                         f"{smooth} >= 0 (a)")
    shape = _grid_shape(L, spacing)
    h = L / np.asarray(shape)
    idx = np.floor(np.mod(x, L) / h).astype(np.int64)
    idx = np.minimum(idx, np.asarray(shape) - 1)           # mod can round up to L itself
    counts = np.bincount(np.ravel_multi_index(idx.T, shape), minlength=int(np.prod(shape)))
    phi = counts.reshape(shape).astype(float) * (4.0 * math.pi / 3.0) / float(np.prod(h))
    if smooth > 0:
        phi = _ndimage.gaussian_filter(phi, sigma=smooth / h, mode=("wrap", "wrap", "constant"),
                                       truncate=3.0)
    return phi


def _periodic_labels(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """Connected components of ``mask`` (faces shared), periodic in axes 0 and 1.

    scipy's labelling is not periodic: components touching across the x (y) faces are merged
    afterwards through the graph of label pairs facing each other there."""
    lab, n = _ndimage.label(mask)
    if n == 0:
        return lab, 0
    pairs = []
    for axis in (0, 1):
        if mask.shape[axis] < 2:
            continue                                 # one cell across: wrapped onto itself
        a = np.take(lab, 0, axis=axis).ravel()
        b = np.take(lab, -1, axis=axis).ravel()
        both = (a > 0) & (b > 0)
        pairs.append(np.stack([a[both], b[both]]))
    if not pairs or sum(p.shape[1] for p in pairs) == 0:
        return lab, n
    p = np.concatenate(pairs, axis=1) - 1
    g = _coo_matrix((np.ones(p.shape[1]), (p[0], p[1])), shape=(n, n))
    m, comp = _connected_components(g, directed=False)
    new = np.concatenate([[0], comp + 1])
    return new[lab], int(m)


def find_bubbles(x: Any, box: Sequence[float], *, spacing: float = SPACING,
                 smooth: float = SMOOTH, void_fraction: float = VOID_FRACTION,
                 min_volume: float = MIN_VOLUME) -> dict[str, Any]:
    """The bubbles of one configuration (module docstring: the definitions).

    x: (N, 3) centres of all spheres (a); box (Lx, Ly, Lz) (a).  Returns a dict:
    ``phi_bed`` (the dense bed's volume fraction), ``threshold`` (phi of a void cell),
    ``volume`` (B,) a^3, ``centroid`` (B, 3) a (periodic mean in x and y, in [0, L)),
    ``radius`` (B,) equivalent-sphere radius (3 V / 4 pi)^(1/3) a, largest bubble first.
    """
    return bubbles_in_field(local_volume_fraction(x, box, spacing=spacing, smooth=smooth), box,
                            void_fraction=void_fraction, min_volume=min_volume)


def bed_volume_fraction(phi: np.ndarray) -> float:
    """phi_bed of a field of `local_volume_fraction`: the mean of phi over the cells where it is
    at least half its maximum (the dense part of the bed; module docstring)."""
    return float(phi[phi >= 0.5 * phi.max()].mean())


def bubbles_in_field(phi: np.ndarray, box: Sequence[float], *,
                     void_fraction: float = VOID_FRACTION,
                     min_volume: float = MIN_VOLUME) -> dict[str, Any]:
    """The bubbles of a volume-fraction field phi (nx, ny, nz) of `local_volume_fraction` on the
    box (a); the result of :func:`find_bubbles` (which is this on the field of its positions:
    a caller that already has the field, e.g. a plot of it, does not compute it twice)."""
    if not (0 < void_fraction < 1):
        raise InputError(f"find_bubbles: void_fraction = {void_fraction}: must be in (0, 1)")
    if not min_volume >= 0:
        raise InputError(f"find_bubbles: min_volume = {min_volume}: must be >= 0 (a^3)")
    L = np.asarray(box, dtype=float)
    h = L / np.asarray(phi.shape)
    phi_bed = bed_volume_fraction(phi)
    thr = void_fraction * phi_bed
    lab, n = _periodic_labels(phi < thr)
    empty = {"phi_bed": phi_bed, "threshold": thr, "volume": np.zeros(0),
             "centroid": np.zeros((0, 3)), "radius": np.zeros(0)}
    if n == 0:
        return empty
    # the freeboard: every component with a cell in the top layer of the grid
    top = np.unique(lab[:, :, -1])
    cell_v = float(np.prod(h))
    flat = lab.ravel()
    sizes = np.bincount(flat, minlength=n + 1).astype(float) * cell_v
    keep = sizes >= max(min_volume, cell_v)
    keep[0] = False
    keep[top] = False
    ids = np.flatnonzero(keep)
    if ids.size == 0:
        return empty
    # centroids: periodic (circular) means in x and y, plain mean in z
    cells = np.flatnonzero(np.isin(flat, ids))        # the bubbles' cells only
    pos = [(i + 0.5) * h[ax] for ax, i in enumerate(np.unravel_index(cells, lab.shape))]
    cent = np.zeros((ids.size, 3))
    order = np.searchsorted(ids, flat[cells])
    cnt = np.bincount(order, minlength=ids.size).astype(float)
    for ax in (0, 1):
        ang = 2.0 * math.pi * pos[ax] / L[ax]
        c = np.bincount(order, np.cos(ang), ids.size)
        s = np.bincount(order, np.sin(ang), ids.size)
        cent[:, ax] = np.mod(np.arctan2(s, c) / (2.0 * math.pi) * L[ax], L[ax])
    cent[:, 2] = np.bincount(order, pos[2], ids.size) / cnt
    vol = sizes[ids]
    o = np.argsort(-vol, kind="stable")
    return {"phi_bed": phi_bed, "threshold": thr, "volume": vol[o], "centroid": cent[o],
            "radius": (3.0 * vol[o] / (4.0 * math.pi)) ** (1.0 / 3.0)}


def track_bubbles(t: Any, frames: Sequence[dict[str, Any]], box: Sequence[float], *,
                  max_step: float | None = None) -> list[dict[str, np.ndarray]]:
    """Follow bubbles from frame to frame: each bubble of frame n joins the track of the nearest
    bubble of frame n-1 (minimum image in x and y) within ``max_step`` a, nearest pairs first
    (one bubble per track and frame); the others start new tracks.

    t: (T,) a/U0; frames: T results of :func:`find_bubbles`.  max_step: default 3 a plus
    1 U0 x the frame interval (a bubble rises at ~U0 or less; 3 a covers the jitter of its
    centroid as spheres rain through it).  Returns the tracks, each {"t": (n,), "centroid": (n,3),
    "volume": (n,)}.
    """
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.size != len(frames):
        raise InputError(f"track_bubbles: {t.size} times for {len(frames)} frames")
    L = np.asarray(box, dtype=float)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    reach = 3.0 + 1.0 * dt if max_step is None else float(max_step)
    tracks: list[dict[str, list]] = []
    live: list[int] = []                 # track index of each bubble of the previous frame
    prev = np.zeros((0, 3))
    for n, fr in enumerate(frames):      # analysis of a stored run, not the per-step path
        c = np.asarray(fr["centroid"], dtype=float).reshape(-1, 3)
        v = np.asarray(fr["volume"], dtype=float)
        now = [-1] * c.shape[0]
        if prev.shape[0] and c.shape[0]:
            d = c[:, None, :] - prev[None, :, :]
            d[..., :2] -= L[:2] * np.round(d[..., :2] / L[:2])
            dist = np.sqrt((d ** 2).sum(-1))
            used_a, used_b = set(), set()
            for k in np.argsort(dist, axis=None):
                a, b = np.unravel_index(k, dist.shape)
                if dist[a, b] > reach:
                    break
                if a in used_a or b in used_b:
                    continue
                used_a.add(a)
                used_b.add(b)
                now[a] = live[b]
        for a in range(c.shape[0]):
            if now[a] < 0:
                tracks.append({"t": [], "centroid": [], "volume": []})
                now[a] = len(tracks) - 1
            tr = tracks[now[a]]
            tr["t"].append(t[n])
            tr["centroid"].append(c[a])
            tr["volume"].append(v[a])
        live, prev = now, c
    return [{"t": np.asarray(tr["t"]), "centroid": np.asarray(tr["centroid"]).reshape(-1, 3),
             "volume": np.asarray(tr["volume"])} for tr in tracks]


def bubble_statistics(t: Any, positions: Any, box: Sequence[float], *, min_track: int = 4,
                      **find: Any) -> dict[str, Any]:
    """Bubble statistics of a run: how often there are bubbles, how big, how fast they rise.

    t: (T,) a/U0; positions: (T, N, 3) all sphere centres (a) of the frames to analyse (e.g. the
    steady state), or a sequence of T arrays (N_n, 3); box (a).  Keyword arguments go to :func:`find_bubbles`.  Returns a JSON-ready
    dict: ``frames``; ``fraction_with_bubbles`` (of the frames); ``mean_count``;
    ``radius_mean`` (a, over bubbles and frames); ``phi_bed``; ``tracks`` (followed over >=
    ``min_track`` frames); ``rise_velocity``: Estimate as dict (U0), the mean over those tracks of
    the least-squares slope of the centroid height against time, with the standard error of the
    track slopes (None with a reason when fewer than 2 tracks).  A bed that fluidizes uniformly
    has ``fraction_with_bubbles`` ~ 0 and no tracks; a bubbling bed has bubbles in a good part of
    its frames and tracks that rise.
    """
    t = np.asarray(t, dtype=float)
    X = [np.asarray(x, dtype=float) for x in positions]
    if t.ndim != 1 or len(X) != t.size or any(x.ndim != 2 or x.shape[1] != 3 for x in X):
        raise InputError(f"bubble statistics: positions have shape {len(X)} frames x "
                         f"{[x.shape for x in X[:2]]}...; expected {t.size} frames of (N, 3) "
                         f"for the {t.size} times")
    if t.size < 2:
        raise InputError("bubble statistics: at least 2 frames needed")
    frames = [find_bubbles(x, box, **find) for x in X]
    counts = np.array([fr["volume"].size for fr in frames])
    radii = np.concatenate([fr["radius"] for fr in frames]) if counts.sum() else np.zeros(0)
    tracks = [tr for tr in track_bubbles(t, frames, box) if tr["t"].size >= min_track]
    slopes = np.array([np.polyfit(tr["t"], tr["centroid"][:, 2], 1)[0] for tr in tracks])
    out: dict[str, Any] = {
        "frames": int(t.size), "fraction_with_bubbles": float(np.mean(counts > 0)),
        "mean_count": float(counts.mean()),
        "radius_mean": float(radii.mean()) if radii.size else None,
        "phi_bed": float(np.mean([fr["phi_bed"] for fr in frames])),
        "tracks": int(len(tracks)), "min_track_frames": int(min_track),
    }
    if slopes.size >= 2:
        out["rise_velocity"] = Estimate(float(slopes.mean()),
                                        float(slopes.std(ddof=1) / math.sqrt(slopes.size)),
                                        int(slopes.size)).as_dict()
    else:
        out["rise_velocity"] = None
        out["rise_velocity_reason"] = (f"{slopes.size} bubble track(s) followed over >= "
                                       f"{min_track} frames; at least 2 needed")
    return out


def column_uniformity(positions: Any, box: Sequence[float], *, spacing: float = SPACING,
                      smooth: float = SMOOTH, floor: float = COLUMN_FLOOR,
                      margin: float = COLUMN_MARGIN) -> dict[str, Any]:
    """How uniform a bed is across its cross-section: the volume fraction of its vertical
    columns, averaged in height over the bed's interior and in time over the frames.

    A bubble that erupts through the surface, and a *channel* (a lasting column of low volume
    fraction through which the fluid escapes, the thesis's channelling state), join the freeboard
    and are no bubbles to :func:`find_bubbles`; they are seen here.  Per frame, phi
    (:func:`local_volume_fraction`) is averaged over the heights ``floor`` <= z <= (bed surface -
    ``margin``), the surface being the highest height whose horizontally averaged phi is at
    least half the bed's volume fraction (the lowest surface over the frames is used, so every
    frame's interior is inside its bed); c(x, y) is that column average, C(x, y) its mean over
    the frames.

    positions: (T, N, 3) or T arrays (N_t, 3), all sphere centres (a); box (a).  Returns a
    JSON-ready dict: ``frames``; ``z_range`` [z_lo, z_hi] (a) of the interior; ``phi_mean`` (the
    interior's mean volume fraction); ``min_over_mean`` = min C / mean C (a channel that stays
    where it is makes it small; a bed that is uniform on average has it near 1);
    ``std_over_mean`` = std C / mean C; ``frame_std_over_mean``: the mean over the frames of a
    frame's own std c / mean c (the instantaneous lateral spread, which moving bubbles and
    random packing give as well); ``columns`` (nx, ny) C as nested lists.  Raises InputError
    with no frames or when the bed has no interior (surface - margin <= floor).
    """
    X = [np.asarray(x, dtype=float) for x in positions]
    if not X:
        raise InputError("column uniformity: no frames")

    def field(x: np.ndarray) -> np.ndarray:
        return local_volume_fraction(x, box, spacing=spacing, smooth=smooth)

    # two passes over the frames, each field made and dropped in turn (a 1e5-sphere bed's field
    # is ~20 MB: a thousand of them would not fit): the surfaces first, then the columns of the
    # interior they leave
    tops = []
    for x in X:
        phi = field(x)
        zc = (np.arange(phi.shape[2]) + 0.5) * (float(box[2]) / phi.shape[2])
        phi_bed = bed_volume_fraction(phi)
        inside = np.nonzero(phi.mean(axis=(0, 1)) >= 0.5 * phi_bed)[0]
        tops.append(zc[inside[-1]] if inside.size and phi_bed > 0 else 0.0)
    z_lo, z_hi = float(floor), float(min(tops)) - float(margin)
    sel = (zc >= z_lo) & (zc <= z_hi)
    if not sel.any():
        raise InputError(f"column uniformity: the bed has no interior between z = {z_lo:g} a "
                         f"(floor) and its lowest surface {min(tops):g} a less the margin "
                         f"{margin:g} a")
    C = 0.0
    spread = []
    for x in X:
        c = field(x)[:, :, sel].mean(axis=2)               # (nx, ny) column averages
        C = C + c / len(X)
        spread.append(c.std() / c.mean())
    mean = float(C.mean())
    return {
        "frames": len(X), "z_range": [z_lo, z_hi], "phi_mean": mean,
        "min_over_mean": float(C.min() / mean) if mean > 0 else None,
        "std_over_mean": float(C.std() / mean) if mean > 0 else None,
        "frame_std_over_mean": float(np.mean(spread)),
        "columns": C.tolist(),
    }
