"""Checkpoints: the full state of a run in one small HDF5 file, replaced atomically.

A checkpoint (``run.ckpt.h5`` beside ``run.h5``, :func:`checkpoint_path`) is written by
``TrajectoryWriter.write_checkpoint`` every ``output.checkpoint_every`` steps and read by
:func:`read_checkpoint` for a bit-identical continuation (``fluidbed resume``).

Atomicity. A checkpoint is a complete small HDF5 file, written under a temporary name,
fsync'ed, then ``os.replace``'d over ``run.ckpt.h5`` (and the directory fsync'ed), so at every
instant ``run.ckpt.h5`` is either the previous complete checkpoint or the new complete one
(:func:`_write_checkpoint_file`). Its group ``/checkpoint`` holds every field of the ``State``
(arrays bit-exactly, in their own dtype, each with a SHA-256 of its bytes; each dataset tagged
with its ``kind`` so that it reads back as the same Python type), the scene, and the run id
shared with the trajectory. A state with non-finite positions or velocities is refused, so a
blown-up run cannot replace the last good checkpoint.

Reading fails loudly (:class:`~fluidbed_mpi.errors.InputError` naming the file and the field)
on a missing or unknown field, a corrupt array or a field inconsistent with the scene.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import math
import os
from pathlib import Path
from typing import Any, Callable, Mapping

import h5py
import numpy as np

from ..config import Scene
from ..errors import InputError
from .h5repair import _open_h5_read
from .schema import (CHECKPOINT_FORMAT, FORMAT, FORMAT_VERSION, UNITS, _REQUIRED_STATE_FIELDS,
                     _code_version, _dumps, _now, _scene_from_attrs)

__all__ = ["checkpoint_path", "read_checkpoint"]

# The State class a checkpoint without a ``state_class`` attribute is rebuilt as.
_DEFAULT_STATE_CLASS = "fluidbed_mpi.dynamics.simulation:State"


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


# --------------------------------------------------------------------------------------------
# Writing


def _write_checkpoint_file(ck: Path, values: Mapping[str, Any], *, state_class: str,
                           run_id: str, trajectory: str, scene: Scene,
                           solver_info_json: str) -> None:
    """Write one checkpoint atomically over ``ck`` (serial: the writer's rank 0 calls it).

    ``values``: every State field (arrays global, already checked against the scene);
    ``state_class``: ``"module:qualname"`` of the State, recorded to rebuild it;
    ``trajectory``: the trajectory's file name, ``run_id`` its run id (a checkpoint belongs to
    one run); ``solver_info_json``: the solver parameters, as JSON.
    """
    what = f"write_checkpoint(step {int(values['step'])})"
    for name in ("positions", "U", "V"):
        if not np.all(np.isfinite(values[name])):
            raise InputError(f"{what}: State.{name} holds non-finite values; checkpoint not "
                             "written (the previous one is kept)")
    tmp = ck.with_name(f"{ck.name}.tmp.{os.getpid()}")
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = CHECKPOINT_FORMAT
            f.attrs["format_version"] = FORMAT_VERSION
            f.attrs["code_version"] = _code_version()
            f.attrs["run_id"] = run_id
            f.attrs["trajectory"] = trajectory
            f.attrs["written_at"] = _now()
            f.attrs["scene_toml"] = scene.to_toml()
            f.attrs["scene_json"] = _dumps(scene.to_dict())
            f.attrs["solver_info_json"] = solver_info_json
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


def _remove_stale_temps(ck: Path) -> None:
    """Delete the temporary files a kill in the middle of a checkpoint write left beside ``ck``."""
    for q in ck.parent.glob(ck.name + ".tmp.*"):
        try:
            q.unlink()
        except OSError:
            pass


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
# Reading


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


#: Modules a ``state_class`` spec of an older checkpoint may name, and where they live now
#: (the flat modules moved into subpackages: ``fluidbed_mpi.simulation`` is
#: ``fluidbed_mpi.dynamics.simulation``). Checkpoints on disk keep the name they were written
#: with, so these stay for as long as such files can be read.
_MOVED_STATE_MODULES = {
    "fluidbed_mpi.simulation": "fluidbed_mpi.dynamics.simulation",
}


def _import_state_class(spec: str, where: str) -> Callable[..., Any]:
    module, _, qualname = spec.partition(":")
    module = _MOVED_STATE_MODULES.get(module, module)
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
    class recorded in the checkpoint (``fluidbed_mpi.dynamics.simulation.State``). ``dict``
    gives a plain dict. Arrays come back in the dtype they were written in, bit for bit.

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

