"""Trajectory analysis of chapter 4 of the thesis: the observables of one run, with error bars.

Pure functions on NumPy arrays (NumPy/SciPy only: no MPI, no PETSc), plus :func:`summarize`,
which reads one trajectory file (``fluidbed_mpi.io.open_trajectory``) and applies them all.
Definitions are the thesis's (K. Ichiki 1996, ch. 4; equation numbers (4.x) are the thesis's;
``shared/docs/physics.md`` section 6).

Units: length in the sphere radius a, velocity in U0, time in a/U0, so E in U0^2, H in a,
D_p in a U0 (= a^2 / (a/U0)), mu_e = u_inf/D_p in 1/a (the thesis's dimensionless units).

Every estimator returns an :class:`Estimate` (value, standard error, number of independent pieces
behind it). Where the data cannot give a quantity (a run too short for a bubble period, a bed
without a first E peak, NaN in the data), an :class:`~fluidbed_mpi.errors.InputError` names the
quantity and the reason; no number is returned in its place.

The quantities and the thesis's rules
-------------------------------------
* steady state: from the first minimum of E after its first peak (4.2.3, 4.3 intro);
* E_bar (4.5), H_bar (4.7): time averages over the steady state; var(H) = <(H - H_bar)^2>
  (Fig 4.10);
* T_bub: intervals between upward crossings of the steady-state mean of E (4.2.3);
* U_bub: speed of the rising low-concentration band in the space-time map of the horizontally
  averaged concentration profile (4.2.4);
* D_p = int_0^inf <U(0).U(t)> dt = (1/2) sum_i D_ii(0) (4.9-4.11), D_ii the two-sided power
  spectrum;
* mu_e = u_inf / D_p (4.13);
* C4/C2^2 of U_x (4.15), the velocity histogram P(U_x / sigma) (Figs 4.28-4.29);
* flow state dead / channelling / bubbling from E_bar and var(H) (Figs 4.1, 4.10).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping, Sequence

import numpy as np
from scipy import signal as _signal

from ..errors import InputError

__all__ = [
    "Estimate", "time_average", "time_variance", "steady_state_start", "bubble_period",
    "concentration_map", "band_velocity", "bubble_rise_velocity", "self_diffusion",
    "effective_viscosity", "fourth_cumulant_ratio", "non_gaussianity", "velocity_histogram",
    "flow_state", "summarize", "flatten_summary", "format_summary", "DEAD_E", "BUBBLING_VAR_H",
    "SMOOTH_E",
]

#: flow_state: a bed whose steady-state E_bar is below this (U0^2) is "dead" (rms particle speed
#: under 0.03 U0). Measured on the thesis cell: at u_inf = 0.05 (below u_c ~ 0.1) the settled bed
#: only creeps while it compacts, E <= 2e-4 for t < 15 a/U0 and ~1e-5 at t = 100-150; fluidized at
#: u_inf = 0.3, St = 10, E_bar = 0.118 (docs/analysis.md). Near u_c, E_bar = A_E (u_inf - u_c)
#: (4.6) with A_E ~ 0.6 crosses 1e-3 at u_inf - u_c ~ 0.002, so the threshold does not move u_c.
DEAD_E = 1e-3

#: flow_state: var(H) (a^2) above which a fluidized bed is "bubbling", below "channelling".
#: Scale: one void of radius ~4 a (area ~50 a^2) rising through the 34 a wide thesis cell lifts
#: the bed above it by ~1.5 a, so H swings by ~+-0.7 a per bubble: var(H) ~ 0.25 a^2; a channel
#: lets the fluid through without lifting the bed and leaves H nearly constant. Measured here
#: (u_inf = 0.3, docs/analysis.md): var(H) = 1.0 +- 0.3 a^2 at St = 10 and 2.4 +- 0.6 at St = 2,
#: both bubbling in the concentration map; no channelling run yet. Provisional: the St line of
#: the issue's part 3 (Fig 4.10's jump at St_c) is to calibrate it.
BUBBLING_VAR_H = 0.25

#: summarize: a bed "reaches the top of the box" in a frame when at least TOP_SPHERES of its
#: mobile spheres are within TOP_MARGIN a of the periodic image of the fixed layer (z = Lz above
#: it); a warning when that holds in more than TOP_FRAMES of the steady frames.  Such a bed packs
#: under the image (measured: bed3d, Lz = 60, at u_inf = 0.5: a dense band at z = 55-60) and its
#: expansion, H_bar and E_bar are the box's, not a free bed's.
TOP_MARGIN = 3.0
TOP_SPHERES = 0.01
TOP_FRAMES = 0.1

#: summarize: the voids (bubbles in 3D, `analysis.voids`) are sought in the last this many
#: steady-state frames (~5 ms a frame in the thesis cell, ~10 ms in bed3d)
VOID_FRAMES = 1000


# ---------------------------------------------------------------------------------------------
# The result type and input checks


@dataclasses.dataclass(frozen=True)
class Estimate:
    """An estimated quantity: ``value`` +- ``stderr`` (one standard error), from ``n`` pieces.

    ``n`` is the number of independent pieces (blocks, intervals, segments, fits) whose spread gave
    ``stderr``; ``info`` holds the method's side results (cross-checks, choices made), JSON-ready.
    """

    value: float
    stderr: float
    n: int
    info: Mapping[str, Any] = dataclasses.field(default_factory=dict, compare=False)

    def as_dict(self) -> dict[str, Any]:
        return {"value": float(self.value), "stderr": float(self.stderr), "n": int(self.n),
                **({"info": dict(self.info)} if self.info else {})}

    def __str__(self) -> str:
        return f"{self.value:.5g} +- {self.stderr:.2g} (n = {self.n})"


def _series(t: Any, y: Any, quantity: str, yname: str) -> tuple[np.ndarray, np.ndarray]:
    """Check a time series: 1-D, same length, finite, t strictly increasing."""
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    if t.ndim != 1 or y.shape[:1] != t.shape:
        raise InputError(f"cannot estimate {quantity}: time has shape {t.shape} and {yname} "
                         f"{y.shape}; expected (T,) and (T, ...)")
    _finite(t, quantity, "time")
    _finite(y, quantity, yname, t)
    if t.size >= 2 and np.any(np.diff(t) <= 0):
        raise InputError(f"cannot estimate {quantity}: time must increase strictly")
    return t, y


def _finite(a: np.ndarray, quantity: str, name: str, t: np.ndarray | None = None, *,
            lead: str | None = None) -> None:
    """InputError naming the first frame where ``a`` (frames along axis 0) is NaN or inf."""
    bad = ~np.isfinite(a)
    if bad.any():
        frame = int(np.argwhere(bad)[0][0])
        when = f" (t = {t[frame]:.6g} a/U0)" if t is not None and frame < t.size else ""
        raise InputError(f"{lead or 'cannot estimate ' + quantity}: {name} is not finite (NaN or "
                         f"inf) at frame {frame}{when}; the run blew up or the file is damaged")


def _uniform_step(t: np.ndarray, quantity: str) -> float:
    """The sampling interval of a uniformly sampled series (spectral estimators need one)."""
    dt = np.diff(t)
    step = float(np.median(dt))
    if np.max(np.abs(dt - step)) > 1e-6 * step:
        raise InputError(f"cannot estimate {quantity}: the frames are not equally spaced in time "
                         f"(intervals {dt.min():.6g} .. {dt.max():.6g} a/U0); the power spectrum "
                         "needs a uniform cadence")
    return step


def _after(t: np.ndarray, t0: float | None, quantity: str, min_frames: int) -> np.ndarray:
    """Boolean mask of the frames at t >= t0 (all if t0 is None); at least ``min_frames``."""
    mask = np.ones(t.shape, bool) if t0 is None else t >= t0
    if int(mask.sum()) < min_frames:
        where = "in the run" if t0 is None else f"at t >= t0 = {t0:.6g} a/U0"
        raise InputError(f"cannot estimate {quantity}: {int(mask.sum())} frames {where}, at "
                         f"least {min_frames} needed; run longer")
    return mask


def _moving_average(y: np.ndarray, width: int) -> np.ndarray:
    """Centred moving average over ``width`` samples (odd), shrinking at the ends."""
    width = max(1, int(width) | 1)
    if width == 1:
        return y.copy()
    kernel = np.ones(width)
    num = np.convolve(y, kernel, mode="same")
    den = np.convolve(np.ones_like(y), kernel, mode="same")
    return num / den


# ---------------------------------------------------------------------------------------------
# Time averages (4.5), (4.7) and var(H) with block standard errors


def _blocks(n: int, n_blocks: int) -> list[slice]:
    edges = np.linspace(0, n, n_blocks + 1).round().astype(int)
    return [slice(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:])]


def _n_blocks(t: np.ndarray, block_time: float | None, n_blocks: int | None, quantity: str) -> int:
    if block_time is not None:
        if not block_time > 0:
            raise InputError(f"{quantity}: block_time = {block_time}: must be > 0 (a/U0)")
        nb = int((t[-1] - t[0] + np.median(np.diff(t))) // block_time)
    else:
        nb = 8 if n_blocks is None else int(n_blocks)
    nb = min(nb, t.size)
    if nb < 2:
        raise InputError(f"cannot estimate the error of {quantity}: the steady state "
                         f"({t[-1] - t[0]:.6g} a/U0) holds fewer than 2 blocks of "
                         f"{block_time:.6g} a/U0 (one bubble period); run longer")
    return nb


def time_average(t: Any, y: Any, t0: float | None = None, *, block_time: float | None = None,
                 n_blocks: int | None = None, name: str = "the time average") -> Estimate:
    """Steady-state time average (1/T) int_T y dt: E_bar (4.5), H_bar (4.7).

    t: (T,) a/U0, uniformly sampled; y: (T,). Frames at t >= t0 are used; the average of the
    samples equals the thesis's integral to O(dt). Standard error from block averaging: the frames
    are cut into ``n_blocks`` (default 8) equal blocks, or into blocks of ``block_time`` (a/U0):
    pass the bubble period, the longest correlation time of a bubbling bed, so that block means
    are nearly independent; stderr = std(block means) / sqrt(blocks).
    """
    t, y = _series(t, y, name, "the series")
    m = _after(t, t0, name, 4)
    t, y = t[m], y[m]
    nb = _n_blocks(t, block_time, n_blocks, name)
    means = np.array([y[s].mean() for s in _blocks(t.size, nb)])
    return Estimate(float(y.mean()), float(means.std(ddof=1) / math.sqrt(nb)), nb)


def time_variance(t: Any, y: Any, t0: float | None = None, *, block_time: float | None = None,
                  n_blocks: int | None = None, name: str = "var(H)") -> Estimate:
    """Steady-state variance <(y - <y>)^2> over t >= t0 (var(H) of Fig 4.10), block stderr.

    The value is the variance about the whole steady-state mean (ddof = 0, a time average); the
    standard error is the spread of the block variances (each about the same global mean, so that
    block-to-block changes of the mean count as variance) over sqrt(blocks). Blocks as in
    :func:`time_average`.
    """
    t, y = _series(t, y, name, "the series")
    m = _after(t, t0, name, 4)
    t, y = t[m], y[m]
    nb = _n_blocks(t, block_time, n_blocks, name)
    d2 = (y - y.mean()) ** 2
    per_block = np.array([d2[s].mean() for s in _blocks(t.size, nb)])
    return Estimate(float(d2.mean()), float(per_block.std(ddof=1) / math.sqrt(nb)), nb)


# ---------------------------------------------------------------------------------------------
# Steady state and bubble period (4.2.3)


#: Default width (a/U0) of the moving average that smooths E(t) before its peaks and crossings
#: are found: 2 a/U0 is above the collision-to-collision jitter of E and far below the shortest
#: bubble period of the thesis (T_bub >= B_T ~ 30 a/U0, eq. 4.3), whose oscillation a 2 a/U0
#: average damps by < 1 % (sinc(2/30)).
SMOOTH_E = 2.0


def _smoothing_width(t: np.ndarray, smooth: float | None) -> int:
    """Samples in the smoothing window of ``smooth`` a/U0 (default SMOOTH_E; >= 1 sample)."""
    dt = float(np.median(np.diff(t)))
    span = SMOOTH_E if smooth is None else float(smooth)
    if span < 0:
        raise InputError(f"smooth = {smooth}: must be >= 0 (a/U0)")
    return max(1, int(round(span / dt)))


def steady_state_start(t: Any, E: Any, *, smooth: float | None = None,
                       prominence: float = 0.3, min_prominence: float = 0.05) -> float:
    """Start of the steady state: the first minimum of E after its first peak (thesis 4.2.3).

    The thesis drops the initial transient (the settled bed lifted as a plug until the first
    bubble bursts) by starting at "the time of the minimum after the first peak of E".

    Robustness to noise (collisions make E jagged on the scale of a few frames):

    * E is first smoothed by a centred moving average of ``smooth`` a/U0 (default
      :data:`SMOOTH_E` = 2 a/U0);
    * a peak counts only if its topographic prominence exceeds ``prominence`` (default 0.3) times
      the range of the smoothed E, so a wiggle is never "the first peak";
    * the minimum is the first local minimum of the smoothed E after the first peak whose
      prominence (its depth below the lower of the maxima that bound it) exceeds
      ``min_prominence`` (default 0.05) times the range; without one, the lowest smoothed E
      between the first peak and the next prominent peak (or the end of the run);
    * a bed whose smoothed E stays below :data:`DEAD_E` has no peak at all (its E is solver noise,
      whose wiggles would otherwise pass the relative prominence test).

    t: (T,) a/U0; E: (T,) U0^2, eq. (4.1). Returns t0 (a/U0). Raises InputError if E has no
    prominent peak (a dead bed, or a run stopped before the first burst) or if the lowest value
    after the peak is the last frame (the run ended before the minimum).
    """
    q = "the steady-state start (first minimum of E after its first peak)"
    t, E = _series(t, E, q, "E")
    if t.size < 5:
        raise InputError(f"cannot estimate {q}: {t.size} frames; at least 5 needed")
    Es = _moving_average(E, _smoothing_width(t, smooth))
    if Es.max() < DEAD_E:
        raise InputError(f"cannot estimate {q}: E(t) stays below {DEAD_E:g} U0^2 (a dead bed: "
                         "no burst, so no first peak)")
    span = float(Es.max() - Es.min())
    if not span > 0:
        raise InputError(f"cannot estimate {q}: E(t) is constant ({Es[0]:.3g} U0^2)")
    peaks, _ = _signal.find_peaks(Es, prominence=prominence * span)
    if peaks.size == 0:
        raise InputError(f"cannot estimate {q}: E(t) has no peak of prominence >= "
                         f"{prominence:g} x its range up to t = {t[-1]:.6g} a/U0 (a dead bed, "
                         "or a run stopped before the first bubble burst); run longer")
    p = int(peaks[0])
    minima, _ = _signal.find_peaks(-Es, prominence=min_prominence * span)
    minima = minima[minima > p]
    if minima.size:
        i = int(minima[0])
    else:                                   # no clear local minimum: the lowest point before the
        end = int(peaks[1]) if peaks.size > 1 else t.size          # next peak (or the end)
        i = p + int(np.argmin(Es[p:end]))
    if i >= t.size - 1:
        raise InputError(f"cannot estimate {q}: after the first peak of E (t = {t[p]:.6g} a/U0) "
                         f"E still falls at the end of the run (t = {t[-1]:.6g}); run longer")
    return float(t[i])


def _upward_crossings(t: np.ndarray, y: np.ndarray, level: float, hysteresis: float) -> np.ndarray:
    """Times where y rises through ``level``, counting one only after y < level - hysteresis.

    A Schmitt trigger: after a counted crossing the next one is armed only by a frame below
    level - hysteresis. Candidate crossings are the frames i with y[i-1] < level <= y[i]; a
    candidate is counted iff a "low" frame lies after the previous candidate. (This equals "after
    the previous counted crossing": an uncounted candidate has no low frame since the one before
    it, so, going back, the first low frame before a candidate always follows the last counted
    one.) The crossing time is interpolated linearly between frames i-1 and i.
    """
    below = y < level
    up = np.flatnonzero(below[:-1] & ~below[1:]) + 1
    if up.size == 0:
        return np.empty(0)
    low = np.flatnonzero(y < level - hysteresis)
    j = np.searchsorted(low, up, side="left") - 1             # last low frame before each candidate
    last_low = np.where(j >= 0, low[np.maximum(j, 0)], -1)
    previous = np.concatenate(([-1], up[:-1]))
    up = up[last_low > previous]
    i0, i1 = up - 1, up
    frac = (level - y[i0]) / (y[i1] - y[i0])
    return t[i0] + frac * (t[i1] - t[i0])


def _spectral_period(t: np.ndarray, y: np.ndarray) -> float:
    """Period (a/U0) of the highest peak of the Hann-windowed periodogram of y - mean(y)."""
    dt = float(np.median(np.diff(t)))
    x = (y - y.mean()) * np.hanning(y.size)
    nfft = 8 * (1 << int(math.ceil(math.log2(max(y.size, 2)))))   # zero padding: fine peak grid
    power = np.abs(np.fft.rfft(x, nfft)) ** 2
    f = np.fft.rfftfreq(nfft, dt)
    lo = int(np.searchsorted(f, 1.0 / (t[-1] - t[0])))        # periods longer than the record
    k = lo + int(np.argmax(power[lo:]))                       # are not resolved
    return float(1.0 / f[k]) if f[k] > 0 else float("inf")


def bubble_period(t: Any, E: Any, t0: float | None = None, *, smooth: float | None = None,
                  hysteresis: float = 0.5, min_intervals: int = 2) -> Estimate:
    """Bubble period T_bub (a/U0): mean interval between upward crossings of mean E (thesis 4.2.3).

    The thesis's rule: in the steady state (t >= t0, default :func:`steady_state_start`) take the
    mean of E, find the times where E rises through it from below, and take their intervals.

    Noise robustness: E is smoothed as in :func:`steady_state_start`, and a crossing counts only
    after E has gone below mean - ``hysteresis`` x std(smoothed E) since the previous one (a
    Schmitt trigger), so the jitter of E near its mean does not make extra crossings.

    Value: the mean interval. stderr: std(intervals) / sqrt(n) for n intervals, times
    sqrt(1 + 2 rho) when the lag-1 correlation rho of successive intervals (estimated, corrected
    for the small-sample bias of the estimate, capped at 1/2) is positive. Why: even for bubbles
    of independent durations (a renewal process) the intervals between crossings are independent
    only if the crossing falls at the start of each cycle; a crossing inside cycles of varying
    length splits each cycle between two intervals, which are then positively correlated, and
    the plain std/sqrt(n) would be too small (tested). A negative rho (jitter of the crossing
    times about a strict period) is not used to shrink the error: the plain formula then
    overestimates it, the safe side.

    ``info``: the crossing times, rho, and the cross-check: the period of the highest peak of the
    periodogram of E (Hann window), and whether it agrees with the crossing period within
    max(3 stderr, the spectral resolution T_bub^2 / T_steady).

    Raises InputError when fewer than ``min_intervals`` + 1 crossings are found (the run is too
    short for a period, or E does not oscillate).
    """
    q = "the bubble period T_bub"
    t, E = _series(t, E, q, "E")
    if t0 is None:
        t0 = steady_state_start(t, E, smooth=smooth)
    m = _after(t, t0, q, 8)
    ts, Es = t[m], _moving_average(E, _smoothing_width(t, smooth))[m]
    level = float(Es.mean())
    crossings = _upward_crossings(ts, Es, level, hysteresis * float(Es.std()))
    if crossings.size < min_intervals + 1:
        raise InputError(f"cannot estimate {q}: {crossings.size} upward crossing(s) of mean E "
                         f"in the steady state t = {ts[0]:.6g} .. {ts[-1]:.6g} a/U0, at least "
                         f"{min_intervals + 1} needed for {min_intervals} periods; run longer")
    dT = np.diff(crossings)
    value = float(dT.mean())
    stderr = float(dT.std(ddof=1) / math.sqrt(dT.size))
    r1 = rho = 0.0
    if dT.size >= 3 and dT.std() > 0:
        d = dT - value
        r1 = float(np.dot(d[:-1], d[1:]) / np.dot(d, d))
        n = dT.size
        # the sample lag-1 autocorrelation is biased low: E[r1] ~ rho - (1 + 4 rho)/n for an
        # AR(1) series with estimated mean (Marriott & Pope, Biometrika 41, 390 (1954); Kendall,
        # ibid. 403), used here as an approximate correction for the MA(1) intervals (the
        # coverage test checks the result); cap at 1/2, the largest lag-1 correlation of an
        # MA(1) sequence (intervals sharing one cycle each)
        rho = (n * r1 + 1.0) / (n - 4.0) if n > 4 else r1
        stderr *= math.sqrt(1.0 + 2.0 * min(max(rho, 0.0), 0.5))
    spectral = _spectral_period(ts, Es)
    resolution = value ** 2 / (ts[-1] - ts[0])
    info = {"crossings": crossings.tolist(), "t0": float(t0), "mean_E": level,
            "interval_lag1_correlation": r1, "interval_lag1_corrected": rho,
            "spectral_period": spectral,
            "spectral_agrees": bool(abs(spectral - value) <= max(3 * stderr, resolution))}
    return Estimate(value, stderr, int(dT.size), info)


# ---------------------------------------------------------------------------------------------
# Bubble rise velocity (4.2.4): the concentration map and its rising band


def concentration_map(z: Any, z_edges: Any, area: float) -> np.ndarray:
    """Horizontally averaged number concentration c(z, t): spheres per unit volume in each slab.

    z: (T, M) heights of the mobile centres (a); z_edges: (K+1,) increasing slab edges (a);
    area: Lx Ly (a^2). Returns (T, K) in 1/a^3 (multiply by 4 pi/3 for the volume fraction).
    sum_k c[t, k] (z_edges[k+1] - z_edges[k]) area = the spheres inside the edges at frame t.
    """
    z = np.asarray(z, dtype=float)
    edges = np.asarray(z_edges, dtype=float)
    if z.ndim != 2:
        raise InputError(f"concentration map: z has shape {z.shape}; expected (T, M)")
    if edges.ndim != 1 or edges.size < 2 or np.any(np.diff(edges) <= 0):
        raise InputError("concentration map: z_edges must be >= 2 strictly increasing heights")
    if not area > 0:
        raise InputError(f"concentration map: area = {area}: must be > 0 (a^2)")
    _finite(z, "the concentration map", "a sphere height")
    k = np.searchsorted(edges, z, side="right") - 1                     # slab of each sphere
    inside = (k >= 0) & (k < edges.size - 1)
    frame = np.broadcast_to(np.arange(z.shape[0])[:, None], z.shape)
    counts = np.zeros((z.shape[0], edges.size - 1))
    np.add.at(counts, (frame[inside], k[inside]), 1.0)
    return counts / (np.diff(edges)[None, :] * area)


def band_velocity(t: Any, z_centres: Any, c: Any, t0: float | None = None, *,
                  z_range: tuple[float, float] | None = None, block_time: float | None = None,
                  max_lag: float | None = None, n_blocks: int | None = None) -> Estimate:
    """Speed (U0) of the rising low-concentration band in a space-time map c(z, t) (thesis 4.2.4).

    A bubble is a void rising through the bed: in the map of the horizontally averaged
    concentration it is a band of low c whose slope dz/dt is its rise velocity. The slope is
    measured by cross-correlation: with dc(z, t) = c(z, t) - <c(z)>_t, the band passes height z
    a lag tau(z) = (z - z_ref) / U_bub after the reference height z_ref (the middle height of
    ``z_range``: lags are negative below it), where tau maximises the cross-correlation
    sum_t dc(z_ref, t) dc(z, t + tau) (refined by a parabola through the three samples around the
    maximum); 1 / U_bub is the least-squares slope of tau against z. The same band is followed
    from height to height: going up (down) from z_ref, the lag at each height is searched within
    a quarter of ``max_lag`` of the lag one slab lower (higher), so the search does not jump to
    the previous or next bubble, whose correlation peaks lie one period away.

    Error: the reference times (the steady state less ``max_lag`` at either end, so that every lag
    sums over a full block) are cut into blocks of ``block_time`` a/U0 (pass the bubble period:
    about one band per block; default 4 blocks); each block gives one estimate; value and stderr
    are the mean and the standard error of the block estimates (n = blocks used). A block counts
    only if its lags lie on a rising straight line (R^2 >= 0.8) spanning at least 4 frames (the
    band's passage must be resolved by the cadence); at least half the blocks (and 2) must count.

    t: (T,) a/U0, uniform; z_centres: (K,) a; c: (T, K). z_range (a): the heights where the band
    is followed, default the bed itself: from the second slab to the highest slab whose mean
    concentration is half the maximum (the bed surface; above it the map holds only splashes).
    max_lag (a/U0): default 0.8 ``block_time``, or a fifth of the steady state; the band must
    cross half of ``z_range`` within it.
    """
    q = "the bubble rise velocity U_bub"
    t, c = _series(t, c, q, "the concentration map")
    zc = np.asarray(z_centres, dtype=float)
    if c.ndim != 2 or c.shape[1] != zc.size:
        raise InputError(f"cannot estimate {q}: the map has shape {c.shape}, expected (T, "
                         f"{zc.size}) for {zc.size} heights")
    m = _after(t, t0, q, 16)
    t, c = t[m], c[m]
    dt = _uniform_step(t, q)
    mean_c = c.mean(axis=0)
    if z_range is None:
        dense = np.flatnonzero(mean_c >= 0.5 * mean_c.max())
        sel = np.arange(1, dense.max() + 1) if dense.size else np.empty(0, int)
    else:
        sel = np.flatnonzero((zc >= z_range[0]) & (zc <= z_range[1]))
    if sel.size < 3:
        raise InputError(f"cannot estimate {q}: {sel.size} heights in the bed to follow the band "
                         "(at least 3 needed; a thin bed or too coarse slabs)")
    dc = c[:, sel] - mean_c[sel]
    T_steady = float(t[-1] - t[0])
    if block_time is not None and not block_time > 0:
        raise InputError(f"{q}: block_time = {block_time}: must be > 0 (a/U0)")
    lag_time = (0.8 * block_time if block_time is not None else 0.2 * T_steady) \
        if max_lag is None else float(max_lag)
    n_lag = int(round(lag_time / dt))
    # reference times leave n_lag frames at either end, so every lag sums over a full block
    n_ref = t.size - 2 * n_lag
    nb = (int((n_ref * dt) // block_time) if block_time is not None else
          (4 if n_blocks is None else int(n_blocks)))
    if n_lag < 2 or nb < 2 or n_ref < 2 * nb:
        raise InputError(f"cannot estimate {q}: the steady state ({T_steady:.6g} a/U0) holds "
                         f"fewer than 2 blocks of reference times plus the lag range "
                         f"+-{lag_time:.6g} a/U0 (blocks of {block_time} a/U0); run longer")
    zs = zc[sel]
    mid = sel.size // 2
    reach = max(2, n_lag // 4)                        # search half-width around the neighbour
    order = [(j, j - 1) for j in range(mid + 1, sel.size)] + \
            [(j, j + 1) for j in range(mid - 1, -1, -1)]
    estimates: list[float] = []
    quality: list[tuple[float, float]] = []
    for blk in _blocks(n_ref, nb):                    # a few blocks; the work is vectorised
        b0, b1 = blk.start + n_lag, blk.stop + n_lag  # reference frames of this block
        ref = dc[b0:b1, mid]
        # win[k, j, n] = dc[b0 - n_lag + k + n, j]: every lag k - n_lag in [-n_lag, n_lag]
        win = np.lib.stride_tricks.sliding_window_view(
            dc[b0 - n_lag:b1 + n_lag], ref.size, axis=0)[:2 * n_lag + 1]
        cc = win @ ref                                # (2 n_lag + 1, K) cross-correlation
        k = np.empty(sel.size, dtype=int)
        k[mid] = n_lag                                # zero lag at the reference height
        for j, nbr in order:                          # ~20 heights: follow the band outward
            lo_k, hi_k = max(0, k[nbr] - reach), min(2 * n_lag, k[nbr] + reach)
            k[j] = lo_k + int(np.argmax(cc[lo_k:hi_k + 1, j]))
        inner = (k > 0) & (k < 2 * n_lag)             # parabola through the 3 samples at the max
        kk = np.clip(k, 1, 2 * n_lag - 1)
        cols = np.arange(cc.shape[1])
        lo, pk, hi = cc[kk - 1, cols], cc[kk, cols], cc[kk + 1, cols]
        den = lo - 2 * pk + hi
        shift = np.where(inner & (den < 0), 0.5 * (lo - hi) / np.where(den < 0, den, -1.0), 0.0)
        shift[mid] = 0.0
        lags = (k - n_lag + shift) * dt
        slope, icept = np.polyfit(zs, lags, 1)        # a/U0 per a = 1 / U_bub
        resid = lags - (slope * zs + icept)
        r2 = 1.0 - float(resid @ resid) / max(float(np.sum((lags - lags.mean()) ** 2)), 1e-300)
        # a band followed through the bed: lags on a straight rising line (R^2 >= 0.8), spanning
        # >= 4 frames so that the slope is resolved by the cadence
        ok = slope > 0 and r2 >= 0.8 and slope * (zs[-1] - zs[0]) >= 4 * dt
        estimates.append(1.0 / slope if ok else np.nan)
        quality.append((float(r2), float(slope * (zs[-1] - zs[0]))))
    est = np.asarray(estimates)
    good = np.isfinite(est)
    if good.sum() < max(2, (nb + 1) // 2):
        r2s = ", ".join(f"{r:.2f}" for r, _ in quality)
        spans = ", ".join(f"{w:.3g}" for _, w in quality)
        raise InputError(
            f"cannot estimate {q}: in {int(np.sum(~good))} of {nb} blocks the low-concentration "
            "band does not rise along a straight line through the bed (lag against height: R^2 "
            f"{r2s}, need >= 0.8; lag span {spans} a/U0, need > 0 and >= 4 frames of {dt:.3g}): "
            "no bubbles, blocks shorter than a bubble passage, or frames too sparse")
    est = est[good]
    return Estimate(float(est.mean()), float(est.std(ddof=1) / math.sqrt(est.size)),
                    int(est.size), {"z_range": [float(zs[0]), float(zs[-1])],
                                    "block_estimates": est.tolist(),
                                    "blocks_rejected": int(nb - est.size)})


def bubble_rise_velocity(t: Any, z: Any, box: Sequence[float], t0: float | None = None, *,
                         dz: float = 2.0, **kwargs: Any) -> Estimate:
    """Bubble rise velocity U_bub (U0) from the sphere heights (thesis 4.2.4, Fig 4.14).

    t: (T,) a/U0; z: (T, M) heights of the mobile centres (a); box: (Lx, Ly, Lz) (a). Builds the
    horizontally averaged concentration map (:func:`concentration_map`, slabs of ``dz`` a, one
    diameter by default: finer slabs hold too few spheres in a 34 a wide cell) and measures its
    rising band (:func:`band_velocity`; keyword arguments go there).
    """
    Lx, Ly, Lz = (float(v) for v in box)
    edges = np.arange(0.0, Lz + 0.5 * dz, dz)
    c = concentration_map(z, edges, Lx * Ly)
    return band_velocity(t, 0.5 * (edges[1:] + edges[:-1]), c, t0, **kwargs)


# ---------------------------------------------------------------------------------------------
# Self-diffusion (4.9-4.11) and effective viscosity (4.13)

#: Welch's overlap correlation of the Hann window at 50 % overlap: sum w_n w_{n+L/2} / sum w_n^2
#: = 1/6 (F. J. Harris, Proc. IEEE 66, 51 (1978), table 1); two overlapping segments' periodogram
#: values are correlated by its square, 1/36, for a spectrum flat over the window's bandwidth.
_HANN_OVERLAP_CORR = (1.0 / 6.0) ** 2


def _steady_velocities(t: Any, U: Any, t0: float | None, components: Sequence[int] | None,
                       q: str) -> tuple[np.ndarray, np.ndarray, float, np.ndarray, list[int]]:
    """The checked steady-state velocities of the D_p estimators: (t, U less its mean over
    particles and frames, the frame interval, the variance per component (3,), the moving
    components), or InputError naming the quantity ``q`` and why."""
    t, U = _series(t, U, q, "U")
    if U.ndim != 3 or U.shape[2] != 3 or U.shape[1] == 0:
        raise InputError(f"cannot estimate {q}: U has shape {U.shape}; expected (T, M, 3) with "
                         "M >= 1 (the file holds no particle velocities)")
    m = _after(t, t0, q, 16)
    t, U = t[m], U[m]
    dt = _uniform_step(t, q)
    U = U - U.mean(axis=(0, 1))
    var = (U ** 2).mean(axis=(0, 1))                               # (3,) per component
    if components is None:
        components = [i for i in range(3) if var[i] > 1e-12 * var.max()] if var.max() > 0 else []
    comps = sorted(set(int(i) for i in components))
    if not comps or any(i not in (0, 1, 2) for i in comps):
        raise InputError(f"cannot estimate {q}: components = {list(components)}: need at least "
                         "one of 0, 1, 2 (x, y, z), and the velocities must not all vanish")
    return t, U, dt, var, comps


def self_diffusion(t: Any, U: Any, t0: float | None = None, components: Sequence[int] | None = None,
                   *, segment_time: float | None = None) -> Estimate:
    """Self-diffusion coefficient D_p (a U0) from the zero-frequency velocity spectrum (4.9-4.11).

    Thesis (4.9): D_ij(omega) = <U~_i(omega) U~_j(-omega)>_alpha, the two-sided power spectrum of
    the particle velocities, and (4.11)
        D_p = int_0^inf <U(0).U(t)>_alpha dt = (1/2) sum_i D_ii(0),
    the sum running over the components that move (x and z in the quasi-2D cell: the thesis's
    (1/2)(D_xx(0) + D_zz(0)); all three in 3D). Since D_ii(0) = 2 int_0^inf <U_i(0) U_i(t)> dt,
    an Ornstein-Uhlenbeck velocity of variance s2 and correlation time tau per component gives
    D_p = s2 tau per moving component (2 s2 tau in the quasi-2D cell). Note that D_p is the
    thesis's sum over components, d times the usual per-axis diffusion coefficient.

    Estimator (Welch): each particle's velocity, less the mean over all particles and frames (the
    bed as a whole is held by the distributor, so this is a drift of order 1/T), is cut into
    segments of ``segment_time`` a/U0 overlapping by half, each multiplied by a Hann window w;
    the zero-frequency periodogram of one segment is dt |sum_n w_n U_n|^2 / sum_n w_n^2. Its
    expectation is int C(tau) rho_w(tau) dtau with rho_w the window's normalised autocorrelation,
    1 - O(tau^2/T_seg^2) for the smooth Hann window (against 1 - |tau|/T_seg for a rectangular
    one), so the relative bias is O((tau_c / T_seg)^2) for a correlation time tau_c. The segment
    must also be several bubble periods long: the circulation of the bubbling keeps the velocity
    correlated over a good part of T_bub, and shorter segments cut that slow part off, so D_p
    comes out low (measured on the thesis cell: D_p grows with T_seg up to ~2 T_bub, then stays;
    docs/analysis.md). :func:`summarize` uses T_seg >= 3 T_bub where the run allows it. Default T_seg: a quarter of
    the steady state (7 half-overlapping segments).

    Confinement: the bed is held between the distributor and gravity, so z stays bounded and the
    strict omega -> 0 limit of D_zz is zero; what the thesis's D_p measures in z is the plateau
    of the circulation on the bubbling time scale, reached for segments of ~2-3 T_bub and lost
    again for much longer ones (measured on the thesis cell, docs/analysis.md). x (periodic) has
    a true limit. ``info["by_component"]`` gives each component's int_0^inf <U_i U_i> dt.

    Sampling: the sampled spectrum at omega = 0 is sum_k S(2 pi k / dt) (aliasing); for an OU
    velocity the relative error is (dt / tau_c)^2 / 12, so the frames must be at least as dense as
    the velocity correlation time (``info`` reports tau_c = D_p / sum_i var(U_i) and this error).

    Error: each segment's estimate is averaged over the particles (they are not independent of one
    another in a bed, so the segments are the independent pieces); stderr = std(segments) /
    sqrt(n) times sqrt(1 + 2 r (n - 1)/n), r = 1/36 the correlation of half-overlapping Hann
    segments.

    t: (T,) a/U0, uniform; U: (T, M, 3) U0; components: indices of the moving components
    (default: those whose variance is above 1e-12 of the largest). Returns D_p in a U0.
    """
    q = "the self-diffusion coefficient D_p"
    t, U, dt, var, comps = _steady_velocities(t, U, t0, components, q)
    T_steady = float(t[-1] - t[0] + dt)
    seg_time = T_steady / 4.0 if segment_time is None else float(segment_time)
    L = int(round(seg_time / dt))
    if L < 8:
        raise InputError(f"cannot estimate {q}: segment_time = {seg_time:.6g} a/U0 is under 8 "
                         f"frames of {dt:.6g}")
    hop = L // 2
    n_seg = (t.size - L) // hop + 1 if t.size >= L else 0
    if n_seg < 2:
        raise InputError(f"cannot estimate {q}: the steady state ({T_steady:.6g} a/U0) holds "
                         f"{n_seg} segment(s) of {seg_time:.6g} a/U0; at least 2 needed for an "
                         "error; run longer or shorten segment_time")
    w = np.hanning(L + 2)[1:-1]                       # Hann without its zero end points
    norm = dt / float(np.sum(w ** 2))
    Uc = U[:, :, comps]                               # (T, M, d)
    # windowed sums sum_n w_n U_n of each segment, (n_seg, M, d); one tensordot per segment (a
    # few to ~100 segments) keeps the memory at one copy of the velocities
    sums = np.stack([np.tensordot(w, Uc[k * hop:k * hop + L], axes=(0, 0))
                     for k in range(n_seg)])
    per_comp = 0.5 * norm * (sums ** 2).mean(axis=1)                  # (n_seg, d): D_ii(0)/2
    per_segment = per_comp.sum(axis=1)                                  # (1/2) sum_i D_ii(0)
    value = float(per_segment.mean())
    inflate = math.sqrt(1.0 + 2.0 * _HANN_OVERLAP_CORR * (n_seg - 1) / n_seg)
    stderr = float(per_segment.std(ddof=1) / math.sqrt(n_seg) * inflate)
    axis = "xyz"
    by_comp = {axis[c]: {"value": float(per_comp[:, i].mean()),
                         "stderr": float(per_comp[:, i].std(ddof=1) / math.sqrt(n_seg) * inflate)}
               for i, c in enumerate(comps)}
    total_var = float(var[comps].sum())
    tau_c = value / total_var if total_var > 0 else float("nan")
    info = {"components": comps, "by_component": by_comp, "segment_time": L * dt,
            "segments": int(n_seg),
            "frame_interval": dt, "correlation_time": tau_c,
            "aliasing_error_estimate": (dt / tau_c) ** 2 / 12.0 if tau_c > 0 else float("nan")}
    return Estimate(value, stderr, int(n_seg), info)


#: the segment of the thesis's D_p reading (a/U0): 128 frames 1 a/U0 apart
THESIS_DP_SEGMENT = 128.0


def thesis_diffusion_reading(t: Any, U: Any, t0: float | None = None,
                             components: Sequence[int] | None = None, *,
                             segment_time: float = THESIS_DP_SEGMENT) -> Estimate:
    """The thesis's D_p as its numbers imply it was computed (U0^2): not (4.11)'s D_p.

        D_p(thesis) = (1/2) sum_i < (mean of U_i over one segment)^2 >,

    averaged over the spheres and over consecutive segments of ``segment_time`` a/U0 (128: the
    thesis's frames are 1 a/U0 apart (its Fig. 4.5) and 128 is a power-of-two FFT length), the
    particles' mean removed as in :func:`self_diffusion`, the sum over the moving components.
    This is the zero-frequency periodogram of each segment with the transform divided by its
    number of frames, i.e. for segments longer than the velocity's correlation time D_p / T_seg
    (a U0 / (a/U0) = U0^2), less where they are not.  Measured on our u_inf line at St = 10 it
    reproduces the thesis's D_p point by point and its fit (4.14), F = 13.7 +- 0.8, E_f = 0.103 +-
    0.011 against 13.7 +- 1.9, 0.113 +- 0.017, where (4.11)'s D_p is ~130x larger
    (docs/results/thesis_chapter4.md, "D_p: the thesis's normalisation found").  Use it to
    compare with the thesis's D_p and mu_e; use :func:`self_diffusion` for the physics.

    Error: std over the segments / sqrt(n) (non-overlapping segments).  t: (T,) a/U0, uniform;
    U: (T, M, 3) U0; components as in :func:`self_diffusion`.
    """
    q = "the thesis's D_p reading"
    if not (math.isfinite(segment_time) and segment_time > 0):
        raise InputError(f"cannot estimate {q}: segment_time = {segment_time}: must be > 0 (a/U0)")
    t, U, dt, _, comps = _steady_velocities(t, U, t0, components, q)
    L = int(round(segment_time / dt))
    n_seg = t.size // L if L >= 1 else 0
    if L < 2 or n_seg < 2:
        raise InputError(f"cannot estimate {q}: the steady state ({t.size} frames of {dt:.6g} "
                         f"a/U0) holds {n_seg} segment(s) of {segment_time:.6g} a/U0; at least 2 "
                         "of 2 or more frames are needed")
    Uc = U[:n_seg * L, :, comps].reshape(n_seg, L, U.shape[1], len(comps))
    per_segment = 0.5 * (Uc.mean(axis=1) ** 2).mean(axis=1).sum(axis=1)        # (n_seg,)
    value = float(per_segment.mean())
    stderr = float(per_segment.std(ddof=1) / math.sqrt(n_seg))
    return Estimate(value, stderr, int(n_seg),
                    {"components": comps, "segment_time": L * dt, "frame_interval": dt,
                     "units": "U0^2 (D_p / T_seg for long segments)"})


def effective_viscosity(u_inf: float, D_p: Estimate) -> Estimate:
    """Effective viscosity mu_e = u_inf / D_p (thesis 4.13; 1/a in the thesis's units).

    The Einstein relation 1/zeta = D/kT (4.12) with the inflow velocity in the place of the
    temperature. Error by first-order propagation, stderr(mu_e) = mu_e stderr(D_p) / D_p (good
    while stderr(D_p) << D_p; ``info`` warns otherwise).
    """
    if not (np.isfinite(u_inf) and u_inf > 0):
        raise InputError(f"cannot estimate mu_e: u_inf = {u_inf}: must be > 0 (U0)")
    if not D_p.value > 0:
        raise InputError(f"cannot estimate mu_e: D_p = {D_p.value:.3g} a U0 is not > 0 (a dead "
                         "bed has an infinite effective viscosity)")
    mu = u_inf / D_p.value
    rel = D_p.stderr / D_p.value
    info = {"first_order_error_reliable": bool(rel < 0.3)}
    return Estimate(float(mu), float(mu * rel), D_p.n, info)


# ---------------------------------------------------------------------------------------------
# Velocity distribution (4.3.5): C4/C2^2 (4.15) and P(U_x / sigma)


def fourth_cumulant_ratio(u: Any) -> float:
    """C4 / C2^2 of a sample (thesis 4.15), no error bar; see :func:`non_gaussianity`.

    C4 = <u^4> - 3 <u^2>^2 - 4 <u><u^3> + 12 <u>^2 <u^2> - 6 <u>^4 (4.15), the fourth cumulant in
    raw moments, and C2 = <u^2> - <u>^2 the variance: the excess kurtosis. It is 0 for a Gaussian,
    6 for the one-sided exponential p(u) = exp(-u) (the thesis's "exponential distribution") and
    3 for the two-sided exponential p(u) = exp(-|u|)/2 (Laplace).
    """
    u = np.asarray(u, dtype=float).ravel()
    m1, m2, m3, m4 = (float(np.mean(u ** k)) for k in (1, 2, 3, 4))
    c4 = m4 - 3 * m2 ** 2 - 4 * m1 * m3 + 12 * m1 ** 2 * m2 - 6 * m1 ** 4
    c2 = m2 - m1 ** 2
    return c4 / c2 ** 2


def non_gaussianity(u: Any, *, n_blocks: int = 10) -> Estimate:
    """Non-Gaussianity C4/C2^2 of a velocity component (thesis 4.15; 0 Gaussian, 6 exponential).

    u: (T,) or (T, M) samples (frames x particles, U0), pooled. The value is
    :func:`fourth_cumulant_ratio` of all samples (evaluated about the raw moments exactly as
    (4.15); the ratio is shift-invariant, so computing it on u - mean(u) is the same number with
    less rounding). Standard error by the jackknife over ``n_blocks`` blocks of consecutive frames
    (the ratio is non-linear; frames close in time are correlated, blocks much less).
    """
    q = "the non-Gaussianity C4/C2^2"
    u = np.asarray(u, dtype=float)
    _finite(u, q, "the velocity")
    if u.ndim not in (1, 2) or u.shape[0] < 2 * n_blocks or n_blocks < 2:
        raise InputError(f"cannot estimate {q}: {u.shape[0] if u.ndim else 0} frames for "
                         f"{n_blocks} jackknife blocks (at least 2 frames per block)")
    u = u - u.mean()
    if not np.any(u):
        raise InputError(f"cannot estimate {q}: the velocity is constant (C2 = 0)")
    value = fourth_cumulant_ratio(u)
    blocks = _blocks(u.shape[0], n_blocks)
    # jackknife from block power sums: leave-one-block-out moments without re-summing
    sums = np.array([[np.sum(u[b] ** k) for k in range(5)] for b in blocks])   # (nb, 5)
    tot = sums.sum(axis=0)
    loo = tot[None, :] - sums
    mom = loo[:, 1:] / loo[:, :1]
    m1, m2, m3, m4 = mom.T
    c4 = m4 - 3 * m2 ** 2 - 4 * m1 * m3 + 12 * m1 ** 2 * m2 - 6 * m1 ** 4
    jack = c4 / (m2 - m1 ** 2) ** 2
    nb = len(blocks)
    stderr = math.sqrt((nb - 1) / nb * float(np.sum((jack - jack.mean()) ** 2)))
    return Estimate(float(value), stderr, nb)


def velocity_histogram(u: Any, *, bins: int = 40, limit: float = 5.0) -> dict[str, Any]:
    """P(U_x / sigma): histogram of a velocity component scaled by its standard deviation.

    The thesis's Figs 4.28-4.29 (horizontal component: symmetric, unlike the vertical one whose
    rise and fall differ). u: samples (U0). Returns ``sigma`` (U0), ``edges`` (bins + 1, in
    units of sigma, from -limit to +limit) and ``density`` (a probability density in u/sigma:
    sum density * width = the fraction of samples inside the edges), and ``outside`` (that
    fraction's complement).
    """
    u = np.asarray(u, dtype=float).ravel()
    _finite(u, "the velocity histogram", "the velocity")
    u = u - u.mean()
    sigma = float(u.std())
    if not sigma > 0:
        raise InputError("cannot estimate the velocity histogram: the velocity is constant")
    edges = np.linspace(-limit, limit, bins + 1)
    counts, _ = np.histogram(u / sigma, edges)
    density = counts / (u.size * np.diff(edges))
    return {"sigma": sigma, "edges": edges.tolist(), "density": density.tolist(),
            "outside": float(1.0 - counts.sum() / u.size)}


# ---------------------------------------------------------------------------------------------
# Flow state (Figs 4.1, 4.10)


def flow_state(E_bar: float, var_H: float, *, dead_E: float = DEAD_E,
               bubbling_var_H: float = BUBBLING_VAR_H) -> str:
    """The flow state of a bed from its steady-state E_bar (U0^2) and var(H) (a^2).

    The thesis's classification (Fig 4.1 with u_c from E_bar, Fig 4.10 for St_c):

    * ``"dead"``: E_bar < ``dead_E`` (default :data:`DEAD_E` = 1e-3 U0^2): the bed does not move
      (u_inf below the minimum fluidization velocity u_c, where E_bar vanishes, Fig 4.15);
    * ``"bubbling"``: fluidized and var(H) > ``bubbling_var_H`` (default
      :data:`BUBBLING_VAR_H` = 0.25 a^2): rising bubbles lift and drop the bed, so its centre
      of mass H oscillates strongly (St > St_c in Fig 4.10);
    * ``"channelling"``: fluidized with small var(H): the fluid escapes through a channel and H
      hardly moves (St < St_c).
    """
    if not (np.isfinite(E_bar) and np.isfinite(var_H)):
        raise InputError(f"cannot decide the flow state: E_bar = {E_bar}, var(H) = {var_H} "
                         "must be finite")
    if E_bar < dead_E:
        return "dead"
    return "bubbling" if var_H > bubbling_var_H else "channelling"


# ---------------------------------------------------------------------------------------------
# One trajectory: everything above


def _moving_components(motion: str) -> list[int]:
    """Velocity components that move: x, z in the quasi-2D cell (y is frozen), all in 3D."""
    return [0, 2] if motion == "quasi2d" else [0, 1, 2]


def summarize(path: Any, *, t0: float | None = None, dead_E: float = DEAD_E,
              bubbling_var_H: float = BUBBLING_VAR_H) -> dict[str, Any]:
    """All the chapter-4 observables of one trajectory file, as a JSON-ready dict.

    Reads ``/time``, ``/E``, ``/H``, ``/positions``, ``/U`` and ``/fixed`` through
    :func:`fluidbed_mpi.io.open_trajectory`. Steps:

    1. t0 = :func:`steady_state_start` (or the given ``t0``). If E has no first peak and its mean
       over the second half of the run is below ``dead_E``, the bed is dead and t0 is the middle
       of the run; a bed whose mean E after t0 is below ``dead_E`` is dead too. In a dead bed the
       dynamic quantities (T_bub, U_bub, D_p, mu_e, the velocity distribution) are not
       estimated: its velocities are creep and solver noise.
    2. T_bub (:func:`bubble_period`); the averages E_bar (4.5), H_bar (4.7) and var(H) take blocks
       of one T_bub for their errors (8 blocks without a period).
    3. U_bub (:func:`bubble_rise_velocity`, blocks of T_bub), D_p (:func:`self_diffusion`, over
       the moving components, segments of max(T_steady/4, 3 T_bub) where 1.5 segments fit the
       steady state), mu_e (:func:`effective_viscosity`), C4/C2^2 and P(U_x/sigma) of the
       horizontal velocity over all mobile spheres and steady frames.
    4. H_rest: the mean height of the settled bed at rest, H of frame 0 when the scene's
       ``particles.init`` is ``"settled"`` (frame 0 is the bed settled by the model at u_inf = 0,
       before the inflow starts); otherwise not available, and no expansion is given.
    5. flow_state from E_bar and var(H).

    Each estimate is ``{"value", "stderr", "n", ...}`` (:meth:`Estimate.as_dict`); a quantity the
    data cannot give is ``None``, with the reason under ``"not_estimated"`` (e.g. a period needs
    three upward crossings of mean E). Caveats that leave a number usable but biased go to
    ``"warnings"``. Raises InputError for a file that cannot be analysed at all: fewer than 5
    frames, no mobile spheres, NaN in E, H, positions or U (naming the frame), or no steady state.
    """
    from ..io import open_trajectory

    with open_trajectory(path) as tr:
        scene = tr.scene
        # the frames complete now (a running job may add more while we read)
        frames = slice(0, tr.n_frames)
        t = tr.read("time", frames)
        if t.size < 5:
            raise InputError(f"cannot analyse {str(path)!r}: {t.size} frames, at least 5 needed")
        E, H = tr.read("E", frames), tr.read("H", frames)
        mobile = ~tr.fixed
        if not mobile.any():
            raise InputError(f"cannot analyse {str(path)!r}: no mobile spheres")
        # heights above the fixed layer, wrapped into [0, Lz) as the simulation measures H
        z_ref = scene.fixed_layer.z if scene.n_fixed else 0.0
        P = tr.read("positions", frames)
        z = np.mod(P[:, mobile, 2] - z_ref, scene.box.size[2])
        U = tr.read("U", frames)
    for name, arr in (("E", E), ("H", H), ("positions", z), ("U", U)):
        _finite(arr, "", name, t, lead=f"cannot analyse {str(path)!r}")

    out: dict[str, Any] = {
        "file": str(path), "frames": int(t.size), "t_first": float(t[0]), "t_last": float(t[-1]),
        "frame_interval": float(np.median(np.diff(t))),
        "physics.stokes": float(scene.physics.stokes), "physics.u_inf": float(scene.physics.u_inf),
        "physics.motion": scene.physics.motion, "seed": int(scene.particles.seed),
        "n_mobile": int(mobile.sum()), "box": [float(v) for v in scene.box.size],
        "units": {"length": "a", "velocity": "U0", "time": "a/U0", "E": "U0^2", "H": "a",
                  "var_H": "a^2", "D_p": "a U0", "mu_e": "1/a",
                  "D_p_thesis": "U0^2", "mu_e_thesis": "1/a"},
        "not_estimated": {}, "warnings": [],
    }
    skipped: dict[str, str] = out["not_estimated"]

    def attempt(key: str, fn: Any) -> Any:
        try:
            return fn()
        except InputError as exc:
            out[key] = None
            skipped[key] = str(exc)
            return None

    dead, rule = False, "given"
    if t0 is None:
        try:
            t0, rule = steady_state_start(t, E), "first minimum of E after its first peak"
        except InputError:
            half = t >= t[0] + 0.5 * (t[-1] - t[0])
            if float(E[half].mean()) >= dead_E:
                raise
            dead, t0 = True, float(t[half][0])
            rule = "middle of the run (dead bed: E has no first peak)"
    if not t[0] <= t0 < t[-1]:
        raise InputError(f"cannot analyse {str(path)!r}: t0 = {t0:.6g} a/U0 is outside the run "
                         f"(t = {t[0]:.6g} .. {t[-1]:.6g})")
    dead = dead or float(E[t >= t0].mean()) < dead_E
    out["t0"] = float(t0)
    out["t0_rule"] = rule
    out["steady_time"] = float(t[-1] - t0)
    Lz = float(scene.box.size[2])
    top = (z[t >= t0] > Lz - TOP_MARGIN).mean(axis=1) >= TOP_SPHERES
    if top.mean() > TOP_FRAMES:
        out["warnings"].append(
            f"the bed reaches the top of the box in {100 * top.mean():.0f} % of the steady frames "
            f"(>= {100 * TOP_SPHERES:g} % of the mobile spheres within {TOP_MARGIN:g} a of the "
            f"periodic image of the fixed layer at z = Lz = {Lz:g} a above it): its expansion, "
            "H_bar and E_bar are confined by the box; a taller box (box.size) is needed")

    T_bub = None if dead else attempt("T_bub", lambda: bubble_period(t, E, t0))
    if dead:
        for key in ("T_bub", "U_bub", "D_p", "mu_e", "D_p_thesis", "mu_e_thesis"):
            out[key] = None
            skipped[key] = (f"dead bed: the mean E after t0 = {t0:.6g} a/U0 is below "
                            f"{dead_E:g} U0^2 (no fluidization)")
    elif T_bub is not None:
        out["T_bub"] = T_bub.as_dict()
        if not T_bub.info.get("spectral_agrees", True):
            out["warnings"].append(
                f"T_bub: the crossing period {T_bub.value:.4g} and the spectral peak "
                f"{T_bub.info['spectral_period']:.4g} a/U0 disagree")
    blocks = {"block_time": T_bub.value} if T_bub is not None else {"n_blocks": 8}
    E_bar = attempt("E_bar", lambda: time_average(t, E, t0, name="E_bar", **blocks))
    H_bar = attempt("H_bar", lambda: time_average(t, H, t0, name="H_bar", **blocks))
    var_H = attempt("var_H", lambda: time_variance(t, H, t0, name="var(H)", **blocks))
    for key, est in (("E_bar", E_bar), ("H_bar", H_bar), ("var_H", var_H)):
        if est is not None:
            out[key] = est.as_dict()

    if scene.particles.init == "settled" and t[0] == 0.0:
        out["H_rest"] = float(H[0])
        out["H_rest_source"] = "H of frame 0: the bed settled by the model at u_inf = 0"
        if H_bar is not None:
            out["expansion"] = Estimate(H_bar.value / H[0], H_bar.stderr / H[0], H_bar.n).as_dict()
    else:
        out["H_rest"] = out["expansion"] = None
        skipped["H_rest"] = skipped["expansion"] = (
            f"particles.init = {scene.particles.init!r} (or the file starts at t = {t[0]:g}): "
            "frame 0 is not the settled bed at rest")

    steady = t >= t0
    moving = not dead and bool(np.any(U[steady]))
    if not dead and not moving:
        for key in ("D_p", "mu_e", "D_p_thesis", "mu_e_thesis", "C4_C2sq",
                    "velocity_histogram"):
            out[key] = None
            skipped[key] = "U is zero in every steady-state frame: the file holds no velocities"
    if not dead and T_bub is not None:
        U_bub = attempt("U_bub", lambda: bubble_rise_velocity(
            t, z, scene.box.size, t0, block_time=T_bub.value))
        if U_bub is not None:
            out["U_bub"] = U_bub.as_dict()
    elif not dead:
        out["U_bub"] = None
        skipped["U_bub"] = "needs the bubble period (blocks of one period): " + skipped["T_bub"]
    if moving:
        T_steady = float(t[-1] - t0)
        seg = T_steady / 4.0
        if T_bub is not None:
            if 1.5 * 3.0 * T_bub.value <= T_steady:
                seg = max(seg, 3.0 * T_bub.value)
            else:
                out["warnings"].append(
                    f"D_p: segments of {seg:.4g} a/U0 are shorter than 3 bubble periods "
                    f"({3 * T_bub.value:.4g}): they cut off the slow part of the velocity "
                    "correlation and D_p comes out low (docs/analysis.md); run longer (>= 4.5 "
                    "T_bub of steady state)")
        else:
            out["warnings"].append(
                f"D_p: segments of {seg:.4g} a/U0 without a bubble period to compare: the "
                "zero-frequency limit is not checked against the bubbling time scale")
        D_p = attempt("D_p", lambda: self_diffusion(
            t, U, t0, _moving_components(scene.physics.motion), segment_time=seg))
        if D_p is not None:
            out["D_p"] = D_p.as_dict()
            if D_p.info["aliasing_error_estimate"] > 0.02:
                out["warnings"].append(
                    f"D_p: frames every {D_p.info['frame_interval']:.3g} a/U0 against a velocity "
                    f"correlation time of {D_p.info['correlation_time']:.3g}: aliasing error "
                    f"~{100 * D_p.info['aliasing_error_estimate']:.0f} %; write frames more often")
            mu = attempt("mu_e", lambda: effective_viscosity(scene.physics.u_inf, D_p))
            if mu is not None:
                out["mu_e"] = mu.as_dict()
        else:
            out["mu_e"] = None
            skipped["mu_e"] = "needs D_p: " + skipped["D_p"]
        # the thesis's own reading of D_p and the mu_e of its Figs 4.25-4.27 (the numbers to
        # compare with the thesis's, ~1/130 of (4.11)'s D_p)
        D_t = attempt("D_p_thesis", lambda: thesis_diffusion_reading(
            t, U, t0, _moving_components(scene.physics.motion)))
        if D_t is not None:
            out["D_p_thesis"] = D_t.as_dict()
            mu_t = attempt("mu_e_thesis",
                           lambda: effective_viscosity(scene.physics.u_inf, D_t))
            if mu_t is not None:
                out["mu_e_thesis"] = mu_t.as_dict()
        else:
            out["mu_e_thesis"] = None
            skipped["mu_e_thesis"] = "needs the thesis's D_p reading: " + skipped["D_p_thesis"]
        ux = U[steady, :, 0]
        c4 = attempt("C4_C2sq", lambda: non_gaussianity(ux))
        if c4 is not None:
            out["C4_C2sq"] = c4.as_dict()
        hist = attempt("velocity_histogram", lambda: velocity_histogram(ux))
        if hist is not None:
            out["velocity_histogram"] = hist
    elif dead:
        for key in ("C4_C2sq", "velocity_histogram"):
            out[key] = None
            skipped[key] = "dead bed: the velocities are creep and solver noise"

    # voids (analysis.voids): every sphere, the fixed layer one radius above the grid's floor;
    # the last VOID_FRAMES contiguous steady frames (bubbles are followed frame to frame)
    from .voids import bubble_statistics, column_uniformity
    sel = np.flatnonzero(steady)[-VOID_FRAMES:]
    Pv = P[sel].copy()
    Pv[..., 2] = np.mod(Pv[..., 2] - z_ref + 1.0, scene.box.size[2])
    vs = attempt("voids", lambda: bubble_statistics(t[sel], Pv, scene.box.size))
    if vs is not None:
        out["voids"] = vs
    # the bed across its cross-section (channels join the freeboard: no bubbles, but a lasting
    # loose column); the map itself is left out of the summary (nx ny numbers)
    cu = attempt("columns", lambda: column_uniformity(Pv, scene.box.size))
    if cu is not None:
        cu.pop("columns")
        out["columns"] = cu

    if E_bar is not None and var_H is not None:
        out["flow_state"] = flow_state(E_bar.value, var_H.value, dead_E=dead_E,
                                       bubbling_var_H=bubbling_var_H)
    else:
        out["flow_state"] = None
        skipped["flow_state"] = "needs E_bar and var(H)"
    return out


def flatten_summary(summary: Mapping[str, Any]) -> dict[str, Any]:
    """One CSV row of a summary: ``key`` and ``key_err`` (and ``key_n``) for every estimate.

    Scalars are kept, estimates become value / stderr / n columns, the histogram, lists and the
    reasons are dropped (``None`` where not estimated).
    """
    row: dict[str, Any] = {}
    for key, v in summary.items():
        if key in ("velocity_histogram", "not_estimated", "warnings", "units", "box"):
            continue
        if key == "voids" and isinstance(v, Mapping):
            # the bubbles as voids (analysis.voids): how often, how many, how big, how fast
            row["void_fraction_of_frames"] = v["fraction_with_bubbles"]
            row["void_mean_count"] = v["mean_count"]
            row["void_radius"] = v["radius_mean"]
            rv = v.get("rise_velocity")
            row["void_rise_velocity"], row["void_rise_velocity_err"], row["void_rise_velocity_n"] = (
                (rv["value"], rv["stderr"], rv["n"]) if rv else (None, None, None))
            continue
        if key == "columns" and isinstance(v, Mapping):
            # lateral uniformity (analysis.voids.column_uniformity)
            for k in ("min_over_mean", "std_over_mean", "frame_std_over_mean"):
                row[f"column_{k}"] = v[k]
            continue
        if isinstance(v, Mapping) and "value" in v:
            row[key], row[key + "_err"], row[key + "_n"] = v["value"], v["stderr"], v["n"]
        elif v is None and key in summary.get("not_estimated", {}):
            row[key], row[key + "_err"], row[key + "_n"] = None, None, None
        elif not isinstance(v, (Mapping, list)):
            row[key] = v
    return row


#: The rows of :func:`format_summary`: key, label, units, the thesis's definition.
_TABLE = (
    ("E_bar", "mean kinetic energy E_bar", "U0^2", "(4.1), (4.5)"),
    ("H_bar", "mean height H_bar", "a", "(4.2), (4.7)"),
    ("var_H", "var(H)", "a^2", "Fig 4.10"),
    ("expansion", "expansion H_bar / H_rest", "-", "Fig 4.20-4.21"),
    ("T_bub", "bubble period T_bub", "a/U0", "4.2.3, (4.3)"),
    ("U_bub", "bubble rise velocity U_bub", "U0", "4.2.4, (4.4)"),
    ("D_p", "self-diffusion D_p", "a U0", "(4.9)-(4.11)"),
    ("mu_e", "effective viscosity mu_e", "1/a", "(4.13)"),
    ("D_p_thesis", "D_p, the thesis's reading", "U0^2", "128 a/U0 segments"),
    ("mu_e_thesis", "mu_e from it (cf. thesis)", "1/a", "Fig 4.25, (4.14)"),
    ("C4_C2sq", "non-Gaussianity C4/C2^2 of U_x", "-", "(4.15)"),
)


def format_summary(summary: Mapping[str, Any]) -> str:
    """A summary (:func:`summarize`) as a human-readable table with the reasons and warnings."""
    s = summary
    lines = [
        f"file:        {s['file']}",
        f"run:         St = {s['physics.stokes']:g}, u_inf = {s['physics.u_inf']:g} U0, "
        f"{s['n_mobile']} mobile spheres, box {' x '.join(f'{v:g}' for v in s['box'])} a, "
        f"{s['physics.motion']}, seed {s['seed']}",
        f"frames:      {s['frames']}, t = {s['t_first']:.6g} .. {s['t_last']:.6g} a/U0, "
        f"every {s['frame_interval']:.3g} a/U0",
        f"steady:      from t0 = {s['t0']:.6g} a/U0 ({s['t0_rule']}), "
        f"{s['steady_time']:.6g} a/U0 long",
        f"flow state:  {s['flow_state'] or 'not decided'}",
    ]
    if s.get("H_rest") is not None:
        lines.append(f"H_rest:      {s['H_rest']:.5g} a ({s['H_rest_source']})")
    lines.append("")
    lines.append(f"{'quantity':<33}{'value':>12}{'stderr':>11}{'n':>5}  {'units':<6} thesis")
    for key, label, units, ref in _TABLE:
        v = s.get(key)
        if isinstance(v, Mapping):
            lines.append(f"{label:<33}{v['value']:>12.5g}{v['stderr']:>11.2g}{v['n']:>5d}  "
                         f"{units:<6} {ref}")
        else:
            lines.append(f"{label:<33}{'-':>12}{'':>11}{'':>5}  {units:<6} {ref}")
    v = s.get("voids")
    if v:
        rv = v.get("rise_velocity")
        lines.append(f"voids:       bubbles in {100 * v['fraction_with_bubbles']:.3g} % of "
                     f"{v['frames']} frames, {v['mean_count']:.3g} per frame"
                     + (f", mean radius {v['radius_mean']:.3g} a" if v["radius_mean"] else "")
                     + f"; {v['tracks']} tracks, rise velocity "
                     + (f"{rv['value']:.4g} +- {rv['stderr']:.2g} U0" if rv else "-"))
    c = s.get("columns")
    if c:
        lines.append(f"columns:     time-averaged volume fraction of the bed's columns (z "
                     f"{c['z_range'][0]:.3g}-{c['z_range'][1]:.3g} a, {c['frames']} frames): "
                     f"min/mean {c['min_over_mean']:.3g}, std/mean {c['std_over_mean']:.3g} "
                     f"(one frame's: {c['frame_std_over_mean']:.3g})")
    h = s.get("velocity_histogram")
    if h:
        lines.append(f"P(U_x/sigma): sigma = {h['sigma']:.4g} U0, {len(h['density'])} bins over "
                     f"+-{h['edges'][-1]:g} sigma ({100 * h['outside']:.2g} % outside); --json "
                     "for the values")
    if s["not_estimated"]:
        lines.append("")
        lines.append("not estimated:")
        lines.extend(f"  {k}: {why}" for k, why in s["not_estimated"].items())
    if s["warnings"]:
        lines.append("")
        lines.append("warnings:")
        lines.extend(f"  {w}" for w in s["warnings"])
    return "\n".join(lines)
