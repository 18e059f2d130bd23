#!/usr/bin/env python3
"""Why our D_p is ~140x the thesis's: the spectrum normalisations of (4.9) side by side.

The thesis's Arrhenius fit mu_e = u_inf / D_p = 13.7 exp(0.113 / u_inf) (4.14) means D_p = 0.015
a U0 at u_inf = 0.3, St = 10; our D_p there is ~2 a U0 (docs/analysis.md).  (4.9)-(4.11) define
D_p = (1/2) sum_i D_ii(0) with D_ii the two-sided power spectrum.  A discrete spectrum can be
normalised in several ways; each reading below is computed on the same steady-state velocities
(t >= t0 of `summarize`; frames every dt a/U0, n frames, the particles' mean removed):

* ``welch``    ours (`self_diffusion`): dt |sum_k w_k U_k|^2 / sum w^2, Hann segments of
               max(T/4, 3 T_bub): the zero-frequency limit of the correctly normalised spectrum;
* ``mean2``    |sum_k U_k|^2 / n^2 over the whole steady record (an FFT divided by n twice):
               = (true D(0)) / T for a record of length T = n dt;
* ``segL``     the same per segment of L = 64, 128, 256 frames (power-of-two FFT lengths),
               averaged over the segments: (true D(0)) / (L dt) for segments longer than the
               correlation time, less where they are not;
* ``nodt``     |sum_k U_k|^2 / n (an FFT without the time step): (true D(0)) / dt.

For each reading it prints D_p and mu_e per run, and, over the u_inf line (the runs at one St,
``--St``), the fit (4.14) of mu_e = F exp(E_f / u_inf) beside the thesis's F = 13.7 +- 1.9,
E_f = 0.113 +- 0.017.  A constant normalisation factor changes F only; E_f (the shape) is
independent of it, so E_f is the test of the physics and F the test of the normalisation.

    .venv/bin/python bench/dp_normalisation.py out/sweeps/ch4/points/*/run.h5 [--St 10]
"""
from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

from fluidbed_mpi.analysis.fits import fit_viscosity
from fluidbed_mpi.analysis.observables import summarize, thesis_diffusion_reading
from fluidbed_mpi.errors import InputError
from fluidbed_mpi.io import open_trajectory


#: segment lengths (frames) of the per-segment reading: power-of-two FFT lengths
SEGMENTS = (64, 128, 256)


def readings(t: np.ndarray, U: np.ndarray, comps: list[int]) -> dict[str, tuple[float, float]]:
    """D_p (a U0) +- stderr by the three alternative normalisations; U (n, M, 3) steady frames."""
    dt = float(np.median(np.diff(t)))
    U_all = U
    U = U[:, :, comps] - U[:, :, comps].mean(axis=(0, 1))
    n = U.shape[0]
    out = {}
    s = U.sum(axis=0)                                   # (M, d) sum over frames
    per_particle = 0.5 * (s ** 2).sum(axis=1)           # (1/2) sum_i |sum_k U_k|^2
    # errors: spread over the particles / sqrt(M) (they are correlated: a lower bound)
    for name, scale in (("mean2", 1.0 / n ** 2), ("nodt", 1.0 / n)):
        v = per_particle * scale
        out[name] = (float(v.mean()), float(v.std(ddof=1) / math.sqrt(v.size)))
    for L in SEGMENTS:
        if n >= 2 * L:
            # the library's reading (`thesis_diffusion_reading`: segment means, squared)
            est = thesis_diffusion_reading(t, U_all, components=comps, segment_time=L * dt)
            out[f"seg{L}"] = (est.value, est.stderr)
    out["dt"] = (dt, 0.0)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="+")
    ap.add_argument("--St", type=float, default=10.0, help="St of the u_inf line (10)")
    ap.add_argument("--json-out", default=None)
    args = ap.parse_args(argv)
    rows = []
    for f in args.files:
        try:
            s = summarize(f)
        except InputError as exc:
            print(f"skipped {f}: {exc}", file=sys.stderr)
            continue
        if s.get("D_p") is None:
            continue
        with open_trajectory(f) as tr:
            t = tr.read("time", slice(0, tr.n_frames))
            U = tr.read("U", slice(0, tr.n_frames))
            if U.shape[1] == tr.fixed.size:               # all spheres stored: keep the mobile
                U = U[:, ~tr.fixed]
        m = t >= s["t0"]
        comps = [0, 2] if s["physics.motion"] == "quasi2d" else [0, 1, 2]
        r = readings(t[m], U[m], comps)
        r["welch"] = (s["D_p"]["value"], s["D_p"]["stderr"])
        rows.append({"St": s["physics.stokes"], "u_inf": s["physics.u_inf"],
                     "T_steady": s["steady_time"], **{k: list(v) for k, v in r.items()}})
    rows.sort(key=lambda r: (r["St"], r["u_inf"]))
    names = ["welch", "mean2"] + [f"seg{L}" for L in SEGMENTS] + ["nodt"]
    print("| St | u_inf | steady T (a/U0) | " + " | ".join(f"D_p {n}" for n in names) +
          " | thesis D_p = u/(13.7 e^(0.113/u)) |")
    print("|---|---|---|" + "---|" * len(names) + "---|")
    for r in rows:
        th = r["u_inf"] / (13.7 * math.exp(0.113 / r["u_inf"]))
        cells = [f"{r[n][0]:.4g} +- {r[n][1]:.2g}" if n in r else "-" for n in names]
        print(f"| {r['St']:g} | {r['u_inf']:g} | {r['T_steady']:.0f} | " + " | ".join(cells) +
              f" | {th:.4g} |")
    line = [r for r in rows if r["St"] == args.St]
    print(f"\nfit (4.14) over the u_inf line at St = {args.St:g} ({len(line)} runs), "
          "thesis F = 13.7 +- 1.9, E_f = 0.113 +- 0.017:")
    fits = {}
    for n in names:
        sel = [r for r in line if n in r and r[n][0] > 0]
        u = np.array([r["u_inf"] for r in sel])
        D = np.array([r[n][0] for r in sel])
        De = np.array([max(r[n][1], 1e-300) for r in sel])
        try:
            fr = fit_viscosity(u, u / D, u / D * De / D)
        except InputError as exc:
            print(f"  {n}: {exc}")
            continue
        fits[n] = {"F": [float(fr.params[0]), float(fr.stderr[0])],
                   "E_f": [float(fr.params[1]), float(fr.stderr[1])],
                   "chi2_dof": [fr.chi2, fr.dof]}
        print(f"  {n:7s} F = {fr.params[0]:.4g} +- {fr.stderr[0]:.2g}, E_f = {fr.params[1]:.4g} "
              f"+- {fr.stderr[1]:.2g} (chi2 {fr.chi2:.3g} / {fr.dof})")
    if args.json_out:
        with open(args.json_out, "w") as fh:
            json.dump({"rows": rows, "fits": fits}, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
