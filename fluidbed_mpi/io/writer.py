"""Writing a run: :class:`TrajectoryWriter` (trajectory frames, checkpoints, the run status).

Safety against SIGKILL. The trajectory is written in HDF5's single-writer/multiple-reader
(SWMR) mode (``libver="latest"``, ``swmr_mode = True`` right after the datasets are created, so
no object or attribute is created afterwards) and flushed after every frame. SWMR orders the
writes so that the file on disk is a valid HDF5 file at every instant: a reader can follow a
running job, and after a kill every flushed frame is there. (This protects against the process
dying, not against the machine losing power: the flush does not fsync.) What a killed writer
leaves behind, HDF5's "open for writing" flags, is handled in :mod:`fluidbed_mpi.io.h5repair`.
Checkpoints are written atomically (:mod:`fluidbed_mpi.io.checkpoint`).

Resume (``TrajectoryWriter(..., resume=True)``): reopen the trajectory in append mode (after
clearing the flags of a killed writer, having checked that it is really gone), check it belongs
to the same run as the checkpoint and that the scene is unchanged (only ``time.t_end`` and
``output.*`` may differ), drop the frames after the checkpoint's step (a continuation
recomputes them bit-identically), and continue appending. Each resume is recorded in the
``resumes_json`` attribute.

MPI. The h5py here is a serial build (``h5py.get_config().mpi`` is False), so there is no
parallel HDF5: the writer gathers the state to rank 0 and rank 0 alone opens and writes the
files. ``State`` arrays may be either replicated (every rank holds all rows) or distributed
(each rank holds a contiguous block of rows, in rank order); the writer tells which from the row
counts on every rank. Errors on rank 0 are broadcast, so every rank raises together and none is
left waiting in a collective. ``comm`` may be an mpi4py communicator, a PETSc one, or None
(serial).
"""

from __future__ import annotations

import json
import math
import os
import platform
import socket
import uuid
from pathlib import Path
from typing import Any, Callable, Mapping

import h5py
import numpy as np

from ..config import Scene
from ..errors import InputError
from ..profiling import profiled
from .checkpoint import (_read_checkpoint_raw, _remove_stale_temps, _write_checkpoint_file,
                         checkpoint_path)
from .h5repair import _clear_write_flags, _open_h5_read, _write_flags, _writer_alive
from .schema import (FORMAT, FORMAT_VERSION, FRAME_ARRAYS, SERIES, STATUS_CLOSED_WITHOUT_END,
                     STATUS_LENGTH, STATUS_RUNNING, UNITS, _FRAME_DATASETS,
                     _REQUIRED_STATE_FIELDS, _STATS_FIELDS, _UNIT_SYSTEM, _code_version, _dumps,
                     _get, _now, _state_fields, _status_bytes)

__all__ = ["TrajectoryWriter"]

# Scene fields that may change between a checkpoint and its continuation: the end time
# (extend a run) and where/how often output goes. Everything else changes the dynamics.
_RESUMABLE_CHANGES = ("time.t_end", "output.")


def _mpi_comm(comm: Any) -> Any:
    """An mpi4py communicator (or None for serial) from mpi4py, PETSc or None."""
    if comm is None:
        return None
    if hasattr(comm, "tompi4py"):  # petsc4py.PETSc.Comm
        return comm.tompi4py()
    if hasattr(comm, "Get_rank") and hasattr(comm, "bcast"):
        return comm
    raise InputError(f"comm = {comm!r}: expected an mpi4py or PETSc communicator, or None")


def _scene_differences(a: Scene, b: Scene) -> list[str]:
    """Dotted keys whose values differ between two scenes."""
    da, db = a.to_dict(), b.to_dict()
    return [f"{s}.{k}" for s in da for k in da[s] if da[s][k] != db[s][k]]



class TrajectoryWriter:
    """Writes a run's trajectory frames and checkpoints (layout: :mod:`fluidbed_mpi.io`).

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
            _create_status(f, STATUS_RUNNING)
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
        _remove_stale_temps(self.checkpoint_file)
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
        _remove_stale_temps(self.checkpoint_file)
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
        # how the previous writer ended, before its status is overwritten: a status still
        # "running" means it never closed the file (killed: SIGKILL, a crash, a node lost);
        # anything else is the end it recorded (e.g. stopped by SIGTERM, checkpointed)
        prev = f["run_status"][()] if "run_status" in f else b""
        prev = prev.decode("utf-8", "replace") if isinstance(prev, bytes) else str(prev)
        resumes = json.loads(f.attrs.get("resumes_json", "[]"))
        resumes.append({"at": _now(), "checkpoint_step": ck_step, "t": float(ck["t"]),
                        "frames_kept": keep, "frames_dropped": n - keep,
                        "after_kill": prev.startswith(STATUS_RUNNING),
                        "previous_status": prev,
                        "last_frame_step": int(steps[n - 1]) if n else None,
                        "code_version": _code_version()})
        self._header(f)
        f.attrs["resumes_json"] = _dumps(resumes)
        if "run_status" not in f:          # a file written before run_status existed
            _create_status(f, "")
        f["run_status"][()] = _status_bytes(f"{STATUS_RUNNING} (resumed from the checkpoint at "
                                            f"step {ck_step})")
        return {"run_id": run_id, "n_frames": keep,
                "last_step": int(steps[keep - 1]) if keep else None, "checkpoint_step": ck_step}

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
        self._check_arrays(values, f"write_checkpoint(step {step})")
        _write_checkpoint_file(self.checkpoint_file, values, state_class=state_class,
                               run_id=self.run_id, trajectory=self.path.name, scene=self.scene,
                               solver_info_json=self._solver_info)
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
                if ds is not None and bytes(ds[()]).startswith(STATUS_RUNNING.encode()):
                    ds[()] = _status_bytes(STATUS_CLOSED_WITHOUT_END)
                self._f.close()
                self._f = None

        self._on_root(_close)

    def __enter__(self) -> "TrajectoryWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()



def _create_status(f: h5py.File, text: str) -> None:
    """The fixed-length ``/run_status`` string (made before SWMR starts: no object may be
    created afterwards, but a dataset's value may be rewritten)."""
    ds = f.create_dataset("run_status", shape=(), dtype=f"S{STATUS_LENGTH}")
    ds[()] = _status_bytes(text)
    ds.attrs["description"] = ("how the run stands or ended: running, finished, stopped (signal; "
                               "checkpointed), failed (error; last good state checkpointed)")

