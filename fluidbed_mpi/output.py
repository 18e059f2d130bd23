"""Trajectory and checkpoint files: self-describing HDF5, safe against a killed run.

Two files per run, side by side::

    run.h5        the trajectory (frames every ``output.every`` steps), written by
                  :class:`TrajectoryWriter`, read by :func:`open_trajectory`
    run.ckpt.h5   the latest checkpoint (every ``output.checkpoint_every`` steps), read by
                  :func:`read_checkpoint`
    run.xdmf      optional ParaView/VisIt index of the trajectory (:func:`write_xdmf`)

Units (``docs/physics.md`` section 1; also stored in the files): length in the sphere radius
``a``, velocity in the single-sphere settling speed ``U0``, time in ``a/U0``, force in
``6 pi mu a U0``.

Trajectory layout (T frames, N spheres of which M = N_mobile are mobile)::

    /positions   (T, N, 3) float64   centres of all spheres, a
    /U, /V       (T, M, 3) float64   particle and terminal velocity of the mobile spheres, U0
    /time        (T,) float64        a/U0 (dimension scale of axis 0 of every frame dataset)
    /step        (T,) int64          step number (dimension scale too)
    /E /H /iterations /residual /solves /wall_time /collisions /min_gap   (T,) per-frame
                                     step statistics (``StepStats``), units in each ``units``
    /fixed       (N,) bool           True for the fixed spheres (the distributor)
    /run_status  () S1024            how the run stands or ended (running, finished, stopped,
                                     failed: see TrajectoryWriter.set_status)
    attributes   format, format_version, code_version, run_id, scene_toml, scene_json,
                 solver_info_json, run_info_json (settling record), units_*, n_total,
                 n_mobile, n_fixed, box, created, ...

Every dataset carries ``units`` and ``description`` attributes. All frame datasets are chunked
and extendible along time (``maxshape=(None, ...)``). A reader should take the number of frames
as the shortest of them (:attr:`Trajectory.n_frames`): after a kill the last frame may be only
partly extended.

Safety against SIGKILL. The trajectory is written in HDF5's single-writer/multiple-reader
(SWMR) mode (``libver="latest"``, ``swmr_mode = True`` right after the datasets are created, so
no object or attribute is created afterwards) and flushed after every frame. SWMR orders the
writes so that the file on disk is a valid HDF5 file at every instant: a reader can follow a
running job, and after a kill every flushed frame is there. (This protects against the process
dying, not against the machine losing power: the flush does not fsync.) A file whose writer was
killed still carries HDF5's "open for writing" superblock flags; plain ``h5py.File(path)`` then
refuses it ("file is already open for write"), so :func:`open_trajectory` falls back to an SWMR
read (``h5py.File(path, "r", libver="latest", swmr=True)``), which accepts it, and resuming
clears the flags (as ``h5clear -s`` would) after checking that the writer is really gone.

Checkpoint atomicity. A checkpoint is a complete small HDF5 file, written under a temporary name,
fsync'ed, then ``os.replace``'d over ``run.ckpt.h5`` (and the directory fsync'ed), so at every
instant ``run.ckpt.h5`` is either the previous complete checkpoint or the new complete one. Its
group ``/checkpoint`` holds every field of the ``State`` (arrays bit-exactly, in their own dtype,
each with a SHA-256 of its bytes), the scene, and the run id shared with the trajectory.
A state with non-finite positions or velocities is refused, so a blown-up run cannot replace the
last good checkpoint.

Resume (``TrajectoryWriter(..., resume=True)``): reopen the trajectory in append mode, check it
belongs to the same run as the checkpoint and that the scene is unchanged (only ``time.t_end``
and ``output.*`` may differ), drop the frames after the checkpoint's step (a continuation
recomputes them bit-identically), and continue appending.

MPI. The h5py here is a serial build (``h5py.get_config().mpi`` is False), so there is no
parallel HDF5: the writer gathers the state to rank 0 and rank 0 alone opens and writes the
files. ``State`` arrays may be either replicated (every rank holds all rows) or distributed
(each rank holds a contiguous block of rows, in rank order); the writer tells which from the row
counts on every rank. Errors on rank 0 are broadcast, so every rank raises together and none is
left waiting in a collective. ``comm`` may be an mpi4py communicator, a PETSc one, or None
(serial).

Public API::

    TrajectoryWriter(path, scene, comm, *, solver_info=None, resume=False, overwrite=False)
        .write_step(state, stats), .write_checkpoint(state), .close()   (context manager)
    open_trajectory(path) -> Trajectory           analysis; needs no simulation module
    read_checkpoint(path, state_cls=None) -> (Scene, State)
    checkpoint_path(path) -> Path                 run.h5 -> run.ckpt.h5
    write_xdmf(h5path, xdmf_path=None) -> Path
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import importlib
import json
import math
import os
import platform
import socket
import sys
import uuid
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import h5py
import numpy as np

from .config import ConfigError, Scene, scene_from_dict
from .errors import InputError
from fluidbed_mpi.profiling import profiled   # absolute: the module may move into io/

__all__ = [
    "FORMAT",
    "CHECKPOINT_FORMAT",
    "FORMAT_VERSION",
    "UNITS",
    "FRAME_ARRAYS",
    "SERIES",
    "TrajectoryWriter",
    "Trajectory",
    "open_trajectory",
    "read_checkpoint",
    "checkpoint_path",
    "write_xdmf",
]

#: ``format`` attribute of a trajectory file.
FORMAT: str = "fluidbed_mpi trajectory"
#: ``format`` attribute of a checkpoint file.
CHECKPOINT_FORMAT: str = "fluidbed_mpi checkpoint"
#: Layout version of both files; bumped on any incompatible change.
FORMAT_VERSION: int = 1
#: Bytes kept of the ``/run_status`` string.
STATUS_LENGTH: int = 1024

#: The unit system, stored as ``units_<quantity>`` attributes in every file.
UNITS: dict[str, str] = {
    "length": "a (sphere radius)",
    "velocity": "U0 (settling speed of an isolated sphere)",
    "time": "a/U0",
    "force": "6 pi mu a U0",
}

# Stored on every dataset beside its own ``units``, so a dataset read alone is self-describing.
_UNIT_SYSTEM = "; ".join(f"{q} in {u}" for q, u in UNITS.items())

#: Per-frame arrays: name -> (rows: "N" all spheres or "M" mobile ones, units, description).
FRAME_ARRAYS: dict[str, tuple[str, str, str]] = {
    "positions": ("N", "a", "sphere centres (x, y, z), all spheres (mobile and fixed), "
                            "shape (T, N, 3); as State.positions"),
    "U": ("M", "U0", "particle velocity of the mobile spheres, shape (T, N_mobile, 3); "
                     "as State.U"),
    "V": ("M", "U0", "terminal (Stokesian, inertia-free) velocity of the mobile spheres, "
                     "shape (T, N_mobile, 3); as State.V"),
}

#: Per-frame scalars: name -> (dtype, units, description). ``time`` and ``step`` come from the
#: State, the others from the StepStats of the step the frame ends.
SERIES: dict[str, tuple[str, str, str]] = {
    "time": ("f8", "a/U0", "simulation time of the frame"),
    "step": ("i8", "1", "step number of the frame (steps of nominal length time.dt)"),
    "E": ("f8", "U0^2", "E(t) = (1/N) sum |U_a|^2 over the mobile spheres (thesis 4.1)"),
    "H": ("f8", "a", "H(t) = (1/N) sum z_a over the mobile spheres, z measured from the "
                     "fixed layer (thesis 4.2)"),
    "iterations": ("i8", "1", "Krylov iterations of the step, all solves; -1 = not reported"),
    "residual": ("f8", "1", "final residual norm of the step's last solve, as reported by the "
                            "solver; NaN = not reported"),
    "solves": ("i8", "1", "linear solves in the step; -1 = not reported"),
    "wall_time": ("f8", "s", "wall-clock time of the step; NaN = not reported"),
    "collisions": ("i8", "1", "hard-core collisions resolved in the step; -1 = not reported"),
    "min_gap": ("f8", "a", "smallest surface gap r - 2 between two spheres at the end of the "
                           "step; NaN = not reported"),
}

_STATS_FIELDS = ("E", "H", "iterations", "residual", "solves", "wall_time", "collisions",
                 "min_gap")
_FRAME_DATASETS = tuple(FRAME_ARRAYS) + tuple(SERIES)

#: Fields every checkpoint must hold (the ``State`` interface of the simulation module).
_REQUIRED_STATE_FIELDS = ("step", "t", "positions", "U", "V", "fixed")

# Scene fields that may change between a checkpoint and its continuation: the end time
# (extend a run) and where/how often output goes. Everything else changes the dynamics.
_RESUMABLE_CHANGES = ("time.t_end", "output.")

_DEFAULT_STATE_CLASS = "fluidbed_mpi.simulation:State"


# --------------------------------------------------------------------------------------------
# Small helpers


def _code_version() -> str:
    pkg = sys.modules.get(__name__.rpartition(".")[0])
    return str(getattr(pkg, "__version__", "unknown"))


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _json_default(obj: Any) -> Any:
    """JSON for the odd types solver parameters come in (NumPy scalars/arrays, dataclasses)."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    if isinstance(obj, (Path, os.PathLike)):
        return os.fspath(obj)
    if isinstance(obj, (set, frozenset, tuple)):
        return list(obj)
    return repr(obj)


def _dumps(obj: Any) -> str:
    return json.dumps(obj, default=_json_default, sort_keys=False)


def checkpoint_path(path: str | os.PathLike[str]) -> Path:
    """The checkpoint file beside a trajectory: ``run.h5`` -> ``run.ckpt.h5``."""
    p = Path(path)
    suffix = p.suffix if p.suffix in (".h5", ".hdf5") else ".h5"
    stem = p.name[: -len(p.suffix)] if p.suffix in (".h5", ".hdf5") else p.name
    return p.with_name(f"{stem}.ckpt{suffix}")


def _fsync_path(path: Path, directory: bool = False) -> None:
    flags = os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if directory else 0)
    try:
        fd = os.open(path, flags)
    except OSError:
        return  # e.g. directories cannot be opened on some platforms; best effort
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _mpi_comm(comm: Any) -> Any:
    """An mpi4py communicator (or None for serial) from mpi4py, PETSc or None."""
    if comm is None:
        return None
    if hasattr(comm, "tompi4py"):  # petsc4py.PETSc.Comm
        return comm.tompi4py()
    if hasattr(comm, "Get_rank") and hasattr(comm, "bcast"):
        return comm
    raise InputError(f"comm = {comm!r}: expected an mpi4py or PETSc communicator, or None")


def _get(obj: Any, name: str) -> Any:
    if obj is None:
        return None
    if isinstance(obj, Mapping):
        return obj.get(name)
    return getattr(obj, name, None)


def _state_fields(state: Any) -> dict[str, Any]:
    """Every field of a State (a dataclass, or any object with attributes), in order."""
    if dataclasses.is_dataclass(state) and not isinstance(state, type):
        return {f.name: getattr(state, f.name) for f in dataclasses.fields(state)}
    if isinstance(state, Mapping):
        return dict(state)
    if hasattr(state, "__dict__"):
        return {k: v for k, v in vars(state).items() if not k.startswith("_")}
    raise InputError(f"state: expected a State dataclass, got {type(state).__name__}")


def _scene_differences(a: Scene, b: Scene) -> list[str]:
    """Dotted keys whose values differ between two scenes."""
    da, db = a.to_dict(), b.to_dict()
    return [f"{s}.{k}" for s in da for k in da[s] if da[s][k] != db[s][k]]


def _scene_from_attrs(attrs: Any, where: str) -> Scene:
    if "scene_json" not in attrs:
        raise InputError(f"{where}: attribute 'scene_json' (the scene) is missing")
    try:
        return scene_from_dict(json.loads(attrs["scene_json"]))
    except (ValueError, ConfigError) as exc:
        raise InputError(f"{where}: attribute 'scene_json' is not a valid scene: {exc}") from None


# --------------------------------------------------------------------------------------------
# HDF5 superblock consistency flags (what h5clear -s does), for resuming after a kill.


def _lookup3(data: bytes, initval: int = 0) -> int:
    """Bob Jenkins' lookup3 ``hashlittle``: HDF5's metadata checksum (H5_checksum_lookup3)."""
    mask = 0xFFFFFFFF

    def rot(x: int, k: int) -> int:
        return ((x << k) | (x >> (32 - k))) & mask

    n = len(data)
    a = b = c = (0xDEADBEEF + n + initval) & mask
    i = 0
    while n > 12:
        a = (a + int.from_bytes(data[i:i + 4], "little")) & mask
        b = (b + int.from_bytes(data[i + 4:i + 8], "little")) & mask
        c = (c + int.from_bytes(data[i + 8:i + 12], "little")) & mask
        a = (a - c) & mask; a ^= rot(c, 4); c = (c + b) & mask    # noqa: E702
        b = (b - a) & mask; b ^= rot(a, 6); a = (a + c) & mask    # noqa: E702
        c = (c - b) & mask; c ^= rot(b, 8); b = (b + a) & mask    # noqa: E702
        a = (a - c) & mask; a ^= rot(c, 16); c = (c + b) & mask   # noqa: E702
        b = (b - a) & mask; b ^= rot(a, 19); a = (a + c) & mask   # noqa: E702
        c = (c - b) & mask; c ^= rot(b, 4); b = (b + a) & mask    # noqa: E702
        n -= 12
        i += 12
    if n == 0:
        return c
    tail = data[i:] + bytes(12 - n)
    a = (a + int.from_bytes(tail[0:4], "little")) & mask
    b = (b + int.from_bytes(tail[4:8], "little")) & mask
    c = (c + int.from_bytes(tail[8:12], "little")) & mask
    c ^= b; c = (c - rot(b, 14)) & mask   # noqa: E702
    a ^= c; a = (a - rot(c, 11)) & mask   # noqa: E702
    b ^= a; b = (b - rot(a, 25)) & mask   # noqa: E702
    c ^= b; c = (c - rot(b, 16)) & mask   # noqa: E702
    a ^= c; a = (a - rot(c, 4)) & mask    # noqa: E702
    b ^= a; b = (b - rot(a, 14)) & mask   # noqa: E702
    c ^= b; c = (c - rot(b, 24)) & mask   # noqa: E702
    return c


_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


def _superblock(path: Path) -> tuple[bytearray, int] | None:
    """(superblock bytes, flags offset) of a version 2/3 superblock at offset 0, else None."""
    with open(path, "rb") as fh:
        head = fh.read(12)
        if len(head) < 12 or head[:8] != _HDF5_SIGNATURE or head[8] not in (2, 3):
            return None
        size = 12 + 4 * head[9] + 4  # fixed part, 4 addresses, checksum
        fh.seek(0)
        sb = bytearray(fh.read(size))
    if len(sb) != size:
        return None
    return sb, 11


def _write_flags(path: Path) -> int:
    """HDF5's file consistency flags (0 = closed cleanly; nonzero = open for write, or killed)."""
    sb = _superblock(path)
    return 0 if sb is None else sb[0][sb[1]]


def _clear_write_flags(path: Path) -> None:
    """Clear the superblock's "open for (SWMR) write" flags left by a killed writer.

    Equivalent to ``h5clear -s``. The stored checksum is verified before anything is written, so
    a file this code does not understand is left untouched.
    """
    sb_info = _superblock(path)
    if sb_info is None:
        raise InputError(f"{path}: cannot clear the HDF5 write flags: superblock version is not "
                         "2 or 3 at offset 0 (not a file written by this code)")
    sb, off = sb_info
    stored = int.from_bytes(sb[-4:], "little")
    if _lookup3(bytes(sb[:-4])) != stored:
        raise InputError(f"{path}: cannot clear the HDF5 write flags: superblock checksum does "
                         "not verify (file damaged?); use h5clear -s if you trust the file")
    sb[off] = 0
    sb[-4:] = _lookup3(bytes(sb[:-4])).to_bytes(4, "little")
    with open(path, "r+b") as fh:
        fh.write(sb)
        fh.flush()
        os.fsync(fh.fileno())


def _writer_alive(attrs: Any) -> int | None:
    """PID of the process that wrote the file, if it is still running on this host."""
    pid, host = attrs.get("writer_pid"), attrs.get("writer_host")
    if pid is None or host != socket.gethostname() or int(pid) == os.getpid():
        return None
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return None
    except PermissionError:
        return int(pid)
    return int(pid)


# --------------------------------------------------------------------------------------------
# Reading


def _open_h5_read(path: str | os.PathLike[str], what: str) -> h5py.File:
    """Open an HDF5 file read-only, also one whose SWMR writer is running or was killed."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{what} {str(p)!r}: no such file")
    if not p.is_file():
        raise InputError(f"{what} {str(p)!r}: not a file")
    if not h5py.is_hdf5(p):
        raise InputError(f"{what} {str(p)!r}: not an HDF5 file")
    try:
        return h5py.File(p, "r")
    except OSError as first:
        try:
            # A running or killed SWMR writer leaves the write flags set; an SWMR reader
            # accepts that (the file is consistent by construction).
            return h5py.File(p, "r", libver="latest", swmr=True)
        except OSError:
            raise InputError(f"{what} {str(p)!r}: cannot be opened by HDF5: {first}") from None


class Trajectory:
    """A trajectory file opened for analysis (read-only; works while it is being written).

    Use :func:`open_trajectory`. Attributes: ``path``, ``file`` (the ``h5py.File``), ``scene``,
    ``solver_info`` (dict), ``n_frames``, ``run_id``, ``code_version``. Arrays are returned as
    NumPy arrays limited to the complete frames.
    """

    def __init__(self, path: str | os.PathLike[str]):
        self.path = Path(path)
        self.file = _open_h5_read(self.path, "trajectory")
        try:
            self._check()
        except BaseException:
            self.file.close()
            raise

    def _check(self) -> None:
        f, where = self.file, f"trajectory {str(self.path)!r}"
        fmt = f.attrs.get("format")
        if fmt == CHECKPOINT_FORMAT:
            raise InputError(f"{where} is a checkpoint file, not a trajectory (open the .h5 file "
                             "beside it, or use read_checkpoint)")
        if fmt != FORMAT:
            raise InputError(f"{where}: not a fluidbed_mpi trajectory (attribute 'format' is "
                             f"{fmt!r}, expected {FORMAT!r})")
        version = int(f.attrs.get("format_version", -1))
        if version != FORMAT_VERSION:
            raise InputError(f"{where}: format_version = {version}, this code reads "
                             f"{FORMAT_VERSION}")
        for name in _FRAME_DATASETS + ("fixed",):
            if name not in f:
                raise InputError(f"{where}: dataset '{name}' is missing")
        self.scene: Scene = _scene_from_attrs(f.attrs, where)
        self.solver_info: dict = json.loads(f.attrs.get("solver_info_json", "{}"))
        self.run_id: str = str(f.attrs.get("run_id", ""))
        self.code_version: str = str(f.attrs.get("code_version", "unknown"))

    # -- sizes and metadata --------------------------------------------------------------

    @property
    def n_frames(self) -> int:
        """Complete frames: the shortest frame dataset (after a kill the last may be partial)."""
        for name in _FRAME_DATASETS:
            if self.file.swmr_mode:
                self.file[name].refresh()
        return min(self.file[name].shape[0] for name in _FRAME_DATASETS)

    def __len__(self) -> int:
        return self.n_frames

    @property
    def attrs(self) -> dict[str, Any]:
        """The file's root attributes (metadata), as a dict."""
        return dict(self.file.attrs)

    @property
    def fixed(self) -> np.ndarray:
        """(N,) bool: True for the fixed spheres."""
        return np.asarray(self.file["fixed"][...], dtype=bool)

    @property
    def mobile_index(self) -> np.ndarray:
        """(N_mobile,) int: sphere index of each row of U and V."""
        return np.flatnonzero(~self.fixed)

    @property
    def run_status(self) -> str:
        """How the run stands or ended (``/run_status``; "" for a file older than it):
        "running" while its writer runs, or if the writer was killed (see `closed_cleanly`)."""
        if "run_status" not in self.file:
            return ""
        ds = self.file["run_status"]
        if self.file.swmr_mode:
            ds.refresh()
        return bytes(ds[()]).decode("utf-8", "replace")

    @property
    def closed_cleanly(self) -> bool:
        """False while the writer runs, or if it was killed (HDF5 write flags still set)."""
        return _write_flags(self.path) == 0

    @property
    def time(self) -> np.ndarray:
        """(T,) float64 frame times, a/U0."""
        return self.read("time")

    @property
    def step(self) -> np.ndarray:
        """(T,) int64 frame step numbers."""
        return self.read("step")

    # -- data ----------------------------------------------------------------------------

    def read(self, name: str, frames: slice | Iterable[int] | int | None = None) -> np.ndarray:
        """A frame dataset (``positions``, ``U``, ``V`` or a series), complete frames only.

        ``frames``: None (all), an int, a slice, or increasing frame indices.
        """
        if name not in _FRAME_DATASETS:
            raise InputError(f"read({name!r}): not a frame dataset; one of "
                             + ", ".join(_FRAME_DATASETS))
        n = self.n_frames
        ds = self.file[name]
        if frames is None:
            return ds[:n]
        if isinstance(frames, slice):
            start, stop, stride = frames.indices(n)
            return ds[start:stop:stride] if stride > 0 else ds[:n][frames]
        if isinstance(frames, (int, np.integer)):
            i = int(frames) + (n if frames < 0 else 0)
            if not 0 <= i < n:
                raise InputError(f"frame {frames}: out of range for {n} frames")
            return ds[i]
        idx = np.asarray(list(frames), dtype=np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= n or np.any(np.diff(idx) <= 0)):
            raise InputError(f"frames {idx.tolist()}: must be increasing indices in [0, {n})")
        return ds[idx] if idx.size else ds[:0]

    def frame(self, i: int) -> dict[str, Any]:
        """One frame: ``positions`` (N, 3), ``U``/``V`` (N_mobile, 3), ``t``, ``step``, stats."""
        out: dict[str, Any] = {name: self.read(name, i) for name in FRAME_ARRAYS}
        out["t"] = float(self.read("time", i))
        out["step"] = int(self.read("step", i))
        for name in _STATS_FIELDS:
            out[name] = self.read(name, i).item()
        return out

    def series(self) -> dict[str, np.ndarray]:
        """Every per-frame series (``time``, ``step``, ``E``, ``H``, ...), complete frames only."""
        return {name: self.read(name) for name in SERIES}

    def checkpoint_info(self) -> dict[str, Any] | None:
        """``{"path", "step", "t", "written_at"}`` of the checkpoint beside the file, or None.

        Reads only metadata: needs no simulation module. A checkpoint of another run (its run id
        differs) is reported with ``"other_run": True``.
        """
        ck = checkpoint_path(self.path)
        if not ck.is_file():
            return None
        _, values, meta = _read_checkpoint_raw(ck)
        return {"path": str(ck), "step": int(values["step"]), "t": float(values["t"]),
                "written_at": meta.get("written_at", ""),
                "other_run": meta.get("run_id") != self.run_id}

    def close(self) -> None:
        self.file.close()

    def __enter__(self) -> "Trajectory":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def open_trajectory(path: str | os.PathLike[str]) -> Trajectory:
    """Open a trajectory file for analysis; a context manager.

    Works on a finished file, on one still being written, and on one whose writer was killed.
    Raises :class:`InputError` (naming the file and what is wrong) for a missing file, a non-HDF5
    file, or a file that is not a fluidbed_mpi trajectory.
    """
    return Trajectory(path)


def _read_field(g: h5py.Group, name: str, where: str) -> Any:
    if name not in g:
        raise InputError(f"{where}: field '{name}' is missing")
    ds = g[name]
    kind = ds.attrs.get("kind")
    if kind == "array":
        arr = ds[()]
        arr = np.asarray(arr)
        digest = hashlib.sha256(np.ascontiguousarray(arr).tobytes()).hexdigest()
        if ds.attrs.get("sha256") != digest:
            raise InputError(f"{where}: field '{name}' is corrupt (SHA-256 of its bytes does not "
                             "match the one stored with it)")
        return arr
    if kind == "scalar":
        return ds[()]
    if kind == "int":
        return int(ds[()])
    if kind == "float":
        return float(ds[()])
    if kind == "bool":
        return bool(ds[()])
    if kind == "json":
        raw = ds[()]
        return json.loads(raw.decode() if isinstance(raw, bytes) else raw)
    raise InputError(f"{where}: field '{name}' has unknown kind {kind!r}")


def _read_checkpoint_raw(path: str | os.PathLike[str]) -> tuple[Scene, dict[str, Any], dict]:
    """(scene, {field: value}, metadata) of a checkpoint file, every field checked."""
    p = Path(path)
    with _open_h5_read(p, "checkpoint") as f:
        where = f"checkpoint {str(p)!r}"
        fmt = f.attrs.get("format")
        if fmt != CHECKPOINT_FORMAT:
            raise InputError(f"{where}: not a fluidbed_mpi checkpoint (attribute 'format' is "
                             f"{fmt!r}, expected {CHECKPOINT_FORMAT!r})")
        if not bool(f.attrs.get("complete", False)):
            raise InputError(f"{where}: incomplete (attribute 'complete' is not set)")
        if "checkpoint" not in f:
            raise InputError(f"{where}: group 'checkpoint' is missing")
        scene = _scene_from_attrs(f.attrs, where)
        g = f["checkpoint"]
        if "fields" not in g.attrs:
            raise InputError(f"{where}: attribute 'checkpoint/fields' (the field list) is missing")
        names = json.loads(g.attrs["fields"])
        for name in _REQUIRED_STATE_FIELDS:
            if name not in names:
                raise InputError(f"{where}: field '{name}' is missing (required: "
                                 + ", ".join(_REQUIRED_STATE_FIELDS) + ")")
        values = {name: _read_field(g, name, where) for name in names}
        meta = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in f.attrs.items()
                if k not in ("scene_json", "scene_toml")}
        meta["state_class"] = str(g.attrs.get("state_class", _DEFAULT_STATE_CLASS))
    _check_state_values(values, scene, where)
    return scene, values, meta


def _check_state_values(v: Mapping[str, Any], scene: Scene, where: str) -> None:
    """Shapes, dtypes and values of a checkpointed state against its scene."""
    n, m = scene.n_total, scene.particles.n_mobile

    def arr(name: str, shape: tuple[int, ...], kind: str) -> np.ndarray:
        a = v[name]
        if not isinstance(a, np.ndarray) or a.shape != shape or a.dtype.kind not in kind:
            got = (f"shape {a.shape} dtype {a.dtype}" if isinstance(a, np.ndarray)
                   else type(a).__name__)
            raise InputError(f"{where}: field '{name}' is inconsistent: expected shape {shape} "
                             f"({'bool' if kind == 'b' else 'float'}), got {got} "
                             f"(scene: N = {n}, N_mobile = {m})")
        return a

    pos = arr("positions", (n, 3), "f")
    fixed = arr("fixed", (n,), "b")
    if int(np.count_nonzero(fixed)) != scene.n_fixed:
        raise InputError(f"{where}: field 'fixed' is inconsistent: {int(np.count_nonzero(fixed))} "
                         f"spheres marked fixed, the scene has {scene.n_fixed}")
    for name in ("U", "V"):
        a = arr(name, (m, 3), "f")
        if not np.all(np.isfinite(a)):
            raise InputError(f"{where}: field '{name}' holds non-finite values")
    if not np.all(np.isfinite(pos)):
        raise InputError(f"{where}: field 'positions' holds non-finite values")
    step, t = v["step"], v["t"]
    if not isinstance(step, (int, np.integer)) or isinstance(step, bool) or step < 0:
        raise InputError(f"{where}: field 'step' = {step!r}: must be an integer >= 0")
    if not isinstance(t, (float, np.floating)) or not math.isfinite(t):
        raise InputError(f"{where}: field 't' = {t!r}: must be a finite float (a/U0)")


def _import_state_class(spec: str, where: str) -> Callable[..., Any]:
    module, _, qualname = spec.partition(":")
    try:
        obj: Any = importlib.import_module(module)
        for part in qualname.split("."):
            obj = getattr(obj, part)
    except (ImportError, AttributeError) as exc:
        raise InputError(f"{where}: cannot import the State class {spec!r} stored in it ({exc}); "
                         "pass state_cls") from None
    return obj


def read_checkpoint(path: str | os.PathLike[str],
                    state_cls: Callable[..., Any] | None = None) -> tuple[Scene, Any]:
    """The scene and State of a checkpoint, for a bit-identical continuation.

    ``path``: the checkpoint file (``run.ckpt.h5``) or the trajectory beside it (``run.h5``).
    ``state_cls``: the class to rebuild (called with every field as a keyword); default the
    class recorded in the checkpoint (``fluidbed_mpi.simulation.State``). ``dict`` gives a plain
    dict. Arrays come back in the dtype they were written in, bit for bit.

    Raises :class:`InputError` naming the file and the field for: a missing file, a file that is
    not a checkpoint, a missing field (one required by the interface, or one the State class has
    no default for), a field the State class does not have, a corrupt array (SHA-256 mismatch),
    or a field inconsistent with the scene (shape, count of fixed spheres, non-finite values).
    """
    p = Path(path)
    if p.is_file() and h5py.is_hdf5(p):
        with _open_h5_read(p, "checkpoint") as f:
            is_trajectory = f.attrs.get("format") == FORMAT
        if is_trajectory:
            ck = checkpoint_path(p)
            if not ck.exists():
                raise InputError(f"trajectory {str(p)!r} has no checkpoint (expected "
                                 f"{str(ck)!r}): the run stopped before its first checkpoint")
            p = ck
    scene, values, meta = _read_checkpoint_raw(p)
    where = f"checkpoint {str(p)!r}"
    cls = state_cls or _import_state_class(meta["state_class"], where)
    if dataclasses.is_dataclass(cls):
        known = {f.name: f for f in dataclasses.fields(cls) if f.init}
        for name, fld in known.items():
            no_default = (fld.default is dataclasses.MISSING
                          and fld.default_factory is dataclasses.MISSING)
            if no_default and name not in values:
                raise InputError(f"{where}: field '{name}' is missing (required by "
                                 f"{cls.__module__}.{cls.__qualname__})")
        for name in values:
            if name not in known:
                raise InputError(f"{where}: field '{name}' is not a field of "
                                 f"{cls.__module__}.{cls.__qualname__} (checkpoint written by "
                                 f"another version: {meta.get('code_version')})")
    return scene, cls(**values)


# --------------------------------------------------------------------------------------------
# Writing


class TrajectoryWriter:
    """Writes a run's trajectory frames and checkpoints (see the module docstring for layout).

    Args:
        path: trajectory HDF5 file; the checkpoint goes to :func:`checkpoint_path` ``(path)``.
        scene: the run's scene (stored in the file as TOML and JSON).
        comm: mpi4py or PETSc communicator, or None for serial. Collective: every rank calls
            every method; rank 0 writes.
        solver_info: solver parameters to record (JSON-serialisable; NumPy values and
            dataclasses are converted). Stored as the ``solver_info_json`` attribute.
        run_info: how the run's initial state was made (e.g. the settling record), stored as
            the ``run_info_json`` attribute of a new file (a resumed file keeps its own).
        resume: continue an existing file from its checkpoint (frames after the checkpoint's
            step are dropped; the scene may differ only in ``time.t_end`` and ``output.*``).
        overwrite: replace an existing file (and delete its checkpoint). Without it an
            existing file is an :class:`InputError`, so a finished run is never lost by accident.

    Attributes (identical on every rank): ``path``, ``checkpoint_file``, ``run_id``,
    ``n_frames``, ``last_step`` (of the last frame, None if none), ``last_checkpoint_step``,
    ``resumed_from`` (checkpoint step on resume, else None).
    """

    def __init__(self, path: str | os.PathLike[str], scene: Scene, comm: Any = None, *,
                 solver_info: Mapping[str, Any] | None = None, resume: bool = False,
                 overwrite: bool = False, run_info: Mapping[str, Any] | None = None):
        if not isinstance(scene, Scene):
            raise InputError(f"scene: expected a Scene, got {type(scene).__name__}")
        self.path = Path(path)
        self.checkpoint_file = checkpoint_path(self.path)
        self.scene = scene
        self._comm = _mpi_comm(comm)
        self._rank = 0 if self._comm is None else self._comm.Get_rank()
        self._size = 1 if self._comm is None else self._comm.Get_size()
        self._n_total = scene.n_total
        self._n_mobile = scene.particles.n_mobile
        self._solver_info = _dumps(dict(solver_info or {}))
        self._run_info = None if run_info is None else _dumps(dict(run_info))
        self._f: h5py.File | None = None
        self._fixed: np.ndarray | None = None
        self._closed = False
        self.n_frames = 0
        self.last_step: int | None = None
        self.last_checkpoint_step: int | None = None
        self.resumed_from: int | None = None
        if resume:
            info = self._on_root(self._open_append)
            self.resumed_from = info["checkpoint_step"]
            self.last_checkpoint_step = info["checkpoint_step"]
        else:
            info = self._on_root(self._create, overwrite)
        self.run_id = info["run_id"]
        self.n_frames = info["n_frames"]
        self.last_step = info["last_step"]

    # -- collectives ----------------------------------------------------------------------

    def _on_root(self, fn: Callable[..., Any], *args: Any) -> Any:
        """Run ``fn`` on rank 0; its result, or its exception, reaches every rank."""
        result, error = None, None
        if self._rank == 0:
            try:
                result = fn(*args)
            except Exception as exc:  # re-raised below, on every rank
                error = exc
        if self._size > 1:
            payload = None if error is None else (type(error).__name__, str(error),
                                                  isinstance(error, InputError))
            payload, result = self._comm.bcast((payload, result), root=0)
            if self._rank != 0 and payload is not None:
                name, msg, is_input = payload
                raise (InputError if is_input else RuntimeError)(f"rank 0: {name}: {msg}")
        if error is not None:
            raise error
        return result

    def _rows(self, name: str, arr: Any, n_global: int) -> np.ndarray | None:
        """The global (n_global, ...) array on rank 0, from replicated or distributed rows."""
        a = np.asarray(arr)
        if self._size == 1:
            return a
        counts = self._comm.allgather(a.shape[0] if a.ndim else -1)
        if all(c == n_global for c in counts):
            return a  # replicated: rank 0's copy is the whole array
        if min(counts) >= 0 and sum(counts) == n_global:
            parts = self._comm.gather(a, root=0)
            return np.concatenate(parts, axis=0) if self._rank == 0 else None
        raise InputError(f"State.{name}: rows per rank {counts} are neither {n_global} on every "
                         f"rank (replicated) nor a partition summing to {n_global} (distributed)")

    def _gather(self, state: Any) -> dict[str, Any]:
        n, m = self._n_total, self._n_mobile
        return {"positions": self._rows("positions", _get(state, "positions"), n),
                "U": self._rows("U", _get(state, "U"), m),
                "V": self._rows("V", _get(state, "V"), m),
                "fixed": self._rows("fixed", _get(state, "fixed"), n)}

    # -- file creation ------------------------------------------------------------------

    def _header(self, f: h5py.File) -> None:
        """Root attributes describing the run (written before SWMR starts)."""
        s = self.scene
        f.attrs["format"] = FORMAT
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["code_version"] = _code_version()
        f.attrs["scene_toml"] = s.to_toml()
        f.attrs["scene_json"] = _dumps(s.to_dict())
        f.attrs["solver_info_json"] = self._solver_info
        for q, unit in UNITS.items():
            f.attrs[f"units_{q}"] = unit
        f.attrs["n_total"] = s.n_total
        f.attrs["n_mobile"] = s.particles.n_mobile
        f.attrs["n_fixed"] = s.n_fixed
        f.attrs["box"] = np.asarray(s.box.size, dtype=np.float64)
        f.attrs["dt"] = s.time.dt
        f.attrs["frame_every"] = s.output.every
        f.attrs["checkpoint_every"] = s.output.checkpoint_every
        f.attrs["checkpoint_file"] = self.checkpoint_file.name
        f.attrs["mpi_size"] = self._size
        f.attrs["writer_pid"] = os.getpid()
        f.attrs["writer_host"] = socket.gethostname()
        f.attrs["software"] = _dumps({
            "python": platform.python_version(), "numpy": np.__version__,
            "h5py": h5py.version.version, "hdf5": h5py.version.hdf5_version})

    def _create(self, overwrite: bool) -> dict[str, Any]:
        p = self.path
        if p.exists() and not overwrite:
            raise InputError(f"output {str(p)!r} already exists: choose another output.file, "
                             "pass overwrite=True (fluidbed run --overwrite), or resume it "
                             "(fluidbed resume)")
        if not p.parent.is_dir():
            raise InputError(f"output {str(p)!r}: directory {str(p.parent)!r} does not exist")
        n, m = self._n_total, self._n_mobile
        run_id = uuid.uuid4().hex
        try:
            f = h5py.File(p, "w", libver="latest")
        except OSError as exc:
            raise InputError(f"output {str(p)!r}: cannot create: {exc}") from None
        try:
            self._header(f)
            f.attrs["run_id"] = run_id
            f.attrs["created"] = _now()
            f.attrs["resumes_json"] = "[]"
            # Chunks of ~64 KiB along time: small enough that the per-frame flush rewrites
            # little, large enough to read a long run quickly.
            for name, (rows, units, desc) in FRAME_ARRAYS.items():
                r = n if rows == "N" else m
                per = max(1, min(64, 65536 // max(1, r * 3 * 8)))
                # (A scene may have no mobile spheres: HDF5 then needs an open row axis.)
                ds = f.create_dataset(name, shape=(0, r, 3), maxshape=(None, r or None, 3),
                                      chunks=(per, max(r, 1), 3), dtype="f8")
                ds.attrs["units"] = units
                ds.attrs["unit_system"] = _UNIT_SYSTEM
                ds.attrs["description"] = desc
            for name, (dtype, units, desc) in SERIES.items():
                ds = f.create_dataset(name, shape=(0,), maxshape=(None,), chunks=(512,),
                                      dtype=dtype)
                ds.attrs["units"] = units
                ds.attrs["unit_system"] = _UNIT_SYSTEM
                ds.attrs["description"] = desc
            ds = f.create_dataset("fixed", shape=(n,), dtype=bool)
            ds.attrs["units"] = "1"
            ds.attrs["unit_system"] = _UNIT_SYSTEM
            ds.attrs["description"] = ("True for the fixed spheres (the distributor); rows of "
                                       "U and V are the spheres with fixed == False, in order")
            _create_status(f, "running")
            if self._run_info is not None:
                f.attrs["run_info_json"] = self._run_info
            f["time"].make_scale("time")
            f["step"].make_scale("step")
            for name in _FRAME_DATASETS:
                if name not in ("time", "step"):
                    f[name].dims[0].label = "frame"
                    f[name].dims[0].attach_scale(f["time"])
                    f[name].dims[0].attach_scale(f["step"])
            f.flush()
            # From here on no object or attribute is created: SWMR keeps the file valid on
            # disk at every instant, so a kill never loses a flushed frame.
            f.swmr_mode = True
        except BaseException:
            f.close()
            raise
        self._f = f
        self._remove_stale_checkpoint_temps()
        if self.checkpoint_file.exists():
            self.checkpoint_file.unlink()  # belongs to the run just overwritten
        return {"run_id": run_id, "n_frames": 0, "last_step": None}

    def _open_append(self) -> dict[str, Any]:
        p = self.path
        ck_scene, ck, ck_meta = _read_checkpoint_raw(self.checkpoint_file) \
            if self.checkpoint_file.exists() else (None, None, None)
        if ck is None:
            if not p.exists():
                raise InputError(f"resume {str(p)!r}: no such file")
            raise InputError(f"resume {str(p)!r}: no checkpoint (expected "
                             f"{str(self.checkpoint_file)!r}); the run stopped before its first "
                             "checkpoint and must be started again")
        if not p.exists():
            raise InputError(f"resume {str(p)!r}: no such file (its checkpoint "
                             f"{str(self.checkpoint_file)!r} exists)")
        with _open_h5_read(p, "trajectory") as f:
            if f.attrs.get("format") != FORMAT:
                raise InputError(f"resume {str(p)!r}: not a fluidbed_mpi trajectory")
            attrs = dict(f.attrs)
        if _write_flags(p):
            pid = _writer_alive(attrs)
            if pid is not None:
                raise InputError(f"resume {str(p)!r}: the file is still being written by process "
                                 f"{pid} on this host; stop it first (if that process is not "
                                 "a fluidbed writer, clear the flags with h5clear -s FILE)")
            _clear_write_flags(p)  # the writer was killed; SWMR kept the file consistent
        try:
            f = h5py.File(p, "r+", libver="latest")
        except OSError as exc:
            raise InputError(f"resume {str(p)!r}: cannot open for appending: {exc}") from None
        try:
            info = self._prepare_append(f, ck_scene, ck, ck_meta)
            f.flush()
            f.swmr_mode = True
        except BaseException:
            f.close()
            raise
        self._f = f
        self._remove_stale_checkpoint_temps()
        return info

    def _prepare_append(self, f: h5py.File, ck_scene: Scene, ck: dict, meta: dict) -> dict:
        where = f"resume {str(self.path)!r}"
        run_id = str(f.attrs.get("run_id", ""))
        if meta.get("run_id") != run_id:
            raise InputError(f"{where}: checkpoint {str(self.checkpoint_file)!r} belongs to "
                             f"another run (run_id {meta.get('run_id')} != {run_id})")
        for name in _FRAME_DATASETS + ("fixed",):
            if name not in f:
                raise InputError(f"{where}: dataset '{name}' is missing")
        diff = [k for k in _scene_differences(ck_scene, self.scene)
                if not k.startswith(_RESUMABLE_CHANGES)]
        if diff:
            raise InputError(f"{where}: the scene differs from the checkpoint's in " +
                             ", ".join(diff) + " (only time.t_end and output.* may change on "
                             "resume)")
        if f["positions"].shape[1:] != (self._n_total, 3) or \
                f["U"].shape[1:] != (self._n_mobile, 3):
            raise InputError(f"{where}: datasets do not match the scene's N = {self._n_total}, "
                             f"N_mobile = {self._n_mobile}")
        n = min(f[name].shape[0] for name in _FRAME_DATASETS)
        steps = f["step"][:n]
        ck_step = int(ck["step"])
        # Keep the frames up to and including the checkpoint's step: the continuation
        # recomputes the later ones bit-identically.
        keep = int(np.searchsorted(steps, ck_step, side="right"))
        for name in _FRAME_DATASETS:
            f[name].resize(keep, axis=0)
        fixed_file = np.asarray(f["fixed"][...], dtype=bool)
        if keep > 0 and not np.array_equal(fixed_file, ck["fixed"]):
            raise InputError(f"{where}: dataset 'fixed' differs from the checkpoint's field "
                             "'fixed'")
        f["fixed"][...] = ck["fixed"]
        self._fixed = np.asarray(ck["fixed"], dtype=bool)
        resumes = json.loads(f.attrs.get("resumes_json", "[]"))
        resumes.append({"at": _now(), "checkpoint_step": ck_step, "t": float(ck["t"]),
                        "frames_kept": keep, "frames_dropped": n - keep,
                        "code_version": _code_version()})
        self._header(f)
        f.attrs["resumes_json"] = _dumps(resumes)
        if "run_status" not in f:          # a file written before run_status existed
            _create_status(f, "")
        f["run_status"][()] = _status_bytes(f"running (resumed from the checkpoint at step "
                                            f"{ck_step})")
        return {"run_id": run_id, "n_frames": keep,
                "last_step": int(steps[keep - 1]) if keep else None, "checkpoint_step": ck_step}

    def _remove_stale_checkpoint_temps(self) -> None:
        prefix = self.checkpoint_file.name + ".tmp."
        for q in self.checkpoint_file.parent.glob(prefix + "*"):
            try:
                q.unlink()
            except OSError:
                pass

    # -- frames ---------------------------------------------------------------------------

    def _check_arrays(self, a: dict[str, Any], what: str) -> None:
        n, m = self._n_total, self._n_mobile
        for name, shape in (("positions", (n, 3)), ("U", (m, 3)), ("V", (m, 3)), ("fixed", (n,))):
            arr = a[name]
            if arr is None or np.shape(arr) != shape:
                raise InputError(f"{what}: State.{name} has shape {np.shape(arr)}, expected "
                                 f"{shape} (scene: N = {n}, N_mobile = {m})")
        if np.asarray(a["fixed"]).dtype != bool:
            raise InputError(f"{what}: State.fixed must be a bool array, got "
                             f"{np.asarray(a['fixed']).dtype}")
        fixed = np.asarray(a["fixed"], dtype=bool)
        if int(np.count_nonzero(~fixed)) != m:
            raise InputError(f"{what}: State.fixed marks {int(np.count_nonzero(~fixed))} spheres "
                             f"mobile, the scene has N_mobile = {m}")
        if self._fixed is None:
            self._f["fixed"][...] = fixed
            self._fixed = fixed.copy()
        elif not np.array_equal(fixed, self._fixed):
            raise InputError(f"{what}: State.fixed changed during the run (the file stores one "
                             "mask for all frames)")

    def _write_frame(self, a: dict[str, Any], step: int, t: float,
                     stats: dict[str, Any]) -> dict[str, Any]:
        self._require_open()
        what = f"write_step(step {step})"
        if self.last_step is not None and step <= self.last_step:
            if step == self.last_step:
                # The same state again (a resumed run re-emits its checkpoint frame).
                return {"n_frames": self.n_frames, "last_step": self.last_step}
            raise InputError(f"{what}: step {step} is before the last written frame "
                             f"(step {self.last_step}); steps must increase")
        self._check_arrays(a, what)
        values = {"positions": a["positions"], "U": a["U"], "V": a["V"], "time": t, "step": step}
        values.update(stats)
        f, i = self._f, self.n_frames
        for name in _FRAME_DATASETS:
            ds = f[name]
            ds.resize(i + 1, axis=0)
            ds[i] = values[name]
        f.flush()
        return {"n_frames": i + 1, "last_step": step}

    def _stats_values(self, state: Any, stats: Any, a: dict[str, Any]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for name in _STATS_FIELDS:
            v = _get(stats, name)
            integer = SERIES[name][0] == "i8"
            out[name] = (-1 if integer else math.nan) if v is None else (
                int(v) if integer else float(v))
        # Without stats (e.g. the initial frame) E and H follow from the state as the
        # simulation measures them (thesis 4.1-4.2): H is the height above the fixed layer,
        # z - fixed_layer.z taken modulo Lz (plain z without a layer).
        if _get(stats, "E") is None and a["U"] is not None and np.shape(a["U"])[0]:
            out["E"] = float(np.mean(np.sum(np.asarray(a["U"], float) ** 2, axis=1)))
        if _get(stats, "H") is None and a["positions"] is not None and a["fixed"] is not None:
            mobile = ~np.asarray(a["fixed"], dtype=bool)
            if np.shape(a["positions"]) == (mobile.size, 3) and mobile.any():
                z_ref = self.scene.fixed_layer.z if self.scene.n_fixed else 0.0
                z = np.asarray(a["positions"], float)[mobile, 2]
                out["H"] = float(np.mean(np.mod(z - z_ref, self.scene.box.size[2])))
        return out

    @profiled("FBOutput")
    def write_step(self, state: Any, stats: Any = None) -> None:
        """Append one frame: the state's positions, U, V, t, step and the step's statistics.

        Collective. ``stats``: the step's ``StepStats`` (or a mapping, or None: unreported
        values are stored as NaN / -1, and E, H are computed from the state). The file is
        flushed before returning. A frame with the same step as the last one is skipped (a
        resumed run re-emits its checkpoint frame); an earlier step is an InputError.
        """
        a = self._gather(state)
        step, t = int(_get(state, "step")), float(_get(state, "t"))
        stats_v = self._stats_values(state, stats, a) if self._rank == 0 else {}
        info = self._on_root(self._write_frame, a, step, t, stats_v)
        self.n_frames, self.last_step = info["n_frames"], info["last_step"]

    # -- checkpoints ----------------------------------------------------------------------

    def _write_checkpoint_file(self, values: dict[str, Any], state_class: str) -> int:
        self._require_open()
        step = int(values["step"])
        what = f"write_checkpoint(step {step})"
        self._check_arrays(values, what)
        for name in ("positions", "U", "V"):
            if not np.all(np.isfinite(values[name])):
                raise InputError(f"{what}: State.{name} holds non-finite values; checkpoint not "
                                 "written (the previous one is kept)")
        ck = self.checkpoint_file
        tmp = ck.with_name(f"{ck.name}.tmp.{os.getpid()}")
        try:
            with h5py.File(tmp, "w") as f:
                f.attrs["format"] = CHECKPOINT_FORMAT
                f.attrs["format_version"] = FORMAT_VERSION
                f.attrs["code_version"] = _code_version()
                f.attrs["run_id"] = self.run_id
                f.attrs["trajectory"] = self.path.name
                f.attrs["written_at"] = _now()
                f.attrs["scene_toml"] = self.scene.to_toml()
                f.attrs["scene_json"] = _dumps(self.scene.to_dict())
                f.attrs["solver_info_json"] = self._solver_info
                for q, unit in UNITS.items():
                    f.attrs[f"units_{q}"] = unit
                g = f.create_group("checkpoint")
                g.attrs["state_class"] = state_class
                g.attrs["fields"] = _dumps(list(values))
                for name, v in values.items():
                    _put_field(g, name, v)
                f.attrs["complete"] = True
            _fsync_path(tmp)
            os.replace(tmp, ck)  # atomic: readers see the old or the new checkpoint, whole
            _fsync_path(ck.parent, directory=True)
        except BaseException:
            try:
                tmp.unlink()
            except OSError:
                pass
            raise
        return step

    @profiled("FBCheckpoint")
    def write_checkpoint(self, state: Any) -> None:
        """Replace the checkpoint with ``state`` (every field of it, arrays bit-exactly).

        Collective. Atomic: the file is written under a temporary name and renamed over the
        previous checkpoint, so a kill at any point leaves a complete checkpoint. Refuses (with
        InputError, keeping the previous one) a state with non-finite positions or velocities.
        """
        fields = _state_fields(state)
        for name in _REQUIRED_STATE_FIELDS:
            if name not in fields:
                raise InputError(f"write_checkpoint: state has no field '{name}' (required: "
                                 + ", ".join(_REQUIRED_STATE_FIELDS) + ")")
        gathered = self._gather(state)
        values = {k: gathered.get(k, v) for k, v in fields.items()}
        cls = type(state)
        spec = f"{cls.__module__}:{cls.__qualname__}"
        step = self._on_root(self._write_checkpoint_file, values, spec)
        self.last_checkpoint_step = step

    # -- lifetime -------------------------------------------------------------------------

    def set_status(self, text: str) -> None:
        """Record how the run stands or ended in the ``/run_status`` dataset (collective).

        ``running`` while it runs; ``finished ...``, ``stopped ...`` (signal, checkpointed) or
        ``failed ...`` (the error, and the step of the last good checkpoint) at the end.  At
        most ``STATUS_LENGTH`` bytes are kept.  Flushed at once, so a reader sees it.
        """
        if self._closed:
            raise RuntimeError(f"TrajectoryWriter({str(self.path)!r}) is closed")

        def _write() -> None:
            self._require_open()     # rank 0 holds the file
            self._f["run_status"][()] = _status_bytes(text)
            self._f.flush()

        self._on_root(_write)

    def _require_open(self) -> None:
        if self._closed or self._f is None:
            raise RuntimeError(f"TrajectoryWriter({str(self.path)!r}) is closed")

    def close(self) -> None:
        """Flush and close the file (collective; idempotent). Clears the HDF5 write flags."""
        if self._closed:
            return
        self._closed = True

        def _close() -> None:
            if self._f is not None:
                # a writer closed without an end status (library use, not `fluidbed run`)
                ds = self._f.get("run_status")
                if ds is not None and bytes(ds[()]).startswith(b"running"):
                    ds[()] = _status_bytes("closed cleanly (no end status recorded)")
                self._f.close()
                self._f = None

        self._on_root(_close)

    def __enter__(self) -> "TrajectoryWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _status_bytes(text: str) -> bytes:
    return str(text).encode("utf-8")[:STATUS_LENGTH]


def _create_status(f: h5py.File, text: str) -> None:
    """The fixed-length ``/run_status`` string (made before SWMR starts: no object may be
    created afterwards, but a dataset's value may be rewritten)."""
    ds = f.create_dataset("run_status", shape=(), dtype=f"S{STATUS_LENGTH}")
    ds[()] = _status_bytes(text)
    ds.attrs["description"] = ("how the run stands or ended: running, finished, stopped (signal; "
                               "checkpointed), failed (error; last good state checkpointed)")


def _put_field(g: h5py.Group, name: str, v: Any) -> None:
    """One State field as a dataset of ``g``, tagged with its kind so it reads back exactly."""
    if isinstance(v, np.ndarray):
        if v.dtype.hasobject:
            raise InputError(f"write_checkpoint: State.{name} is an object array; not storable")
        arr = np.ascontiguousarray(v)
        ds = g.create_dataset(name, data=arr)
        ds.attrs["kind"] = "array"
        ds.attrs["sha256"] = hashlib.sha256(arr.tobytes()).hexdigest()
    elif isinstance(v, np.generic):
        ds = g.create_dataset(name, data=v)
        ds.attrs["kind"] = "scalar"
    elif isinstance(v, bool):
        ds = g.create_dataset(name, data=np.bool_(v))
        ds.attrs["kind"] = "bool"
    elif isinstance(v, int) and -2**63 <= v < 2**63:
        ds = g.create_dataset(name, data=np.int64(v))
        ds.attrs["kind"] = "int"
    elif isinstance(v, float):
        ds = g.create_dataset(name, data=np.float64(v))  # float64: bit-exact
        ds.attrs["kind"] = "float"
    else:
        try:
            text = json.dumps(v)
        except (TypeError, ValueError):
            raise InputError(f"write_checkpoint: State.{name} of type {type(v).__name__} is "
                             "neither an array, a number nor JSON-serialisable") from None
        ds = g.create_dataset(name, data=text, dtype=h5py.string_dtype())
        ds.attrs["kind"] = "json"


# --------------------------------------------------------------------------------------------
# XDMF


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Contiguous [start, stop) runs of True in a bool mask."""
    padded = np.concatenate([[False], mask, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])]


def _hyperslab(h5ref: str, full: tuple[int, ...], frame: int, row0: int, rows: int) -> ET.Element:
    """XDMF HyperSlab of rows [row0, row0 + rows) of frame ``frame`` of a (T, R, 3) dataset."""
    item = ET.Element("DataItem", ItemType="HyperSlab", Type="HyperSlab",
                      Dimensions=f"1 {rows} 3")
    sel = ET.SubElement(item, "DataItem", Dimensions="3 3", Format="XML", NumberType="Int")
    sel.text = f"{frame} {row0} 0  1 1 1  1 {rows} 3"
    src = ET.SubElement(item, "DataItem", Dimensions=" ".join(map(str, full)), Format="HDF",
                        NumberType="Float", Precision="8")
    src.text = h5ref
    return item


def _uniform_grid(name: str, rows: int) -> ET.Element:
    grid = ET.Element("Grid", Name=name, GridType="Uniform")
    ET.SubElement(grid, "Topology", TopologyType="Polyvertex", NumberOfElements=str(rows),
                  NodesPerElement="1")
    return grid


def write_xdmf(h5path: str | os.PathLike[str],
               xdmf_path: str | os.PathLike[str] | None = None) -> Path:
    """Write an XDMF index of a trajectory so ParaView/VisIt can open it; returns its path.

    Default path: the trajectory's with suffix ``.xdmf``, beside it (the HDF5 file is referenced
    relative to it). Layout: a temporal collection ``mobile spheres`` with one Polyvertex grid
    per frame (positions as geometry, U and V as node vectors), and a static grid
    ``fixed spheres`` (positions of the first frame; fixed spheres do not move). If the mobile
    spheres are not one contiguous block of indices, each frame is a spatial collection of one
    grid per contiguous block. Only the complete frames are indexed.
    """
    h5path = Path(h5path)
    out = Path(xdmf_path) if xdmf_path is not None else h5path.with_suffix(".xdmf")
    with open_trajectory(h5path) as tr:
        n_frames = tr.n_frames
        if n_frames == 0:
            raise InputError(f"trajectory {str(h5path)!r} has no frames to index")
        fixed = tr.fixed
        times = tr.time
        shapes = {name: tuple(tr.file[name].shape) for name in FRAME_ARRAYS}
    ref = os.path.relpath(h5path.resolve(), out.resolve().parent).replace(os.sep, "/")
    mobile_runs = _runs(~fixed)
    fixed_runs = _runs(fixed)
    mobile_offset = np.concatenate([[0], np.cumsum(~fixed)]).astype(int)

    root = ET.Element("Xdmf", Version="3.0")
    domain = ET.SubElement(root, "Domain")

    def grid_for(name: str, frame: int, lo: int, hi: int, with_velocity: bool) -> ET.Element:
        g = _uniform_grid(name, hi - lo)
        geom = ET.SubElement(g, "Geometry", GeometryType="XYZ")
        geom.append(_hyperslab(f"{ref}:/positions", shapes["positions"], frame, lo, hi - lo))
        if with_velocity:
            m0 = int(mobile_offset[lo])
            for vname in ("U", "V"):
                att = ET.SubElement(g, "Attribute", Name=vname, AttributeType="Vector",
                                    Center="Node")
                att.append(_hyperslab(f"{ref}:/{vname}", shapes[vname], frame, m0, hi - lo))
        return g

    if fixed_runs:
        if len(fixed_runs) == 1:
            lo, hi = fixed_runs[0]
            domain.append(grid_for("fixed spheres", 0, lo, hi, False))
        else:
            coll = ET.SubElement(domain, "Grid", Name="fixed spheres", GridType="Collection",
                                 CollectionType="Spatial")
            for k, (lo, hi) in enumerate(fixed_runs):
                coll.append(grid_for(f"fixed block {k}", 0, lo, hi, False))
    if mobile_runs:
        temporal = ET.SubElement(domain, "Grid", Name="mobile spheres", GridType="Collection",
                                 CollectionType="Temporal")
        for i in range(n_frames):
            time_el = ET.Element("Time", Value=repr(float(times[i])))
            if len(mobile_runs) == 1:
                lo, hi = mobile_runs[0]
                g = grid_for(f"frame {i}", i, lo, hi, True)
                g.insert(0, time_el)
            else:
                g = ET.Element("Grid", Name=f"frame {i}", GridType="Collection",
                               CollectionType="Spatial")
                g.append(time_el)
                for k, (lo, hi) in enumerate(mobile_runs):
                    g.append(grid_for(f"frame {i} block {k}", i, lo, hi, True))
            temporal.append(g)
    ET.indent(root, space=" ")
    text = ('<?xml version="1.0" ?>\n<!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>\n'
            + ET.tostring(root, encoding="unicode") + "\n")
    tmp = out.with_name(out.name + f".tmp.{os.getpid()}")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, out)
    return out
