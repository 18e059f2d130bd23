"""Correctness of the far-field speed-ups: reproducible FFTW_MEASURE plans, the spatially
ordered real-space matrix, the per-size FFT cost model (docs/farfield_benchmarks.md §0)."""
import os
import subprocess
import sys

import numpy as np
import pytest
from mpi4py import MPI
from petsc4py import PETSc

import fluidbed_mpi as fb
from fluidbed_mpi.farfield import parameters as ep
from fluidbed_mpi.distribution import ParticleLayout
from fluidbed_mpi.geometry import Box

_FFT_SCRIPT = """
import hashlib, os, sys
import numpy as np
from fluidbed_mpi.farfield.fft import SerialFFT
fft = SerialFFT((30, 24, 20), os.environ.get("FB_TEST_DTYPE", "float64"))
data = np.random.default_rng(0).standard_normal((3, 30, 24, 20))
for c in range(3):
    fft.real[c][...] = data[c]
fft.forward()
spec = np.concatenate([s.ravel() for s in fft.spec])
fft.backward()
back = np.concatenate([r.ravel() for r in fft.real])
print(hashlib.sha1(spec.tobytes() + back.tobytes()).hexdigest())
np.save(sys.argv[1], spec)
"""


def _run_fft(tmp_path, tag, **env):
    e = dict(os.environ, **env)
    e["PYTHONPATH"] = os.pathsep.join([os.path.dirname(os.path.dirname(os.path.abspath(fb.__file__))),
                                       e.get("PYTHONPATH", "")])
    out = tmp_path / f"{tag}.npy"
    r = subprocess.run([sys.executable, "-c", _FFT_SCRIPT, str(out)], env=e, capture_output=True,
                       text=True, check=True)
    return r.stdout.strip().splitlines()[-1], np.load(out)


def test_measured_plans_reproducible_across_processes(tmp_path):
    # a restart (new process) must rebuild bit-identical plans from the wisdom file
    w = str(tmp_path / "wisdom.txt")
    h1, s1 = _run_fft(tmp_path, "a", FLUIDBED_FFTW_WISDOM=w)
    assert os.path.exists(w)
    h2, _ = _run_fft(tmp_path, "b", FLUIDBED_FFTW_WISDOM=w)
    h3, _ = _run_fft(tmp_path, "c", FLUIDBED_FFTW_WISDOM=w)
    assert h1 == h2 == h3
    # ESTIMATE plans (no file) agree to round-off
    _, se = _run_fft(tmp_path, "e", FLUIDBED_FFTW_PLANNER="estimate")
    assert np.max(np.abs(se - s1)) <= 1e-12 * np.max(np.abs(s1))


def test_single_precision_plans_have_their_own_wisdom(tmp_path):
    # fftwf keeps separate wisdom: a file of its own (suffix .f32), reproducible the same way,
    # and the float32 transform agrees with the float64 one to float32 round-off
    w = str(tmp_path / "wisdom.txt")
    h1, s1 = _run_fft(tmp_path, "a", FLUIDBED_FFTW_WISDOM=w, FB_TEST_DTYPE="float32")
    assert os.path.exists(w + ".f32") and not os.path.exists(w)
    assert s1.dtype == np.complex64
    h2, _ = _run_fft(tmp_path, "b", FLUIDBED_FFTW_WISDOM=w, FB_TEST_DTYPE="float32")
    assert h1 == h2
    _, sd = _run_fft(tmp_path, "d", FLUIDBED_FFTW_WISDOM=w)
    assert os.path.exists(w)
    # 14400 points per transform: float32 round-off ~ eps sqrt(log n) of the largest values
    assert np.max(np.abs(s1 - sd)) <= 2e-6 * np.max(np.abs(sd))


@pytest.mark.mpi
def test_spatially_ordered_real_space_matches_plain():
    from fluidbed_mpi.farfield.real import assemble_real_operator, assemble_real_space
    x = fb.random_hard_spheres(300, (16.0, 12.0, 20.0), seed=3)
    box = Box((16.0, 12.0, 20.0))
    params = fb.choose_parameters(box.L, 300, 1e-6)
    # a layout in the spheres' own (random) order within the ranks: the operator is assembled
    # in spatial order and wrapped; from_positions' layout is spatial already (no wrapper)
    spatial = ParticleLayout.from_positions(PETSc.COMM_WORLD, x, box.L)
    owner = np.floor(x[:, 0] / box.L[0] * spatial.size).astype(np.int64).clip(0, spatial.size - 1)
    lay = ParticleLayout(PETSc.COMM_WORLD, owner)
    assert np.array_equal(np.sort(lay.owned), np.sort(spatial.owned))
    C = assemble_real_operator(spatial, x, box, params)
    assert C.getType() != "python"
    C.destroy()
    # ... and a layout whose rank 0 alone is in spatial order (on 2 ranks): every rank must
    # still take the wrapped path together
    from fluidbed_mpi.distribution import spatial_order
    sp = spatial_order(x, box.L)
    shuffled = np.random.default_rng(1).permutation(300)
    mixed = ParticleLayout(PETSc.COMM_WORLD, owner,
                           np.concatenate([sp[owner[sp] == 0], shuffled[owner[shuffled] != 0]]))
    for lay in ([lay, mixed] if spatial.size > 1 else [lay]):
        A = assemble_real_space(lay, x, box, params)
        B = assemble_real_operator(lay, x, box, params)
        try:
            assert B.getType() == "python"
            v, ya, yb = lay.create_vec(), lay.create_vec(), lay.create_vec()
            v.setArray(lay.local_from_global(np.random.default_rng(0).standard_normal((300, 3))).reshape(-1))
            A.mult(v, ya)
            B.mult(v, yb)
            d = float(np.max(np.abs(ya.getArray() - yb.getArray()))) if lay.n_local else 0.0
            s = float(np.max(np.abs(ya.getArray()))) if lay.n_local else 0.0
            # same blocks, summed in another order
            assert MPI.COMM_WORLD.allreduce(d, op=MPI.MAX) <= 1e-13 * MPI.COMM_WORLD.allreduce(s, op=MPI.MAX)
            for w in (v, ya, yb):
                w.destroy()
        finally:
            A.destroy()
            B.destroy()


def test_fast_fft_sizes():
    for m in (5, 17, 100, 161, 175, 333):
        n = ep.fast_fft_size(m)
        assert m <= n <= max(1.25 * m, m + 2)
        a, b, c, d = ep._factor_counts(n)
        assert d <= 1 and not (b >= 3 and d >= 1)
    # the modelled FFT cost never exceeds the smallest admissible size's
    for m in range(8, 400, 7):
        n = ep.fast_fft_size(m)
        n0 = ep.nice_fft_size(m)
        if ep._factor_counts(n0)[3] <= 1:
            assert n * ep.fft_size_factor(n) <= n0 * ep.fft_size_factor(n0) + 1e-9
