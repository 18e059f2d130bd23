"""Campaigns: parameter sweeps of the bed, run here (resumable) or emitted as cluster job arrays.

A campaign file (TOML) names a base scene and the points to run::

    [campaign]
    scene = "thesis_cell"            # shipped scene name or a scene file
    seeds = [1, 2]                   # replicas per point (particles.seed)
    duration = 1000.0                # time.t_end, a/U0 (optional)
    output_every = 10                # output.every, steps (optional)
    checkpoint_every = 100           # output.checkpoint_every, steps (optional)
    [campaign.set]                   # overrides for every point
    "accuracy.tol" = 1e-4
    [campaign.grid]                  # every combination of these lists is a point
    "physics.stokes" = [1.0, 3.0, 10.0]
    "physics.u_inf" = [0.3]
    [[campaign.points]]              # explicit points, added to the grid's (optional)
    "physics.stokes" = 100.0
    "physics.u_inf" = 0.5

Keys are those of ``fluidbed run --set`` (``section.field``); ``scene`` may also vary in the grid
and the explicit points (other cells of the thesis's table). Every point's scene is built with
:func:`fluidbed_mpi.config.apply_overrides` and so validated before anything runs: an unknown
key, an empty grid, an out-of-range value is an :class:`~fluidbed_mpi.errors.InputError` naming
the field.

``fluidbed sweep CAMPAIGN.toml --out DIR`` lays out::

    DIR/campaign.toml              the campaign as resolved (spec, base scenes, point list)
    DIR/summary.csv                one row per point and seed (rewritten atomically)
    DIR/sweep.log                  what the sweep did, appended
    DIR/points/<id>/scene.toml     the point's resolved scene (output.file = "run.h5")
    DIR/points/<id>/run.h5         trajectory, run.ckpt.h5 its checkpoint (fluidbed run)
    DIR/points/<id>/log.txt        stdout and stderr of every attempt, appended
    DIR/points/<id>/attempts.jsonl one line per attempt start and end (exit status, wall time)

and runs each point as its own ``fluidbed run`` subprocess, or ``fluidbed resume`` when its
checkpoint exists, K at a time on R ranks each. A point is *done* when its last attempt exited 0
and its checkpoint reached ``time.t_end``; done points are never run again. ``--emit slurm|pbs``
writes job-array scripts for the same layout instead (see :mod:`fluidbed_mpi.campaign_emit`).

Exit statuses of ``fluidbed sweep``: 0 every point done; 1 some point failed (the others ran,
see summary.csv); 2 bad input; 75 interrupted (SIGTERM/SIGUSR1: forwarded to the runs, which
checkpoint; re-run the same command to continue).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime
import difflib
import fcntl
import hashlib
import io
import itertools
import json
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence, TextIO

from .config import ConfigError, Scene, apply_overrides, load_scene
from .errors import EXIT_FAILURE, EXIT_INTERRUPTED, EXIT_OK, InputError

__all__ = [
    "Campaign",
    "Point",
    "load_campaign",
    "campaign_from_dict",
    "prepare_directory",
    "point_record",
    "write_summary",
    "Sweep",
    "add_sweep_parser",
    "sweep_command",
]

#: Keys of the [campaign] table.
CAMPAIGN_KEYS = ("name", "description", "scene", "seeds", "duration", "output_every",
                 "checkpoint_every", "set", "grid", "points")

#: [campaign] shorthands and the scene field each one sets.
SHORTHANDS = {"duration": "time.t_end", "output_every": "output.every",
              "checkpoint_every": "output.checkpoint_every"}

#: Scene fields the sweep sets itself (per point), not allowed in a campaign.
RESERVED_KEYS = {"output.file": "the sweep writes each point to DIR/points/<id>/run.h5"}

POINTS_DIR = "points"
SCENE_FILE = "scene.toml"
TRAJECTORY_FILE = "run.h5"
CHECKPOINT_FILE = "run.ckpt.h5"      # output.checkpoint_path("run.h5")
LOG_FILE = "log.txt"
ATTEMPTS_FILE = "attempts.jsonl"
ANALYSIS_FILE = "analysis.json"
SUMMARY_FILE = "summary.csv"
RESOLVED_FILE = "campaign.toml"
LOCK_FILE = ".sweep.lock"
SWEEP_LOG = "sweep.log"
SUPERSEDED_DIR = "superseded"

#: Status values of summary.csv.
STATUSES = ("done", "running", "pending", "failed")

#: Longest readable point id; longer ones are cut and get a hash suffix.
MAX_ID_LENGTH = 96


# --------------------------------------------------------------------------------------------
# TOML values and documents (the resolved campaign is written back as TOML)


def toml_literal(v: Any) -> str:
    """A plain value (bool, int, float, str, list of them) as a TOML literal.

    Floats use ``repr`` (shortest round-trip form, always with ``.`` or an exponent, so TOML
    reads them back as the same float).
    """
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        # JSON strings are TOML basic strings, except that TOML forbids a raw DEL.
        return json.dumps(v, ensure_ascii=False).replace("\x7f", "\\u007F")
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_literal(x) for x in v) + "]"
    raise TypeError(f"not a TOML value: {v!r}")


def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k, ensure_ascii=False)


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def dump_toml(doc: Mapping[str, Any], _path: tuple[str, ...] = ()) -> str:
    """A nested dict (tables, arrays of tables of plain values, plain values) as TOML text."""
    lines: list[str] = []
    for k, v in doc.items():
        if not isinstance(v, dict) and not _is_table_array(v):
            lines.append(f"{_toml_key(k)} = {toml_literal(v)}")
    for k, v in doc.items():
        path = _path + (k,)
        header = ".".join(_toml_key(p) for p in path)
        if isinstance(v, dict):
            lines.append(f"\n[{header}]")
            lines.append(dump_toml(v, path))
        elif _is_table_array(v):
            for item in v:
                lines.append(f"\n[[{header}]]")
                lines.append(dump_toml(item, path))
    return "\n".join(x for x in lines if x != "")


def _flatten(doc: Any, prefix: str = "") -> dict[str, Any]:
    """{dotted path: value} of a parsed TOML document (arrays of tables indexed ``[i]``)."""
    out: dict[str, Any] = {}
    if isinstance(doc, dict):
        for k, v in doc.items():
            key = _toml_key(k)
            out.update(_flatten(v, f"{prefix}.{key}" if prefix else key))
    elif _is_table_array(doc):
        for i, item in enumerate(doc):
            out.update(_flatten(item, f"{prefix}[{i}]"))
    else:
        out[prefix] = doc
    return out


def document_differences(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    """Human-readable differences between two parsed TOML documents, by dotted path."""
    a, b = _flatten(dict(old)), _flatten(dict(new))
    diffs = []
    for key in list(a) + [k for k in b if k not in a]:
        if key not in b:
            diffs.append(f"{key}: {toml_literal(a[key])} -> (absent)")
        elif key not in a:
            diffs.append(f"{key}: (absent) -> {toml_literal(b[key])}")
        elif a[key] != b[key] or type(a[key]) is not type(b[key]):
            diffs.append(f"{key}: {toml_literal(a[key])} -> {toml_literal(b[key])}")
    return diffs


# --------------------------------------------------------------------------------------------
# Files written atomically


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` so that a reader (or a kill) sees the old or the new file.

    temp file in the same directory, fsync, ``os.replace``, fsync of the directory.
    """
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w", encoding="utf-8", newline="") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def append_line(path: Path, record: Mapping[str, Any]) -> None:
    """Append one JSON line and fsync (a torn last line after a kill is skipped on reading)."""
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(record, sort_keys=True) + "\n")
        f.flush()
        os.fsync(f.fileno())


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


# --------------------------------------------------------------------------------------------
# The campaign


@dataclass(frozen=True)
class Point:
    """One run of a campaign.

    Attributes:
        id: directory name under ``DIR/points/`` (deterministic, readable).
        values: ``((key, value), ...)`` the point's own keys as written in the grid or the
            explicit point (``scene`` included when it varies), without the seed.
        seed: ``particles.seed`` of the run.
        scene_ref: the base scene as written (shipped name or file).
        overrides: every ``key=value`` applied to the base scene, in order.
        scene: the resolved, validated scene (``output.file = "run.h5"``).
    """

    id: str
    values: tuple[tuple[str, Any], ...]
    seed: int
    scene_ref: str
    overrides: tuple[str, ...]
    scene: Scene

    def column(self, key: str) -> Any:
        """Value of a summary column: the scene reference or the resolved scene's field."""
        if key == "scene":
            return self.scene_ref
        section, _, name = key.partition(".")
        return self.scene.to_dict()[section].get(name, "")


@dataclass(frozen=True)
class Campaign:
    """A validated campaign: its spec (the [campaign] table, normalised) and its points.

    Attributes:
        name: short name (job names); default the file's stem.
        spec: the [campaign] table as plain values (the part a user edits).
        columns: summary columns before ``seed``: the grid keys as written, then the keys of
            the explicit points that are not grid keys.
        points: every (point, seed), grid points first (row-major in the order written).
        base_scenes: ``{scene reference: Scene}`` of every base scene used.
        source: the campaign file (None when built from a dict).
    """

    name: str
    spec: dict[str, Any]
    columns: tuple[str, ...]
    points: tuple[Point, ...]
    base_scenes: dict[str, Scene]
    source: Path | None = None

    def resolved_document(self) -> dict[str, Any]:
        """What ``DIR/campaign.toml`` holds: the spec, every base scene in full, the points.

        Two campaigns with equal documents run the same scenes, so comparing documents is how
        a changed campaign under an existing DIR is detected.
        """
        return {
            "campaign": self.spec,
            "resolved": {
                "columns": list(self.columns),
                "scenes": {ref: s.to_dict() for ref, s in self.base_scenes.items()},
                "points": [{"id": p.id, "scene": p.scene_ref, "seed": p.seed,
                            "overrides": list(p.overrides)} for p in self.points],
            },
        }

    def resolved_toml(self) -> str:
        head = ("# The campaign as resolved by `fluidbed sweep` (do not edit: a changed campaign\n"
                "# is refused unless --force). [campaign] is the spec as given; [resolved] holds\n"
                "# every base scene in full and the point list (the array index of each point).\n")
        if self.source is not None:
            head += f"# source: {self.source}\n"
        return head + "\n" + dump_toml(self.resolved_document()) + "\n"


def _shown(v: Any) -> str:
    """A value for an error message (also one that is not a plain TOML value)."""
    try:
        return toml_literal(v)
    except TypeError:
        return "{...}" if isinstance(v, dict) else str(v)


def _check_plain_value(where: str, v: Any) -> None:
    """A campaign value must be a number, string, boolean or array of them (a scene value)."""
    if v is None:
        raise InputError(f"{where}: expected a value (number, string, boolean or array), got "
                         "none")
    if isinstance(v, dict):
        raise InputError(f"{where}: expected a value (number, string, boolean or array), got a "
                         "table")
    if isinstance(v, (datetime.date, datetime.time, datetime.datetime)):
        raise InputError(f"{where} = {v}: expected a number, string, boolean or array, got a "
                         "date/time")
    if isinstance(v, list):
        for i, x in enumerate(v):
            _check_plain_value(f"{where}[{i}]", x)


def _valid_scene_keys() -> list[str]:
    from .config import _section_classes  # the same table apply_overrides checks against
    return [f"{s}.{f.name}" for s, c in _section_classes().items()
            for f in dataclasses.fields(c)]


def _check_key(where: str, key: str, allow_scene: bool) -> None:
    """A campaign key must be a scene field (or ``scene`` in the grid and explicit points)."""
    if allow_scene and key == "scene":
        return
    if key in RESERVED_KEYS:
        raise InputError(f"{where}: {key} cannot be set in a campaign ({RESERVED_KEYS[key]})")
    valid = _valid_scene_keys()
    if key not in valid:
        close = difflib.get_close_matches(key, valid, n=1, cutoff=0.6)
        hint = f" (did you mean {close[0]}?)" if close else ""
        extra = "; or scene (the base scene)" if allow_scene else ""
        raise InputError(f"{where}: unknown key {key!r}{hint}; valid keys: section.field as in "
                         f"'fluidbed run --set', e.g. physics.u_inf{extra}")


def _resolve_scene_ref(ref: Any, where: str, base_dir: Path | None) -> tuple[str, Scene]:
    """(reference as written, Scene) of a base scene: a scene file (relative to the campaign
    file's folder, then to the working directory) or a shipped name."""
    if not isinstance(ref, str) or not ref:
        raise InputError(f"{where} = {_shown(ref) if ref is not None else '(missing)'}: "
                         "expected a shipped scene name (see 'fluidbed scenes') or a scene file")
    candidates = []
    if base_dir is not None and not Path(ref).is_absolute():
        candidates.append(base_dir / ref)
    candidates.append(Path(ref))
    try:
        for c in candidates:
            if c.is_file():
                return ref, load_scene(c)
        return ref, load_scene(ref)
    except InputError as exc:
        raise InputError(f"{where} = {toml_literal(ref)}: {exc}") from None


def _id_part(v: Any) -> str:
    """A value as it appears in a point id: 10.0 -> 10, [34.0, 2.0, 75.0] -> 34x2x75."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        text = repr(v)
        return text[:-2] if text.endswith(".0") else text
    if isinstance(v, (list, tuple)):
        return "x".join(_id_part(x) for x in v)
    if isinstance(v, str):
        return Path(v).stem if v.endswith(".toml") else v
    return str(v)


def _sanitise(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=+-]+", "-", text).strip("-") or "point"


def point_id(values: Sequence[tuple[str, Any]], seed: int) -> str:
    """Deterministic readable id: ``physics.stokes=10_physics.u_inf=0.3_seed1``.

    Characters outside ``[A-Za-z0-9._=+-]`` become ``-``; an id longer than MAX_ID_LENGTH is
    cut and gets 8 hex digits of a SHA-1 of the exact values, so it stays unique.
    """
    readable = _sanitise("_".join([f"{k}={_id_part(v)}" for k, v in values] + [f"seed{seed}"]))
    if len(readable) <= MAX_ID_LENGTH:
        return readable
    digest = hashlib.sha1(json.dumps([list(map(list, values)), seed]).encode()).hexdigest()[:8]
    return readable[:MAX_ID_LENGTH - 9] + "-" + digest


def campaign_from_dict(data: Mapping[str, Any], *, source: Path | None = None,
                       name: str | None = None, base_dir: Path | None = None) -> Campaign:
    """Validate a parsed campaign document and resolve every point (see the module docstring).

    ``source`` names the file in messages; ``base_dir`` is where relative scene files are
    looked for first (the campaign file's folder); ``name`` is the default campaign name.
    Raises :class:`InputError` naming the field (``campaign.grid."physics.stokes"[2]``) for an
    unknown key, a missing scene, an empty grid, a repeated point, or any value the scene
    rejects (the message then carries the scene's own text: field, value, allowed range).
    """
    try:
        return _campaign_from_dict(data, source, name, base_dir)
    except InputError as exc:
        raise InputError(f"{source}: {exc}" if source is not None else str(exc)) from None


def _campaign_from_dict(data: Mapping[str, Any], source: Path | None, name: str | None,
                        base_dir: Path | None) -> Campaign:
    if not isinstance(data, Mapping):
        raise InputError("campaign: expected a TOML document with a [campaign] table")
    extra = [k for k in data if k != "campaign"]
    if extra:
        raise InputError(f"unknown top-level table or key {extra[0]!r}: a campaign file has "
                         "only [campaign] and its sub-tables ([campaign.set], [campaign.grid], "
                         "[[campaign.points]])")
    if "campaign" not in data or not isinstance(data["campaign"], Mapping):
        raise InputError("[campaign] is missing: a campaign file needs a [campaign] table with "
                         "at least scene = \"...\"")
    c = dict(data["campaign"])
    for key in c:
        if key not in CAMPAIGN_KEYS:
            close = difflib.get_close_matches(key, CAMPAIGN_KEYS, n=1, cutoff=0.6)
            hint = f" (did you mean {close[0]}?)" if close else ""
            raise InputError(f"unknown key campaign.{key}{hint}; valid keys: "
                             + ", ".join(CAMPAIGN_KEYS))
    # --- name, description
    cname = c.get("name", name if name is not None else (source.stem if source else "campaign"))
    if not isinstance(cname, str) or not re.fullmatch(r"[A-Za-z0-9._-]{1,64}", cname):
        raise InputError(f"campaign.name = {_shown(cname)}: must be 1-64 characters of "
                         "A-Z a-z 0-9 . _ - (it names the scheduler jobs)")
    desc = c.get("description", "")
    if not isinstance(desc, str):
        raise InputError(f"campaign.description: expected a string, got {_shown(desc)}")

    # --- base scene
    if "scene" not in c:
        raise InputError("campaign.scene is missing: a shipped scene name (see 'fluidbed "
                         "scenes') or a scene file")
    default_ref, _ = _resolve_scene_ref(c["scene"], "campaign.scene", base_dir)

    # --- set, grid, explicit points
    set_ = c.get("set", {})
    grid = c.get("grid", {})
    points_in = c.get("points", [])
    if not isinstance(set_, Mapping):
        raise InputError("campaign.set: expected a table [campaign.set] of key = value")
    if not isinstance(grid, Mapping):
        raise InputError("campaign.grid: expected a table [campaign.grid] of key = [values]")
    if not isinstance(points_in, list) or not all(isinstance(p, Mapping) for p in points_in):
        raise InputError("campaign.points: expected an array of tables [[campaign.points]], "
                         "each of key = value")
    if "grid" in c and not grid:
        raise InputError("campaign.grid is empty: give at least one key = [values], or remove "
                         "[campaign.grid]")
    for key, v in set_.items():
        where = f'campaign.set."{key}"'
        _check_key(where, key, allow_scene=False)
        _check_plain_value(where, v)
    for key, vals in grid.items():
        where = f'campaign.grid."{key}"'
        _check_key(where, key, allow_scene=True)
        if not isinstance(vals, list):
            raise InputError(f"{where} = {_shown(vals)}: expected an array of values (every "
                             "combination of the grid's arrays is a point)")
        if not vals:
            raise InputError(f"{where} = []: empty; a grid key needs at least one value")
        for i, v in enumerate(vals):
            _check_plain_value(f"{where}[{i}]", v)
        for i, v in enumerate(vals):
            if vals.index(v) != i:
                raise InputError(f"{where}[{i}] = {toml_literal(v)}: repeated (also at "
                                 f"[{vals.index(v)}]); each grid value must be distinct")
        if key in set_:
            raise InputError(f'{where} and campaign.set."{key}": a key is either set for every '
                             "point or varied in the grid, not both")
    for i, p in enumerate(points_in):
        if not p:
            raise InputError(f"campaign.points[{i}] is empty: give key = value pairs")
        for key, v in p.items():
            where = f'campaign.points[{i}]."{key}"'
            _check_key(where, key, allow_scene=True)
            _check_plain_value(where, v)
            if key in set_:
                raise InputError(f'{where} and campaign.set."{key}": set for every point '
                                 "already; vary it in the points or set it, not both")

    # --- shorthands
    shorthand_overrides: list[tuple[str, Any]] = []
    for short, key in SHORTHANDS.items():
        if short not in c:
            continue
        v = c[short]
        varied = key in set_ or key in grid or any(key in p for p in points_in)
        if varied:
            raise InputError(f'campaign.{short} and "{key}" in [campaign.set]/[campaign.grid]/'
                             f"[[campaign.points]]: campaign.{short} is {key}; give it once")
        _check_plain_value(f"campaign.{short}", v)
        shorthand_overrides.append((key, v))

    # --- seeds
    seed_elsewhere = ("particles.seed" in set_ or "particles.seed" in grid
                      or any("particles.seed" in p for p in points_in))
    if "seeds" in c:
        seeds = c["seeds"]
        if seed_elsewhere:
            raise InputError('campaign.seeds and "particles.seed" in [campaign.set]/'
                             "[campaign.grid]/[[campaign.points]]: the replicas are "
                             "campaign.seeds; give the seed once")
        if not isinstance(seeds, list) or not seeds:
            raise InputError(f"campaign.seeds = {_shown(seeds)}: expected a non-empty array of "
                             "integers >= 0 (replicas per point, particles.seed)")
        for i, s in enumerate(seeds):
            if not isinstance(s, int) or isinstance(s, bool) or s < 0:
                raise InputError(f"campaign.seeds[{i}] = {_shown(s)}: must be an integer "
                                 ">= 0 (particles.seed)")
            if seeds.index(s) != i:
                raise InputError(f"campaign.seeds[{i}] = {s}: repeated; seeds must be distinct")
        seed_list: list[int | None] = list(seeds)
    else:
        seed_list = [None]  # the scene's own particles.seed (maybe varied in the grid)

    # --- the points: grid product (row-major, keys in the order written), then explicit
    grid_keys = list(grid)
    combos: list[list[tuple[str, Any]]] = []
    if grid_keys:
        for values in itertools.product(*(grid[k] for k in grid_keys)):
            combos.append(list(zip(grid_keys, values)))
    combos.extend([list(p.items()) for p in points_in])
    if not combos:
        combos = [[]]  # no grid and no points: the base scene itself is the one point
    columns = grid_keys + [k for p in points_in for k in p if k not in grid_keys]
    columns = list(dict.fromkeys(columns))
    # The varied keys name the points: those that take more than one value, or any key of
    # an explicit point (so an explicit point never borrows a grid point's name).
    multi = {k for k in grid_keys if len(grid[k]) > 1} | {k for p in points_in for k in p}
    name_keys = [k for k in columns if k in multi]

    base_scenes: dict[str, Scene] = {default_ref: _resolve_scene_ref(
        c["scene"], "campaign.scene", base_dir)[1]}
    common = [f"{k}={toml_literal(v)}" for k, v in shorthand_overrides]
    common += [f"{k}={toml_literal(v)}" for k, v in set_.items()]
    points: list[Point] = []
    seen: dict[str, int] = {}
    for n, combo in enumerate(combos):
        n_grid = len(combos) - len(points_in)
        where_pt = (f"campaign.points[{n - n_grid}]" if n >= n_grid else
                    "campaign.grid point " + ", ".join(f"{k} = {toml_literal(v)}"
                                                      for k, v in combo))
        ref = default_ref
        for k, v in combo:
            if k == "scene":
                ref, sc = _resolve_scene_ref(v, f'{where_pt}: "scene"', base_dir)
                base_scenes.setdefault(ref, sc)
        base = base_scenes[ref]
        own = [f"{k}={toml_literal(v)}" for k, v in combo if k != "scene"]
        for seed in seed_list:
            seed_ov = [] if seed is None else [f"particles.seed={seed}"]
            overrides = tuple(common + own + seed_ov + [f'output.file="{TRAJECTORY_FILE}"'])
            try:
                scene = apply_overrides(base, overrides)
            except ConfigError as exc:
                raise InputError(f"{where_pt}{'' if seed is None else f', seed {seed}'}: "
                                 f"{exc}") from None
            absolute = _absolute_particle_file(scene, base_dir)
            if absolute is not None:  # the overrides reproduce the scene exactly
                overrides += (absolute,)
                scene = apply_overrides(base, overrides)
            values = tuple((k, v) for k, v in combo if k in name_keys)
            pid = point_id(values, scene.particles.seed)
            if pid in seen:
                raise InputError(f"{where_pt}{'' if seed is None else f', seed {seed}'}: the "
                                 f"same point as number {seen[pid] + 1} (id {pid}); every point "
                                 "must differ")
            seen[pid] = len(points)
            points.append(Point(pid, tuple(combo), scene.particles.seed, ref, overrides, scene))

    spec: dict[str, Any] = {"name": cname}
    if desc:
        spec["description"] = desc
    spec["scene"] = c["scene"]
    if "seeds" in c:
        spec["seeds"] = list(c["seeds"])
    for short in SHORTHANDS:
        if short in c:
            spec[short] = c[short]
    if set_:
        spec["set"] = dict(set_)
    if grid:
        spec["grid"] = {k: list(v) for k, v in grid.items()}
    if points_in:
        spec["points"] = [dict(p) for p in points_in]
    return Campaign(cname, spec, tuple(columns), tuple(points), base_scenes, source)


def _absolute_particle_file(scene: Scene, base_dir: Path | None) -> str | None:
    """The override that makes a relative ``particles.file`` absolute (relative to the
    campaign file's folder if it is there, else to the working directory), or None: each run
    starts in its own point folder."""
    f = scene.particles.file
    if not f or Path(f).is_absolute():
        return None
    p = (base_dir / f) if base_dir is not None and (base_dir / f).exists() else Path(f)
    return f"particles.file={toml_literal(str(p.resolve()))}"


def load_campaign(path: str | os.PathLike[str]) -> Campaign:
    """Load and validate a campaign file, or a shipped campaign by name (:func:`list_campaigns`).

    A relative scene file named in the campaign is looked for beside the campaign file first.
    """
    p = Path(path)
    if p.is_file():
        text, source, base_dir, name = p.read_text(encoding="utf-8"), p.resolve(), \
            p.resolve().parent, None
    else:
        name = p.name[:-5] if p.name.endswith(".toml") else p.name
        shipped = list_campaigns()
        if p.parent != Path(".") or name not in shipped:
            close = difflib.get_close_matches(name, shipped, n=1, cutoff=0.6)
            raise InputError(f"campaign {str(path)!r}: no such file, and no shipped campaign of "
                             f"that name{f' (did you mean {close[0]}?)' if close else ''}; "
                             "shipped: " + ", ".join(shipped))
        from importlib import resources
        text = resources.files(__package__ + ".campaigns").joinpath(
            f"{name}.toml").read_text(encoding="utf-8")
        source, base_dir = Path(f"campaign {name!r}"), None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{source}: invalid TOML: {exc}") from None
    return campaign_from_dict(data, source=source, name=name, base_dir=base_dir)


def list_campaigns() -> list[str]:
    """Names of the shipped campaigns (``fluidbed_mpi/campaigns/*.toml``)."""
    from importlib import resources
    folder = resources.files(__package__ + ".campaigns")
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


# --------------------------------------------------------------------------------------------
# The output directory


def _point_dir(out: Path, p: Point) -> Path:
    return out / POINTS_DIR / p.id


class DirectoryLock:
    """An exclusive ``flock`` on ``DIR/.sweep.lock``: one sweep per DIR at a time.

    The kernel drops the lock when the holder dies (also by SIGKILL), so a killed sweep never
    leaves a stale lock. Children do not inherit it (``subprocess`` closes other fds).
    """

    def __init__(self, out: Path):
        self.path = out / LOCK_FILE
        self.fd: int | None = None

    def acquire(self, blocking: bool = False) -> bool:
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
        except BlockingIOError:
            os.close(fd)
            return False
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()} {socket.gethostname()}\n".encode())
        self.fd = fd
        return True

    def holder(self) -> str:
        try:
            return self.path.read_text().strip() or "unknown"
        except OSError:
            return "unknown"

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def _check_writable_dir(out: Path) -> None:
    """Create DIR (and its parents) or fail with an InputError naming --out."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"--out {str(out)!r}: cannot create the directory ({exc.strerror}); "
                         "give a writable directory") from None
    if not out.is_dir():
        raise InputError(f"--out {str(out)!r}: exists and is not a directory")
    probe = out / f".write-test-{os.getpid()}"
    try:
        with open(probe, "w") as f:
            f.write("x")
        probe.unlink()
    except OSError as exc:
        raise InputError(f"--out {str(out)!r}: not writable ({exc.strerror}); give a writable "
                         "directory") from None


def prepare_directory(campaign: Campaign, out: Path, *, force: bool = False,
                      log: TextIO | None = None) -> list[str]:
    """Create or check DIR for ``campaign``: campaign.toml, a folder and scene.toml per point.

    An existing DIR/campaign.toml must resolve to the same document; otherwise InputError
    naming the differences, unless ``force``: then a point folder whose scene is still in the
    campaign under another id is renamed to it; points whose resolved scene changed, and
    points no longer in the campaign, are moved to ``DIR/superseded/<id>.<UTC time>/``
    (nothing is deleted) and start afresh. Returns the differences found (empty if none).
    """
    _check_writable_dir(out)
    resolved = out / RESOLVED_FILE
    new_doc = tomllib.loads(campaign.resolved_toml())  # normalised as it will be read back
    diffs: list[str] = []
    if resolved.exists():
        try:
            old_doc = tomllib.loads(resolved.read_text(encoding="utf-8"))
        except (tomllib.TOMLDecodeError, OSError) as exc:
            raise InputError(f"{resolved}: unreadable ({exc}); not a fluidbed sweep directory? "
                             "Choose another --out") from None
        diffs = document_differences(old_doc, new_doc)
        if diffs and not force:
            shown = "\n  ".join(diffs[:8]) + (f"\n  ... and {len(diffs) - 8} more"
                                              if len(diffs) > 8 else "")
            raise InputError(f"--out {str(out)!r} holds a different campaign "
                             f"({RESOLVED_FILE} there -> this one):\n  {shown}\n"
                             "Use another --out, restore the campaign file, or pass --force "
                             "(changed points are moved to superseded/ and run afresh)")
    elif (out / POINTS_DIR).exists():
        raise InputError(f"--out {str(out)!r} has a points/ folder but no {RESOLVED_FILE}: not "
                         "a sweep directory this command wrote; choose another --out")
    points_dir = out / POINTS_DIR
    points_dir.mkdir(exist_ok=True)
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    ids = {p.id for p in campaign.points}
    if force and diffs:
        # A point whose id changed but whose scene did not (e.g. a grid key that took one
        # value now takes several, so it names the points) keeps its folder under the new id.
        leftover = {d.name: _stored_scene(d) for d in sorted(points_dir.iterdir())
                    if d.is_dir() and d.name not in ids}
        for p in campaign.points:
            if _point_dir(out, p).exists():
                continue
            match = next((name for name, sc in leftover.items()
                          if sc is not None and sc == p.scene.to_dict()), None)
            if match is not None:
                os.replace(points_dir / match, _point_dir(out, p))
                del leftover[match]
                if log is not None:
                    log.write(f"[sweep] {match}: same scene as the new point {p.id}; renamed\n")
        for name in leftover:
            _supersede(out, points_dir / name, stamp, log, "no longer in the campaign")
    for p in campaign.points:
        d = _point_dir(out, p)
        scene_file = d / SCENE_FILE
        if scene_file.exists():
            same = _stored_scene(d) == p.scene.to_dict()
            if not same:
                if not force:
                    raise InputError(f"{scene_file}: differs from the point's resolved scene "
                                     "(edited by hand?); pass --force to move the point to "
                                     "superseded/ and run it afresh")
                _supersede(out, d, stamp, log, "its resolved scene changed")
        if not scene_file.exists():
            d.mkdir(parents=True, exist_ok=True)
            header = (f"# Point {p.id} of campaign {campaign.name!r}, resolved by fluidbed "
                      "sweep:\n# base " + p.scene_ref + " with " + " ".join(p.overrides) + "\n")
            write_atomic(scene_file, header + p.scene.to_toml())
    write_atomic(resolved, campaign.resolved_toml())
    return diffs


def _stored_scene(d: Path) -> dict[str, Any] | None:
    """The resolved scene a point folder was made for (its scene.toml), or None."""
    from .config import scene_from_toml_string
    try:
        return scene_from_toml_string((d / SCENE_FILE).read_text(encoding="utf-8"),
                                      str(d / SCENE_FILE)).to_dict()
    except (OSError, InputError):
        return None


def _supersede(out: Path, d: Path, stamp: str, log: TextIO | None, why: str) -> None:
    target = out / SUPERSEDED_DIR / f"{d.name}.{stamp}"
    target.parent.mkdir(exist_ok=True)
    os.replace(d, target)
    if log is not None:
        log.write(f"[sweep] {d.name}: {why}; moved to {target}\n")


# --------------------------------------------------------------------------------------------
# Point status, from the files (the same for local sweeps and cluster array tasks)


def read_attempts(d: Path) -> list[dict[str, Any]]:
    """The attempt records of a point (``start`` and ``end`` events), torn lines skipped."""
    path = d / ATTEMPTS_FILE
    if not path.exists():
        return []
    out = []
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut by a kill
        if isinstance(rec, dict) and rec.get("event") in ("start", "end"):
            out.append(rec)
    return out


_CKPT_CACHE: dict[Path, tuple[tuple[int, int], int]] = {}


def checkpoint_step(d: Path) -> int | None:
    """Step of the point's checkpoint, or None (no checkpoint, or unreadable)."""
    ck = d / CHECKPOINT_FILE
    try:
        st = ck.stat()
    except FileNotFoundError:
        return None
    key = (st.st_mtime_ns, st.st_size)
    cached = _CKPT_CACHE.get(ck)
    if cached is not None and cached[0] == key:
        return cached[1]
    from .output import read_checkpoint
    try:
        _, values = read_checkpoint(ck, state_cls=dict)
    except (InputError, OSError):
        return None
    step = int(values["step"])
    _CKPT_CACHE[ck] = (key, step)
    return step


def _last_error_line(d: Path) -> str:
    """The error of the point's last attempt, from its log: the last 'error' line (the CLI's
    ``fluidbed: error: ...``, a Python exception line), else the last line."""
    path = d / LOG_FILE
    try:
        with open(path, "rb") as f:
            f.seek(max(0, path.stat().st_size - 65536))
            text = f.read().decode("utf-8", errors="replace")
    except OSError:
        return ""
    section = text.rsplit("\n=== attempt", 1)[-1]
    lines = [ln.strip() for ln in section.splitlines() if ln.strip()]
    for ln in reversed(lines):
        if re.search(r"error|exception|traceback|abort", ln, re.IGNORECASE) and \
                not ln.startswith("==="):
            return ln[:300]
    return lines[-1][:300] if lines else ""


def _summarize_function() -> Any:
    """``fluidbed_mpi.analysis.summarize`` if that module exists, else None."""
    try:
        from . import analysis  # optional: written by the analysis work (chapter 4 numbers)
    except ImportError:
        return None
    return getattr(analysis, "summarize", None)


def point_analysis(d: Path) -> dict[str, Any]:
    """Scalar analysis numbers of a done point, cached in ``analysis.json`` beside its run.

    Calls ``fluidbed_mpi.analysis.summarize(trajectory_path)`` when it exists and keeps the
    items that are numbers (or strings); an analysis failure is recorded as
    ``{"analysis_error": ...}`` and never fails the sweep.
    """
    fn = _summarize_function()
    if fn is None:
        return {}
    cache = d / ANALYSIS_FILE
    ck = d / CHECKPOINT_FILE
    try:
        if cache.exists() and cache.stat().st_mtime_ns >= ck.stat().st_mtime_ns:
            return json.loads(cache.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        pass
    try:
        result = fn(str(d / TRAJECTORY_FILE))
        values = {str(k): (float(v) if not isinstance(v, (bool, int, str)) else v)
                  for k, v in dict(result).items()
                  if isinstance(v, (int, float, str)) or _is_numpy_scalar(v)}
    except Exception as exc:  # analysis is a convenience; the run's data are safe on disk
        values = {"analysis_error": f"{type(exc).__name__}: {exc}"[:300]}
    write_atomic(cache, json.dumps(values, sort_keys=True, indent=1) + "\n")
    return values


def _is_numpy_scalar(v: Any) -> bool:
    return type(v).__module__ == "numpy" and getattr(v, "ndim", 1) == 0


def point_record(out: Path, p: Point, running: bool = False) -> dict[str, Any]:
    """The summary row of a point from its files: status, wall time, exit status, error.

    done: the last attempt ended with exit status 0 and the checkpoint reached time.t_end.
    failed: the last attempt ended with another status (not 75, "interrupted").
    pending: never run, interrupted (75, or killed: a start without an end), or running in a
    sweep that is no longer alive. running: only when the caller says so.
    """
    d = _point_dir(out, p)
    attempts = read_attempts(d)
    ends = [a for a in attempts if a["event"] == "end"]
    wall = sum(float(a.get("wall_time_s", 0.0)) for a in ends)
    step = checkpoint_step(d)
    n_steps = p.scene.time.n_steps
    rec: dict[str, Any] = {"point": p.id, "seed": p.seed, "status": "pending",
                           "wall_time_s": round(wall, 3), "exit_status": "", "error": "",
                           "step": "" if step is None else step, "n_steps": n_steps,
                           "attempts": len(ends)}
    last = attempts[-1] if attempts else None
    if running:
        rec["status"] = "running"
    elif last is None:
        pass
    elif last["event"] == "start":
        rec["error"] = (f"attempt started {last.get('at', '?')} did not finish (killed?); "
                        "continues from the checkpoint" if step is not None else
                        f"attempt started {last.get('at', '?')} did not finish (killed?)")
    else:
        rc = last.get("exit_status")
        rec["exit_status"] = rc
        if rc == EXIT_OK and step is not None and step >= n_steps:
            rec["status"] = "done"
        elif rc == EXIT_OK:
            rec["status"] = "failed"
            rec["error"] = (f"exited 0 but its checkpoint is at step {step} of {n_steps}"
                            if step is not None else "exited 0 but wrote no checkpoint")
        elif rc == EXIT_INTERRUPTED or last.get("interrupted"):
            rec["error"] = (f"interrupted (exit status {rc}) at step {step}; continues from the "
                            "checkpoint" if step is not None else
                            f"interrupted (exit status {rc}) before its first checkpoint")
        else:
            rec["status"] = "failed"
            rec["error"] = last.get("error") or _last_error_line(d)
    if rec["status"] == "done":
        rec.update({k: v for k, v in point_analysis(d).items() if k not in rec})
    return rec


def _csv_cell(v: Any) -> Any:
    if isinstance(v, (list, tuple)):
        return toml_literal(v)
    if isinstance(v, bool):
        return "true" if v else "false"
    return v


def summary_rows(campaign: Campaign, out: Path,
                 running: Iterable[str] = ()) -> tuple[list[str], list[dict[str, Any]]]:
    """(header, rows) of summary.csv."""
    running = set(running)
    rows = []
    extra: list[str] = []
    fixed = ["seed", "status", "wall_time_s", "exit_status", "error", "point", "step", "n_steps",
             "attempts"]
    for p in campaign.points:
        rec = point_record(out, p, p.id in running)
        row = {k: _csv_cell(p.column(k)) for k in campaign.columns}
        row.update({k: _csv_cell(v) for k, v in rec.items()})
        for k in rec:
            if k not in fixed and k not in extra and k not in campaign.columns:
                extra.append(k)
        rows.append(row)
    header = list(campaign.columns) + fixed + extra
    return header, rows


def write_summary(campaign: Campaign, out: Path, running: Iterable[str] = ()) -> list[dict]:
    """Rewrite DIR/summary.csv atomically; returns its rows."""
    header, rows = summary_rows(campaign, out, running)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=header, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow(r)
    write_atomic(out / SUMMARY_FILE, buf.getvalue())
    return rows


# --------------------------------------------------------------------------------------------
# Running here


def _hms(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "--:--:--"
    s = int(round(seconds))
    return f"{s // 3600:d}:{s % 3600 // 60:02d}:{s % 60:02d}"


def available_cores() -> int:
    """Cores this process may run on (the affinity mask, e.g. a Slurm allocation)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def child_environment() -> dict[str, str]:
    """The environment for the runs.

    ``os.environ`` (Python's copy taken at start-up), not the C-level environment: importing
    this package initialised MPI as a singleton, which added PMIX_*/OMPI_* variables to the
    process's own environment; an ``mpirun`` child that inherits them fails silently (exit 1,
    measured with Open MPI 4.1.4). Variables of an enclosing MPI job are removed for the same
    reason. Threads per process default to 1 (the K x R processes fill the cores already).
    """
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("PMIX_", "OMPI_COMM_WORLD", "OMPI_MCA_ess", "OMPI_MCA_orte_",
                                "OMPI_MCA_pmix", "OMPI_FILE_LOCATION", "OMPI_UNIVERSE_SIZE",
                                "OMPI_FIRST_RANKS", "OMPI_APP_CTX", "OMPI_NUM_APP_CTX",
                                "OMPI_ARGV", "OMPI_COMMAND"))}
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(var, "1")
    return env


def mpi_launcher(ranks: int, total_processes: int, cores: int) -> list[str]:
    """The command prefix that starts one run on ``ranks`` MPI processes.

    ``FLUIDBED_MPIRUN`` (split on spaces) replaces ``mpirun`` if set. With Open MPI, every run
    gets ``--bind-to none`` (otherwise each of the K concurrent mpiruns binds its ranks to the
    same first cores), ``--oversubscribe`` when K x R exceeds the cores, and
    ``--allow-run-as-root`` when running as root.
    """
    base = os.environ.get("FLUIDBED_MPIRUN", "mpirun").split()
    cmd = base + ["-n", str(ranks)]
    if _is_open_mpi(base[0]):
        cmd += ["--bind-to", "none"]
        if total_processes > cores:
            cmd.append("--oversubscribe")
        if hasattr(os, "geteuid") and os.geteuid() == 0:
            cmd.append("--allow-run-as-root")
    return cmd


_OPEN_MPI: dict[str, bool] = {}


def _is_open_mpi(exe: str) -> bool:
    if exe not in _OPEN_MPI:
        try:
            r = subprocess.run([exe, "--version"], capture_output=True, text=True, timeout=20,
                               env=child_environment())
            _OPEN_MPI[exe] = "Open MPI" in (r.stdout + r.stderr)
        except (OSError, subprocess.SubprocessError):
            _OPEN_MPI[exe] = False
    return _OPEN_MPI[exe]


def fluidbed_command() -> list[str]:
    """How to start ``fluidbed``: this very interpreter, so that the runs use the same code
    (a venv, or PYTHONPATH pointing at a checkout) as the sweep."""
    return [sys.executable, "-m", "fluidbed_mpi.cli"]


def point_action(d: Path) -> list[str]:
    """``resume run.h5`` when the point has a checkpoint, else ``run scene.toml`` (replacing a
    trajectory that a kill left before its first checkpoint)."""
    if (d / CHECKPOINT_FILE).exists() and (d / TRAJECTORY_FILE).exists():
        return ["resume", TRAJECTORY_FILE]
    return ["run", SCENE_FILE, "--output", TRAJECTORY_FILE, "--overwrite"]


def _process_alive(pid: int, needle: str) -> bool:
    """Whether ``pid`` is alive and its command line mentions ``needle`` (Linux /proc)."""
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
        cwd = os.readlink(f"/proc/{pid}/cwd")
    except OSError:
        return False
    return needle in cmdline or cwd.endswith(needle)


@dataclass
class _Running:
    point: Point
    proc: subprocess.Popen
    started: float
    log: Any
    mpi: bool
    start_fraction: float = 0.0


class Sweep:
    """Runs the unfinished points of a campaign in DIR, ``jobs`` at a time, ``ranks`` each.

    The sweep holds DIR's lock while it runs; each point is a ``fluidbed run`` or ``fluidbed
    resume`` child process of the same interpreter. SIGTERM and SIGUSR1 are forwarded to the
    runs (as SIGUSR1 to an ``mpirun``, which relays it to its ranks; Open MPI's mpirun turns a
    SIGTERM into SIGKILL after a short grace time, SIGUSR1 it passes on), no new run starts,
    and after every run has checkpointed and exited the sweep exits 75. SIGINT (Ctrl-C) reaches
    the runs directly from the terminal (same process group); the sweep then only waits.
    """

    def __init__(self, campaign: Campaign, out: Path, *, jobs: int | None = None,
                 ranks: int = 1, stream: TextIO | None = None, poll_s: float = 0.2):
        if ranks < 1:
            raise InputError(f"--ranks {ranks}: must be >= 1 (MPI ranks per run)")
        if jobs is not None and jobs < 1:
            raise InputError(f"--jobs {jobs}: must be >= 1 (runs at a time)")
        self.campaign, self.out, self.ranks = campaign, out, ranks
        self.cores = available_cores()
        self.jobs = jobs if jobs is not None else max(1, self.cores // ranks)
        self.stream = stream if stream is not None else sys.stdout
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.poll_s = poll_s
        self.running: dict[str, _Running] = {}
        self.stop_signal: int | None = None
        self.durations: list[float] = []
        self._t0 = time.monotonic()
        self._last_status = 0.0
        self._sweep_log: TextIO | None = None

    # -- messages ---------------------------------------------------------------------------

    def say(self, text: str) -> None:
        line = f"[sweep] {text}"
        if self.tty:
            self.stream.write("\r\033[K")
        self.stream.write(line + "\n")
        self.stream.flush()
        if self._sweep_log is not None:
            self._sweep_log.write(f"{_now()} {text}\n")
            self._sweep_log.flush()

    def _counts(self, rows: list[dict]) -> dict[str, int]:
        return {s: sum(1 for r in rows if r["status"] == s) for s in STATUSES}

    def eta(self, todo_points: int) -> float:
        """Seconds until every point is done: remaining work / throughput.

        Work is counted in points; a running point counts for the fraction its run has left
        (from the last progress line ``NN.N%  step k/n`` in its log), a pending one for 1. The
        time per point is the mean over points finished in this sweep, else estimated from
        the running ones (elapsed / fraction done).
        """
        fracs = {pid: self._fraction(r) for pid, r in self.running.items()}
        if self.durations:
            per_point = sum(self.durations) / len(self.durations)
        else:
            # (a resumed run started at the fraction its checkpoint had reached)
            rates = [(time.monotonic() - r.started) / (fracs[pid] - r.start_fraction)
                     for pid, r in self.running.items() if fracs[pid] - r.start_fraction > 0.02]
            if not rates:
                return math.inf
            per_point = sum(rates) / len(rates)
        remaining = todo_points - len(self.running) + sum(1 - f for f in fracs.values())
        return remaining * per_point / self.jobs

    def _fraction(self, r: _Running) -> float:
        path = _point_dir(self.out, r.point) / LOG_FILE
        try:
            with open(path, "rb") as f:
                f.seek(max(0, path.stat().st_size - 4096))
                tail = f.read().decode("utf-8", errors="replace")
        except OSError:
            return 0.0
        found = re.findall(r"\[fluidbed\]\s+[0-9.]+%\s+step (\d+)/\d+", tail)
        if not found:
            return r.start_fraction
        # the run's step is absolute (a resumed run counts from its checkpoint's step)
        return min(1.0, int(found[-1]) / max(1, r.point.scene.time.n_steps))

    def status_line(self, rows: list[dict]) -> str:
        c = self._counts(rows)
        todo = c["running"] + c["pending"]
        return (f"{c['done']}/{len(rows)} done, {c['running']} running, {c['pending']} pending, "
                f"{c['failed']} failed; elapsed {_hms(time.monotonic() - self._t0)}, ETA "
                f"{_hms(self.eta(todo)) if todo else _hms(0)}")

    # -- signals ----------------------------------------------------------------------------

    def _on_signal(self, signum: int, frame: Any) -> None:
        first = self.stop_signal is None
        self.stop_signal = signum
        name = signal.Signals(signum).name
        if signum == signal.SIGINT:
            if first:
                self.say(f"{name}: no new runs; the runs got it from the terminal and "
                         "checkpoint")
            return
        for r in self.running.values():
            try:
                r.proc.send_signal(signal.SIGUSR1 if r.mpi else signum)
            except ProcessLookupError:
                pass
        if first:
            self.say(f"{name}: forwarded to {len(self.running)} run(s); waiting for their "
                     "checkpoints, no new runs")

    # -- one point --------------------------------------------------------------------------

    def _start(self, p: Point) -> None:
        d = _point_dir(self.out, p)
        action = point_action(d)
        mpi = self.ranks > 1
        cmd = (mpi_launcher(self.ranks, self.jobs * self.ranks, self.cores) if mpi else [])
        cmd += fluidbed_command() + action
        log = open(d / LOG_FILE, "ab")
        n_attempt = sum(1 for a in read_attempts(d) if a["event"] == "start") + 1
        log.write(f"\n=== attempt {n_attempt}: {' '.join(action)} "
                  f"({self.ranks} rank(s)) at {_now()} on {socket.gethostname()}\n".encode())
        log.flush()
        proc = subprocess.Popen(cmd, cwd=d, stdin=subprocess.DEVNULL, stdout=log,
                                stderr=subprocess.STDOUT, env=child_environment())
        append_line(d / ATTEMPTS_FILE, {"event": "start", "action": action[0], "at": _now(),
                                        "host": socket.gethostname(), "pid": proc.pid,
                                        "ranks": self.ranks})
        step0 = checkpoint_step(d) if action[0] == "resume" else None
        self.running[p.id] = _Running(p, proc, time.monotonic(), log, mpi,
                                      (step0 or 0) / max(1, p.scene.time.n_steps))
        self.say(f"start {p.id}: {action[0]} ({self.ranks} rank(s))")
        if self.stop_signal not in (None, signal.SIGINT):
            # the signal came while this run was being started: it must checkpoint too
            proc.send_signal(signal.SIGUSR1 if mpi else self.stop_signal)

    def _finish(self, r: _Running, rc: int) -> dict:
        d = _point_dir(self.out, r.point)
        wall = time.monotonic() - r.started
        r.log.close()
        interrupted = self.stop_signal is not None and rc != EXIT_OK
        rec: dict[str, Any] = {"event": "end", "exit_status": rc, "wall_time_s": round(wall, 3),
                               "at": _now()}
        if interrupted:
            rec["interrupted"] = True
        if rc not in (EXIT_OK, EXIT_INTERRUPTED) and not interrupted:
            rec["error"] = _last_error_line(d)
        append_line(d / ATTEMPTS_FILE, rec)
        row = point_record(self.out, r.point)
        if row["status"] == "done":
            self.durations.append(wall)
        detail = f": {row['error']}" if row["error"] else ""
        self.say(f"{row['status']} {r.point.id} (exit status {rc}, {_hms(wall)}){detail}")
        return row

    # -- the loop ---------------------------------------------------------------------------

    def run(self) -> int:
        """Run every point that is not done; returns the sweep's exit status."""
        lock = DirectoryLock(self.out)
        if not lock.acquire():
            raise InputError(f"--out {str(self.out)!r} is in use by another fluidbed sweep "
                             f"(pid/host {lock.holder()}); wait for it or stop it")
        handlers = {}
        try:
            if self.ranks > 1:
                launcher = mpi_launcher(self.ranks, self.jobs * self.ranks, self.cores)[0]
                if shutil.which(launcher) is None:
                    raise InputError(f"--ranks {self.ranks}: the MPI launcher {launcher!r} is not "
                                     "on PATH (install Open MPI, or set FLUIDBED_MPIRUN)")
            self._sweep_log = open(self.out / SWEEP_LOG, "a", encoding="utf-8")
            todo = self._todo()
            n = len(self.campaign.points)
            self.say(f"campaign {self.campaign.name!r}: {n} point(s), {n - len(todo)} done, "
                     f"{len(todo)} to run, {self.jobs} at a time on {self.ranks} rank(s) each "
                     f"({self.cores} cores) -> {self.out}")
            for s in (signal.SIGTERM, signal.SIGUSR1, signal.SIGINT):
                handlers[s] = signal.signal(s, self._on_signal)
            rows = write_summary(self.campaign, self.out)
            queue = list(todo)
            while queue or self.running:
                while queue and len(self.running) < self.jobs and self.stop_signal is None:
                    self._start(queue.pop(0))
                    rows = write_summary(self.campaign, self.out, self.running)
                changed = False
                for pid, r in list(self.running.items()):
                    rc = r.proc.poll()
                    if rc is not None:
                        del self.running[pid]
                        self._finish(r, rc)
                        changed = True
                if changed:
                    rows = write_summary(self.campaign, self.out, self.running)
                    self.say(self.status_line(rows))
                if self.stop_signal is not None and not self.running:
                    break
                self._progress(rows)
                time.sleep(self.poll_s)
            rows = write_summary(self.campaign, self.out)
            c = self._counts(rows)
            self.say(f"finished: {c['done']}/{n} done, {c['failed']} failed, {c['pending']} "
                     f"pending; {_hms(time.monotonic() - self._t0)}; summary: "
                     f"{self.out / SUMMARY_FILE}")
            if self.stop_signal is not None:
                self.say("interrupted: re-run the same command to continue")
                return EXIT_INTERRUPTED
            return EXIT_FAILURE if c["failed"] else EXIT_OK
        finally:
            for s, h in handlers.items():
                signal.signal(s, h)
            for r in self.running.values():  # only on an exception in the loop itself
                if r.proc.poll() is None:
                    r.proc.send_signal(signal.SIGUSR1 if r.mpi else signal.SIGTERM)
                    r.proc.wait()
                r.log.close()
            if self._sweep_log is not None:
                self._sweep_log.close()
                self._sweep_log = None
            lock.release()

    def _todo(self) -> list[Point]:
        todo = []
        for p in self.campaign.points:
            d = _point_dir(self.out, p)
            attempts = read_attempts(d)
            if attempts and attempts[-1]["event"] == "start":
                pid = attempts[-1].get("pid")
                if (attempts[-1].get("host") == socket.gethostname() and isinstance(pid, int)
                        and _process_alive(pid, str(d))):
                    raise InputError(f"point {p.id} is still being run by process {pid} (left "
                                     "by a sweep that was killed alone): wait for it to end or "
                                     "stop it, then re-run")
            if point_record(self.out, p)["status"] != "done":
                todo.append(p)
        return todo

    def _progress(self, rows: list[dict]) -> None:
        now = time.monotonic()
        every = 1.0 if self.tty else 60.0
        if now - self._last_status < every:
            return
        self._last_status = now
        rows = [dict(r, status="running" if r["point"] in self.running else r["status"])
                for r in rows]
        if self.tty:
            self.stream.write("\r\033[K[sweep] " + self.status_line(rows))
            self.stream.flush()
        else:
            self.say(self.status_line(rows))


# --------------------------------------------------------------------------------------------
# Command line (the `sweep` subcommand of `fluidbed`)


def add_sweep_parser(sub: Any) -> argparse.ArgumentParser:
    """Add ``fluidbed sweep`` to the CLI's subparsers."""
    sw = sub.add_parser(
        "sweep", allow_abbrev=False, help="run a campaign (parameter sweep), or emit it for "
        "Slurm/PBS", description="Run every point of a campaign as its own fluidbed run "
        "(resumable: re-run the same command after a kill), or write job-array scripts.")
    sw.add_argument("campaign", metavar="CAMPAIGN", nargs="?",
                    help="campaign TOML file or shipped campaign name (see --list); with "
                         "--collect: optional (DIR's campaign.toml is used)")
    sw.add_argument("--out", metavar="DIR", help="sweep directory (created)")
    sw.add_argument("--jobs", type=int, metavar="K",
                    help="runs at a time (default: cores // ranks)")
    sw.add_argument("--ranks", type=int, default=1, metavar="R",
                    help="MPI ranks per run (default 1; mpirun when > 1)")
    sw.add_argument("--emit", choices=("slurm", "pbs"),
                    help="instead of running: write a job-array script (one task per point), "
                         "a dependent aggregation job and submit.sh, and print the command")
    sw.add_argument("--walltime", default="24:00:00", metavar="HH:MM:SS",
                    help="with --emit: wall-time limit of each array task (default 24:00:00)")
    sw.add_argument("--force", action="store_true",
                    help="accept a changed campaign under an existing DIR (changed points are "
                         "moved to DIR/superseded/ and run afresh)")
    sw.add_argument("--collect", action="store_true",
                    help="only rebuild DIR/summary.csv from the point folders and print it")
    sw.add_argument("--list", action="store_true", help="list the shipped campaigns")
    return sw


def _print_rows(campaign: Campaign, rows: list[dict], stream: TextIO) -> None:
    cols = list(campaign.columns) + ["seed", "status", "wall_time_s", "step", "n_steps"]
    widths = {c: max(len(c), *(len(str(r.get(c, ""))) for r in rows)) for c in cols}
    stream.write("  ".join(c.ljust(widths[c]) for c in cols) + "\n")
    for r in rows:
        stream.write("  ".join(str(r.get(c, "")).ljust(widths[c]) for c in cols) + "\n")


def sweep_command(args: argparse.Namespace) -> int:
    """``fluidbed sweep``: validate everything, then run, emit or collect."""
    if args.list:
        for name in list_campaigns():
            c = load_campaign(name)
            print(f"{name:<24} {len(c.points):>4} points  {c.spec.get('description', '')}")
        return EXIT_OK
    if not args.out:
        raise InputError("--out DIR is required (the sweep directory)")
    out = Path(args.out).absolute()
    if args.collect:
        return _collect(args, out)
    if not args.campaign:
        raise InputError("CAMPAIGN is required (a campaign TOML file or a shipped name)")
    if args.ranks is not None and args.ranks < 1:
        raise InputError(f"--ranks {args.ranks}: must be >= 1 (MPI ranks per run)")
    if args.jobs is not None and args.jobs < 1:
        raise InputError(f"--jobs {args.jobs}: must be >= 1 (runs at a time)")
    campaign = load_campaign(args.campaign)
    if args.emit:
        from .campaign_emit import check_walltime, emit
        check_walltime(args.walltime)
        _prepare_locked(campaign, out, args.force)
        submit = emit(campaign, out, args.emit, ranks=args.ranks, walltime=args.walltime)
        print(f"[sweep] wrote {args.emit} scripts for {len(campaign.points)} point(s) under "
              f"{submit.parent}; submit with:\n{'bash ' + str(submit)}")
        return EXIT_OK
    _prepare_locked(campaign, out, args.force)
    return Sweep(campaign, out, jobs=args.jobs, ranks=args.ranks).run()


def _prepare_locked(campaign: Campaign, out: Path, force: bool) -> None:
    _check_writable_dir(out)
    lock = DirectoryLock(out)
    if not lock.acquire():
        raise InputError(f"--out {str(out)!r} is in use by another fluidbed sweep (pid/host "
                         f"{lock.holder()}); wait for it or stop it")
    try:
        diffs = prepare_directory(campaign, out, force=force, log=sys.stdout)
        if diffs:
            print(f"[sweep] --force: campaign changed ({len(diffs)} difference(s), first: "
                  f"{diffs[0]})")
    finally:
        lock.release()


def _collect(args: argparse.Namespace, out: Path) -> int:
    resolved = out / RESOLVED_FILE
    if not resolved.is_file():
        raise InputError(f"--out {str(out)!r}: no {RESOLVED_FILE} there (not a sweep directory)")
    stored = _load_resolved(resolved)
    if args.campaign:
        given = load_campaign(args.campaign)
        diffs = document_differences(tomllib.loads(stored.resolved_toml()),
                                     tomllib.loads(given.resolved_toml()))
        if diffs:
            raise InputError(f"CAMPAIGN {args.campaign!r} differs from {resolved}: "
                             + "; ".join(diffs[:5]))
    lock = DirectoryLock(out)
    if lock.acquire():
        try:
            rows = write_summary(stored, out)
        finally:
            lock.release()
        print(f"[sweep] {out / SUMMARY_FILE}:")
    else:
        _, rows = summary_rows(stored, out)
        print(f"[sweep] a sweep is running on {out} (pid/host {lock.holder()}); its summary.csv "
              "is live. Current state:")
    _print_rows(stored, rows, sys.stdout)
    failed = sum(1 for r in rows if r["status"] == "failed")
    return EXIT_FAILURE if failed else EXIT_OK


def _load_resolved(path: Path) -> Campaign:
    """The Campaign stored in DIR/campaign.toml (its [campaign] spec, re-validated).

    Scene files are not re-read: the base scenes stored in [resolved.scenes] are used, so the
    collection works where the campaign's own files are not (e.g. on the cluster).
    """
    doc = tomllib.loads(path.read_text(encoding="utf-8"))
    from .config import scene_from_dict
    scenes = {ref: scene_from_dict(d) for ref, d in doc["resolved"]["scenes"].items()}
    points = []
    for rec in doc["resolved"]["points"]:
        scene = apply_overrides(scenes[rec["scene"]], rec["overrides"])
        spec_values = _values_from_overrides(rec["overrides"], rec["scene"],
                                             doc["resolved"]["columns"])
        points.append(Point(rec["id"], spec_values, int(rec["seed"]), rec["scene"],
                            tuple(rec["overrides"]), scene))
    spec = doc["campaign"]
    return Campaign(spec["name"], spec, tuple(doc["resolved"]["columns"]), tuple(points),
                    scenes, path)


def _values_from_overrides(overrides: Sequence[str], scene_ref: str,
                           columns: Sequence[str]) -> tuple[tuple[str, Any], ...]:
    vals = []
    for col in columns:
        if col == "scene":
            vals.append(("scene", scene_ref))
            continue
        for ov in overrides:
            k, _, text = ov.partition("=")
            if k == col:
                vals.append((k, tomllib.loads(f"v = {text}")["v"]))
    return tuple(vals)
