"""Reading a trajectory file: :func:`open_trajectory` -> :class:`Trajectory`.

Needs no simulation module: analysis, plots and ``fluidbed info`` read files with this alone.
A file can be read while its writer runs (SWMR: each read refreshes the datasets' extent), after
it finished, and after its writer was killed (:mod:`fluidbed_mpi.io.h5repair`). The number of
frames is the shortest frame dataset (:attr:`Trajectory.n_frames`): after a kill the last frame
may be only partly extended (``positions`` one frame longer than ``time``, say), and every array
this reader returns is cut to the complete frames.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from ..config import Scene
from ..errors import InputError
from .checkpoint import _read_checkpoint_raw, checkpoint_path
from .h5repair import _open_h5_read, _write_flags, writer_state
from .schema import (CHECKPOINT_FORMAT, FORMAT, FORMAT_VERSION, FRAME_ARRAYS, SERIES,
                     _FRAME_DATASETS, _STATS_FIELDS, _scene_from_attrs)

__all__ = ["Trajectory", "open_trajectory"]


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
        "running" while its writer runs, or if the writer was killed (see `writer_state`)."""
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
    def writer_state(self) -> str:
        """``"closed"``, ``"alive"`` (being written), ``"killed"`` or ``"unknown"`` (flags set,
        writer on another host): see :func:`fluidbed_mpi.io.h5repair.writer_state`."""
        return writer_state(self.path, self.file.attrs)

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

