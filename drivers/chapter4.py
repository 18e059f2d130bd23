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
* ``comparison.md``   the tables of docs/results/thesis_chapter4.md: every run's numbers beside
                      the thesis's laws where it gives one, and the fits beside the thesis's

* ``compare.md``      with ``--compare OTHER.csv``: this set's runs beside another set's (another
                      summary table, e.g. the quasi-2D cell's beside the 3D bed's) at the same
                      St and u_inf: flow state, E_bar, H_bar, expansion, var(H), T_bub, voids,
                      the lateral uniformity of the bed's columns (analysis.voids)

Run:  .venv/bin/python drivers/chapter4.py runs/*.h5 --out out/chapter4
      .venv/bin/python drivers/chapter4.py --table campaign/summary.csv --out out/chapter4
      .venv/bin/python drivers/chapter4.py runs/*.h5 --with-json other_run.json \
          --compare quasi2d/summary.csv --compare-label "quasi-2D" --out out/bed3d
(``--with-json``: summaries made before, ``fluidbed analyze RUN.h5 --json``, added to the
trajectories' own.)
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


def _pm(row: dict, key: str, fmt: str = ".4g") -> str:
    v, e = row.get(key), row.get(key + "_err")
    if v is None:
        return "-"
    return f"{v:{fmt}}" + ("" if e is None else f" +- {e:.2g}")


def comparison_markdown(rows: list[dict], fits: dict, St_line_u: float, u_line_St: float) -> str:
    """The runs and the fits as Markdown, ours beside the thesis's laws (4.3), (4.8), (4.14).

    The thesis's law at a run's parameters, with the error propagated from its fit parameters
    (independent errors assumed: the thesis gives no covariance)."""
    import math
    A_T, eA = THESIS["4.3"]["A_T"]
    B_T, eB = THESIS["4.3"]["B_T"]
    C_H, eC = THESIS["4.8"]["C_H"]
    D_H, eD = THESIS["4.8"]["D_H"]
    F, eF = THESIS["4.14"]["F"]
    E_f, eE = THESIS["4.14"]["E_f"]
    out = ["| St | u_inf | state | E_bar (U0^2) | H_bar (a) | thesis H_bar (4.8) | var(H) (a^2) | "
           "T_bub (a/U0) | thesis T_bub (4.3) | U_bub (U0) | D_p (a U0) | mu_e (1/a) | "
           "thesis mu_e (4.14) | C4/C2^2 | bubbles (frames, voids) |",
           "|" + "---|" * 15]
    for r in sorted(rows, key=lambda r: (r["physics.stokes"], r["physics.u_inf"])):
        St, u = float(r["physics.stokes"]), float(r["physics.u_inf"])
        on_st = abs(u - St_line_u) < 1e-9
        on_u = abs(St - u_line_St) < 1e-9
        th_T = (f"{A_T * St + B_T:.4g} +- {math.hypot(eA * St, eB):.2g}" if on_st else "")
        th_H = (f"{C_H * math.log(St) + D_H:.4g} +- {math.hypot(eC * math.log(St), eD):.2g}"
                if on_st and St > 0 else "")
        mu = F * math.exp(E_f / u)
        th_mu = (f"{mu:.4g} +- {mu * math.hypot(eF / F, eE / u):.2g}" if on_u else "")
        vf = r.get("void_fraction_of_frames")
        out.append(f"| {St:g} | {u:g} | {r.get('flow_state') or '-'} | {_pm(r, 'E_bar')} | "
                   f"{_pm(r, 'H_bar')} | {th_H} | {_pm(r, 'var_H')} | {_pm(r, 'T_bub')} | "
                   f"{th_T} | {_pm(r, 'U_bub')} | {_pm(r, 'D_p')} | {_pm(r, 'mu_e')} | {th_mu} | "
                   f"{_pm(r, 'C4_C2sq', '.3g')} | "
                   + ("-" if vf is None else f"{100 * vf:.0f} %") + " |")
    out += ["", "| fit | parameter | ours | thesis | difference / combined error |",
            "|---|---|---|---|---|"]
    for eq, fit in fits.items():
        if "not_fitted" in fit:
            out.append(f"| ({eq}) | - | not fitted: {fit['not_fitted']} | | |")
            continue
        for name, (tv, te) in THESIS[eq].items():
            p = fit.get(name)
            if p is None:
                continue
            comb = math.hypot(p["stderr"], te or 0.0)
            d = (p["value"] - tv) / comb if comb > 0 else float("nan")
            out.append(f"| ({eq}), {fit['n_points']} runs, chi2/dof {fit['chi2']:.3g}/"
                       f"{fit['dof']} | {name} | {p['value']:.4g} +- {p['stderr']:.2g} | {tv:g}"
                       + ("" if te is None else f" +- {te:g}") + f" | {d:+.1f} |")
        extra = [n for n in fit if isinstance(fit[n], dict) and n not in THESIS[eq]]
        for name in extra:
            p = fit[name]
            out.append(f"| ({eq}) | {name} | {p['value']:.4g} +- {p['stderr']:.2g} | "
                       "(not given) | |")
    return "\n".join(out) + "\n"


#: the columns of compare.md: (summary key, heading, format)
_COMPARE = (("E_bar", "E_bar (U0^2)", ".3g"), ("H_bar", "H_bar (a)", ".4g"),
            ("expansion", "H_bar / H_rest", ".3g"), ("var_H", "var(H) (a^2)", ".3g"),
            ("T_bub", "T_bub (a/U0)", ".4g"))


def compare_markdown(rows: list[dict], other: list[dict], label: str, other_label: str) -> str:
    """Markdown: every run of ``rows`` beside the runs of ``other`` at the same (St, u_inf)
    (several seeds of a point: one line each; a point missing from ``other``: "-")."""
    def key(r: dict) -> tuple[float, float]:
        return round(float(r["physics.stokes"]), 9), round(float(r["physics.u_inf"]), 9)

    def cells(r: dict | None) -> list[str]:
        if r is None:
            return ["-"] * (len(_COMPARE) + 2)
        vf = r.get("void_fraction_of_frames")
        cm, cs = r.get("column_min_over_mean"), r.get("column_std_over_mean")
        return ([r.get("flow_state") or "-"] + [_pm(r, k, f) for k, _, f in _COMPARE]
                + ["-" if vf is None else f"{100 * float(vf):.0f} %"]
                + ["-" if cm is None else f"{float(cm):.2f} / {float(cs):.3f}"])

    heads = (["state"] + [h for _, h, _ in _COMPARE]
             + ["frames with voids", "columns min/mean / std/mean"])
    out = ["| St | u_inf | " + " | ".join(f"{label}: {h}" for h in heads) + " | "
           + " | ".join(f"{other_label}: {h}" for h in heads) + " |",
           "|" + "---|" * (2 + 2 * len(heads))]
    by_key: dict[tuple[float, float], list[dict]] = {}
    for r in other:
        by_key.setdefault(key(r), []).append(r)
    for r in sorted(rows, key=key):
        St, u = key(r)
        for o in by_key.get((St, u)) or [None]:
            out.append(f"| {St:g} | {u:g} | " + " | ".join(cells(r)) + " | "
                       + " | ".join(cells(o)) + " |")
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    p.add_argument("files", nargs="*", metavar="FILE", help="trajectory files")
    p.add_argument("--table", metavar="CSV", help="a summary table instead of trajectory files")
    p.add_argument("--out", metavar="DIR", default="out/chapter4", help="output folder")
    p.add_argument("--St-line-u", type=float, default=0.3, help="u_inf of the St line (0.3)")
    p.add_argument("--u-line-St", type=float, default=10.0, help="St of the u_inf line (10)")
    p.add_argument("--with-json", nargs="+", default=[], metavar="JSON",
                   help="summaries made before (fluidbed analyze --json), added to the files'")
    p.add_argument("--compare", metavar="CSV", help="another set's summary table: compare.md")
    p.add_argument("--label", default="this set", help="this set's name in compare.md")
    p.add_argument("--compare-label", default="other", help="the other set's name in compare.md")
    args = p.parse_args(argv)
    if bool(args.files or args.with_json) == bool(args.table):
        p.error("give trajectory files (or --with-json) or --table, not both or neither")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.files or args.with_json:
        summaries = []
        for f in args.files:
            try:
                summaries.append(summarize(f))
            except InputError as exc:     # one unusable run does not stop the others
                print(f"chapter4: skipped {f}: {exc}", file=sys.stderr)
        for f in args.with_json:
            try:
                s = json.loads(Path(f).read_text())
            except (OSError, ValueError) as exc:
                raise SystemExit(f"chapter4: --with-json {f}: not a readable summary ({exc})")
            if not isinstance(s, dict) or "physics.stokes" not in s or "physics.u_inf" not in s:
                raise SystemExit(f"chapter4: --with-json {f}: not a run summary (no "
                                 "physics.stokes / physics.u_inf; made by fluidbed analyze "
                                 "--json?)")
            summaries.append(s)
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
    (out / "comparison.md").write_text(comparison_markdown(table, res["fits"], args.St_line_u,
                                                          args.u_line_St))
    if args.compare:
        (out / "compare.md").write_text(compare_markdown(table, read_summary_table(args.compare),
                                                         args.label, args.compare_label))
    print(f"{len(table)} runs; {len(res['files'])} figures and comparison.md"
          + (" and compare.md" if args.compare else "") + f" in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
