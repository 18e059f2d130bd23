#!/usr/bin/env python3
"""Replicas of a campaign's points (other seeds): their scatter against the runs' own error bars,
and the fit (4.3) T_bub = A_T St + B_T over every run of the St line (a thin driver).

Input: summary tables (``drivers/chapter4.py``'s ``summary.csv``; several tables are joined,
e.g. the seed-1 runs of one campaign and the seeds 2-3 of another).  Output (stdout, or
``--out FILE.md``): per point of the St line at ``--u`` and per estimate, the runs (value +- block
error, one per seed), their mean, the sample standard deviation, the error of the mean from the
replicas (sd / sqrt(n)), the rms of the runs' error bars and the ratio sd / rms
(`fluidbed_mpi.analysis.fits.replica_statistics`); then (4.3) fitted to one run per point
(seed 1) and to every run (each replica a point of the weighted fit; the errors scaled by
sqrt(chi2/dof) where > 1), beside the thesis's A_T, B_T.

Run:  .venv/bin/python drivers/replicas.py docs/results/chapter4/summary.csv \
          docs/results/chapter4_seeds/summary.csv --out docs/results/chapter4_seeds/replicas.md
Units: time in a/U0, lengths in a, velocities in U0.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from fluidbed_mpi.analysis.fits import (THESIS, fit_bubble_period, read_summary_table,
                                        replica_statistics)

KEYS = ("T_bub", "H_bar", "E_bar", "var_H", "U_bub", "D_p", "mu_e", "C4_C2sq")


def _fmt(v: float, digits: int = 3) -> str:
    return "-" if v is None or not np.isfinite(v) else f"{v:.{digits}g}"


def replicas_markdown(rows: list[dict], u: float, keys=KEYS, *, line: str = "St",
                      St: float = 10.0) -> str:
    """The replica table of one line of runs: the St line at u_inf = ``u`` (``line="St"``, then
    (4.3) fitted below it) or the u_inf line at St = ``St`` (``line="u"``; its laws are fitted
    over the joined table by drivers/chapter4.py)."""
    if line == "St":
        fixed, value, var, label = "physics.u_inf", u, "physics.stokes", "St"
        title = f"## Replicas of the St line at u_inf = {u:g}\n"
    else:
        fixed, value, var, label = "physics.stokes", St, "physics.u_inf", "u_inf"
        title = f"## Replicas of the u_inf line at St = {St:g}\n"
    sel = [r for r in rows if r.get(fixed) is not None and abs(float(r[fixed]) - value) < 1e-9]
    out = [title,
           f"| estimate | {label} | runs (seed: value +- block error) | n | mean | sd | sd/sqrt(n) | "
           "rms error bar | sd / rms |", "|---|---|---|---|---|---|---|---|---|"]
    for key in keys:
        stats = sorted(replica_statistics(sel, key), key=lambda s: s[var])
        for s in stats:
            x = s[var]
            runs = sorted((r for r in sel if abs(float(r[var]) - x) < 1e-9
                           and r.get(key) is not None),
                          key=lambda r: float(r.get("seed") or 0))
            cells = ", ".join(f"{int(float(r.get('seed') or 0))}: {_fmt(float(r[key]))} +- "
                              f"{_fmt(r.get(key + '_err'), 2)}" for r in runs)
            out.append(f"| {key} | {x:g} | {cells} | {s['n']} | {_fmt(s['mean'])} | "
                       f"{_fmt(s['sd'], 2)} | {_fmt(s['sem'], 2)} | {_fmt(s['err_rms'], 2)} | "
                       f"{_fmt(s['ratio'], 2)} |")
    if line != "St":
        return "\n".join(out) + "\n"
    st_rows = sel
    # (4.3) over one run per point and over every run
    out += ["", "## (4.3) T_bub = A_T St + B_T\n",
            "| runs | points | A_T | B_T | chi2/dof | thesis A_T | thesis B_T | B_T difference / "
            "combined error |", "|---|---|---|---|---|---|---|---|"]
    ta, tb = THESIS["4.3"]["A_T"], THESIS["4.3"]["B_T"]
    seed1 = [r for r in st_rows if float(r.get("seed") or 1) == 1]
    for label, sel in (("seed 1 (one run per St)", seed1), ("every replica", st_rows)):
        ok = [r for r in sel if r.get("T_bub") is not None and r.get("T_bub_err") is not None]
        if len(ok) < 3:
            out.append(f"| {label} | {len(ok)} | - | - | - | {ta[0]} +- {ta[1]} | "
                       f"{tb[0]} +- {tb[1]} | - |")
            continue
        fit = fit_bubble_period([float(r["physics.stokes"]) for r in ok],
                                [float(r["T_bub"]) for r in ok],
                                [float(r["T_bub_err"]) for r in ok])
        a, ea = fit["A_T"]
        b, eb = fit["B_T"]
        out.append(f"| {label} | {fit.n_points} | {a:.2f} +- {ea:.2f} | {b:.1f} +- {eb:.1f} | "
                   f"{fit.chi2:.1f}/{fit.dof} | {ta[0]} +- {ta[1]} | {tb[0]} +- {tb[1]} | "
                   f"{(b - tb[0]) / np.hypot(eb, tb[1]):+.1f} |")
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("tables", nargs="+", help="summary CSV files (joined)")
    ap.add_argument("--u", type=float, default=0.3, help="u_inf of the St line (0.3)")
    ap.add_argument("--line", choices=("St", "u"), default="St",
                    help="St: the St line at --u, with (4.3); u: the u_inf line at --St")
    ap.add_argument("--St", type=float, default=10.0, help="St of the u_inf line (10)")
    ap.add_argument("--out", help="write the markdown here (default: stdout)")
    a = ap.parse_args(argv)
    rows = [r for t in a.tables for r in read_summary_table(t)]
    text = replicas_markdown(rows, a.u, line=a.line, St=a.St)
    if a.out:
        with open(a.out, "w", encoding="utf-8") as fh:
            fh.write(text)
    sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
