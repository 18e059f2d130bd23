"""The chapter-4 fits (fluidbed_mpi.analysis.fits) on synthetic data with known parameters.

Data are drawn from each law with known Gaussian errors. A fit must return the parameters within
4 of its standard errors, its covariance must be the exact weighted least-squares one where the
model is linear, and over many realisations the unscaled 1- and 2-sigma intervals must cover the
truth at the normal rate within a binomial band p +- 3 sqrt(p (1 - p) / R) (see test_analysis).
"""

import csv
import math

import numpy as np
import pytest

from fluidbed_mpi.analysis import fits as F
from fluidbed_mpi.errors import InputError

P1, P2 = 0.6826894921370859, 0.9544997361036416


def band(p, R):
    h = 3 * math.sqrt(p * (1 - p) / R)
    return p - h, p + h


def coverage(values, errors, truth):
    z = np.abs(np.asarray(values) - truth) / np.asarray(errors)
    R = z.size
    for k, p in ((1, P1), (2, P2)):
        lo, hi = band(p, R)
        assert lo <= np.mean(z < k) <= hi, (k, np.mean(z < k))


ST = np.array([0.3, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0])


def test_bubble_period_fit_is_exact_wls_and_covers():
    rng = np.random.default_rng(1)
    sig = 2.0 + 0.05 * ST * 5.33                     # error bars growing with T_bub
    X = np.stack([ST, np.ones_like(ST)], axis=1)
    cov_exact = np.linalg.inv(X.T @ (X / sig[:, None] ** 2))
    A, B, eA, eB = [], [], [], []
    for _ in range(200):
        T = 5.33 * ST + 30.9 + sig * rng.standard_normal(ST.size)
        fit = F.fit_bubble_period(ST, T, sig)
        # a linear model: the covariance is (X^T W X)^-1 whatever the data (to the optimiser's
        # finite-difference Jacobian, exact for a linear model up to rounding)
        assert np.allclose(fit.stderr_unscaled ** 2, np.diag(cov_exact), rtol=1e-6)
        assert fit.dof == ST.size - 2 and fit.scale >= 1.0
        A.append(fit.params[0]); eA.append(fit.stderr_unscaled[0])
        B.append(fit.params[1]); eB.append(fit.stderr_unscaled[1])
    coverage(A, eA, 5.33)
    coverage(B, eB, 30.9)
    assert str(fit).startswith("(4.3) A_T = ")
    assert fit["A_T"][0] == fit.params[0]


def test_energy_fit_u_c_covers():
    rng = np.random.default_rng(2)
    u = np.linspace(0.15, 0.6, 8)
    sig = np.full(u.size, 0.01)
    uc, ucerr = [], []
    for _ in range(200):
        E = 0.8 * (u - 0.1) + sig * rng.standard_normal(u.size)
        fit = F.fit_energy(u, E, sig)
        uc.append(fit["u_c"][0])
        ucerr.append(fit.stderr_unscaled[1])
    # a(u - u_c) is a reparametrised straight line: u_c = -b/a is nearly Gaussian at these errors
    coverage(uc, ucerr, 0.1)


@pytest.mark.parametrize("free_uc", [False, True])
def test_rise_velocity_fit(free_uc):
    rng = np.random.default_rng(3)
    u = np.linspace(0.15, 0.8, 10)
    U_true = 2.0 * (u - 0.1) ** 0.441
    sig = 0.02 * U_true
    U = U_true + sig * rng.standard_normal(u.size)
    fit = F.fit_rise_velocity(u, U, sig, u_c=None if free_uc else 0.1)
    a, ea = fit["alpha"]
    assert abs(a - 0.441) < 4 * ea and ea < 0.2      # alpha recovered, and resolved
    if free_uc:
        assert abs(fit["u_c"][0] - 0.1) < 4 * fit["u_c"][1]


def test_height_fit_natural_log():
    rng = np.random.default_rng(4)
    St = np.array([10.0, 15.0, 20.0, 30.0, 50.0, 70.0, 100.0])
    H = 3.087 * np.log(St) + 16.51
    sig = np.full(St.size, 0.1)
    fit = F.fit_height(St, H + sig * rng.standard_normal(St.size), sig)
    assert abs(fit["C_H"][0] - 3.087) < 4 * fit["C_H"][1]
    assert abs(fit["D_H"][0] - 16.51) < 4 * fit["D_H"][1]
    # the same points read with log10 would need C_H x ln 10: the fit's log is the natural one
    fit10 = F.fit_height(St, 3.087 * np.log10(St) + 16.51, sig)
    assert fit10["C_H"][0] == pytest.approx(3.087 / math.log(10), rel=1e-6)
    with pytest.raises(InputError, match="St must be > 0"):
        F.fit_height([0.0, 1.0, 2.0], [1, 2, 3], [1, 1, 1])


def test_viscosity_fit():
    rng = np.random.default_rng(5)
    u = np.linspace(0.15, 0.6, 9)
    mu_true = 13.7 * np.exp(0.113 / u)
    sig = 0.05 * mu_true
    fits = [F.fit_viscosity(u, mu_true + sig * rng.standard_normal(u.size), sig)
            for _ in range(200)]
    coverage([f["E_f"][0] for f in fits], [f.stderr_unscaled[1] for f in fits], 0.113)
    coverage([f["F"][0] for f in fits], [f.stderr_unscaled[0] for f in fits], 13.7)


def test_fit_bad_input():
    with pytest.raises(InputError, match=r"\(4.3\).*2 usable points.*at least 3"):
        F.fit_bubble_period([1, 2, np.nan], [1, 2, 3], [1, 1, 1])
    with pytest.raises(InputError, match="error bar must be > 0"):
        F.fit_bubble_period([1, 2, 3], [1, 2, 3], [1, 0, 1])
    # several runs at one St (seeds) cannot determine a slope
    with pytest.raises(InputError, match=r"\(4.3\).*1 distinct abscissa"):
        F.fit_bubble_period([10, 10, 10, 10], [80, 85, 90, 95], [5, 5, 5, 5])
    with pytest.raises(InputError, match="must match"):
        F.fit_bubble_period([1, 2, 3], [1, 2], [1, 1, 1])


def test_figures_from_a_summary_table(tmp_path):
    """A synthetic campaign table (both lines of runs) -> CSV -> figures and fits."""
    rng = np.random.default_rng(6)
    rows = []
    for St in ST:                                   # the St line at u_inf = 0.3
        state = "bubbling" if St >= 5 else "channelling"
        H = 3.087 * math.log(St) + 16.51 if St >= 5 else 21.5
        rows.append({"physics.stokes": St, "physics.u_inf": 0.3, "seed": 1,
                     "T_bub": 5.33 * St + 30.9 + rng.normal(0, 2), "T_bub_err": 2.0,
                     "H_bar": H + rng.normal(0, 0.1), "H_bar_err": 0.1,
                     "var_H": 0.2 if St < 5 else 3.0, "var_H_err": 0.1,
                     # E_bar, U_bub, mu_e on the u_inf laws at u_inf = 0.3 (the St = 10 run
                     # is on both lines)
                     "E_bar": 0.8 * 0.2, "E_bar_err": 0.005, "D_p": 1.0, "D_p_err": 0.1,
                     "mu_e": 13.7 * math.exp(0.113 / 0.3), "mu_e_err": 0.5,
                     "C4_C2sq": 1.0, "C4_C2sq_err": 0.2,
                     "U_bub": 2.0 * 0.2 ** 0.441, "U_bub_err": 0.02, "flow_state": state})
    # the u_inf line at St = 10 (its u_inf = 0.3 run is the St line's St = 10 run, above)
    for u in (0.05, 0.15, 0.2, 0.25, 0.4, 0.5, 0.6, 0.7):
        live = u > 0.1
        rows.append({"physics.stokes": 10.0, "physics.u_inf": u, "seed": 1,
                     "T_bub": 80.0 if live else None, "T_bub_err": 5.0 if live else None,
                     "E_bar": 0.8 * (u - 0.1) + rng.normal(0, 0.005) if live else 1e-6,
                     "E_bar_err": 0.005,
                     "U_bub": 2.0 * (u - 0.1) ** 0.441 if live else None,
                     "U_bub_err": 0.02 if live else None,
                     "mu_e": 13.7 * math.exp(0.113 / u) if live else None,
                     "mu_e_err": 0.5 if live else None, "H_bar": 20.0, "H_bar_err": 0.1,
                     "flow_state": "bubbling" if live else "dead"})
    # a channelling run whose "band" is a slow channel drift, far off the law: (4.4) leaves it out
    rows.append({"physics.stokes": 10.0, "physics.u_inf": 0.12, "seed": 1, "T_bub": None,
                 "E_bar": 0.8 * 0.02 + rng.normal(0, 0.005), "E_bar_err": 0.005,
                 "U_bub": 1.5, "U_bub_err": 0.02, "mu_e": 13.7 * math.exp(0.113 / 0.12),
                 "mu_e_err": 0.5, "H_bar": 20.0, "H_bar_err": 0.1, "flow_state": "channelling"})
    path = tmp_path / "summary.csv"
    keys = sorted({k for r in rows for k in r})
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, keys)
        w.writeheader()
        w.writerows(rows)
    table = F.read_summary_table(path)
    assert len(table) == len(rows) and table[0]["physics.stokes"] == ST[0]
    res = F.plot_thesis_figures(table, tmp_path / "figs")
    for f in res["files"]:
        assert (tmp_path / "figs" / f.split("/")[-1]).stat().st_size > 1000
    assert len(res["files"]) == 14
    fits = res["fits"]
    assert abs(fits["4.3"]["A_T"]["value"] - 5.33) < 4 * fits["4.3"]["A_T"]["stderr"]
    assert abs(fits["4.8"]["C_H"]["value"] - 3.087) < 4 * fits["4.8"]["C_H"]["stderr"]
    assert fits["4.8"]["n_points"] == 5             # bubbling runs only (St >= 5)
    assert abs(fits["4.6"]["u_c"]["value"] - 0.1) < 4 * fits["4.6"]["u_c"]["stderr"]
    assert abs(fits["4.4"]["alpha"]["value"] - 0.441) < 0.05
    assert fits["4.4"]["n_points"] == 8             # bubbling runs only, not the channelling one
    assert abs(fits["4.14"]["E_f"]["value"] - 0.113) < 4 * fits["4.14"]["E_f"]["stderr"]


def test_velocity_histogram_figures(tmp_path):
    from fluidbed_mpi.analysis.observables import velocity_histogram

    rng = np.random.default_rng(7)
    summaries = [{"physics.stokes": St, "physics.u_inf": u,
                  "velocity_histogram": velocity_histogram(rng.laplace(size=20000))}
                 for St, u in ((10.0, 0.2), (10.0, 0.3), (2.0, 0.3), (10.0, 0.05))]
    summaries.append({"physics.stokes": 10.0, "physics.u_inf": 0.5, "velocity_histogram": None})
    files = F.plot_velocity_histograms(summaries, tmp_path)
    assert [f.split("/")[-1] for f in files] == ["P_Ux_vs_u.png", "P_Ux_vs_St.png"]
    assert all((tmp_path / f.split("/")[-1]).stat().st_size > 1000 for f in files)


def test_replica_statistics_against_known_scatter():
    # three points, replicas drawn with a known scatter: the sample sd, its error of the mean,
    # the runs' error bars and their ratio; a point with one run has no replica scatter
    from fluidbed_mpi.analysis.fits import replica_statistics
    rows = []
    for St, vals, err in ((1.0, [10.0, 12.0, 14.0], 1.0), (10.0, [50.0, 50.0, 53.0], 3.0),
                          (30.0, [7.0], 0.5)):
        for seed, v in enumerate(vals, 1):
            rows.append({"physics.stokes": St, "physics.u_inf": 0.3, "seed": seed,
                         "T_bub": v, "T_bub_err": err})
    rows.append({"physics.stokes": 1.0, "physics.u_inf": 0.3, "seed": 9, "T_bub": None,
                 "T_bub_err": None})             # a run without a period: left out
    a, b, c = replica_statistics(rows, "T_bub")
    assert (a["physics.stokes"], a["n"], a["mean"]) == (1.0, 3, 12.0)
    assert a["sd"] == pytest.approx(2.0) and a["sem"] == pytest.approx(2.0 / np.sqrt(3))
    assert a["err_rms"] == pytest.approx(1.0) and a["ratio"] == pytest.approx(2.0)
    assert b["sd"] == pytest.approx(np.sqrt(3.0)) and b["ratio"] == pytest.approx(np.sqrt(3) / 3)
    assert c["n"] == 1 and np.isnan(c["sd"]) and np.isnan(c["ratio"])
