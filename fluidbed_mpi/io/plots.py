"""Summary plots of a trajectory file (matplotlib, Agg: no display needed).

* :func:`plot_snapshots`: strips of the x-z positions at evenly spaced times, as in the thesis's
  Fig. 4.3 (mobile spheres in blue, fixed spheres in red, drawn to scale with radius a = 1 and
  their periodic images across the box edges).
* :func:`plot_series`: E(t) = (1/N) sum |U|^2 (thesis 4.1) and H(t) = (1/N) sum z (4.2).
* :func:`plot_slices` (3D beds): maps of the coarse-grained volume fraction in a vertical slab
  through the middle of the box at evenly spaced times, with the bubbles found there
  (`analysis.voids`) circled, so a reader can see whether a 3D bed bubbles.
* :func:`plot_all`: all of them that apply, named after the trajectory, into a folder.

These read the file through :func:`fluidbed_mpi.io.open_trajectory` only, so they work on any
trajectory (finished, running, or killed) without the simulation module. Figures are built with
``matplotlib.figure.Figure`` and the Agg canvas directly, so pyplot's global state and the
user's backend are left alone.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import EllipseCollection
from matplotlib.figure import Figure

from ..errors import InputError
from .trajectory import open_trajectory

__all__ = ["plot_snapshots", "plot_series", "plot_slices", "plot_all"]

MOBILE_COLOUR = "#1f77b4"
FIXED_COLOUR = "#d62728"


def _scene_title(scene) -> str:
    lx, ly, lz = scene.box.size
    return (f"N = {scene.n_total} ({scene.particles.n_mobile} mobile, {scene.n_fixed} fixed), "
            f"box {lx:g} x {ly:g} x {lz:g} a, u_inf = {scene.physics.u_inf:g} U0, "
            f"St = {scene.physics.stokes:g}")


def _with_images(xz: np.ndarray, lx: float, lz: float) -> np.ndarray:
    """Wrapped x-z centres plus the periodic images of spheres that cross a box edge."""
    xz = np.column_stack([np.mod(xz[:, 0], lx), np.mod(xz[:, 1], lz)])
    out = [xz]
    for dx in (-lx, 0.0, lx):
        for dz in (-lz, 0.0, lz):
            if dx == 0.0 and dz == 0.0:
                continue
            shifted = xz + (dx, dz)
            inside = ((shifted[:, 0] > -1) & (shifted[:, 0] < lx + 1)
                      & (shifted[:, 1] > -1) & (shifted[:, 1] < lz + 1))
            out.append(shifted[inside])
    return np.concatenate(out)


def _draw_spheres(ax, xz: np.ndarray, colour: str) -> None:
    if len(xz) == 0:
        return
    # Unit radius in data coordinates: widths/heights are full axes (diameter 2 a).
    ax.add_collection(EllipseCollection(
        widths=2.0, heights=2.0, angles=0.0, units="xy", offsets=xz,
        offset_transform=ax.transData, facecolors=colour, edgecolors="none"))


def _evenly_spaced_frames(h5path, n: int, what: str):
    """``n`` evenly spaced frames of a trajectory: (frame indices, positions (k, N, 3) a,
    times (k,) a/U0, fixed mask (N,), scene)."""
    if int(n) < 1:
        raise InputError(f"n = {n}: must be >= 1 (number of {what})")
    with open_trajectory(h5path) as tr:
        total = tr.n_frames
        if total == 0:
            raise InputError(f"trajectory {str(h5path)!r} has no frames to plot")
        idx = np.unique(np.linspace(0, total - 1, min(int(n), total)).round().astype(int))
        return idx, tr.read("positions", idx), tr.read("time", idx), tr.fixed, tr.scene


def _save(fig: Figure, out_png: str | os.PathLike[str]) -> Path:
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(out, dpi=120)
    return out


def plot_snapshots(h5path: str | os.PathLike[str], out_png: str | os.PathLike[str],
                   n: int = 8) -> Path:
    """Strips of the x-z sphere positions at ``n`` evenly spaced frames; returns the PNG path.

    x and z are wrapped into the periodic box; y is projected out (for quasi-2D scenes it is
    constant). Fixed spheres are drawn in red, mobile ones in blue.
    """
    idx, positions, times, fixed, scene = _evenly_spaced_frames(h5path, n, "snapshots")
    lx, _, lz = scene.box.size
    aspect = lz / lx
    panel_h = float(np.clip(1.9 * aspect, 1.6, 7.0))
    panel_w = float(np.clip(panel_h / aspect, 0.6, 4.0))
    fig = Figure(figsize=(panel_w * len(idx) + 0.9, panel_h + 1.1))
    axes = np.atleast_1d(fig.subplots(1, len(idx), sharey=True, squeeze=False)[0])
    for ax, pos, t in zip(axes, positions, times):
        _draw_spheres(ax, _with_images(pos[~fixed][:, [0, 2]], lx, lz), MOBILE_COLOUR)
        _draw_spheres(ax, _with_images(pos[fixed][:, [0, 2]], lx, lz), FIXED_COLOUR)
        ax.set_xlim(0, lx)
        ax.set_ylim(0, lz)
        ax.set_aspect("equal")
        ax.set_title(f"t = {t:.4g}", fontsize=9)
        ax.set_xlabel("x / a", fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0].set_ylabel("z / a", fontsize=8)
    fig.suptitle(_scene_title(scene) + "\n(time in a/U0; blue mobile, red fixed)", fontsize=8)
    w, h = fig.get_figwidth(), fig.get_figheight()
    fig.subplots_adjust(left=0.6 / w, right=1 - 0.15 / w, bottom=0.5 / h, top=1 - 0.7 / h,
                        wspace=0.08)
    return _save(fig, out_png)


def plot_series(h5path: str | os.PathLike[str], out_png: str | os.PathLike[str]) -> Path:
    """E(t) and H(t) of a trajectory, one above the other; returns the PNG path."""
    with open_trajectory(h5path) as tr:
        if tr.n_frames == 0:
            raise InputError(f"trajectory {str(h5path)!r} has no frames to plot")
        t, e, h = tr.read("time"), tr.read("E"), tr.read("H")
        scene = tr.scene
    fig = Figure(figsize=(7.0, 5.0))
    ax_e, ax_h = fig.subplots(2, 1, sharex=True)
    ax_e.plot(t, e, color=MOBILE_COLOUR, lw=1.0)
    ax_e.set_ylabel(r"$E = \frac{1}{N}\sum |U|^2$ / $U_0^2$")
    ax_h.plot(t, h, color="#2ca02c", lw=1.0)
    ax_h.set_ylabel(r"$H = \frac{1}{N}\sum z$ / $a$")
    ax_h.set_xlabel(r"$t$ / $(a/U_0)$")
    for ax in (ax_e, ax_h):
        ax.grid(alpha=0.3)
    ax_e.set_title(_scene_title(scene), fontsize=8)
    fig.tight_layout()
    return _save(fig, out_png)


def plot_slices(h5path: str | os.PathLike[str], out_png: str | os.PathLike[str], n: int = 6,
                half_width: float = 3.0) -> Path:
    """3D beds: x-z maps of the volume fraction phi in the slab |y - Ly/2| < ``half_width`` a at
    ``n`` evenly spaced frames, the bubbles whose centroid lies in the slab circled (equivalent
    radius); returns the PNG path.

    phi is `analysis.voids.local_volume_fraction` (Gaussian of 1.5 a over 1 a cells, every
    sphere), averaged over the slab's cells; the bubbles are `analysis.voids.bubbles_in_field` of
    the whole 3D field (the same definitions as `fluidbed analyze`).  Heights are
    measured from one radius below the fixed layer, as there.
    """
    from ..analysis.voids import bubbles_in_field, local_volume_fraction

    idx, positions, times, _, scene = _evenly_spaced_frames(h5path, n, "slices")
    L = np.asarray(scene.box.size, dtype=float)
    z_ref = scene.fixed_layer.z if scene.n_fixed else 0.0
    aspect = L[2] / L[0]
    panel_h = float(np.clip(1.9 * aspect, 1.6, 7.0))
    panel_w = float(np.clip(panel_h / aspect, 0.8, 4.0))
    fig = Figure(figsize=(panel_w * len(idx) + 1.6, panel_h + 1.1))
    axes = np.atleast_1d(fig.subplots(1, len(idx), sharey=True, squeeze=False)[0])
    im = None
    for ax, pos, t in zip(axes, positions, times):
        x = pos.copy()
        x[:, 2] = np.mod(x[:, 2] - z_ref + 1.0, L[2])
        phi = local_volume_fraction(x, L)
        ny = phi.shape[1]
        yc = (np.arange(ny) + 0.5) * L[1] / ny
        slab = np.abs(yc - 0.5 * L[1]) < half_width
        im = ax.imshow(phi[:, slab, :].mean(axis=1).T, origin="lower", cmap="viridis",
                       vmin=0.0, vmax=0.65, extent=(0, L[0], 0, L[2]), aspect="equal",
                       interpolation="nearest")
        b = bubbles_in_field(phi, L)                  # the same field as the picture
        inside = np.abs(b["centroid"][:, 1] - 0.5 * L[1]) < half_width if b["volume"].size \
            else np.zeros(0, bool)
        for c, r in zip(b["centroid"][inside], b["radius"][inside]):
            ax.add_patch(_circle((c[0], c[2]), r))
        ax.set_title(f"t = {t:.4g}\n{b['volume'].size} bubble(s)", fontsize=8)
        ax.set_xlabel("x / a", fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0].set_ylabel("z / a (from 1 a below the fixed layer)", fontsize=8)
    if im is not None:
        fig.colorbar(im, ax=list(axes), fraction=0.02, pad=0.01, label="volume fraction")
    fig.suptitle(_scene_title(scene) + f"\nslab |y - Ly/2| < {half_width:g} a; bubbles "
                 "(voids, fluidbed_mpi.analysis.voids) circled; time in a/U0", fontsize=8)
    return _save(fig, out_png)


def _circle(centre, radius):
    from matplotlib.patches import Circle
    return Circle(centre, radius, fill=False, edgecolor="white", lw=1.2)


def plot_all(h5path: str | os.PathLike[str], out_dir: str | os.PathLike[str] | None = None,
             n: int = 8) -> list[Path]:
    """The plots as ``<stem>_snapshots.png``, ``<stem>_series.png`` and, for 3D scenes,
    ``<stem>_slices.png`` in ``out_dir``.

    ``out_dir`` defaults to the trajectory's folder; it is created if missing.
    """
    h5path = Path(h5path)
    out = Path(out_dir) if out_dir is not None else h5path.parent
    stem = h5path.stem
    files = [plot_snapshots(h5path, out / f"{stem}_snapshots.png", n=n),
             plot_series(h5path, out / f"{stem}_series.png")]
    with open_trajectory(h5path) as tr:
        three_d = tr.scene.physics.motion == "3d"
    if three_d:
        files.append(plot_slices(h5path, out / f"{stem}_slices.png", n=min(int(n), 6)))
    return files
