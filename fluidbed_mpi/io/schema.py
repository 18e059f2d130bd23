"""The file layout as data: format names and version, units, frame datasets, status strings.

Everything a writer and a reader of the trajectory and checkpoint files must agree on lives
here, so that the two cannot drift apart (the layout itself is described in the docstring of
:mod:`fluidbed_mpi.io`). Also the small helpers both sides use: JSON of solver parameters,
reading a field from a State or a mapping, the scene stored in a file's attributes.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import sys
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..config import ConfigError, Scene, scene_from_dict
from ..errors import InputError

__all__ = ["FORMAT", "CHECKPOINT_FORMAT", "FORMAT_VERSION", "STATUS_LENGTH", "STATUS_RUNNING",
           "STATUS_CLOSED_WITHOUT_END", "UNITS", "FRAME_ARRAYS", "SERIES"]

#: ``format`` attribute of a trajectory file.
FORMAT: str = "fluidbed_mpi trajectory"
#: ``format`` attribute of a checkpoint file.
CHECKPOINT_FORMAT: str = "fluidbed_mpi checkpoint"
#: Layout version of both files; bumped on any incompatible change.
FORMAT_VERSION: int = 1
#: Bytes kept of the ``/run_status`` string.
STATUS_LENGTH: int = 1024

# ``/run_status`` values. The writer sets STATUS_RUNNING when it opens a file (on resume:
# "running (resumed from the checkpoint at step K)"); `fluidbed run` ends it with a line
# starting "finished", "stopped" (a stop signal, checkpointed) or "failed" (the error; the last
# good state checkpointed); a writer closed without an end status (library use) leaves
# STATUS_CLOSED_WITHOUT_END. A killed writer leaves a status starting with STATUS_RUNNING.
#: Status of a run whose writer is open (or was killed while open).
STATUS_RUNNING: str = "running"
#: Status of a writer closed by a library user who recorded no end status.
STATUS_CLOSED_WITHOUT_END: str = "closed cleanly (no end status recorded)"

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


# --------------------------------------------------------------------------------------------
# Small helpers


def _code_version() -> str:
    # __version__ lives on the top-level package (fluidbed_mpi), not on this subpackage
    pkg = sys.modules.get(__name__.partition(".")[0])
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


def _scene_from_attrs(attrs: Any, where: str) -> Scene:
    if "scene_json" not in attrs:
        raise InputError(f"{where}: attribute 'scene_json' (the scene) is missing")
    try:
        return scene_from_dict(json.loads(attrs["scene_json"]))
    except (ValueError, ConfigError) as exc:
        raise InputError(f"{where}: attribute 'scene_json' is not a valid scene: {exc}") from None


def _status_bytes(text: str) -> bytes:
    """``/run_status`` is a fixed-length string: UTF-8, cut to STATUS_LENGTH bytes."""
    return str(text).encode("utf-8")[:STATUS_LENGTH]

