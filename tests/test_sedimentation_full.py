"""drivers/sedimentation.py, full Stokesian dynamics (issue 12 part 5; docs/sedimentation.md §4-5).

* the full-resistance mean through the driver's function equals the dense direct oracle;
* two spheres settling in a periodic box: the full solve equals the model's exact pair answer
  1 / (1/M_s + X_lub) (M_s: the far-field pair-sum mobility of the same box), and tends to the
  exact Stimson-Jeffery (1926) free-space value, computed here from its own series;
* the dilute lubrication integral of the thesis, <R_lub> = 1.49 phi (3.98);
* the cut-off and finite-size extrapolations on synthetic data with known answers.
"""
import importlib.util
import os

import numpy as np
import pytest

from fluidbed_mpi.errors import InputError
from fluidbed_mpi.nearfield.two_sphere import lubrication_pair_sum_functions

_PATH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "drivers",
                     "sedimentation.py")
_spec = importlib.util.spec_from_file_location("sedimentation_driver", _PATH)
sed = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(sed)


def _min_image_distances(x, L):
    d = x[:, None, :] - x[None, :, :]
    d -= L * np.round(d / L)
    r = np.linalg.norm(d, axis=-1)
    return r[np.triu_indices(len(x), 1)]


@pytest.mark.mpi
@pytest.mark.parametrize("hydro", ["full", "farfield"])
def test_mean_matches_dense_oracle(hydro):
    """Fast distributed solve vs the dense direct oracle (dense Ewald M_inf, dense R_lub,
    Cholesky) on 6 spheres, one pair at a gap of 0.01 (lubrication dominated)."""
    L = 8.0
    x = np.array([[1.0, 1.0, 1.0], [3.01, 1.0, 1.0], [5.0, 5.0, 5.0], [5.0, 7.05, 5.5],
                  [2.0, 6.0, 3.0], [6.5, 2.0, 6.5]])
    assert _min_image_distances(x, L).min() >= 2.01 - 1e-12
    tol = 1e-6
    u_fast, V = sed.mean_settling_velocity(x, L, hydrodynamics=hydro, tol=tol, lub_cutoff=4.0,
                                           method="fast", return_velocities=True)
    u_direct = sed.mean_settling_velocity(x, L, hydrodynamics=hydro, tol=tol, lub_cutoff=4.0,
                                          method="direct")
    # tol bounds the relative 2-norm error of V, so the error of the mean of V_z is at most
    # tol * ||V|| / sqrt(N) = tol * rms|V|; a factor 3 for the split between far-field and
    # Krylov tolerances.  Measured: ~1e-8.
    rms = np.sqrt(np.mean(np.sum(V ** 2, axis=1)))
    assert abs(u_fast - u_direct) <= 3 * tol * rms
    assert 0.3 < u_direct < 1.0          # hindered, positive: a sanity range, not the test


def _stimson_jeffery(r):
    """X11A + X12A of two equal spheres translating together along their line of centres,
    centre distance r (a): Stimson & Jeffery (1926), bispherical coordinates, cosh(alpha) = r/2,
    lambda = 4/3 sinh(alpha) sum_n n(n+1)/((2n-1)(2n+3)) [1 - (4 sinh^2((n+1/2) alpha)
    - (2n+1)^2 sinh^2 alpha) / (2 sinh((2n+1) alpha) + (2n+1) sinh(2 alpha))]."""
    a = np.arccosh(r / 2.0)
    n = np.arange(1.0, min(2000.0, 300.0 / a))     # terms ~ exp(-2 n alpha): < 1e-100 at the end
    num = 4 * np.sinh((n + 0.5) * a) ** 2 - (2 * n + 1) ** 2 * np.sinh(a) ** 2
    den = 2 * np.sinh((2 * n + 1) * a) + (2 * n + 1) * np.sinh(2 * a)
    return 4.0 / 3.0 * np.sinh(a) * np.sum(n * (n + 1) / ((2 * n - 1) * (2 * n + 3)) * (1 - num / den))


@pytest.mark.mpi
@pytest.mark.parametrize("gap", [0.01, 0.1, 1.0])
@pytest.mark.parametrize("axis", [2, 0])          # 2: falling along the line of centres; 0: broadside
def test_two_sphere_sedimentation(gap, axis):
    """Two spheres in a periodic cube, both pulled by -e_z.  By the symmetries of the cubic
    lattice (the pair is swapped by the inversion through its midpoint, and the reflections
    that keep the line of centres keep the cube) the z velocities are equal and decouple:
    M_inf gives the pair-sum mobility M_s = m_self + m_12 (the far-field mean of this very
    configuration) and R_lub adds its pair sum (X11 + X12)_lub along the line, (Y11 + Y12)_lub
    across, so the full model's answer is exactly U = 1 / (1/M_s + X_lub)."""
    L = 60.0
    r = 2.0 + gap
    x = np.full((2, 3), 0.5 * L)
    x[1, axis] += r
    tol = 1e-7
    u_far = sed.mean_settling_velocity(x, L, hydrodynamics="farfield", tol=tol)
    u_full = sed.mean_settling_velocity(x, L, hydrodynamics="full", tol=tol, lub_cutoff=4.0)
    XL, YL = lubrication_pair_sum_functions(r)
    lub = XL if axis == 2 else YL
    u_model = 1.0 / (1.0 / u_far + lub)
    # both solves are accurate to ~tol relative (factor 10: two solves and the far field's own
    # share of tol); measured ~1e-9
    assert abs(u_full - u_model) <= 10 * tol * u_model
    if axis == 2:
        # Free space: U = 1 / (X11A + X12A), Stimson-Jeffery.  The box lowers M_s by the
        # periodic images of the pair's total force, -2 * 2.837297 / L (Hasimoto); U then
        # follows exactly from the model.  The neglected periodic terms are O(L^-3) (Hasimoto's
        # self term 4 pi / (3 L^3) and a pair term ~ r^2 / L^3): measured (u_full - u_pred) L^3
        # = 25.2 (r = 2.01) and 49.1 (r = 3) at L = 40, 60 and 80 alike, i.e.
        # ~ (6 + 4.8 r^2) / L^3; the bound below is (8 + 6 r^2) / L^3.
        xinf = 3.0 / (2.0 * r) - 1.0 / r ** 3            # RPY x12: M_s free = 1 + xinf
        m_s = 1.0 + xinf - 2.0 * sed.HASIMOTO / L
        u_pred = 1.0 / (1.0 / m_s + _stimson_jeffery(r) - 1.0 / (1.0 + xinf))
        assert abs(u_full - u_pred) <= (8.0 + 6.0 * r * r) / L ** 3
        # and the box matters at this level (the check is not vacuous): free-space value
        assert abs(u_full - 1.0 / _stimson_jeffery(r)) > 0.02


def test_dilute_lubrication_integral_is_the_thesis_1_49():
    """(3.97)-(3.98): <R_lub> / phi = int_2^inf r^2 (X + 2 Y)_lub dr over g = 1 is 1.49 in the
    thesis (three digits: the interval [1.485, 1.495])."""
    rl = sed.pair_integrals(0.01, uniform=True)["RL"]
    assert 1.485 <= rl <= 1.495
    # the truncated integral approaches it like TAIL_R4 / r_c (next term O(r_c^-2): 13/(2 r_c^2))
    for rc in (20.0, 50.0):
        part = sed.pair_integrals(0.01, rc, uniform=True)["RL"]
        assert abs(rl - part - sed.TAIL_R4 / rc) <= 13.0 / (2 * rc ** 2) * 1.5


def test_model_dilute_coefficient_below_rpy():
    """The model's O(phi) coefficient -5 + K4 lies below the far field's -5 (lubrication only
    hinders) and its P-Y version reduces to it as phi -> 0 (g_PY -> 1 at r >= 2)."""
    k4 = sed.pair_integrals(1e-4, uniform=True)["K4"]
    assert k4 < 0
    th = sed.full_theory(1e-4)
    assert abs((th["py_3.79_model"] - 1) / 1e-4 - (-5 + k4)) < 0.02   # O(phi) difference of g_PY


def test_cutoff_extrapolation_and_finite_size_fit_on_synthetic_data():
    u_inf, b = 0.165, 0.05
    r1, r2 = 6.0, 12.0
    assert sed.extrapolate_cutoff(u_inf + b / r1, u_inf + b / r2, r1, r2) == pytest.approx(u_inf, abs=1e-14)
    n = np.array([100, 300, 1000])
    phi = 0.3
    u = 0.2 - 0.12 * (phi / n) ** (1 / 3)
    err = np.full(3, 1e-3)
    free = sed.finite_size_fit(n, phi, u, err)
    assert free["u_inf"] == pytest.approx(0.2, abs=1e-12) and free["c"] == pytest.approx(0.12, abs=1e-12)
    fixed = sed.finite_size_fit(n, phi, u, err, c=0.12)
    assert fixed["u_inf"] == pytest.approx(0.2, abs=1e-12) and fixed["chi2"] == pytest.approx(0, abs=1e-12)
    with pytest.raises(InputError, match="at least 2"):
        sed.finite_size_fit(n[:1], phi, u[:1], err[:1])


def test_bad_input_names_the_field():
    x = np.array([[1.0, 1.0, 1.0], [5.0, 5.0, 5.0]])
    with pytest.raises(InputError, match="hydrodynamics"):
        sed.mean_settling_velocity(x, 10.0, hydrodynamics="lubrication")
    with pytest.raises(InputError, match="fixed"):
        sed.mean_settling_velocity(x, 10.0, fixed=np.array([True, False]))
    with pytest.raises(InputError, match="lub_cutoff"):
        sed.pair_integrals(0.1, 1.5)


@pytest.mark.mpi
def test_packed_bed_onset_stops_the_mean_motion():
    """`packed_bed`'s u* = v0 / w from two solves (V is linear in F and u_inf): a third solve
    with gravity and u_inf = u* must give a zero mean velocity of the mobile spheres.  Small
    bed: 8 mobile spheres above 2 fixed ones, the pair at gap 0.05 and the fixed ones close."""
    L = 9.0
    x = np.array([[1.0, 1.0, 1.0], [5.0, 1.0, 1.0],                  # fixed
                  [1.0, 1.0, 3.05], [3.1, 1.2, 3.0], [5.2, 1.0, 3.1], [7.3, 1.1, 2.9],
                  [2.0, 5.0, 5.0], [4.05, 5.0, 5.0], [6.5, 6.0, 6.5], [2.5, 7.0, 7.5]])
    fixed = np.zeros(len(x), bool)
    fixed[:2] = True
    assert _min_image_distances(x, L).min() >= 2.04
    tol = 1e-6
    row = sed.packed_bed(x, L, fixed, lub_cutoffs=(6.0,), tol=tol)[0]
    assert row["w"] > 0 and row["v0"] > 0
    u = sed.mean_settling_velocity(x, L, hydrodynamics="full", tol=tol, lub_cutoff=6.0, fixed=fixed,
                                   u_inf=(0.0, 0.0, row["u_star"]))
    # each solve accurate to ~tol relative (|V| ~ 1): the mean of the third is 0 to a few tol
    # (measured 1.5e-9)
    assert abs(u) <= 10 * tol
    vf = sed.bed_volume_fraction(x, L, fixed, margin=0.0)
    assert vf["n_counted"] == 9          # centres in [1, 7.5): the 2 fixed (z = 1) and 7 mobile
