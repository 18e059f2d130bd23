"""Bubble detection in the coarse-grained volume fraction (fluidbed_mpi.analysis.voids).

Synthetic configurations with known answers: a jittered lattice bed with a spherical cavity
(one bubble, where it was cut out; also across the periodic x face), the same bed without one and
equilibrium hard-sphere suspensions (no bubbles), a cavity rising at a known speed (its rise
velocity), and the freeboard above a bed (not a bubble).
"""
import math

import numpy as np
import pytest

from fluidbed_mpi.analysis.voids import (bubble_statistics, find_bubbles,
                                         local_volume_fraction, track_bubbles)
from fluidbed_mpi.dynamics.packing import random_hard_spheres
from fluidbed_mpi.errors import InputError

BOX = (24.2, 24.2, 60.0)          # 11 lattice sites of 2.2 a across: periodic without a seam


def lattice_bed(seed=1, a=2.2, ztop=25.0, jitter=0.1, box=BOX):
    """Simple cubic lattice (spacing a: phi = (4 pi/3)/a^3 = 0.39) filling 1 <= z < ztop."""
    rng = np.random.default_rng(seed)
    g = [np.arange(a / 2, box[0], a), np.arange(a / 2, box[1], a), np.arange(1.0, ztop, a)]
    x = np.stack(np.meshgrid(*g, indexing="ij"), -1).reshape(-1, 3)
    return x + rng.uniform(-jitter, jitter, x.shape)


def cut_cavity(x, centre, radius, box=BOX):
    d = x - np.asarray(centre)
    d[:, :2] -= np.asarray(box[:2]) * np.round(d[:, :2] / np.asarray(box[:2]))
    return x[(d ** 2).sum(1) > radius ** 2]


def test_volume_fraction_conserves_the_spheres_volume():
    x = lattice_bed()
    phi = local_volume_fraction(x, BOX)
    h = np.asarray(BOX) / np.asarray(phi.shape)
    # the Gaussian is wrapped in x, y and cut at z = 0 and Lz: the bed's lowest layer (z = 1,
    # 0.67 widths from the bottom) loses the tail below z = 0, at most 1/11 layers x 25 % = 2.3 %
    total = phi.sum() * np.prod(h)
    assert total == pytest.approx(x.shape[0] * 4 * math.pi / 3, rel=0.03)
    assert total <= x.shape[0] * 4 * math.pi / 3 * (1 + 1e-12)


@pytest.mark.parametrize("centre", [(12.1, 12.1, 12.0), (0.5, 12.1, 12.0)])  # inside; across x
def test_one_cavity_is_one_bubble_where_it_was_cut(centre):
    R = 5.0
    b = find_bubbles(cut_cavity(lattice_bed(), centre, R), BOX)
    assert b["volume"].size == 1
    d = b["centroid"][0] - np.asarray(centre)
    d[:2] -= np.asarray(BOX[:2]) * np.round(d[:2] / np.asarray(BOX[:2]))
    # the centroid of a grid of 1 a cells around a cavity cut from a lattice of 2.2 a: within
    # half a lattice spacing
    assert np.abs(d).max() < 1.1
    # no centres within R: the Gaussian (1.5 a) blurs the edge, and the void cells (phi < 0.3 of
    # the bed's) are those well inside it: measured r_eq = R - 0.9; a radius within 1.5 a of R
    # and below it
    assert R - 1.5 < b["radius"][0] < R
    assert b["phi_bed"] == pytest.approx((4 * math.pi / 3) / 2.2 ** 3, rel=0.05)


def test_uniform_beds_have_no_bubbles():
    assert find_bubbles(lattice_bed(), BOX)["volume"].size == 0
    # equilibrium hard spheres (periodic cube): no void of 8 sphere volumes at phi 0.3-0.5
    for phi in (0.3, 0.5):
        n = int(round(phi * 20.0 ** 3 / (4 * math.pi / 3)))
        for seed in range(2):
            x = random_hard_spheres(n, (20.0, 20.0, 20.0), seed=seed)
            assert find_bubbles(x, (20.0, 20.0, 20.0))["volume"].size == 0, (phi, seed)


def test_freeboard_is_not_a_bubble_but_a_cavity_under_it_is():
    x = lattice_bed(ztop=25.0)                 # the bed fills z < 25, the freeboard above
    assert find_bubbles(x, BOX)["volume"].size == 0
    b = find_bubbles(cut_cavity(x, (12.1, 12.1, 15.0), 5.0), BOX)
    assert b["volume"].size == 1
    # a cavity open to the freeboard joins it: not a bubble any more (it has erupted)
    assert find_bubbles(cut_cavity(x, (12.1, 12.1, 24.0), 5.0), BOX)["volume"].size == 0


def test_rising_cavity_gives_its_rise_velocity():
    v = 0.5                                    # U0
    t = np.arange(0.0, 21.0, 1.0)              # frames every 1 a/U0
    x = lattice_bed(ztop=45.0)
    frames = [cut_cavity(x, (12.1, 12.1, 10.0 + v * tt), 5.0) for tt in t]
    st = bubble_statistics(t, frames, BOX)         # frames of different N: a list
    assert st["fraction_with_bubbles"] == 1.0
    assert st["tracks"] == 1
    # one track: its stderr is undefined, so rise_velocity needs >= 2 tracks
    assert st["rise_velocity"] is None
    tracks = track_bubbles(t, [find_bubbles(f, BOX) for f in frames], BOX)
    assert len(tracks) == 1
    slope = np.polyfit(tracks[0]["t"], tracks[0]["centroid"][:, 2], 1)[0]
    # the centroid moves with the lattice-discretised cavity: sites enter and leave in layers of
    # 2.2 a, so the centroid jitters by ~0.3 a about the true line; over 20 a/U0 the slope is
    # good to ~0.3 * sqrt(12) / 20 / sqrt(21) = 1 % (measured error below 2 %): 5 %
    assert slope == pytest.approx(v, rel=0.05)


def test_two_rising_cavities_give_the_mean_rise_velocity():
    t = np.arange(0.0, 11.0, 1.0)
    x = lattice_bed(ztop=45.0)
    frames = [cut_cavity(cut_cavity(x, (6.0, 6.0, 8.0 + 0.4 * tt), 4.5),
                         (18.0, 18.0, 12.0 + 0.6 * tt), 4.5) for tt in t]
    fr = [find_bubbles(f, BOX) for f in frames]
    assert all(f["volume"].size == 2 for f in fr)
    tracks = track_bubbles(t, fr, BOX)
    slopes = sorted(np.polyfit(tr["t"], tr["centroid"][:, 2], 1)[0] for tr in tracks)
    assert len(tracks) == 2
    # same discretisation jitter as above over half the time: 10 %
    assert slopes == pytest.approx([0.4, 0.6], rel=0.1)


def test_bad_input_names_the_problem():
    with pytest.raises(InputError, match="positions"):
        find_bubbles(np.full((3, 3), np.nan), BOX)
    with pytest.raises(InputError, match="void_fraction"):
        find_bubbles(lattice_bed(), BOX, void_fraction=1.5)
    with pytest.raises(InputError, match="box"):
        local_volume_fraction(lattice_bed(), (1.0, -1.0, 2.0))
    with pytest.raises(InputError, match="shape"):
        bubble_statistics(np.arange(3.0), np.zeros((2, 5, 3)), BOX)


def cut_column(x, centre_xy, radius, box=BOX):
    """Remove the spheres of a vertical column (a channel through the whole bed)."""
    d = x[:, :2] - np.asarray(centre_xy)
    d -= np.asarray(box[:2]) * np.round(d / np.asarray(box[:2]))
    return x[(d ** 2).sum(1) > radius ** 2]


def test_column_uniformity_sees_a_lasting_channel_and_not_moving_voids():
    from fluidbed_mpi.analysis.voids import column_uniformity
    # a lattice of spacing 2 a on the grid of 1 a cells (the 2.2 a lattice of the other tests
    # beats against the grid: a 12-cell modulation of +-15 % that the smoothing keeps)
    box = (24.0, 24.0, 60.0)

    def bed(seed):
        return lattice_bed(seed=seed, a=2.0, box=box)

    # a uniform bed (a new jitter each frame): every column has the bed's volume fraction
    # (measured: min/mean 0.955, std/mean 0.015)
    uni = column_uniformity([bed(s) for s in range(6)], box)
    assert uni["min_over_mean"] > 0.9 and uni["std_over_mean"] < 0.03
    assert uni["phi_mean"] == pytest.approx((4 * math.pi / 3) / 2.0 ** 3, rel=0.05)
    # interior: from the floor (3 a) to the bed's surface (~ztop 25 a, cells of 1 a) less 3 a
    assert uni["z_range"][0] == 3.0 and 20.0 < uni["z_range"][1] < 23.0
    # a channel of radius 3 a through the whole bed, in the same place in every frame: its
    # columns are nearly empty on average (the 1.5 a smoothing fills its centre to ~1/3 of the
    # bed's volume fraction: measured 0.36), and the time average is as non-uniform as a frame
    chan = column_uniformity([cut_column(bed(s), (12.0, 12.0), 3.0, box) for s in range(6)], box)
    assert chan["min_over_mean"] < 0.5
    assert chan["std_over_mean"] > 0.9 * chan["frame_std_over_mean"]
    # the same hole in a new place every frame (bubbles passing, not a channel): each frame is
    # as non-uniform, the time average much less (measured: min 0.885, std 0.051 against 0.153
    # in one frame)
    rng = np.random.default_rng(3)
    mov = column_uniformity([cut_column(bed(s), rng.uniform(0, 24.0, 2), 3.0, box)
                             for s in range(6)], box)
    assert mov["frame_std_over_mean"] > 0.8 * chan["frame_std_over_mean"]
    assert mov["std_over_mean"] < 0.6 * mov["frame_std_over_mean"]
    assert mov["min_over_mean"] > 0.8
    # no interior: a bed 4 a deep has none above the floor and below its surface less 3 a
    with pytest.raises(InputError, match="no interior"):
        column_uniformity([lattice_bed(ztop=4.0, a=2.0, box=box)], box)
    with pytest.raises(InputError, match="no frames"):
        column_uniformity([], box)
