"""Distributed real-to-complex 3-D FFTs of three grid components, on x-slabs.

The reciprocal Ewald operator transforms three real fields (the force
components) forward and three back per apply.  Three implementations share
one interface (``real``, ``spec``: lists of the three local arrays;
``real_planes``: the owned x-planes; ``spec_slices``: the local spectral block;
``buffers``: any other work arrays, for the caller to touch once at set-up;
``forward()``, ``backward()``, ``destroy()``), in float64 or float32 (``dtype``):

* `SerialFFT`, one rank: one FFTW 3-D plan per component and direction.
* `SlabFFT`, several ranks: real space in x-slabs, spectral space in y-slabs.
  Forward = batched 2-D r2c FFT over (y, z) of the owned x-planes, a global
  transpose (one Alltoallv per component, received straight into the
  spectral array), batched in-place 1-D FFT along x; backward in reverse.
  Against mpi4py-fft's PFFT (1-D transforms, transposes through derived
  datatypes) this was 25-30 % faster at 168^3 on 2 ranks and needs three
  arrays per component instead of about six (docs/farfield_benchmarks.md).
* `PencilFFT`, fallback through mpi4py-fft when a slab split is impossible
  (fewer x- or y-planes than ranks).

Planner: FFTW_MEASURE (1.3-2x faster transforms than FFTW_ESTIMATE at the
N = 1e5 grids, docs/farfield_benchmarks.md), made reproducible with an FFTW
*wisdom file*.  MEASURE times candidate algorithms and may pick a different
one in each process, which changes the last bits of the result; so every
process imports the wisdom file before planning, plans (problems found in the
file get exactly the recorded algorithm, new ones are measured) and writes the
merged wisdom back, all under an exclusive lock on the file (`planning`).  The
first run on a machine measures; every later process, e.g. a restart, rebuilds
bit-identical plans from the file.  The file is ``$FLUIDBED_FFTW_WISDOM`` or
``$XDG_CACHE_HOME/fluidbed_mpi/fftw_wisdom_<host>.txt`` (default cache
``~/.cache``); ``FLUIDBED_FFTW_PLANNER=estimate`` (or a wisdom path that cannot
be written) falls back to FFTW_ESTIMATE, deterministic without any file.
The backward transform is normalised by 1/(M0 M1 M2).
"""
from __future__ import annotations

import contextlib
import fcntl
import os
import socket
import tempfile

import numpy as np
from mpi4py import MPI
from mpi4py_fft import PFFT, fftw, newDistArray
from mpi4py_fft.fftw import fftw_xfftn as _fftw_double
from mpi4py_fft.fftw import fftwf_xfftn as _fftw_single

_ESTIMATE = (fftw.FFTW_ESTIMATE,)
_PLANNERS = {"estimate": fftw.FFTW_ESTIMATE, "measure": fftw.FFTW_MEASURE, "patient": fftw.FFTW_PATIENT}


#: the two precisions the transforms come in: real dtype -> (complex dtype, FFTW library
#: module of mpi4py-fft, MPI datatype of a complex value, wisdom-file suffix); single
#: precision (fftwf) serves the looser far fields, see farfield.parameters.SINGLE_PRECISION_MIN_TOL
PRECISIONS = {
    np.dtype(np.float64): (np.dtype(np.complex128), _fftw_double, MPI.C_DOUBLE_COMPLEX, ""),
    np.dtype(np.float32): (np.dtype(np.complex64), _fftw_single, MPI.C_FLOAT_COMPLEX, ".f32"),
}


def _precision(dtype):
    dtype = np.dtype(dtype)
    if dtype not in PRECISIONS:
        raise ValueError(f"FFT dtype {dtype}: allowed float64, float32")
    return dtype


def wisdom_path(dtype=np.float64):
    """Path of the FFTW wisdom file (see the module docstring) of the transforms in ``dtype``
    (fftw and fftwf keep separate wisdom; the single-precision file has the suffix .f32);
    None: no file (ESTIMATE plans)."""
    suffix = PRECISIONS[_precision(dtype)][3]
    p = os.environ.get("FLUIDBED_FFTW_WISDOM")
    if p is not None:
        return (p + suffix) if p else None
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "fluidbed_mpi", f"fftw_wisdom_{socket.gethostname()}.txt{suffix}")


@contextlib.contextmanager
def planning(dtype=np.float64):
    """Context for creating FFTW plans in ``dtype`` (float64: fftw, float32: fftwf)
    reproducibly; yields the planner flags to use.

    With a usable wisdom file: lock it (exclusive, so concurrent processes
    never measure the same problem twice with different outcomes), import it,
    yield (FFTW_MEASURE,) (or $FLUIDBED_FFTW_PLANNER's), then export the merged
    wisdom atomically (temporary file + rename) and unlock.  Otherwise yield
    (FFTW_ESTIMATE,).  Not collective: every rank plans its own local transforms.
    """
    dtype = _precision(dtype)
    lib = PRECISIONS[dtype][1]
    planner = os.environ.get("FLUIDBED_FFTW_PLANNER", "measure").lower()
    path = wisdom_path(dtype)
    if planner not in _PLANNERS or planner == "estimate" or path is None:
        yield _ESTIMATE
        return
    folder = os.path.dirname(os.path.abspath(path))
    try:
        os.makedirs(folder, exist_ok=True)
        lock = open(path + ".lock", "a")
    except OSError:
        lock = None
    if lock is None or not os.access(folder, os.W_OK):
        # the measured plans could not be recorded for a restart: stay deterministic
        if lock is not None:
            lock.close()
        yield _ESTIMATE
        return
    with lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX)
        except OSError:             # e.g. a file system without locks
            yield _ESTIMATE
            return
        try:
            if os.path.exists(path):
                # FFTW rejects wisdom (import returns 0) until its planner has been set up by a
                # first plan in this process: make a trivial one first
                fftw.rfftn(aligned_empty((4,), dtype), axes=(0,), flags=_ESTIMATE)
                # merged into this process's wisdom; an unreadable file is replaced below
                lib.import_wisdom(bytearray(path, "utf-8"))
            yield (_PLANNERS[planner],)
            fd, tmp = tempfile.mkstemp(dir=folder, prefix=".wisdom")
            os.close(fd)
            if lib.export_wisdom(bytearray(tmp, "utf-8")):
                os.replace(tmp, path)
            else:
                os.unlink(tmp)
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


#: byte alignment of every FFT array: FFTW's plans (and with FFTW_MEASURE the algorithm chosen)
#: depend on the arrays' alignment, and mpi4py-fft's allocator gives 32 or 64 bytes by chance,
#: which made measured plans differ between processes; 64 suits every SIMD width
ALIGN = 64


def aligned_empty(shape, dtype) -> np.ndarray:
    """Uninitialised C-contiguous array whose data start at a multiple of ALIGN bytes."""
    dtype = np.dtype(dtype)
    nbytes = int(np.prod(shape)) * dtype.itemsize
    raw = np.empty(nbytes + ALIGN, dtype=np.uint8)
    off = (-raw.ctypes.data) % ALIGN
    return raw[off:off + nbytes].view(dtype).reshape(shape)


def split_range(n: int, parts: int) -> np.ndarray:
    """Boundaries (parts + 1,) of a split of range(n) into near-equal consecutive blocks."""
    base, extra = divmod(n, parts)
    sizes = np.full(parts, base, dtype=np.int64)
    sizes[:extra] += 1
    return np.concatenate([[0], np.cumsum(sizes)])


class SerialFFT:
    """One rank: FFTW 3-D plans, grid shape M (3,), real arrays of ``dtype`` (float64 or float32)."""

    def __init__(self, M, dtype=np.float64):
        dtype = _precision(dtype)
        cdtype = PRECISIONS[dtype][0]
        self.dtype = dtype
        shape = tuple(int(m) for m in M)
        self.real_planes = (0, shape[0])
        self.spec_slices = (slice(0, shape[0]), slice(0, shape[1]), slice(0, shape[2] // 2 + 1))
        self._fwd, self._bwd = [], []
        with planning(dtype) as flags:
            for _ in range(3):
                f = fftw.rfftn(aligned_empty(shape, dtype), axes=(0, 1, 2), flags=flags,
                               output_array=aligned_empty(shape[:2] + (shape[2] // 2 + 1,), cdtype))
                # the backward plan works on the same two arrays: c2r destroys its input,
                # but the spectrum is recomputed by every forward transform anyway
                b = fftw.irfftn(f.output_array, s=shape, axes=(0, 1, 2), flags=flags,
                                output_array=f.input_array)
                self._fwd.append(f)
                self._bwd.append(b)
        self.real = [f.input_array for f in self._fwd]
        self.spec = [f.output_array for f in self._fwd]
        self.buffers = []                          # no work arrays besides real and spec

    def forward(self):
        for f in self._fwd:
            f()

    def backward(self):
        """spec -> real (normalised); destroys spec."""
        for b in self._bwd:
            b(normalize=True)

    def destroy(self):
        self._fwd = self._bwd = self.real = self.spec = None


class SlabFFT:
    """Several ranks: real x-slabs, spectral y-slabs, one transpose per direction.

    Parameters
    ----------
    mpi : mpi4py communicator
    M : (3,) grid points per axis; needs M0 >= ranks and M1 >= ranks
    dtype : real dtype of the grids, float64 or float32
    """

    def __init__(self, mpi, M, dtype=np.float64):
        dtype = _precision(dtype)
        cdtype, _, self._mpi_complex, _ = PRECISIONS[dtype]
        self.dtype = dtype
        self.mpi = mpi
        size, rank = mpi.Get_size(), mpi.Get_rank()
        M0, M1, M2 = (int(m) for m in M)
        Mh = M2 // 2 + 1
        self.xb = split_range(M0, size)             # x-planes of each rank (real space)
        self.yb = split_range(M1, size)             # y-planes of each rank (spectral space)
        x0, x1 = int(self.xb[rank]), int(self.xb[rank + 1])
        y0, y1 = int(self.yb[rank]), int(self.yb[rank + 1])
        self.real_planes = (x0, x1)
        self.spec_slices = (slice(0, M0), slice(y0, y1), slice(0, Mh))
        nx, ny = x1 - x0, y1 - y0
        self._shape = (M0, M1, M2, Mh, nx, ny)
        self._r2c, self._c2r, self._fx, self._bx = [], [], [], []
        # three arrays per component: the backward plans reuse the forward plans'
        # arrays (each intermediate is recomputed every apply) and the x-transforms
        # are in place
        with planning(dtype) as flags:
            for _ in range(3):
                f = fftw.rfftn(aligned_empty((nx, M1, M2), dtype), axes=(1, 2), flags=flags,
                               output_array=aligned_empty((nx, M1, Mh), cdtype))
                b = fftw.irfftn(f.output_array, s=(M1, M2), axes=(1, 2), flags=flags,
                                output_array=f.input_array)
                spec = aligned_empty((M0, ny, Mh), cdtype)
                fx = fftw.fftn(spec, axes=(0,), flags=flags, output_array=spec)
                bx = fftw.ifftn(spec, axes=(0,), flags=flags, output_array=spec)
                self._r2c.append(f)
                self._c2r.append(b)
                self._fx.append(fx)
                self._bx.append(bx)
        self.real = [f.input_array for f in self._r2c]
        self.spec = [fx.output_array for fx in self._fx]
        # transposes, one component at a time (complex values): this rank's block
        # for rank r is (nx, ny_r, Mh); rank r's block for this rank (nx_r, ny, Mh),
        # which lands contiguously in spec at planes x0_r..x1_r
        ny_r = np.diff(self.yb)
        nx_r = np.diff(self.xb)
        self._xy_counts = nx * ny_r * Mh
        self._yx_counts = nx_r * ny * Mh
        self._xy_displ = np.concatenate([[0], np.cumsum(self._xy_counts)[:-1]])
        self._yx_displ = np.concatenate([[0], np.cumsum(self._yx_counts)[:-1]])
        self._buf = np.empty(nx * M1 * Mh, dtype=cdtype)      # one component, packed by y-block
        # work arrays besides real and spec: the packing buffer, the 2-D transforms' outputs
        self.buffers = [self._buf] + [f.output_array for f in self._r2c]

    def forward(self):
        """real (owned x-planes) -> spec (all x, owned y), unnormalised."""
        M0, M1, M2, Mh, nx, ny = self._shape
        for c in range(3):
            self._r2c[c]()
            out = self._r2c[c].output_array
            for r in range(len(self.yb) - 1):
                y0, y1 = int(self.yb[r]), int(self.yb[r + 1])
                d = self._xy_displ[r]
                self._buf[d:d + self._xy_counts[r]].reshape(nx, y1 - y0, Mh)[...] = out[:, y0:y1, :]
            self.mpi.Alltoallv([self._buf, self._xy_counts, self._xy_displ, self._mpi_complex],
                               [self.spec[c].reshape(-1), self._yx_counts, self._yx_displ,
                                self._mpi_complex])
            self._fx[c]()

    def backward(self):
        """spec -> real, normalised by 1/(M0 M1 M2); destroys spec."""
        M0, M1, M2, Mh, nx, ny = self._shape
        for c in range(3):
            self._bx[c](normalize=True)               # in place on spec
            # spec's planes x0_r..x1_r are rank r's block: sent without packing
            self.mpi.Alltoallv([self.spec[c].reshape(-1), self._yx_counts, self._yx_displ,
                                self._mpi_complex],
                               [self._buf, self._xy_counts, self._xy_displ, self._mpi_complex])
            inp = self._c2r[c].input_array
            for r in range(len(self.yb) - 1):
                y0, y1 = int(self.yb[r]), int(self.yb[r + 1])
                d = self._xy_displ[r]
                inp[:, y0:y1, :] = self._buf[d:d + self._xy_counts[r]].reshape(nx, y1 - y0, Mh)
            self._c2r[c](normalize=True)              # -> real (destroys the r2c output)

    def destroy(self):
        self._r2c = self._c2r = self._fx = self._bx = self.real = self.spec = self.buffers = None


class PencilFFT:
    """Fallback through mpi4py-fft's PFFT (x-slabs in real space)."""

    def __init__(self, mpi, M, dtype=np.float64):
        self.dtype = _precision(dtype)
        self.fft = PFFT(mpi, tuple(int(m) for m in M), axes=(0, 1, 2), dtype=self.dtype,
                        grid=(-1, 1, 1), backend="fftw", planner_effort="FFTW_ESTIMATE")
        rs = self.fft.local_slice(False)
        self.real_planes = (rs[0].start, rs[0].stop)
        self.spec_slices = tuple(self.fft.local_slice(True))
        self._real = [newDistArray(self.fft, False) for _ in range(3)]
        self._spec = [newDistArray(self.fft, True) for _ in range(3)]
        # plain ndarray views for indexing (DistArray indexing is restricted)
        self.real = [np.asarray(a) for a in self._real]
        self.spec = [np.asarray(a) for a in self._spec]
        self.buffers = []                          # mpi4py-fft's own work arrays are internal

    def forward(self):
        for r, s in zip(self._real, self._spec):
            self.fft.forward(r, s, normalize=False)

    def backward(self):
        for r, s in zip(self._real, self._spec):
            self.fft.backward(s, r, normalize=True)

    def destroy(self):
        self.fft.destroy()
        self._real = self._spec = self.real = self.spec = None


def make_fft(mpi, M, dtype=np.float64):
    """The fastest applicable implementation for communicator ``mpi``, grid M (3,) and real
    dtype (float64 or float32)."""
    size = mpi.Get_size()
    if size == 1:
        return SerialFFT(M, dtype)
    if int(M[0]) >= size and int(M[1]) >= size:
        return SlabFFT(mpi, M, dtype)
    return PencilFFT(mpi, M, dtype)
