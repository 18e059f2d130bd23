#!/usr/bin/env python3
"""Is (4.8)'s slope C_H a matter of one run per St?  The fit from single runs, every choice.

The thesis fits H_bar = C_H ln St + D_H (4.8) to one run per St (u_inf = 0.3, St >= St_c) and
gets C_H = 3.087 +- 0.055.  Our three seeds per St give 2.57 +- 0.08 (after the 256/266
rescaling of H to the thesis's definition, docs/results/thesis_chapter4.md).  If a single run's
H_bar scattered by more than its block error bar, a one-run-per-St fit could land far from the
replica mean.  This script fits (4.8) to every way of taking one run per St from a summary table
(with three seeds and four St: 3^4 = 81 fits), and prints per-seed fits and the spread of C_H
over all choices beside the thesis's value.

    .venv/bin/python bench/height_fit_scatter.py docs/results/chapter4_all/summary.csv \
        [--u-inf 0.3] [--st-min 5] [--scale 256/266]

Input: a `drivers/chapter4.py` summary.csv (columns physics.stokes, physics.u_inf, seed, H_bar,
H_bar_err).  Units: H in a.
"""
from __future__ import annotations

import argparse
import csv
import itertools
import sys
from fractions import Fraction

import numpy as np

from fluidbed_mpi.analysis.fits import THESIS, fit_height


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("table")
    ap.add_argument("--u-inf", type=float, default=0.3)
    ap.add_argument("--st-min", type=float, default=5.0, help="fit St >= this (St_c)")
    ap.add_argument("--scale", default="256/266",
                    help="factor on H (256/266: the thesis's H counts the 10 fixed spheres at z=0)")
    args = ap.parse_args(argv)
    scale = float(Fraction(args.scale))
    runs: dict[float, list[tuple[int, float, float]]] = {}
    with open(args.table) as fh:
        for r in csv.DictReader(fh):
            try:
                St, u = float(r["physics.stokes"]), float(r["physics.u_inf"])
                H, e = float(r["H_bar"]), float(r["H_bar_err"])
            except (KeyError, ValueError):
                continue
            if abs(u - args.u_inf) > 1e-9 or St < args.st_min or not (np.isfinite(H) and e > 0):
                continue
            runs.setdefault(St, []).append((int(r.get("seed") or 1), scale * H, scale * e))
    if len(runs) < 3:
        print(f"{args.table}: {len(runs)} St values with H_bar at u_inf = {args.u_inf} and "
              f"St >= {args.st_min}; (4.8) needs at least 3", file=sys.stderr)
        return 2
    Sts = sorted(runs)
    th = THESIS["4.8"]
    print(f"(4.8) H_bar = C_H ln St + D_H at u_inf = {args.u_inf}, St = "
          f"{', '.join(f'{s:g}' for s in Sts)}, H x {args.scale}; thesis C_H = "
          f"{th['C_H'][0]} +- {th['C_H'][1]}\n")
    print("| runs | C_H | D_H | chi2/dof |\n|---|---|---|---|")
    seeds = sorted({p[0] for v in runs.values() for p in v})
    for seed in seeds:
        pts = [next((p for p in runs[s] if p[0] == seed), None) for s in Sts]
        if any(p is None for p in pts):
            continue
        f = fit_height(Sts, [p[1] for p in pts], [p[2] for p in pts])
        print(f"| seed {seed} | {f.params[0]:.3f} +- {f.stderr[0]:.3f} | {f.params[1]:.2f} +- "
              f"{f.stderr[1]:.2f} | {f.chi2:.1f}/{f.dof} |")
    allp = [p for s in Sts for p in runs[s]]
    f = fit_height([s for s in Sts for _ in runs[s]], [p[1] for p in allp], [p[2] for p in allp])
    print(f"| all {len(allp)} | {f.params[0]:.3f} +- {f.stderr[0]:.3f} | {f.params[1]:.2f} +- "
          f"{f.stderr[1]:.2f} | {f.chi2:.1f}/{f.dof} |")
    C = np.array([fit_height(Sts, [p[1] for p in c], [p[2] for p in c]).params[0]
                  for c in itertools.product(*(runs[s] for s in Sts))])
    lo = th["C_H"][0] - 2 * th["C_H"][1]
    print(f"\none run per St, all {C.size} choices: C_H mean {C.mean():.3f}, sd {C.std():.3f}, "
          f"min {C.min():.3f}, max {C.max():.3f}; choices with C_H >= {lo:.3f} (the thesis's "
          f"value - 2 sd): {int(np.sum(C >= lo))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
