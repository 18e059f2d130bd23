"""Chapter-4 estimators (fluidbed_mpi.analysis.observables) on synthetic signals with known answers.

Each estimator is checked for its value against the known truth and for its error bar: over many
independent synthetic realisations the 1-sigma (and 2-sigma) intervals must cover the truth at
the normal rate, within a binomial band. With R realisations and true rate p the number covered
is Binomial(R, p); the accepted band is p +- 3 sqrt(p (1 - p) / R) (a correct error bar fails it
with probability ~0.3 %; an error bar 30 % too small or too large fails it almost surely at
R = 100-200). Every random generator is seeded, so each test is deterministic.
"""

import dataclasses
import math

import numpy as np
import pytest
import scipy.stats

from fluidbed_mpi.analysis import observables as A
from fluidbed_mpi.errors import InputError


def coverage_band(p: float, R: int) -> tuple[float, float]:
    half = 3.0 * math.sqrt(p * (1.0 - p) / R)
    return p - half, p + half


P1 = 0.6826894921370859    # P(|Z| < 1), Z standard normal
P2 = 0.9544997361036416    # P(|Z| < 2)


def check_coverage(values, errors, truth, *, dof=None):
    """Fraction of |value - truth| < k stderr for k = 1, 2 inside the binomial band.

    With few pieces behind each stderr (dof = n - 1) the studentised error follows Student's t,
    whose 1- and 2-sigma rates are used instead of the normal ones.
    """
    values, errors = np.asarray(values), np.asarray(errors)
    R = values.size
    z = np.abs(values - truth) / errors
    for k, p_normal in ((1, P1), (2, P2)):
        p = p_normal if dof is None else float(2 * scipy.stats.t.cdf(k, dof) - 1)
        lo, hi = coverage_band(p, R)
        rate = float(np.mean(z < k))
        assert lo <= rate <= hi, (k, rate, (lo, hi))


# ---------------------------------------------------------------------------------------------
# Ornstein-Uhlenbeck velocities: D_p (4.11)


def ou_velocities(rng, T, M, dt, tau, s2, components=(0, 2)):
    """(T, M, 3) exact AR(1) sampling of OU velocities (variance s2, correlation time tau)."""
    a = math.exp(-dt / tau)
    U = np.zeros((T, M, 3))
    x = rng.standard_normal((M, len(components))) * math.sqrt(s2)
    kick = math.sqrt(s2 * (1 - a * a))
    noise = rng.standard_normal((T, M, len(components))) * kick
    for n in range(T):               # time recursion of the synthetic signal (test set-up only)
        x = a * x + noise[n]
        U[n][:, list(components)] = x
    return U


def ou_dp_sampled(dt, tau, s2, d):
    """D_p of the sampled OU velocity: (1/2) sum_i dt sum_k C(k dt) = (d/2) s2 dt coth(dt/2tau).

    The continuous value is d s2 tau; sampling at dt adds the aliased spectrum (relative
    (dt/tau)^2/12 for small dt/tau). The test compares with the exact sampled value.
    """
    return 0.5 * d * s2 * dt / math.tanh(dt / (2 * tau))


def test_self_diffusion_ou_value_and_coverage():
    # 100 realisations of M = 10 particles, 2 moving components, T = 1600 tau, segments of
    # 80 tau (39 half-overlapping): the Hann-window bias 13 (tau/T_seg)^2 = 0.2 % is far below
    # one stderr (~4 %).
    dt, tau, s2, M, T = 0.5, 1.0, 0.04, 10, 3200
    rng = np.random.default_rng(20261218)
    t = np.arange(T) * dt
    truth = ou_dp_sampled(dt, tau, s2, 2)
    assert truth == pytest.approx(2 * s2 * tau, rel=0.025)   # the OU identity D_p = 2 s2 tau
    vals, errs = [], []
    U_all = ou_velocities(rng, T, 100 * M, dt, tau, s2)      # 100 realisations side by side
    for r in range(100):
        est = A.self_diffusion(t, U_all[:, r * M:(r + 1) * M], segment_time=80.0)
        assert est.info["components"] == [0, 2] and est.n == 39
        vals.append(est.value)
        errs.append(est.stderr)
    vals, errs = np.array(vals), np.array(errs)
    # the mean of 100 estimates: within 3 standard errors of the mean (~0.4 % each)
    assert abs(vals.mean() - truth) < 3 * vals.std(ddof=1) / 10
    # the stated error bar is the real spread of the estimates (to the 10 % a 100-sample std has)
    assert np.mean(errs) == pytest.approx(vals.std(ddof=1), rel=0.2)
    check_coverage(vals, errs, truth, dof=38)


def test_self_diffusion_3d_and_correlation_time():
    # three moving components; the reported correlation time is D_p / sum var = tau (to the
    # statistical error of a single run, a few %)
    dt, tau, s2 = 0.25, 2.0, 1.0
    rng = np.random.default_rng(5)
    U = ou_velocities(rng, 8000, 16, dt, tau, s2, components=(0, 1, 2))
    est = A.self_diffusion(np.arange(8000) * dt, U, segment_time=100.0)
    truth = ou_dp_sampled(dt, tau, s2, 3)
    assert est.info["components"] == [0, 1, 2]
    assert abs(est.value - truth) < 4 * est.stderr
    assert est.stderr < 0.05 * truth            # the test can tell a wrong D_p apart
    assert est.info["correlation_time"] == pytest.approx(tau, rel=0.1)
    # each component's share: int_0^inf <U_i U_i> dt, the sampled value truth / 3, within 4 sigma
    for axis, part in est.info["by_component"].items():
        assert abs(part["value"] - truth / 3) < 4 * part["stderr"], axis


def test_self_diffusion_after_t0_and_bad_input():
    dt = 0.5
    rng = np.random.default_rng(1)
    U = ou_velocities(rng, 1000, 4, dt, 1.0, 1.0)
    t = np.arange(1000) * dt
    # a huge transient before t0 must not enter the estimate
    U[:500] *= 100.0
    late = A.self_diffusion(t, U, t0=t[500], segment_time=50.0)
    assert late.value < 10 * ou_dp_sampled(dt, 1.0, 1.0, 2)
    with pytest.raises(InputError, match="D_p.*not finite.*frame 7"):
        bad = U.copy()
        bad[7, 0, 0] = np.nan
        A.self_diffusion(t, bad)
    with pytest.raises(InputError, match="D_p.*no particle velocities"):
        A.self_diffusion(t, np.zeros((1000, 0, 3)))
    with pytest.raises(InputError, match="D_p.*velocities must not all vanish"):
        A.self_diffusion(t, np.zeros((1000, 3, 3)))
    with pytest.raises(InputError, match="D_p.*segment"):
        A.self_diffusion(t, U, segment_time=400.0)
    with pytest.raises(InputError, match="D_p.*equally spaced"):
        A.self_diffusion(t ** 1.01 + t, U)


def test_thesis_diffusion_reading_is_the_segment_mean_variance():
    """The thesis's D_p reading: (1/2) sum_i <(segment mean of U_i)^2> over 128 a/U0 segments.
    For a sampled OU velocity (variance s2, correlation a = exp(-dt/tau) per frame) the variance
    of the mean of L frames is exactly (s2 / L^2) (L + 2 sum_m (L - m) a^m); for segments much
    longer than tau that is (4.11)'s D_p / T_seg."""
    dt, tau, s2, M = 1.0, 4.0, 1.0, 20
    L = int(A.THESIS_DP_SEGMENT / dt)
    rng = np.random.default_rng(11)
    n_seg = 60
    U = ou_velocities(rng, L * n_seg, M, dt, tau, s2)
    t = np.arange(U.shape[0]) * dt
    est = A.thesis_diffusion_reading(t, U)
    a = math.exp(-dt / tau)
    m = np.arange(1, L)
    var_mean = s2 / L ** 2 * (L + 2.0 * np.sum((L - m) * a ** m))
    exact = 0.5 * 2 * var_mean                  # two moving components (x, z)
    assert est.n == n_seg and est.info["components"] == [0, 2]
    assert abs(est.value - exact) < 4.0 * est.stderr
    assert est.stderr < 0.15 * exact
    # long segments: D_p / T_seg, ~1/128 of the zero-frequency D_p of the same velocities
    assert exact * L * dt == pytest.approx(ou_dp_sampled(dt, tau, s2, 2), rel=0.07)
    # bad input: the quantity and the reason
    with pytest.raises(InputError, match="thesis's D_p reading.*segment"):
        A.thesis_diffusion_reading(t[:200], U[:200])
    with pytest.raises(InputError, match="thesis's D_p reading.*no particle velocities"):
        A.thesis_diffusion_reading(t, np.zeros((t.size, 0, 3)))
    with pytest.raises(InputError, match="thesis's D_p reading.*segment_time"):
        A.thesis_diffusion_reading(t, U, segment_time=-1.0)


def test_effective_viscosity_propagation():
    D = A.Estimate(0.5, 0.05, 7)
    mu = A.effective_viscosity(0.3, D)
    assert mu.value == pytest.approx(0.6, rel=1e-14)          # (4.13) u_inf / D_p
    assert mu.stderr == pytest.approx(0.06, rel=1e-14)        # relative error carried over
    assert mu.n == 7
    with pytest.raises(InputError, match="mu_e.*D_p.*not > 0"):
        A.effective_viscosity(0.3, A.Estimate(0.0, 0.1, 3))
    with pytest.raises(InputError, match="mu_e.*u_inf"):
        A.effective_viscosity(0.0, D)


# ---------------------------------------------------------------------------------------------
# E(t): steady-state start and bubble period (4.2.3)


def transient_then_cycles(rng, periods, *, dt=0.5, shape="cosine", noise=0.02, t_start=80.0):
    """E(t): a transient pulse (raised cosine of height 3 on [20, t_start] over E = 1), then cycles.

    Cycle k lasts periods[k]. shape "cosine": E = 1 + (1 - cos(2 pi phase))/2, starting at its
    minimum E = 1 where the pulse ends (so t_start is the first minimum after the first peak);
    its upward crossing of the mean 1.5 is at phase 1/4, so each interval between crossings
    takes 3/4 of one cycle and 1/4 of the next (positively correlated intervals). shape "sine":
    E = 1.5 + sin(2 pi phase)/2, crossing its mean at each cycle start (intervals = the cycle
    lengths, independent). White noise of std ``noise`` is added.
    """
    edges = t_start + np.concatenate(([0.0], np.cumsum(periods)))
    t = np.arange(0.0, edges[-1], dt)
    E = np.full(t.shape, 1.0)
    pulse = (t >= 20) & (t < t_start)
    E[pulse] += 3.0 * 0.5 * (1 - np.cos(2 * np.pi * (t[pulse] - 20) / (t_start - 20)))
    k = np.searchsorted(edges, t, side="right") - 1
    cyc = (k >= 0) & (k < len(periods))
    phase = (t[cyc] - edges[k[cyc]]) / np.asarray(periods)[k[cyc]]
    if shape == "sine":
        E[cyc] += 0.5 + 0.5 * np.sin(2 * np.pi * phase)
    else:
        E[cyc] += 0.5 * (1 - np.cos(2 * np.pi * phase))
    return t, E + noise * rng.standard_normal(t.shape)


def test_steady_state_start_known_minimum():
    rng = np.random.default_rng(3)
    # cosine cycles start at their minimum E = 0.5 right where the pulse ends (t = 80), the first
    # minimum after the first peak (t = 50). A moving average of width w moves a minimum between
    # two monotone flanks by at most w/2 (at the smoothed minimum E(t - w/2) = E(t + w/2)).
    t, E = transient_then_cycles(rng, [60.0] * 8)
    assert abs(A.steady_state_start(t, E, smooth=4.0) - 80.0) <= 2.0 + 0.5   # w/2 + one frame
    assert abs(A.steady_state_start(t, E) - 80.0) <= A.SMOOTH_E / 2 + 0.5
    # no peak: a dead bed
    with pytest.raises(InputError, match="steady-state start.*dead bed"):
        A.steady_state_start(t, np.full(t.shape, 1e-6) + 1e-7 * rng.standard_normal(t.shape))
    # stopped while E still falls after its peak
    with pytest.raises(InputError, match="steady-state start.*still falls"):
        A.steady_state_start(t[(t < 70)], E[(t < 70)])


def test_bubble_period_exact_and_spectral_crosscheck():
    rng = np.random.default_rng(4)
    t, E = transient_then_cycles(rng, [75.0] * 12, shape="cosine")
    est = A.bubble_period(t, E)
    # strictly periodic cycles: every interval is 75 up to the noise jitter of a crossing
    # (noise 0.02 over a slope pi/75 per a/U0 at the crossing: ~0.5 a/U0), so the mean of 11
    # intervals is within 0.5 a/U0
    assert est.n == 11
    assert est.value == pytest.approx(75.0, abs=0.5)
    assert est.info["spectral_agrees"]
    assert est.info["spectral_period"] == pytest.approx(75.0, rel=0.03)   # resolution ~ 75/900


@pytest.mark.parametrize("shape", ["sine", "cosine"])
def test_bubble_period_coverage(shape):
    # renewal process: cycle lengths 60 (1 + 0.15 xi), 20 cycles; the truth is the mean cycle
    # length 60. "cosine" puts the crossing inside the cycle, making successive intervals
    # correlated (r1 = 0.3): the lag-1 correction of the stderr is what keeps the coverage right.
    rng = np.random.default_rng({"sine": 11, "cosine": 12}[shape])
    vals, errs = [], []
    for _ in range(150):
        periods = 60.0 * (1 + 0.15 * rng.standard_normal(20))
        t, E = transient_then_cycles(rng, periods, shape=shape)
        est = A.bubble_period(t, E, t0=80.0)
        vals.append(est.value)
        errs.append(est.stderr)
    # ~19 intervals per estimate; Student's t with 18 degrees of freedom
    check_coverage(vals, errs, 60.0, dof=18)


def test_bubble_period_too_short_and_nan():
    rng = np.random.default_rng(6)
    t, E = transient_then_cycles(rng, [60.0] * 12, shape="cosine")
    short = t < 180                    # steady state 80 .. 180: crossings at 95, 155
    with pytest.raises(InputError,
                       match="bubble period T_bub: 2 upward crossing.*at least 3.*run longer"):
        A.bubble_period(t[short], E[short], t0=80.0)
    bad = E.copy()
    bad[300] = np.nan
    with pytest.raises(InputError, match="bubble period.*E is not finite.*frame 300"):
        A.bubble_period(t, bad)


# ---------------------------------------------------------------------------------------------
# Averages with block errors


def test_time_average_and_variance_coverage():
    # AR(1) series with correlation time 2 (frames 0.5): 8 blocks of 500 a/U0 are independent
    rng = np.random.default_rng(8)
    a = math.exp(-0.5 / 2.0)
    T, R = 8000, 200
    x = np.zeros((R, T))
    noise = rng.standard_normal((R, T)) * math.sqrt(1 - a * a)
    x[:, 0] = rng.standard_normal(R)
    for n in range(1, T):
        x[:, n] = a * x[:, n - 1] + noise[:, n]
    t = np.arange(T) * 0.5
    means = [A.time_average(t, 3.0 + x[r]) for r in range(R)]
    check_coverage([m.value for m in means], [m.stderr for m in means], 3.0, dof=7)
    vars_ = [A.time_variance(t, x[r]) for r in range(R)]
    # variance 1 less the O(tau/T) bias of subtracting the sample mean (~1e-3, << stderr ~0.03)
    check_coverage([v.value for v in vars_], [v.stderr for v in vars_], 1.0, dof=7)
    with pytest.raises(InputError, match="E_bar.*fewer than 2 blocks"):
        A.time_average(t, x[0], block_time=5000.0, name="E_bar")


# ---------------------------------------------------------------------------------------------
# Bubble rise velocity: concentration map and the rising band (4.2.4)


def test_concentration_map_counts():
    rng = np.random.default_rng(9)
    z = rng.uniform(0, 40, (5, 300))
    edges = np.arange(0.0, 42.0, 2.0)
    c = A.concentration_map(z, edges, area=34.0 * 2.0)
    # number in each slab recovered exactly (integer counts)
    counts = np.stack([np.histogram(z[i], edges)[0] for i in range(5)])
    assert np.array_equal(np.rint(c * 2.0 * 68.0).astype(int), counts)
    assert np.allclose(c.sum(axis=1) * 2.0 * 68.0, 300.0)


def rising_band_map(rng, U, period, t_end, *, dt=0.5, z_lo=4.0, z_hi=40.0, width=3.0,
                    noise=0.004, c0=0.1, depth=0.05):
    """c(z, t): bands of depth ``depth`` (Gaussian in z, width a) launched at z_lo every period
    (random phase), rising at U through a bed of concentration c0, plus white noise."""
    z = np.arange(1.0, 50.0, 2.0)
    t = np.arange(0.0, t_end, dt)
    c = np.full((t.size, z.size), c0)
    phase = rng.uniform(0, period)
    for t_k in np.arange(-2 * period + phase, t_end, period):   # a few dozen bands: set-up only
        zb = z_lo + U * (t - t_k)
        live = (zb > z_lo - 3 * width) & (zb < z_hi + 3 * width)
        c[live] -= depth * np.exp(-0.5 * ((z[None, :] - zb[live, None]) / width) ** 2)
    c[:, z > z_hi] = 0.002                       # above the bed surface: almost empty
    return t, z, c + noise * rng.standard_normal(c.shape)


def test_band_velocity_value_and_coverage():
    U_true, period = 1.5, 60.0
    rng = np.random.default_rng(10)
    vals, errs = [], []
    for _ in range(100):
        t, z, c = rising_band_map(rng, U_true, period, 21 * period)
        est = A.band_velocity(t, z, c, block_time=period)
        vals.append(est.value)
        errs.append(est.stderr)
        # default height range: the bed (second slab to the surface at z_hi = 40)
        assert est.info["z_range"] == [3.0, 39.0]
    vals = np.array(vals)
    assert abs(vals.mean() - U_true) < 3 * vals.std(ddof=1) / 10
    check_coverage(vals, errs, U_true, dof=est.n - 1)


def test_bubble_rise_velocity_from_positions():
    # spheres placed by inverse-CDF sampling of a map with a rising band of speed 2: the whole
    # path positions -> map -> band speed recovers it to a few % (Poisson noise of ~250 spheres)
    rng = np.random.default_rng(12)
    t, z, c = rising_band_map(rng, 2.0, 50.0, 600.0, noise=0.0, depth=0.08)
    edges = np.concatenate((z - 1.0, [z[-1] + 1.0]))
    cdf = np.concatenate((np.zeros((t.size, 1)), np.cumsum(c, axis=1)), axis=1)
    cdf /= cdf[:, -1:]
    u = rng.uniform(size=(t.size, 250))
    zpos = np.stack([np.interp(u[i], cdf[i], edges) for i in range(t.size)])
    est = A.bubble_rise_velocity(t, zpos, (34.0, 2.0, 100.0), block_time=50.0)
    assert abs(est.value - 2.0) < max(3 * est.stderr, 0.05 * 2.0)
    assert est.stderr < 0.2                    # informative enough for the check to bite


def test_band_velocity_no_band():
    rng = np.random.default_rng(13)
    t = np.arange(0, 600, 0.5)
    z = np.arange(1.0, 50.0, 2.0)
    # a band falling at 1.5 (lag decreasing with height): no rising bubble
    # the rising map played backwards: a band falling at 1.5 (lag decreasing with height)
    _, _, c = rising_band_map(rng, 1.5, 60.0, 600.0)
    with pytest.raises(InputError,
                       match="bubble rise velocity.*does not rise along a straight line"):
        A.band_velocity(t, z, c[::-1], block_time=60.0)
    with pytest.raises(InputError, match="bubble rise velocity.*run longer"):
        A.band_velocity(t[:200], z, c[:200], block_time=60.0)


# ---------------------------------------------------------------------------------------------
# Velocity distribution: C4/C2^2 (4.15)


def test_fourth_cumulant_formula_against_scipy():
    # (4.15) written in raw moments is the fourth cumulant: C4/C2^2 is the (biased, Fisher)
    # excess kurtosis, for any sample, to rounding
    rng = np.random.default_rng(14)
    for u in (rng.standard_normal(50) + 3.0, rng.exponential(2.0, 37), rng.uniform(-1, 5, 20)):
        assert A.fourth_cumulant_ratio(u) == pytest.approx(
            scipy.stats.kurtosis(u, fisher=True, bias=True), rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("name, draw, truth", [
    ("gauss", lambda r, n: r.normal(0.3, 2.0, n), 0.0),
    ("exponential", lambda r, n: r.exponential(1.5, n), 6.0),     # the thesis's "6"
    ("laplace", lambda r, n: r.laplace(0.0, 1.0, n), 3.0),        # two-sided exponential
])
def test_non_gaussianity_known_distributions(name, draw, truth):
    rng = np.random.default_rng(15)
    est = A.non_gaussianity(draw(rng, 1_000_000).reshape(10_000, 100))
    # the jackknife stderr is honest (checked by coverage below for the Gaussian); 4 sigma
    assert abs(est.value - truth) < 4 * est.stderr
    # and small enough to tell 0, 3 and 6 apart by > 7 sigma (the exponential's heavy tail
    # makes its sample kurtosis noisy: sd ~ sqrt(m8 / n) ~ 0.2 at n = 1e6)
    assert est.stderr < 0.4


def test_non_gaussianity_coverage_gaussian():
    rng = np.random.default_rng(16)
    ests = [A.non_gaussianity(rng.standard_normal((400, 20))) for _ in range(200)]
    check_coverage([e.value for e in ests], [e.stderr for e in ests], 0.0, dof=9)


def test_velocity_histogram_gaussian():
    rng = np.random.default_rng(17)
    h = A.velocity_histogram(rng.normal(0.5, 0.2, 200_000), bins=20, limit=4.0)
    assert h["sigma"] == pytest.approx(0.2, rel=0.01)
    edges, dens = np.array(h["edges"]), np.array(h["density"])
    centre = 0.5 * (edges[1:] + edges[:-1])
    expected = (scipy.stats.norm.cdf(edges[1:]) - scipy.stats.norm.cdf(edges[:-1])) / np.diff(edges)
    # bins of 0.4 sigma hold >= 2000 samples near the centre: Poisson error < 3 %; 5 sigma
    inner = np.abs(centre) < 2
    width = np.diff(edges)[inner]
    err = np.sqrt(expected[inner] * width * 200_000) / (200_000 * width)
    assert np.all(np.abs(dens[inner] - expected[inner]) < 5 * err)
    assert h["outside"] == pytest.approx(2 * scipy.stats.norm.sf(4.0), abs=1e-4)


# ---------------------------------------------------------------------------------------------
# Flow state


def test_flow_state_rule():
    # the thresholds as documented: E_bar 1e-3 U0^2, var(H) 0.25 a^2
    assert A.flow_state(5e-4, 5.0) == "dead"
    assert A.flow_state(2e-3, 5.0) == "bubbling"
    assert A.flow_state(0.05, 0.1) == "channelling"
    assert A.flow_state(0.05, 0.3) == "bubbling"
    assert A.flow_state(0.05, 0.5, bubbling_var_H=1.0) == "channelling"
    assert A.flow_state(0.05, 5.0, dead_E=0.1) == "dead"
    with pytest.raises(InputError, match="flow state"):
        A.flow_state(float("nan"), 1.0)


# ---------------------------------------------------------------------------------------------
# summarize(path) and `fluidbed analyze` on trajectory files


@dataclasses.dataclass
class _State:
    step: int
    t: float
    positions: np.ndarray
    U: np.ndarray
    V: np.ndarray
    fixed: np.ndarray


def write_trajectory(path, t, z_mobile, U, *, init="settled", Lz=40.0, motion="quasi2d"):
    """A trajectory file through the real writer: M mobile spheres + 2 fixed, box (10, 2, Lz).

    z_mobile: (T, M) heights, U: (T, M, 3). E and H are left to the writer, which computes them
    from the state as the simulation does (4.1, 4.2), so they are consistent with U and z.
    """
    from fluidbed_mpi.config import scene_from_dict
    from fluidbed_mpi.io import TrajectoryWriter

    T, M = z_mobile.shape
    dt = float(t[1] - t[0])
    scene = scene_from_dict({
        "box": {"size": [10.0, 2.0, Lz]},
        "particles": {"n_mobile": M, "init": init, "region_z": [2.0, Lz - 2.0]},
        "fixed_layer": {"count": [2, 1]},
        "physics": {"u_inf": 0.3, "stokes": 10.0, "motion": motion},
        "time": {"dt": dt, "t_end": float(t[-1]) + dt},
        "output": {"file": str(path), "every": 1, "checkpoint_every": 10 ** 6},
    })
    rng = np.random.default_rng(0)
    fixed = np.zeros(M + 2, bool)
    fixed[M:] = True
    x = rng.uniform(0, 10, M)
    with TrajectoryWriter(path, scene, None) as w:
        for k in range(T):
            pos = np.zeros((M + 2, 3))
            pos[:M, 0], pos[:M, 1], pos[:M, 2] = x, 1.0, z_mobile[k]
            pos[M:, 0], pos[M:, 1] = (2.5, 7.5), 1.0
            w.write_step(_State(k, float(t[k]), pos, U[k], U[k], fixed), None)
    return scene


def bubbling_file(path, rng, *, period=40.0, cycles=8, dt=2.0, M=8, motion="quasi2d", Lz=40.0):
    """E(t) = transient + cosine cycles (period ``period``) carried by |U|^2, H = 10 + 2 sin."""
    t_gen, E = transient_then_cycles(rng, [period] * cycles, dt=dt, noise=0.0)
    T = t_gen.size
    comps = [0, 2] if motion == "quasi2d" else [0, 1, 2]
    sign = rng.choice([-1.0, 1.0], size=(T, M, len(comps)))
    U = np.zeros((T, M, 3))
    U[:, :, comps] = sign * np.sqrt(0.05 * E / len(comps))[:, None, None]   # |U|^2 = 0.05 E
    H = 10.0 + 2.0 * np.sin(2 * np.pi * t_gen / period)
    H[0] = 8.0                                                         # the bed at rest
    z = H[:, None] + np.linspace(-3, 3, M)[None, :]
    write_trajectory(path, t_gen, z, U, motion=motion, Lz=Lz)
    return t_gen, 0.05 * E, H


def test_summarize_synthetic_bubbling_file(tmp_path, capsys):
    import json

    from fluidbed_mpi import cli

    rng = np.random.default_rng(21)
    path = tmp_path / "bub.h5"
    t, E, H = bubbling_file(path, rng)
    s = A.summarize(path)
    # steady state from the end of the transient pulse (t = 80, within the smoothing half-width)
    assert abs(s["t0"] - 80.0) <= A.SMOOTH_E / 2 + 0.5
    # the crossings of a strictly periodic E are exactly one period apart (no noise here)
    assert s["T_bub"]["value"] == pytest.approx(40.0, abs=0.05)
    steady = t >= s["t0"]
    # E_bar, H_bar: the time averages of the file's series, which the writer computed from U, z
    assert s["E_bar"]["value"] == pytest.approx(E[steady].mean(), rel=1e-9)
    assert s["H_bar"]["value"] == pytest.approx(H[steady].mean(), rel=1e-9)
    # var(H) of 2 sin(.) over whole periods is 2 (the steady state holds 8 whole periods, and
    # the sampled sine at 20 frames a period has exactly that variance)
    assert s["var_H"]["value"] == pytest.approx(2.0, rel=1e-3)
    assert s["H_rest"] == pytest.approx(8.0, rel=1e-12)
    assert s["expansion"]["value"] == pytest.approx(s["H_bar"]["value"] / 8.0, rel=1e-12)
    assert s["flow_state"] == "bubbling"
    for key in ("E_bar", "H_bar", "var_H", "T_bub", "D_p", "mu_e", "C4_C2sq"):
        assert s[key] is not None, s["not_estimated"].get(key)
        assert np.isfinite(s[key]["value"]) and s[key]["stderr"] >= 0
    # a strictly periodic E, H sampled 20 times a period: every interval is one period and
    # every block (one period long) has the same mean, so those errors vanish; the random
    # signs of U make the velocity statistics noisy
    assert s["T_bub"]["stderr"] < 1e-9 and s["E_bar"]["stderr"] < 1e-9
    assert min(s[k]["stderr"] for k in ("D_p", "mu_e", "C4_C2sq")) > 0
    # D_p of velocities with random signs every frame (white noise of spectrum dt var):
    # (1/2) sum_i D_ii(0) = (1/2) dt sum_i var(U_i) = (1/2) dt E_bar, within 4 stderr
    white = 0.5 * 2.0 * E[steady].mean()
    assert abs(s["D_p"]["value"] - white) < 4 * s["D_p"]["stderr"]
    # signs +-1 scaled by a slowly varying amplitude: C4/C2^2 of a two-point distribution is -2,
    # raised by the amplitude's modulation; it must be finite and far from Gaussian-positive
    assert s["C4_C2sq"]["value"] < 0
    assert json.loads(json.dumps(s)) == s                          # JSON-ready
    row = A.flatten_summary(s)
    assert row["T_bub"] == s["T_bub"]["value"] and row["T_bub_err"] == s["T_bub"]["stderr"]
    assert row["physics.stokes"] == 10.0 and row["seed"] == 1

    assert cli.main(["analyze", str(path)]) == 0
    out = capsys.readouterr().out
    assert "bubble period T_bub" in out and "flow state:  bubbling" in out
    assert cli.main(["analyze", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["T_bub"] == s["T_bub"]


def test_summarize_bad_files(tmp_path, capsys):
    from fluidbed_mpi import cli

    rng = np.random.default_rng(22)
    t = np.arange(0.0, 100.0, 2.0)
    M = 6
    z = np.tile(np.linspace(2, 10, M), (t.size, 1))
    # NaN in the velocities: an error naming the dataset and the frame, and exit status 2
    U = 0.1 * rng.standard_normal((t.size, M, 3))
    U[17, 2, 0] = np.nan
    write_trajectory(tmp_path / "nan.h5", t, z, U)
    # (the writer's E, computed from U, is NaN at that frame too and is checked first)
    with pytest.raises(InputError, match="cannot analyse.*nan.h5.*E is not finite.*frame 17"):
        A.summarize(tmp_path / "nan.h5")
    assert cli.main(["analyze", str(tmp_path / "nan.h5")]) == 2
    assert "frame 17" in capsys.readouterr().err
    # too few frames
    write_trajectory(tmp_path / "short.h5", t[:4], z[:4], np.zeros((4, M, 3)))
    with pytest.raises(InputError, match="4 frames, at least 5"):
        A.summarize(tmp_path / "short.h5")
    # dead beds: the state is "dead", the dynamic quantities are not estimated. (a) creep as
    # measured at u_inf = 0.05 (E peaks at 2e-4 while the packing compacts, then decays): no
    # peak above DEAD_E; (b) a burst of E = 5e-3 that dies out to 1e-5: a peak, but the mean E
    # after the minimum that follows it is below DEAD_E
    for name, peak in (("creep", 2e-4), ("burst", 5e-3)):
        E_t = 1e-5 + peak * np.exp(-0.5 * ((t - 10.0) / 4.0) ** 2)
        U = np.zeros((t.size, M, 3))
        U[:, :, [0, 2]] = (rng.choice([-1.0, 1.0], (t.size, M, 2))
                           * np.sqrt(E_t / 2)[:, None, None])
        write_trajectory(tmp_path / f"{name}.h5", t, z, U, init="random")
        s = A.summarize(tmp_path / f"{name}.h5")
        assert s["flow_state"] == "dead", name
        assert s["E_bar"]["value"] < A.DEAD_E
        for key in ("T_bub", "U_bub", "D_p", "mu_e", "C4_C2sq"):
            assert s[key] is None and "dead bed" in s["not_estimated"][key], (name, key)
    assert s["H_rest"] is None and "init = 'random'" in s["not_estimated"]["H_rest"]
    # a file whose velocities are zero while the bed moves (no velocities stored): D_p and the
    # velocity distribution are refused with that reason (E(t) here comes from the positions'
    # stats path: we write a bubbling file, then zero its U)
    import h5py
    path = tmp_path / "nou.h5"
    bubbling_file(path, rng)
    with h5py.File(path, "r+") as f:
        E_saved = f["E"][...]
        f["U"][...] = 0.0
    assert np.any(E_saved > 0)
    s = A.summarize(path)
    for key in ("D_p", "mu_e", "C4_C2sq", "velocity_histogram"):
        assert s[key] is None and "no velocities" in s["not_estimated"][key]
    assert s["T_bub"] is not None                  # E(t) alone still gives the period


def test_summarize_real_trajectory(tmp_path):
    """A real run of the thesis cell (the settled bed of tests/data, 40 steps of 0.1 a/U0, the
    inflow switched on): the summary is finite and its units agree with the raw datasets."""
    from pathlib import Path

    from fluidbed_mpi import cli
    from fluidbed_mpi.io import open_trajectory

    d = np.load(Path(__file__).parent / "data" / "settled_thesis_cell.npz")
    start = tmp_path / "settled.npy"
    np.save(start, d["x"][~d["fixed"]])
    path = tmp_path / "real.h5"
    assert cli.main(["run", "thesis_cell", "--set", "particles.init=file",
                     f"particles.file={start}", "time.t_end=4", "output.every=1",
                     "output.plots=false", "output.xdmf=false", "--output", str(path)]) == 0
    # the bed has just started to move: no first peak of E yet, so the steady state is given
    with pytest.raises(InputError, match="steady-state start"):
        A.summarize(path)
    # the bed has only started to move (E rises from 0 to ~4e-3 U0^2): the test is about units,
    # so the dead-bed threshold is lowered for the velocity statistics to be computed
    s = A.summarize(path, t0=0.0, dead_E=1e-5)
    with open_trajectory(path) as tr:
        t, E, H, U = tr.time, tr.read("E"), tr.read("H"), tr.read("U")
        z = tr.read("positions")[:, ~tr.fixed, 2]
    # units: frames every dt x every = 0.1 a/U0; E in U0^2 is (1/N) sum |U|^2 of the mobile
    # spheres (4.1) and H in a their mean height above the fixed layer at z = 0 (4.2), exactly
    # as stored (rounding only)
    assert s["frames"] == 41 and s["frame_interval"] == pytest.approx(0.1, rel=1e-9)
    assert np.allclose(E, np.mean(np.sum(U ** 2, axis=2), axis=1), rtol=1e-12, atol=0)
    assert np.allclose(H, z.mean(axis=1), rtol=1e-12, atol=0)
    assert s["E_bar"]["value"] == pytest.approx(E.mean(), rel=1e-12)
    assert s["H_bar"]["value"] == pytest.approx(H.mean(), rel=1e-12)
    assert s["var_H"]["value"] == pytest.approx(H.var(), rel=1e-9)
    assert s["H_rest"] is None                 # init = "file": frame 0 is not a settled start
    # the inflow lifts the bed: speeds of a fraction of U0, E well above the dead level
    assert 1e-5 < s["E_bar"]["value"] < 1.0
    assert s["flow_state"] in ("channelling", "bubbling")
    # the velocity statistics: finite, with a finite error (D_p over x and z only: quasi2d)
    for key in ("E_bar", "H_bar", "var_H", "D_p", "mu_e", "C4_C2sq"):
        assert np.isfinite(s[key]["value"]) and np.isfinite(s[key]["stderr"]), key
    assert s["D_p"]["info"]["components"] == [0, 2] and s["D_p"]["value"] > 0
    assert np.all(U[:, :, 1] == 0.0)           # quasi-2D: no y velocity
    assert s["mu_e"]["value"] == pytest.approx(0.3 / s["D_p"]["value"], rel=1e-12)
    assert "T_bub" in s["not_estimated"] and "U_bub" in s["not_estimated"]


def test_summarize_3d_and_t0(tmp_path):
    # motion = "3d": D_p sums all three components, each carrying a third of E (white noise:
    # (1/2) dt var per component)
    rng = np.random.default_rng(23)
    path = tmp_path / "bub3d.h5"
    t, E, _ = bubbling_file(path, rng, motion="3d", cycles=6)
    s = A.summarize(path)
    assert s["D_p"]["info"]["components"] == [0, 1, 2]
    steady = t >= s["t0"]
    for axis, part in s["D_p"]["info"]["by_component"].items():
        assert abs(part["value"] - 0.5 * 2.0 * E[steady].mean() / 3) < 4 * part["stderr"], axis
    # a given t0 is used as given, and one outside the run is refused
    assert A.summarize(path, t0=100.0)["t0_rule"] == "given"
    with pytest.raises(InputError, match="t0 = 5000 a/U0 is outside the run"):
        A.summarize(path, t0=5000.0)


def test_a_bed_that_reaches_the_top_of_the_box_is_flagged(tmp_path):
    # the same bubbling bed (H = 10 +- 2, spheres spread +-3 a about H) in a box of Lz = 40 (no
    # warning) and Lz = 16, where its top sphere (1 of 8) comes within 3 a of the periodic image
    # of the fixed layer whenever H > 10: in about half the steady frames
    from fluidbed_mpi.analysis.observables import summarize
    rng = np.random.default_rng(21)
    bubbling_file(tmp_path / "free.h5", rng)
    free = summarize(tmp_path / "free.h5")
    assert not any("top of the box" in w for w in free["warnings"])
    rng = np.random.default_rng(21)
    bubbling_file(tmp_path / "low.h5", rng, Lz=16.0)
    low = summarize(tmp_path / "low.h5")
    msg = [w for w in low["warnings"] if "top of the box" in w]
    assert len(msg) == 1 and "Lz = 16 a" in msg[0]
    frac = float(msg[0].split("box in ")[1].split(" %")[0])
    assert 35 <= frac <= 65
