#!/usr/bin/env python3
"""Why our B_T of (4.3) is ~46 a/U0 against the thesis's 30.9: the bubble-period rule, varied.

The thesis (4.2.3) takes T_bub as the mean interval between the times E(t) rises through its
steady-state mean.  Applied to the frames as they are, that rule also counts the fast, small
wiggles of E about its mean as periods.  `analysis.bubble_period` guards against them in two
ways: E is smoothed over SMOOTH_E = 2 a/U0, and a crossing counts only after E has dropped
below mean - 0.5 std (a Schmitt trigger).  Both matter only where the bubble cycle is short
and E is jagged: at small St.

This script recomputes T_bub on the same trajectories (the same t0, `steady_state_start`) with
the guards switched off one at a time, and with the frames thinned (the bare rule depends on
the sampling: every extra frame can add a crossing; the thesis does not give its cadence),
then fits (4.3) T_bub = A_T St + B_T to each variant beside the thesis's values.

    .venv/bin/python bench/period_rule.py /work/ch4seeds/sweep/points/*/run.h5 [--strides 1 2 4]

Files need /time, /E and the scene's Stokes number (``run.h5`` of `fluidbed run`/`sweep`).
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from fluidbed_mpi.analysis.fits import THESIS, fit_bubble_period
from fluidbed_mpi.analysis.observables import bubble_period, steady_state_start
from fluidbed_mpi.errors import InputError
from fluidbed_mpi.io import open_trajectory

#: (label, smooth a/U0 (None: the default SMOOTH_E), hysteresis in std of E)
RULES = (
    ("default: smoothed 2 a/U0, hysteresis 0.5 sd", None, 0.5),
    ("smoothed, no hysteresis", None, 0.0),
    ("unsmoothed, hysteresis 0.5 sd", 0.0, 0.5),
    ("unsmoothed, hysteresis 0.25 sd", 0.0, 0.25),
    ("bare (the thesis's rule as written)", 0.0, 0.0),
)


def stokes_number(tr) -> float:
    """St of the run, from the scene stored in the file's attributes."""
    attrs = tr.attrs
    if "scene_json" not in attrs:
        raise InputError(f"{tr.path}: no scene_json attribute, so no Stokes number")
    return float(json.loads(attrs["scene_json"])["physics"]["stokes"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("files", nargs="+")
    ap.add_argument("--strides", type=int, nargs="+", default=[1, 2, 4],
                    help="use every k-th frame (k = 1: all frames)")
    args = ap.parse_args(argv)
    runs = []
    for f in args.files:
        with open_trajectory(f) as tr:
            runs.append((stokes_number(tr), f, np.asarray(tr.time), np.asarray(tr.read("E"))))
    runs.sort(key=lambda r: (r[0], r[1]))
    frame_dt = float(np.median(np.diff(runs[0][2])))
    thesis_A, thesis_B = THESIS["4.3"]["A_T"], THESIS["4.3"]["B_T"]
    for stride in args.strides:
        print(f"\n## frames every {stride * frame_dt:g} a/U0\n")
        St_values = sorted({r[0] for r in runs})
        print("| rule | " + " | ".join(f"St {s:g}" for s in St_values)
              + " | (4.3) A_T | B_T | chi2/dof | B_T - thesis / combined error |")
        print("|---|" + "---|" * len(St_values) + "---|---|---|---|")
        for label, smooth, hyst in RULES:
            S, T, Terr, per = [], [], [], {}
            for st, _, t, E in runs:
                t0 = steady_state_start(t, E)
                e = bubble_period(t[::stride], E[::stride], t0, smooth=smooth, hysteresis=hyst)
                S.append(st)
                T.append(e.value)
                Terr.append(e.stderr)
                per.setdefault(st, []).append(e.value)
            fit = fit_bubble_period(S, T, Terr)
            (A, sA), (B, sB) = fit["A_T"], fit["B_T"]
            dB = (B - thesis_B[0]) / np.hypot(sB, thesis_B[1])
            cells = " | ".join(f"{np.mean(per[s]):.1f}" for s in St_values)
            print(f"| {label} | {cells} | {A:.2f} +- {sA:.2f} | {B:.1f} +- "
                  f"{sB:.1f} | {fit.chi2:.0f}/{fit.dof} | {dB:+.1f} |")
    print(f"\nthesis (4.3): A_T = {thesis_A[0]} +- {thesis_A[1]}, B_T = {thesis_B[0]} +- {thesis_B[1]}; "
          f"cells: mean T_bub (a/U0) over the {len(runs)} runs' seeds at each St")
    return 0


if __name__ == "__main__":
    sys.exit(main())
