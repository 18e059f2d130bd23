#!/usr/bin/env python3
"""Is E_bar linear in u_inf (4.6)?  The fit over the fluidized runs up to a largest u_inf.

The thesis says E_bar "rises linearly in the flow velocity at the critical velocity u_c" (its
Fig. 4.15 and 4.3.1): a statement about the onset.  Over the whole u_inf line (0.1-0.5) our
E_bar curves upward (chi2/dof ~17).  This script fits (4.6) E_bar = A_E (u_inf - u_c) to the
fluidized runs with u_inf <= u_max, for several u_max, and prints A_E, u_c and chi2/dof.

    .venv/bin/python bench/energy_onset_fit.py docs/results/chapter4_all/summary.csv [--St 10]

Input: a `drivers/chapter4.py` summary.csv.  Units: E in U0^2, u in U0.
"""
from __future__ import annotations

import argparse
import csv
import sys

from fluidbed_mpi.analysis.fits import fit_energy
from fluidbed_mpi.errors import InputError


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("table")
    ap.add_argument("--St", type=float, default=10.0)
    ap.add_argument("--u-max", type=float, nargs="*", default=[0.2, 0.25, 0.3, 0.4, 0.5])
    args = ap.parse_args(argv)
    with open(args.table) as fh:
        rows = [r for r in csv.DictReader(fh)
                if abs(float(r["physics.stokes"]) - args.St) < 1e-9
                and r.get("flow_state") not in (None, "", "dead") and r.get("E_bar")]
    print(f"(4.6) E_bar = A_E (u_inf - u_c), fluidized runs at St = {args.St:g}\n")
    print("| u_inf <= | runs | A_E | u_c | chi2/dof |\n|---|---|---|---|---|")
    for umax in args.u_max:
        sel = [r for r in rows if float(r["physics.u_inf"]) <= umax + 1e-9]
        try:
            f = fit_energy([float(r["physics.u_inf"]) for r in sel],
                           [float(r["E_bar"]) for r in sel], [float(r["E_bar_err"]) for r in sel])
        except InputError as exc:
            print(f"| {umax:g} | {len(sel)} | not fitted: {exc} | | |")
            continue
        print(f"| {umax:g} | {len(sel)} | {f.params[0]:.3f} +- {f.stderr[0]:.3f} | "
              f"{f.params[1]:.4f} +- {f.stderr[1]:.4f} | {f.chi2:.1f}/{f.dof} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
