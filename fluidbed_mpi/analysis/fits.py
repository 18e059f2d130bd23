"""The thesis's fits over many runs (ch. 4): weighted least squares with parameter errors, figures.

Input: one row per run, the flattened summaries of
:func:`fluidbed_mpi.analysis.observables.summarize`
(:func:`fluidbed_mpi.analysis.observables.flatten_summary`), e.g. a campaign's ``summary.csv``
with the columns ``physics.stokes``, ``physics.u_inf``, ``seed`` and ``T_bub``, ``T_bub_err``, ...

The fits (equation numbers are the thesis's):

    (4.3)  T_bub = A_T St + B_T                      at fixed u_inf (thesis: u_inf = 0.3)
    (4.4)  U_bub = A_U (u_inf - u_c)^alpha           bubbling runs at fixed St (thesis: St = 10)
    (4.6)  E_bar = A_E (u_inf - u_c)                  fluidized runs at fixed St
    (4.8)  H_bar = C_H ln St + D_H                    bubbling runs with St >= H_FIT_MIN_ST (5,
                                                     the thesis's St_c = 5-10) at fixed u_inf
    (4.14) mu_e  = F exp(E_f / u_inf)                 at fixed St

The logarithm of (4.8) is the natural one: the thesis inverts (4.8) as St = exp((H_bar - D_H)/C_H)
(its eq. 5.1), and with its C_H = 3.087, D_H = 16.51 the natural log gives H_bar(St = 10) = 23.6 a,
where the thesis cell measured here sits (H_bar ~ 24-25 a at St = 10, u_inf = 0.3), against
19.6 a with log10.

Weighted least squares: minimise chi^2 = sum ((y - f(x; p)) / sigma_y)^2 with sigma_y the runs'
standard errors. Parameter errors: the square roots of the diagonal of the covariance
(J^T W J)^-1, multiplied by the scale factor S = max(1, sqrt(chi^2 / dof)) (Particle Data Group
practice: when the scatter exceeds the error bars, the error bars are taken as too small by S).
The thesis does not say how its +- were obtained; both the scaled and unscaled errors are kept.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from scipy import optimize

from ..errors import InputError

__all__ = ["FitResult", "weighted_least_squares", "fit_bubble_period", "fit_rise_velocity",
           "fit_energy", "fit_height", "fit_viscosity", "THESIS", "read_summary_table",
           "replica_statistics",
           "plot_thesis_figures", "plot_velocity_histograms"]

#: The thesis's fitted values (value, stderr; None where it gives none), ch. 4 (N = 266, box
#: 34 x 2 x 100).
#: (4.8) is fitted to the bubbling runs with St >= this: the thesis's St_c = 5-10 (its Fig 4.22
#: fits above St_c); our St line has channelling at St = 3 and bubbling from St = 10 (docs/results/
#: thesis_chapter4.md)
H_FIT_MIN_ST = 5.0

THESIS: dict[str, dict[str, tuple[float, float | None]]] = {
    "4.3": {"A_T": (5.33, 0.15), "B_T": (30.9, 4.4)},              # u_inf = 0.3, Fig 4.13
    "4.4": {"alpha": (0.441, 0.040)},                               # St = 10, Fig 4.14
    "4.6": {"u_c": (0.1, None)},                                    # "~0.1", any St, Fig 4.18
    "4.8": {"C_H": (3.087, 0.055), "D_H": (16.51, 0.14)},           # u_inf = 0.3, Fig 4.22
    "4.14": {"F": (13.7, 1.9), "E_f": (0.113, 0.017)},              # St = 10, Fig 4.25
}
#: the same law fitted to mu_e from the thesis's D_p reading (`observables.
#: thesis_diffusion_reading`, 128 a/U0 segments): the one to set beside the thesis's F
THESIS["4.14t"] = THESIS["4.14"]


@dataclasses.dataclass(frozen=True)
class FitResult:
    """A weighted least-squares fit: parameters, their standard errors, and its quality.

    ``stderr`` is scaled by ``scale`` = max(1, sqrt(chi2 / dof)); ``stderr_unscaled`` is from the
    error bars alone. ``cov`` is the scaled covariance (len(params) x len(params)).
    """

    equation: str
    names: tuple[str, ...]
    params: np.ndarray
    stderr: np.ndarray
    stderr_unscaled: np.ndarray
    cov: np.ndarray
    chi2: float
    dof: int
    n_points: int

    @property
    def scale(self) -> float:
        return max(1.0, math.sqrt(self.chi2 / self.dof)) if self.dof > 0 else 1.0

    def __getitem__(self, name: str) -> tuple[float, float]:
        i = self.names.index(name)
        return float(self.params[i]), float(self.stderr[i])

    def as_dict(self) -> dict[str, Any]:
        return {"equation": self.equation, "n_points": self.n_points, "chi2": self.chi2,
                "dof": self.dof, "scale": self.scale,
                **{n: {"value": float(v), "stderr": float(e), "stderr_unscaled": float(u)}
                   for n, v, e, u in zip(self.names, self.params, self.stderr,
                                         self.stderr_unscaled)}}

    def __str__(self) -> str:
        parts = ", ".join(f"{n} = {v:.4g} +- {e:.2g}" for n, v, e in
                          zip(self.names, self.params, self.stderr))
        return f"({self.equation}) {parts}  (chi2/dof = {self.chi2:.3g}/{self.dof})"


def _points(x: Any, y: Any, yerr: Any, what: str, min_points: int) -> tuple[np.ndarray, ...]:
    x, y, e = (np.asarray(v, dtype=float).ravel() for v in (x, y, yerr))
    if not (x.shape == y.shape == e.shape):
        raise InputError(f"fit ({what}): x, y and their errors have {x.size}, {y.size}, {e.size} "
                         "values; they must match")
    keep = np.isfinite(x) & np.isfinite(y) & np.isfinite(e)
    x, y, e = x[keep], y[keep], e[keep]
    if np.any(e <= 0):
        raise InputError(f"fit ({what}): every error bar must be > 0 (a zero error would give one "
                         "point infinite weight)")
    if x.size < min_points:
        raise InputError(f"fit ({what}): {x.size} usable points (finite value and error), at "
                         f"least {min_points} needed")
    distinct = np.unique(x).size
    if distinct < min_points - 1:
        raise InputError(f"fit ({what}): the points have {distinct} distinct abscissa value(s); "
                         f"at least {min_points - 1} are needed to determine the parameters")
    return x, y, e


def weighted_least_squares(f: Callable[..., np.ndarray], x: Any, y: Any, yerr: Any,
                           p0: Sequence[float], names: Sequence[str], equation: str,
                           bounds: tuple[Any, Any] = (-np.inf, np.inf)) -> FitResult:
    """Fit y = f(x, *p) minimising sum ((y - f) / yerr)^2 (scipy.optimize.curve_fit).

    ``absolute_sigma=True``: the covariance is (J^T W J)^-1 from the error bars themselves; the
    reported errors are then scaled by max(1, sqrt(chi2/dof)) (see the module docstring).
    """
    x, y, e = _points(x, y, yerr, equation, len(p0) + 1)
    p, cov = optimize.curve_fit(f, x, y, p0=p0, sigma=e, absolute_sigma=True, bounds=bounds,
                                maxfev=20000)
    if not np.all(np.isfinite(cov)):
        raise InputError(f"fit ({equation}): the parameters are not determined by the points "
                         "(singular covariance); more points or a wider range are needed")
    chi2 = float(np.sum(((y - f(x, *p)) / e) ** 2))
    dof = x.size - len(p)
    scale = max(1.0, math.sqrt(chi2 / dof)) if dof > 0 else 1.0
    err0 = np.sqrt(np.diag(cov))
    return FitResult(equation, tuple(names), np.asarray(p, float), err0 * scale, err0,
                     cov * scale ** 2, chi2, dof, int(x.size))


def fit_bubble_period(St: Any, T_bub: Any, T_err: Any) -> FitResult:
    """(4.3) T_bub = A_T St + B_T (thesis Fig 4.13: A_T = 5.33 +- 0.15, B_T = 30.9 +- 4.4)."""
    return weighted_least_squares(lambda s, a, b: a * s + b, St, T_bub, T_err, (5.0, 30.0),
                                  ("A_T", "B_T"), "4.3")


def fit_energy(u_inf: Any, E_bar: Any, E_err: Any) -> FitResult:
    """(4.6) E_bar = A_E (u_inf - u_c), over fluidized runs (pass only those; u > u_c).

    Linear in u_inf; the parameters are (A_E, u_c) directly, so u_c's error includes its
    correlation with A_E. Thesis: u_c ~ 0.1 at every St (Fig 4.18).
    """
    u, E, e = _points(u_inf, E_bar, E_err, "4.6", 3)
    slope, icept = np.polyfit(u, E, 1, w=1.0 / e)           # the straight line, as start
    a0 = float(slope) if slope != 0 else 1.0
    return weighted_least_squares(lambda x, a, uc: a * (x - uc), u, E, e,
                                  (a0, -float(icept) / a0), ("A_E", "u_c"), "4.6")


def fit_rise_velocity(u_inf: Any, U_bub: Any, U_err: Any, u_c: float | None = None) -> FitResult:
    """(4.4) U_bub = A_U (u_inf - u_c)^alpha (thesis Fig 4.14: alpha = 0.441 +- 0.040).

    With ``u_c`` given (the thesis: the u_c of (4.6)), A_U and alpha are fitted; otherwise u_c
    too (it must stay below the smallest u_inf). Only runs with u_inf > u_c enter.
    """
    u, U, e = _points(u_inf, U_bub, U_err, "4.4", 2)
    if u_c is not None:
        m = u > u_c
        return weighted_least_squares(lambda x, a, al: a * (x - u_c) ** al, u[m], U[m], e[m],
                                      (float(np.max(U[m])), 0.5), ("A_U", "alpha"), "4.4",
                                      bounds=([0.0, 0.0], [np.inf, 5.0]))
    lo = float(np.min(u))
    return weighted_least_squares(
        lambda x, a, uc, al: a * np.clip(x - uc, 1e-12, None) ** al, u, U, e,
        (float(np.max(U)), 0.5 * lo, 0.5), ("A_U", "u_c", "alpha"), "4.4",
        bounds=([0.0, -np.inf, 0.0], [np.inf, lo - 1e-9, 5.0]))


def fit_height(St: Any, H_bar: Any, H_err: Any) -> FitResult:
    """(4.8) H_bar = C_H ln St + D_H, natural log (see the module docstring); bubbling runs.

    Thesis Fig 4.22 (u_inf = 0.3, St > St_c): C_H = 3.087 +- 0.055, D_H = 16.51 +- 0.14.
    """
    s = np.asarray(St, float)
    if np.any(s[np.isfinite(s)] <= 0):
        raise InputError("fit (4.8): every St must be > 0 (ln St)")
    return weighted_least_squares(lambda x, c, d: c * np.log(x) + d, St, H_bar, H_err,
                                  (3.0, 16.0), ("C_H", "D_H"), "4.8")


def fit_viscosity(u_inf: Any, mu_e: Any, mu_err: Any) -> FitResult:
    """(4.14) mu_e = F exp(E_f / u_inf) (thesis Fig 4.25: F = 13.7 +- 1.9, E_f = 0.113 +- 0.017).

    Nonlinear weighted fit on mu_e itself, started from the straight line ln mu_e = ln F + E_f/u.
    """
    u, mu, e = _points(u_inf, mu_e, mu_err, "4.14", 3)
    if np.any(mu <= 0) or np.any(u <= 0):
        raise InputError("fit (4.14): mu_e and u_inf must be > 0")
    w = (mu / e) ** 2                                          # weights of ln mu (sigma = e/mu)
    b, a = np.polyfit(1.0 / u, np.log(mu), 1, w=np.sqrt(w))
    return weighted_least_squares(lambda x, F, Ef: F * np.exp(Ef / x), u, mu, e,
                                  (math.exp(a), b), ("F", "E_f"), "4.14")


# ---------------------------------------------------------------------------------------------
# The table of runs and the figures


def read_summary_table(path: str | Path) -> list[dict[str, Any]]:
    """Rows of a summary CSV (``flatten_summary`` columns); numbers parsed, empty cells None."""
    rows = []
    with open(path, newline="", encoding="utf-8") as fh:
        for raw in csv.DictReader(fh):
            row: dict[str, Any] = {}
            for k, v in raw.items():
                if v is None or v == "" or v == "None":
                    row[k] = None
                    continue
                try:
                    row[k] = float(v)
                except ValueError:
                    row[k] = v
            rows.append(row)
    for need in ("physics.stokes", "physics.u_inf"):
        if rows and need not in rows[0]:
            raise InputError(f"summary table {str(path)!r}: column {need!r} is missing")
    return rows


def replica_statistics(rows: Sequence[Mapping[str, Any]], key: str,
                       by: Sequence[str] = ("physics.stokes", "physics.u_inf")) -> list[dict]:
    """Replicas (runs of one point with other seeds) of ``key`` against its error bars.

    ``rows``: summary-table rows (`read_summary_table`) with ``key`` and ``key_err`` (the run's
    block-averaging standard error); grouped by the columns ``by``.  Per group with a value:
    ``n`` runs, ``mean``, ``sd`` (the sample standard deviation of the runs, n - 1), ``sem``
    (sd / sqrt(n): the error of the mean from the replicas alone), ``err_rms`` (the rms of the
    runs' own error bars) and ``ratio`` = sd / err_rms: ~1 when one run's error bar describes its
    scatter, > 1 when a single run's error bar is too small (with 3 replicas, sd itself is
    uncertain by ~50 %, so a ratio of 2 is not distinct from 1).  NaN where undefined (n < 2).
    Groups are in the order of first appearance.
    """
    groups: dict[tuple, list] = {}
    for r in rows:
        if r.get(key) is None or not np.isfinite(float(r[key])):
            continue
        g = tuple(None if r.get(b) is None else float(r[b]) for b in by)
        groups.setdefault(g, []).append(r)
    out = []
    for g, rs in groups.items():
        v = np.array([float(r[key]) for r in rs])
        e = np.array([np.nan if r.get(key + "_err") is None else float(r[key + "_err"])
                      for r in rs])
        n = v.size
        sd = float(np.std(v, ddof=1)) if n > 1 else float("nan")
        rms = float(np.sqrt(np.mean(e ** 2))) if np.all(np.isfinite(e)) else float("nan")
        out.append({**dict(zip(by, g)), "n": n, "mean": float(v.mean()), "sd": sd,
                    "sem": sd / math.sqrt(n) if n > 1 else float("nan"), "err_rms": rms,
                    "ratio": sd / rms if n > 1 and rms > 0 else float("nan")})
    return out


def _column(rows: Sequence[Mapping[str, Any]], key: str) -> np.ndarray:
    return np.array([np.nan if r.get(key) is None else float(r[key]) for r in rows])


def _line(rows: Sequence[Mapping[str, Any]], fixed: str, value: float) -> list:
    return [r for r in rows if r.get(fixed) is not None and abs(float(r[fixed]) - value) < 1e-9]


def plot_thesis_figures(rows: Sequence[Mapping[str, Any]], outdir: str | Path, *,
                        St_line_u: float = 0.3, u_line_St: float = 10.0) -> dict[str, Any]:
    """PNG figures in the thesis's layout from per-run summaries, each with both fits.

    Two lines of runs as in the thesis: the St line at u_inf = ``St_line_u`` and the u_inf line
    at St = ``u_line_St``. Figures (thesis numbers): var(H) and E_bar against St (4.10, 4.19),
    T_bub against St (4.13) and u_inf (4.12), U_bub against u_inf (4.14), E_bar against u_inf
    (4.15), H_bar against St (4.22), D_p against u_inf and St (4.23, 4.24), mu_e against u_inf and
    St (4.25, 4.27), C4/C2^2 against u_inf and St (4.30, 4.31), the phase map (4.1). Ours is
    drawn as a solid line, the thesis's fit dashed. Returns the fits made (as dicts) and the files.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    St_rows, u_rows = _line(rows, "physics.u_inf", St_line_u), _line(rows, "physics.stokes",
                                                                       u_line_St)
    fits: dict[str, Any] = {}
    files: list[str] = []

    def attempt(name: str, fn: Callable[[], FitResult]) -> FitResult | None:
        try:
            res = fn()
        except (InputError, RuntimeError, ValueError) as exc:
            fits[name] = {"not_fitted": str(exc)}
            return None
        fits[name] = res.as_dict()
        return res

    def panel(fname: str, xkey: str, ykey: str, sel: list, *, logx: bool = False,
              xlabel: str = "", ylabel: str = "", title: str = "",
              ours: Callable[[np.ndarray], np.ndarray] | None = None,
              thesis: Callable[[np.ndarray], np.ndarray] | None = None,
              ours_label: str = "", thesis_label: str = "",
              thesis_vline: float | None = None) -> None:
        fig, ax = plt.subplots(figsize=(5, 3.6))
        x, y, e = _column(sel, xkey), _column(sel, ykey), _column(sel, ykey + "_err")
        ok = np.isfinite(x) & np.isfinite(y)
        ax.errorbar(x[ok], y[ok], yerr=np.where(np.isfinite(e[ok]), e[ok], 0), fmt="o", ms=4,
                    capsize=2, label="this code")
        if ok.any():
            lo, hi = float(np.min(x[ok])), float(np.max(x[ok]))
            xs = np.geomspace(lo, hi, 200) if logx else np.linspace(lo, hi, 200)
            if ours is not None:
                ax.plot(xs, ours(xs), "-", label=ours_label)
            if thesis is not None:
                ax.plot(xs, thesis(xs), "--", label=thesis_label)
        if thesis_vline is not None:
            ax.axvline(thesis_vline, ls="--", c="C1", label=thesis_label)
        if logx:
            ax.set_xscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=7)
        fig.tight_layout()
        path = out / fname
        fig.savefig(path, dpi=120)
        plt.close(fig)
        files.append(str(path))

    def xy(sel: list, xkey: str, ykey: str) -> tuple[np.ndarray, ...]:
        return _column(sel, xkey), _column(sel, ykey), _column(sel, ykey + "_err")

    # (4.3) T_bub(St), Fig 4.13
    f43 = attempt("4.3", lambda: fit_bubble_period(*xy(St_rows, "physics.stokes", "T_bub")))
    A_T, B_T = THESIS["4.3"]["A_T"][0], THESIS["4.3"]["B_T"][0]
    panel("T_bub_vs_St.png", "physics.stokes", "T_bub", St_rows, logx=True, xlabel="St",
          ylabel="T_bub (a/U0)", title=f"Fig 4.13: bubble period, u_inf = {St_line_u:g}",
          ours=(lambda s: f43.params[0] * s + f43.params[1]) if f43 else None,
          ours_label=str(f43) if f43 else "", thesis=lambda s: A_T * s + B_T,
          thesis_label=f"thesis: {A_T} St + {B_T}")
    panel("T_bub_vs_u.png", "physics.u_inf", "T_bub", u_rows, xlabel="u_inf (U0)",
          ylabel="T_bub (a/U0)", title=f"Fig 4.12: bubble period, St = {u_line_St:g}")
    # (4.6) E_bar(u), Fig 4.15; fluidized runs only
    fluid = [r for r in u_rows if r.get("flow_state") not in ("dead", None)]
    f46 = attempt("4.6", lambda: fit_energy(*xy(fluid, "physics.u_inf", "E_bar")))
    uc_thesis = THESIS["4.6"]["u_c"][0]
    panel("E_bar_vs_u.png", "physics.u_inf", "E_bar", u_rows, xlabel="u_inf (U0)",
          ylabel="E_bar (U0^2)", title=f"Fig 4.15: mean kinetic energy, St = {u_line_St:g}",
          ours=(lambda u: f46.params[0] * np.clip(u - f46.params[1], 0, None)) if f46 else None,
          ours_label=str(f46) if f46 else "", thesis_vline=uc_thesis,
          thesis_label="thesis: u_c ~ 0.1 (A_E not given)")
    # (4.4) U_bub(u), Fig 4.14, with our u_c
    uc = f46.params[1] if f46 else uc_thesis
    # bubbling runs only: U_bub is a bubble's rise speed, and in a channelling run the slow band
    # of the concentration map is the channel's drift, not a bubble (measured on the St = 10
    # line: with the channelling runs u_inf = 0.1, 0.15 alpha = 0.30 +- 0.02, without them
    # 0.36 +- 0.05; docs/results/thesis_chapter4.md)
    bub_u = [r for r in u_rows if r.get("flow_state") == "bubbling"]
    f44 = attempt("4.4", lambda: fit_rise_velocity(*xy(bub_u, "physics.u_inf", "U_bub"),
                                                   u_c=float(uc)))
    alpha_t = THESIS["4.4"]["alpha"][0]
    panel("U_bub_vs_u.png", "physics.u_inf", "U_bub", u_rows, xlabel="u_inf (U0)",
          ylabel="U_bub (U0)", title=f"Fig 4.14: bubble rise velocity, St = {u_line_St:g}",
          ours=(lambda u: f44.params[0] * np.clip(u - uc, 0, None) ** f44.params[1])
          if f44 else None, ours_label=str(f44) if f44 else "",
          # the thesis gives alpha only: its curve is drawn through our amplitude
          thesis=(lambda u: f44.params[0] * np.clip(u - uc_thesis, 0, None) ** alpha_t)
          if f44 else None, thesis_label=f"thesis alpha = {alpha_t} (u_c = 0.1, our A_U)")
    # (4.8) H_bar(St), Fig 4.22: bubbling runs
    # the thesis fits (4.8) above St_c only (its Fig 4.22); "bubbling" by var(H) alone also
    # takes low-St runs whose H drifts slowly while the bed compacts (measured: St = 1 at
    # u_inf = 0.3, var(H) = 5 a^2 from a drift), so St >= H_FIT_MIN_ST as well
    bub = [r for r in St_rows if r.get("flow_state") == "bubbling"
           and float(r["physics.stokes"]) >= H_FIT_MIN_ST]
    f48 = attempt("4.8", lambda: fit_height(*xy(bub, "physics.stokes", "H_bar")))
    C_H, D_H = THESIS["4.8"]["C_H"][0], THESIS["4.8"]["D_H"][0]
    panel("H_bar_vs_St.png", "physics.stokes", "H_bar", St_rows, logx=True, xlabel="St",
          ylabel="H_bar (a)", title=f"Fig 4.22: mean height, u_inf = {St_line_u:g}",
          ours=(lambda s: f48.params[0] * np.log(s) + f48.params[1]) if f48 else None,
          ours_label=str(f48) if f48 else "", thesis=lambda s: C_H * np.log(s) + D_H,
          thesis_label=f"thesis: {C_H} ln St + {D_H}")
    # (4.14) mu_e(u), Fig 4.25
    f414 = attempt("4.14", lambda: fit_viscosity(*xy(u_rows, "physics.u_inf", "mu_e")))
    if any(r.get("mu_e_thesis") not in (None, "") for r in u_rows):
        attempt("4.14t", lambda: fit_viscosity(*xy(u_rows, "physics.u_inf", "mu_e_thesis")))
    F, E_f = THESIS["4.14"]["F"][0], THESIS["4.14"]["E_f"][0]
    panel("mu_e_vs_u.png", "physics.u_inf", "mu_e", u_rows, xlabel="u_inf (U0)",
          ylabel="mu_e (1/a)", title=f"Fig 4.25: effective viscosity, St = {u_line_St:g}",
          ours=(lambda u: f414.params[0] * np.exp(f414.params[1] / u)) if f414 else None,
          ours_label=str(f414) if f414 else "", thesis=lambda u: F * np.exp(E_f / u),
          thesis_label=f"thesis: {F} exp({E_f}/u_inf)")
    # figures without a fitted law
    for fname, xkey, ykey, sel, logx, ylabel, title in (
            ("var_H_vs_St.png", "physics.stokes", "var_H", St_rows, True, "var(H) (a^2)",
             "Fig 4.10: variance of H"),
            ("E_bar_vs_St.png", "physics.stokes", "E_bar", St_rows, True, "E_bar (U0^2)",
             "Fig 4.19: mean kinetic energy"),
            ("D_p_vs_u.png", "physics.u_inf", "D_p", u_rows, False, "D_p (a U0)",
             "Fig 4.23: self-diffusion"),
            ("D_p_vs_St.png", "physics.stokes", "D_p", St_rows, True, "D_p (a U0)",
             "Fig 4.24: self-diffusion"),
            ("mu_e_vs_St.png", "physics.stokes", "mu_e", St_rows, True, "mu_e (1/a)",
             "Fig 4.27: effective viscosity"),
            ("C4_vs_u.png", "physics.u_inf", "C4_C2sq", u_rows, False, "C4/C2^2",
             "Fig 4.30: non-Gaussianity"),
            ("C4_vs_St.png", "physics.stokes", "C4_C2sq", St_rows, True, "C4/C2^2",
             "Fig 4.31: non-Gaussianity")):
        panel(fname, xkey, ykey, sel, logx=logx, xlabel=xkey.split(".")[1], ylabel=ylabel,
              title=title)
    # Fig 4.1: the phase map (St, u_inf) by flow state, with u_c
    fig, ax = plt.subplots(figsize=(5, 3.6))
    marks = {"dead": ("x", "k"), "channelling": ("s", "C1"), "bubbling": ("o", "C0")}
    for state, (m, c) in marks.items():
        sel = [r for r in rows if r.get("flow_state") == state]
        if sel:
            ax.scatter(_column(sel, "physics.stokes"), _column(sel, "physics.u_inf"), marker=m,
                       c=c, label=state)
    ax.axhline(uc_thesis, ls="--", c="gray", label="thesis u_c ~ 0.1")
    if f46:
        ax.axhline(f46.params[1], ls="-", c="C3", label=f"our u_c (St = {u_line_St:g})")
    ax.set_xscale("log")
    ax.set_xlabel("St")
    ax.set_ylabel("u_inf (U0)")
    ax.set_title("Fig 4.1: flow states", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "phase_map.png", dpi=120)
    plt.close(fig)
    files.append(str(out / "phase_map.png"))
    return {"fits": fits, "files": files}


def plot_velocity_histograms(summaries: Sequence[Mapping[str, Any]], outdir: str | Path, *,
                             St_line_u: float = 0.3, u_line_St: float = 10.0) -> list[str]:
    """Figs 4.28-4.29: P(U_x / sigma) of the runs along the u_inf line and the St line.

    ``summaries``: full summaries (with ``velocity_histogram``), e.g. ``summaries.json`` of
    drivers/chapter4.py. A unit Gaussian is drawn for comparison; log scale, so the tails (the
    non-Gaussianity of (4.15)) show.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for fname, fixed, value, label, title in (
            ("P_Ux_vs_u.png", "physics.stokes", u_line_St, "physics.u_inf",
             f"Fig 4.28: P(U_x/sigma), St = {u_line_St:g}"),
            ("P_Ux_vs_St.png", "physics.u_inf", St_line_u, "physics.stokes",
             f"Fig 4.29: P(U_x/sigma), u_inf = {St_line_u:g}")):
        sel = sorted((s for s in summaries if s.get("velocity_histogram")
                      and abs(float(s[fixed]) - value) < 1e-9), key=lambda s: float(s[label]))
        fig, ax = plt.subplots(figsize=(5, 3.6))
        for s in sel:
            h = s["velocity_histogram"]
            edges = np.asarray(h["edges"])
            dens = np.asarray(h["density"], float)
            centre = 0.5 * (edges[1:] + edges[:-1])
            ok = dens > 0
            ax.plot(centre[ok], dens[ok], "o-", ms=3, label=f"{label.split('.')[1]} = "
                                                             f"{float(s[label]):g}")
        x = np.linspace(-5, 5, 201)
        ax.plot(x, np.exp(-0.5 * x * x) / math.sqrt(2 * math.pi), "k--", label="Gaussian")
        ax.set_yscale("log")
        ax.set_ylim(1e-5, 1)
        ax.set_xlabel("U_x / sigma")
        ax.set_ylabel("P")
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / fname, dpi=120)
        plt.close(fig)
        files.append(str(out / fname))
    return files
