#!/usr/bin/env python3
"""The thesis's chapter-4 analysis over a set of runs: summaries, fits, figures (a thin driver).

Input: trajectory files (each summarised by ``fluidbed_mpi.analysis.summarize``) or a summary
table already made (``--table summary.csv``, e.g. a campaign's). Output in ``--out``:

* ``summary.csv``     one row per run (``flatten_summary``: ``physics.stokes``, ``physics.u_inf``,
                      ``seed``, and ``key``, ``key_err``, ``key_n`` per estimate)
* ``summaries.json``  the full summaries (with the reasons for what was not estimated, the
                      warnings and the velocity histograms)
* ``fits.json``       the fits (4.3), (4.4), (4.6), (4.8), (4.14) with parameter errors, beside
                      the thesis's values
* ``*.png``           the figures in the thesis's layout (``plot_thesis_figures``; from
                      trajectory files also the velocity histograms, Figs 4.28-4.29)

Run:  .venv/bin/python drivers/chapter4.py runs/*.h5 --out out/chapter4
      .venv/bin/python drivers/chapter4.py --table campaign/summary.csv --out out/chapter4
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

from fluidbed_mpi.analysis.observables import flatten_summary, summarize
from fluidbed_mpi.analysis.fits import (THESIS, plot_thesis_figures, plot_velocity_histograms,
                                        read_summary_table)
from fluidbed_mpi.errors import InputError


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    p.add_argument("files", nargs="*", metavar="FILE", help="trajectory files")
    p.add_argument("--table", metavar="CSV", help="a summary table instead of trajectory files")
    p.add_argument("--out", metavar="DIR", default="out/chapter4", help="output folder")
    p.add_argument("--St-line-u", type=float, default=0.3, help="u_inf of the St line (0.3)")
    p.add_argument("--u-line-St", type=float, default=10.0, help="St of the u_inf line (10)")
    args = p.parse_args(argv)
    if bool(args.files) == bool(args.table):
        p.error("give trajectory files or --table, not both or neither")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.files:
        summaries = []
        for f in args.files:
            try:
                summaries.append(summarize(f))
            except InputError as exc:     # one unusable run does not stop the others
                print(f"chapter4: skipped {f}: {exc}", file=sys.stderr)
        (out / "summaries.json").write_text(json.dumps(summaries, indent=1))
        rows = [flatten_summary(s) for s in summaries]
        keys = list(dict.fromkeys(k for r in rows for k in r))
        with open(out / "summary.csv", "w", newline="", encoding="utf-8") as fh:
            w = csv.DictWriter(fh, keys)
            w.writeheader()
            w.writerows(rows)
        table = read_summary_table(out / "summary.csv")
        plot_velocity_histograms(summaries, out, St_line_u=args.St_line_u,
                                 u_line_St=args.u_line_St)
    else:
        table = read_summary_table(args.table)
    res = plot_thesis_figures(table, out, St_line_u=args.St_line_u, u_line_St=args.u_line_St)
    (out / "fits.json").write_text(json.dumps({"ours": res["fits"], "thesis": THESIS}, indent=1))
    for eq, fit in res["fits"].items():
        print(f"({eq}) " + (fit["not_fitted"] if "not_fitted" in fit else ", ".join(
            f"{k} = {v['value']:.4g} +- {v['stderr']:.2g}" for k, v in fit.items()
            if isinstance(v, dict))) + "   thesis: " + ", ".join(
            f"{k} = {v[0]:g}" + ("" if v[1] is None else f" +- {v[1]:g}")
            for k, v in THESIS[eq].items()))
    print(f"{len(table)} runs; {len(res['files'])} figures in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
