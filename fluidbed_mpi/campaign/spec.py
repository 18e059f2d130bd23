"""Campaigns: parameter sweeps of the bed. This module: the campaign file and its points.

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

The campaign modules (the subpackage fluidbed_mpi.campaign):

* ``spec``       (this one) the campaign file: validation, points and their ids, the
                 resolved campaign document stored as ``DIR/campaign.toml``, the
                 file layout of a sweep directory (names below);
* ``directory``  the sweep directory: preparing it, its lock, each point's state from
                 its files (attempts, checkpoint), ``summary.csv``;
* ``runner``     ``fluidbed sweep``: the resumable local runner (K runs at a time, R
                 ranks each, signals, progress) and the command line;
* ``emit``       ``--emit slurm|pbs``: job-array scripts for the same layout.

Layout of a sweep directory ``DIR``::

    DIR/campaign.toml              the campaign as resolved (spec, base scenes, point list)
    DIR/summary.csv                one row per point and seed (rewritten atomically)
    DIR/sweep.log                  what the sweep did, appended
    DIR/points/<id>/scene.toml     the point's resolved scene (output.file = "run.h5")
    DIR/points/<id>/run.h5         trajectory, run.ckpt.h5 its checkpoint (fluidbed run)
    DIR/points/<id>/log.txt        stdout and stderr of every attempt, appended
    DIR/points/<id>/attempts.jsonl one line per attempt start and end (exit status, wall time)
"""

from __future__ import annotations

import dataclasses
import datetime
import difflib
import hashlib
import itertools
import json
import math
import os
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

from ..config import ConfigError, Scene, apply_overrides, load_scene
from ..errors import InputError

__all__ = ["Campaign", "Point", "load_campaign", "campaign_from_dict", "list_campaigns",
           "load_resolved_campaign", "point_id", "toml_literal", "dump_toml",
           "document_differences"]

#: Keys of the [campaign] table.
CAMPAIGN_KEYS = ("name", "description", "scene", "seeds", "duration", "output_every",
                 "checkpoint_every", "set", "grid", "points")

#: [campaign] shorthands and the scene field each one sets.
SHORTHANDS = {"duration": "time.t_end", "output_every": "output.every",
              "checkpoint_every": "output.checkpoint_every"}

#: Scene fields the sweep sets itself (per point), not allowed in a campaign.
RESERVED_KEYS = {"output.file": "the sweep writes each point to DIR/points/<id>/run.h5"}

# File layout of a sweep directory (module docstring); the job scripts use the same names.
POINTS_DIR = "points"
SCENE_FILE = "scene.toml"
TRAJECTORY_FILE = "run.h5"
CHECKPOINT_FILE = "run.ckpt.h5"      # io.checkpoint_path("run.h5")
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
    from ..config import _section_classes  # the same table apply_overrides checks against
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
    """Names of the shipped campaigns (``fluidbed_mpi/campaign/campaigns/*.toml``)."""
    from importlib import resources
    folder = resources.files(__package__ + ".campaigns")
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def load_resolved_campaign(path: Path) -> Campaign:
    """The Campaign stored in DIR/campaign.toml (its [campaign] spec, re-validated).

    Scene files are not re-read: the base scenes stored in [resolved.scenes] are used, so the
    collection works where the campaign's own files are not (e.g. on the cluster).
    """
    doc = tomllib.loads(path.read_text(encoding="utf-8"))
    from ..config import scene_from_dict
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
