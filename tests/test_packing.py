"""Equilibrium hard-sphere configurations from `random_hard_spheres` (issue 12, part 5).

The references are independent of the generator: the Carnahan-Starling contact value (spheres),
Henderson's contact value (disks), and the Percus-Yevick g(r) computed from the closed-form P-Y
direct correlation function through the Ornstein-Zernike equation (`percus_yevick_rdf`, itself
checked here against the exact P-Y contact value and compressibility).  Error bars come from
the spread of independent configurations (independent seeds), never from a tuned constant.
"""
import numpy as np
import pytest

import fluidbed_mpi as fb
from fluidbed_mpi.errors import InputError
from fluidbed_mpi.geometry import Box, image_pairs, min_separation
from fluidbed_mpi.dynamics.packing import (carnahan_starling_contact, henderson_disk_contact,
                                  percus_yevick_rdf, random_hard_spheres)


def pair_distribution(configs, L, edges, planar=False):
    """g(r) per configuration, shape (n_configs, n_bins), from the image-pair counts.

    Directed pairs (i -> j and j -> i) over every periodic image; normalised by the ideal-gas
    count N (N - 1)/V x shell volume (canonical ensemble), so g -> 1 at large r.  planar:
    disks in the x-z plane (all y equal), y-images dropped, shells are annuli, V is the area.
    """
    b = Box(tuple(L))
    out = []
    for x in configs:
        n = len(x)
        i, j, r = image_pairs(x, b, edges[-1])
        if planar:
            r = r[np.abs(r[:, 1]) < 1e-9]
            shell, vol = np.pi * np.diff(edges ** 2), L[0] * L[2]
        else:
            shell, vol = 4.0 * np.pi / 3.0 * np.diff(edges ** 3), float(np.prod(L))
        d = np.sqrt(np.einsum("ij,ij->i", r, r))
        cnt = np.histogram(d, edges)[0]
        out.append(cnt / (n * (n - 1) / vol * shell))
    return np.array(out)


def contact_value(g_bins, edges):
    """g(2+) extrapolated from the bins over [2, 2.1]: a straight line through ln g."""
    rc = 0.5 * (edges[1:] + edges[:-1]) - 2.0
    slope, icpt = np.polyfit(rc, np.log(g_bins), 1)
    return float(np.exp(icpt))


def block_contact(gs, edges, blocks=8):
    """Mean and standard error of the contact value over `blocks` groups of configurations."""
    est = [contact_value(gb.mean(axis=0), edges) for gb in np.array_split(gs, blocks)]
    return float(np.mean(est)), float(np.std(est, ddof=1) / np.sqrt(blocks))


CONTACT_EDGES = np.linspace(2.0, 2.1, 6)


def py_bin_means(edges, phi, planar=False):
    """Shell averages of the P-Y g(r) over the bins (the same weighting as a histogram)."""
    out = []
    for a, b in zip(edges[:-1], edges[1:]):
        r = np.linspace(a, b, 201)
        w = r if planar else r * r
        out.append(np.trapz(percus_yevick_rdf(r, phi) * w, r) / np.trapz(w, r))
    return np.array(out)


def spheres(phi, n, seeds):
    L = (n * 4 * np.pi / 3 / phi) ** (1 / 3)
    return [random_hard_spheres(n, L, seed=s) for s in seeds], (L, L, L)


# --------------------------------------------------------------------------- references

@pytest.mark.parametrize("phi", [0.1, 0.3, 0.45])
def test_percus_yevick_reference_is_exact_where_known(phi):
    # the P-Y g(r) has the closed-form contact value (1 + phi/2)/(1 - phi)^2 and the P-Y
    # compressibility S(0) = 1 + n int h = (1 - phi)^4 / (1 + 2 phi)^2 (Wertheim 1963); the
    # Richardson-extrapolated transform reaches both to <1e-4 (measured 1e-8 .. 6e-6 and 4e-5:
    # tolerances 1e-4 and 2e-4 leave room for the interpolation between grid points)
    assert percus_yevick_rdf(2.0, phi) == pytest.approx((1 + phi / 2) / (1 - phi) ** 2, abs=1e-4)
    r = np.linspace(2.0, 60.0, 290001)
    h = percus_yevick_rdf(r, phi) - 1.0
    S0 = 1.0 + 3 * phi / (4 * np.pi) * (np.trapz(4 * np.pi * r * r * h, r) - 4 * np.pi * 8 / 3)
    assert S0 == pytest.approx((1 - phi) ** 4 / (1 + 2 * phi) ** 2, abs=2e-4)
    assert percus_yevick_rdf(1.9, phi) == 0.0 and percus_yevick_rdf(40.0, phi) == pytest.approx(1.0, abs=1e-4)


def test_percus_yevick_far_field_mean_low_density_limit():
    # exact to O(phi^2): g = 1 + n V_overlap(r) for 2 < r < 4, V the lens of two spheres of
    # radius 2, gives 1 - 5 phi + 3 phi int_2^4 r (phi/16)(8 + r)(4 - r)^2 dr = 1 - 5 phi
    # + 13.2 phi^2 (the integral is 70.4); Richardson from phi = 0.002, 0.004 removes the
    # O(phi^3) term (c3 ~ -22 measured at 0.1: a residual ~1e-3 after extrapolation), the
    # quadrature error (~1e-8 in <U>) is < 0.01 in the coefficient at phi = 0.002
    from fluidbed_mpi.dynamics.packing import percus_yevick_far_field_mean as m
    c = [(m(p) - 1 + 5 * p) / p ** 2 for p in (0.002, 0.004)]
    assert 2 * c[0] - c[1] == pytest.approx(13.2, abs=0.05)     # (3.84) would give 13.0


# --------------------------------------------------------------------------- 3-D hard spheres

@pytest.mark.parametrize("phi", [0.1, 0.2, 0.3])
def test_contact_value_is_carnahan_starling(phi):
    # 40 independent configurations of 500 spheres; the contact value extrapolated over
    # (measured: 1.276 +- 0.031, 1.799 +- 0.069, 2.497 +- 0.056 against CS 1.303, 1.758, 2.478)
    # 2 <= r < 2.1, its error bar from 8 blocks of 5 configurations.  The estimator's own bias
    # (a straight line through ln g over a curved g) is measured on the P-Y g(r) binned the same
    # way and added to the tolerance, with 3.5 standard errors of sampling
    gs = pair_distribution(*spheres(phi, 500, range(40)), CONTACT_EDGES)
    g0, se = block_contact(gs, CONTACT_EDGES)
    bias = abs(contact_value(py_bin_means(CONTACT_EDGES, phi), CONTACT_EDGES)
               - percus_yevick_rdf(2.0, phi))
    cs = float(carnahan_starling_contact(phi))
    assert abs(g0 - cs) < 3.5 * se + bias, (g0, se, bias, cs)
    assert se < 0.06 * cs                 # the test has power: measured se 2-5 % of g(2+)
    # and the generator's old defect is gone: the push-apart placement alone is far off
    x0 = [random_hard_spheres(500, spheres(phi, 500, [])[1], seed=s, mc_sweeps=0, start="random") for s in range(3)]
    g_push = pair_distribution(x0, spheres(phi, 500, [])[1], CONTACT_EDGES).mean(axis=0)[0]
    assert g_push > cs + 10 * se                 # measured: 12.7 at phi = 0.3 (CS 2.48)


def test_pair_distribution_is_percus_yevick_at_phi_0_3():
    phi = 0.3
    edges = np.linspace(2.0, 4.0, 21)
    configs, L = spheres(phi, 500, range(100, 140))
    gs = pair_distribution(configs, L, edges)
    # the 40 configurations are independent (own seeds): their spread is the error bar
    g, se = gs.mean(axis=0), gs.std(axis=0, ddof=1) / np.sqrt(len(gs))
    py = py_bin_means(edges, phi)
    dev = (g - py) / se
    # beyond the contact bin P-Y is accurate to ~0.01-0.02 at phi 0.3 (its contact error
    # decays within ~0.1 a); the sampling error of a 0.1-wide bin is 0.5-1.5 %: every bin from
    # r = 2.1 on within 4 standard errors (t with 39 degrees of freedom: P(|t| > 4) = 3e-4 a
    # bin; measured: at most 2.8 here, 3.5 with seeds 200-239)
    far = edges[:-1] >= 2.1 - 1e-9
    assert np.all(np.abs(dev[far]) < 4.0), np.round(dev, 1)
    # at contact P-Y is known to be low (2.35 against the Carnahan-Starling 2.48, the value
    # simulations give): the measured first bin lies above P-Y, by less than the CS-PY gap
    gap = carnahan_starling_contact(phi) - percus_yevick_rdf(2.0, phi)
    assert 0 < g[0] - py[0] < gap + 3 * se[0], (g[0], py[0], se[0])


def test_no_overlaps_and_options_respected():
    for n, L, kw in ((300, (14.0, 14.0, 14.0), {}),                         # phi 0.46
                     (200, (20.0, 20.0, 20.0), dict(min_gap=0.3)),
                     (150, (20.0, 20.0, 40.0), dict(z_range=(5.0, 25.0))),
                     (120, (34.0, 2.0, 30.0), dict(quasi2d=True, z_range=(3.0, 27.0)))):
        x = random_hard_spheres(n, L, seed=3, **kw)
        b = Box(L)
        dmin = 2.0 + kw.get("min_gap", 0.0)
        i, j, r = image_pairs(x, b, dmin)
        keep = i != j                               # a sphere may touch its own image (Ly = 2)
        assert not keep.any() or np.sqrt((r[keep] ** 2).sum(1)).min() >= dmin * (1 - 1e-12)
        assert np.all((x >= 0) & (x < np.array(L)))
        if "z_range" in kw:
            assert x[:, 2].min() >= kw["z_range"][0] and x[:, 2].max() <= kw["z_range"][1]
        if kw.get("quasi2d"):
            assert np.all(x[:, 1] == L[1] / 2)
    _, _, d = min_separation(random_hard_spheres(300, 14.0, seed=9), Box((14.0,) * 3))
    assert d >= 2.0 * (1 - 1e-12)


def test_deterministic_from_the_seed():
    a = random_hard_spheres(200, 16.0, seed=11)
    b = random_hard_spheres(200, 16.0, seed=11)
    assert a.tobytes() == b.tobytes()
    c = random_hard_spheres(200, 16.0, seed=12)
    assert not np.array_equal(a, c)
    q1 = random_hard_spheres(80, (30.0, 2.0, 30.0), seed=2, quasi2d=True)
    q2 = random_hard_spheres(80, (30.0, 2.0, 30.0), seed=2, quasi2d=True)
    assert q1.tobytes() == q2.tobytes()


def test_step_adapts_to_the_target_acceptance():
    # the step is adapted over the first half of the sweeps, held fixed in the second, where the
    # acceptance is measured: it must lie in the documented 30-50 % band
    for phi in (0.1, 0.3):
        L = (400 * 4 * np.pi / 3 / phi) ** (1 / 3)
        _, info = random_hard_spheres(400, L, seed=1, return_info=True, mc_sweeps=200)
        assert (0.3 <= info["mc_acceptance"] <= 0.5
                or info["mc_step"] == fb.dynamics.packing.MC_MAX_STEP), info
    _, info = random_hard_spheres(400, 20.0, seed=1, return_info=True, mc_sweeps=200)
    assert 0.3 <= info["mc_acceptance"] <= 0.5, info


def test_bad_mc_options_name_the_field():
    for bad in (-1, 2.5, True):
        with pytest.raises(InputError, match="mc_sweeps"):
            random_hard_spheres(10, 10.0, mc_sweeps=bad)
    with pytest.raises(InputError, match="start"):
        random_hard_spheres(10, 10.0, start="fcc")
    with pytest.raises(InputError, match="min_gap"):
        random_hard_spheres(10, 10.0, min_gap=-0.1)
    with pytest.raises(InputError, match="phi"):
        percus_yevick_rdf(2.0, 0.7)


# --------------------------------------------------------------------------- 2-D hard disks

@pytest.mark.parametrize("eta, n_configs", [(0.3, 48), (0.45, 24)])
def test_quasi2d_disks_contact_value_is_henderson(eta, n_configs):
    # quasi-2D placement (all centres at y = Ly/2) is the hard-disk problem: in-plane moves only.
    # 800 disks a configuration, error bar from 8 blocks.  No closed-form disk g(r) to measure
    # the extrapolation bias on; in 3-D it is < 2e-4 at contact values 1.3-2.5 (the P-Y check
    # above), negligible against the sampling error here (3-4 %), so the tolerance is 3.5
    # standard errors (t with 7 degrees of freedom: P(|t| > 3.5) = 1 %).  Measured here: 1.7 and
    # 2.3 standard errors; with 96 configurations at eta 0.45: 2.654 +- 0.036 (Henderson 2.655)
    n = 800
    Lx = Lz = np.sqrt(n * np.pi / eta)
    L = (Lx, 2.0, Lz)
    xs = [random_hard_spheres(n, L, seed=s, quasi2d=True) for s in range(n_configs)]
    assert all(np.all(x[:, 1] == 1.0) for x in xs)
    gs = pair_distribution(xs, L, CONTACT_EDGES, planar=True)
    g0, se = block_contact(gs, CONTACT_EDGES)
    hd = float(henderson_disk_contact(eta))
    assert abs(g0 - hd) < 3.5 * se, (g0, se, hd)
    assert se < 0.05 * hd                 # the test has power: a 15 % error would fail it


@pytest.mark.mpi
def test_same_configuration_on_every_rank():
    # computed serially from the seed on each rank (no communication): every rank holds the
    # same bytes (run under mpirun -n 2 by scripts/test.sh)
    import hashlib
    from mpi4py import MPI
    x = random_hard_spheres(300, 15.0, seed=5)
    digest = hashlib.sha256(x.tobytes()).hexdigest()
    assert len(set(MPI.COMM_WORLD.allgather(digest))) == 1
