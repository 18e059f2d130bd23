"""Scene description of an ideal fluidized bed: a TOML file, validated when it is loaded.

A *scene* fixes everything a run needs: the periodic box, the mobile spheres and how they are first
placed, the fixed layer (the distributor), the physics (hydrodynamic model, inflow velocity,
Stokes number), the accuracy target, the linear solver, the time stepping and the output.

Units (as in the model, see ``docs/physics.md`` section 1): all spheres are equal with radius
``a = 1``; lengths are in ``a``, velocities in the single-sphere settling speed ``U0``, time in
``a/U0``, forces in ``6 pi mu a U0``.

Every field is checked up front, so a typo or an out-of-range value fails at load time with a
:class:`ConfigError` whose message names the field by its dotted path (``physics.stokes``) and the
allowed range or values, never deep inside a solver. The section dataclasses validate themselves in
``__post_init__``, so a :class:`Scene` that exists is always valid, whichever way it was built
(TOML, dict, ``dataclasses.replace``, overrides).

Public API::

    load_scene("thesis_cell")            # a shipped scene, by name
    load_scene("my_run.toml")            # or a file
    scene_from_toml_string(text)
    scene_from_dict(d); scene.to_dict()  # plain dict, round-trips exactly (stored in HDF5 output)
    apply_overrides(scene, ["physics.u_inf=0.2", "time.dt=0.05"])
    list_scenes()
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import os
import tomllib
import types
import typing
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any, ClassVar, Iterable, Mapping

from .errors import InputError
# the choice tuples of the modules that own them (none of these imports PETSc)
from .farfield.parameters import PRECISIONS
from .dynamics.collisions import MAX_BOUNCE_GAP
from .dynamics.integrator import SCHEMES
from .solver.settings import HYDRODYNAMICS, METHODS, PRECONDITIONERS
from .farfield.windows import WINDOWS

__all__ = [
    "ConfigError",
    "BoxConfig",
    "ParticlesConfig",
    "FixedLayerConfig",
    "PhysicsConfig",
    "AccuracyConfig",
    "SolverConfig",
    "TimeConfig",
    "OutputConfig",
    "Scene",
    "DEFAULT_SCENE",
    "MAX_RANDOM_VOLUME_FRACTION",
    "SETTLE_HYDRODYNAMICS",
    "load_scene",
    "scene_from_dict",
    "scene_from_toml_string",
    "list_scenes",
    "apply_overrides",
]

#: Name of the shipped scene used when none is given: the thesis reference cell.
DEFAULT_SCENE: str = "thesis_cell"

#: Upper limit (exclusive) on the volume fraction N (4/3) pi / V of mobile spheres placed at random
#: ("random" and "settled" init). Random non-overlapping insertion becomes impractically slow, and
#: then impossible, well below random close packing (~0.64); above this the request is a mistake.
MAX_RANDOM_VOLUME_FRACTION: float = 0.6

#: ``particles.settle_hydrodynamics``: how a settled bed is prepared (`ParticlesConfig`)
SETTLE_HYDRODYNAMICS: tuple[str, ...] = ("model", "stokes_drag")

# Volume of one sphere of radius a = 1.
_SPHERE_VOLUME = 4.0 / 3.0 * math.pi


class ConfigError(InputError):
    """An invalid scene description (a ``ValueError``, via the package's ``InputError``).

    The message always names the offending field(s) by dotted path (``physics.stokes``,
    ``box.size[1]``) and states the allowed range or values, e.g.
    ``physics.stokes = -1.0: must be >= 0 (Stokes number; 0 = no inertia)``.
    """


# --------------------------------------------------------------------------------------------
# Field rules: one small immutable description per field, carried in the dataclass metadata, so
# that parsing, checking and the error text all come from the same place.


@dataclass(frozen=True)
class _Range:
    """Allowed numeric range of a field (or of each element of an array field).

    ``auto_zero``: the value 0 is also accepted and means "derive automatically".
    """

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    auto_zero: bool = False

    def ok(self, v: float) -> bool:
        if self.auto_zero and v == 0:
            return True
        if self.lo is not None and (v <= self.lo if self.lo_open else v < self.lo):
            return False
        if self.hi is not None and (v >= self.hi if self.hi_open else v > self.hi):
            return False
        return True

    def describe(self) -> str:
        if self.lo is not None and self.hi is not None:
            text = (f"in {'(' if self.lo_open else '['}{self.lo:g}, "
                    f"{self.hi:g}{')' if self.hi_open else ']'}")
        elif self.lo is not None:
            text = f"{'>' if self.lo_open else '>='} {self.lo:g}"
        elif self.hi is not None:
            text = f"{'<' if self.hi_open else '<='} {self.hi:g}"
        else:
            text = "any finite value"
        return f"0 (automatic) or {text}" if self.auto_zero else text


def _spec(default: Any = dataclasses.MISSING, doc: str = "", *, rule: _Range | None = None,
          choices: tuple[str, ...] | None = None, nonempty: bool = False,
          default_factory: Any = dataclasses.MISSING) -> Any:
    """A dataclass field with its validation rule and one-line description (units included)."""
    meta = {"doc": doc, "rule": rule, "choices": choices, "nonempty": nonempty}
    if default_factory is not dataclasses.MISSING:
        return field(default_factory=default_factory, metadata=meta)
    return field(default=default, metadata=meta)


def _fmt(v: Any) -> str:
    """A value as it would be written in TOML (so messages quote what the user wrote)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_fmt(x)}" for k, x in v.items()) + "}"
    return repr(v)


def _type_name(v: Any) -> str:
    """The TOML name of a Python value's type, for 'got ...' in messages."""
    for t, name in ((bool, "a boolean"), (int, "an integer"), (float, "a float"),
                    (str, "a string"), ((list, tuple), "an array"), (dict, "a table")):
        if isinstance(v, t):
            return name
    return type(v).__name__


def _scalar_expected(t: type) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string"}[t]


def _unwrap_optional(hint: Any) -> tuple[Any, bool]:
    """(inner type, optional?) for ``X | None``."""
    args = typing.get_args(hint)
    if typing.get_origin(hint) in (typing.Union, types.UnionType) and type(None) in args:
        inner = [a for a in args if a is not type(None)]
        return inner[0], True
    return hint, False


def _expected(hint: Any) -> str:
    """Human description of the expected TOML type of a field."""
    hint, optional = _unwrap_optional(hint)
    if typing.get_origin(hint) is tuple:
        args = typing.get_args(hint)
        elem = "numbers" if args[0] is float else "integers"
        text = f"an array of {len(args)} {elem}"
    else:
        text = _scalar_expected(hint)
    return f"{text} (or omitted)" if optional else text


def _field_help(f: dataclasses.Field, hint: Any, each: bool = False) -> str:
    """Allowed values and meaning of a field: 'must be >= 0 (Stokes number; ...)'.

    ``each``: the text is about a whole array field whose rule applies per element.
    """
    meta = f.metadata
    inner = _unwrap_optional(hint)[0]
    elem = typing.get_args(inner)[0] if typing.get_origin(inner) is tuple else inner
    if meta.get("choices"):
        allowed = "one of " + ", ".join(_fmt(c) for c in meta["choices"])
    elif meta.get("rule") is not None:
        allowed = meta["rule"].describe()
    elif meta.get("nonempty"):
        allowed = "a non-empty string"
    elif elem is float:
        allowed = "finite"
    else:
        allowed = _expected(hint)
    allowed = ("each must be " if each else "must be ") + allowed
    return f"{allowed} ({meta['doc']})" if meta.get("doc") else allowed


def _coerce_scalar(path: str, v: Any, t: type, f: dataclasses.Field, hint: Any) -> Any:
    """Check one scalar against its type and rule; return it normalised (int -> float)."""
    ok_type = (isinstance(v, bool) if t is bool else
               isinstance(v, int) and not isinstance(v, bool) if t is int else
               isinstance(v, (int, float)) and not isinstance(v, bool) if t is float else
               isinstance(v, str))
    if not ok_type:
        raise ConfigError(f"{path} = {_fmt(v)}: expected {_scalar_expected(t)}, "
                          f"got {_type_name(v)}; {_field_help(f, hint)}")
    if t is float:
        v = float(v)
        if not math.isfinite(v):
            help_text = _field_help(f, hint)
            if not help_text.startswith("must be finite"):
                help_text = "must be finite; " + help_text
            raise ConfigError(f"{path} = {_fmt(v)}: {help_text}")
    meta = f.metadata
    if meta.get("choices") and v not in meta["choices"]:
        raise ConfigError(f"{path} = {_fmt(v)}: {_field_help(f, hint)}")
    if meta.get("nonempty") and not v:
        raise ConfigError(f"{path} = {_fmt(v)}: {_field_help(f, hint)}")
    rule = meta.get("rule")
    if rule is not None and not rule.ok(v):
        raise ConfigError(f"{path} = {_fmt(v)}: {_field_help(f, hint)}")
    return v


def _coerce(path: str, v: Any, hint: Any, f: dataclasses.Field) -> Any:
    """Check a field value against its type hint and rule; return it normalised.

    Arrays become tuples (hashable, immutable), integers given for floats become floats.
    """
    inner, optional = _unwrap_optional(hint)
    if v is None:
        if optional:
            return None
        raise ConfigError(f"{path} is missing: expected {_expected(hint)}; {_field_help(f, hint)}")
    if typing.get_origin(inner) is tuple:
        args = typing.get_args(inner)
        if not isinstance(v, (list, tuple)) or len(v) != len(args):
            got = f"an array of {len(v)}" if isinstance(v, (list, tuple)) else _type_name(v)
            raise ConfigError(f"{path} = {_fmt(v)}: expected {_expected(inner)}, got {got}; "
                              f"{_field_help(f, hint, each=True)}")
        return tuple(_coerce_scalar(f"{path}[{i}]", x, t, f, hint)
                     for i, (x, t) in enumerate(zip(v, args)))
    return _coerce_scalar(path, v, inner, f, hint)


def _plain(v: Any) -> Any:
    """A normalised field value as a plain JSON/TOML value (tuples -> lists)."""
    return list(v) if isinstance(v, tuple) else v


class _Section:
    """Mixin for the section dataclasses: validation on construction and plain-dict export."""

    #: TOML table name of the section, the first part of every dotted field path.
    section: ClassVar[str]

    def __post_init__(self) -> None:
        hints = typing.get_type_hints(type(self))
        for f in fields(self):  # type: ignore[arg-type]
            value = _coerce(f"{self.section}.{f.name}", getattr(self, f.name), hints[f.name], f)
            # Frozen dataclass: normalising in place is the documented way (object.__setattr__).
            object.__setattr__(self, f.name, value)
        self._cross_check()

    def _cross_check(self) -> None:
        """Checks between fields of this section (errors name both fields)."""

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of this section; optional fields left unset (None) are omitted."""
        return {f.name: _plain(getattr(self, f.name))
                for f in fields(self)  # type: ignore[arg-type]
                if getattr(self, f.name) is not None}


# --------------------------------------------------------------------------------------------
# Sections


@dataclass(frozen=True)
class BoxConfig(_Section):
    """The periodic cell.

    Attributes:
        size: ``(Lx, Ly, Lz)`` in sphere radii a; default ``(34, 2, 100)`` (the thesis cell).
            Each side must be >= 2 so that a sphere does not overlap its own periodic image;
            ``Ly = 2`` exactly is allowed (the thesis cell: a sphere touches its y images).
            Inflow and gravity are along z.
    """

    section: ClassVar[str] = "box"
    size: tuple[float, float, float] = _spec(
        (34.0, 2.0, 100.0), "periodic box side, a; a sphere must not overlap its own image",
        rule=_Range(lo=2.0))

    @property
    def volume(self) -> float:
        """Cell volume ``Lx Ly Lz`` in a^3."""
        return self.size[0] * self.size[1] * self.size[2]


@dataclass(frozen=True)
class ParticlesConfig(_Section):
    """The mobile spheres and their initial placement.

    Attributes:
        n_mobile: number of mobile spheres (int >= 0; >= 1 unless a fixed layer is present);
            default 256.
        init: initial placement; default ``"settled"``.
            ``"random"``: uniform random, non-overlapping; ``"settled"``: random, then settled by
            the model itself at ``u_inf = 0`` (a packed bed resting on the fixed layer);
            ``"lattice"``: on a lattice; ``"file"``: read from ``file``.
        file: with ``init = "file"`` (and only then): a ``.npy`` array of positions, shape
            ``(N, 3)`` float64 in a, or an HDF5 output file of this code (``.h5``/``.hdf5``).
            Relative paths are relative to the working directory. Default ``""``.
        seed: random seed (int >= 0); default 1. Positions are generated by global particle
            index, so they do not depend on the number of MPI ranks.
        region_z: optional ``(zmin, zmax)`` in a: centres of the mobile spheres are first placed
            with ``zmin <= z <= zmax``; requires ``0 <= zmin < zmax <= Lz``. Default: not set,
            the generator uses the whole box (keeping clear of the fixed layer).
        settle_steps: with ``init = "settled"``: the settling stage's budget, steps of 1 a/U0
            (int >= 1; default 500); it stops earlier when the bed is at rest
            (`initial_conditions.settle_bed`).
        settle_hydrodynamics: with ``init = "settled"``: how the settling stage moves the
            spheres (how the bed is *prepared*; the run afterwards always uses ``physics``).
            ``"model"`` (default): the scene's own hydrodynamics (``physics.hydrodynamics``,
            lubrication), as the thesis prepared its beds; ``"stokes_drag"``: free draining,
            ``V = F`` for every sphere (no hydrodynamic solve, no interactions), with the same
            non-overlap constraint and stop criterion: the end state is also a packed bed at
            rest on the fixed layer, at the cost of the collision pass alone (what makes
            settling 1e4-1e5 spheres affordable; `settling.settle_bed`).

    With ``physics.motion = "quasi2d"`` the generator places every initial position (mobile and,
    for the line layer, fixed) at ``y = Ly/2``; this is a generator concern, not checked here.
    """

    section: ClassVar[str] = "particles"
    n_mobile: int = _spec(256, "number of mobile spheres", rule=_Range(lo=0))
    init: str = _spec("settled", "initial placement of the mobile spheres",
                      choices=("random", "settled", "lattice", "file"))
    file: str = _spec("", "initial positions: .npy (N, 3) array in a, or an HDF5 output file; "
                          "required iff particles.init = \"file\"")
    seed: int = _spec(1, "random seed", rule=_Range(lo=0))
    region_z: tuple[float, float] | None = _spec(
        None, "[zmin, zmax] of the initial placement of mobile sphere centres, a; "
              "0 <= zmin < zmax <= Lz", rule=_Range(lo=0.0))
    settle_steps: int = _spec(500, "with init = \"settled\": at most this many settling steps "
                                   "of 1 a/U0 (the stage stops earlier when the bed is at rest)",
                              rule=_Range(lo=1))
    settle_hydrodynamics: str = _spec(
        "model", "with init = \"settled\": hydrodynamics of the settling stage (\"model\": the "
                 "scene's physics; \"stokes_drag\": free draining, V = F, no solve)",
        choices=SETTLE_HYDRODYNAMICS)

    def _cross_check(self) -> None:
        if self.init == "file" and not self.file:
            raise ConfigError('particles.init = "file" requires particles.file: the path of a .npy '
                              "(N, 3) position array or an HDF5 output file of this code")
        if self.init != "file" and self.file:
            raise ConfigError(f"particles.file = {_fmt(self.file)} is only used with "
                              f'particles.init = "file", but particles.init = {_fmt(self.init)}: '
                              "remove the file or set init = \"file\"")
        if self.file and not self.file.lower().endswith((".npy", ".h5", ".hdf5")):
            raise ConfigError(f"particles.file = {_fmt(self.file)}: must end in .npy (positions, "
                              "(N, 3) float64) or .h5/.hdf5 (an output file of this code)")
        if self.region_z is not None and not self.region_z[0] < self.region_z[1]:
            raise ConfigError(f"particles.region_z = {_fmt(self.region_z)}: must be [zmin, zmax] "
                              "with 0 <= zmin < zmax <= Lz (initial placement height, a)")


@dataclass(frozen=True)
class FixedLayerConfig(_Section):
    """The fixed spheres at the bottom of the bed (the distributor, thesis 3.137-3.139).

    Fixed spheres have velocity 0 in the lab frame, i.e. ``-u_inf`` relative to the inflow.

    Attributes:
        enabled: whether there is a fixed layer; default true.
        arrangement: ``"line"`` (thesis: ``count[0]`` spheres evenly spaced along x at
            ``y = Ly/2``, height ``z``; needs ``count[1] == 1``) or ``"lattice"`` (square lattice
            in x-y at height ``z``, spacing ``Lx/count[0]``, ``Ly/count[1]``); default ``"line"``.
        count: spheres along x and y (ints >= 1); default ``(10, 1)``. The spacing along an axis
            must be >= 2 (no overlap) unless the count along it is 1.
        z: height of the layer's centres in a, ``0 <= z < Lz``; default 0.
    """

    section: ClassVar[str] = "fixed_layer"
    enabled: bool = _spec(True, "whether a fixed bottom layer is present")
    arrangement: str = _spec("line", "fixed sphere arrangement", choices=("line", "lattice"))
    count: tuple[int, int] = _spec((10, 1), "fixed spheres along x and y", rule=_Range(lo=1))
    z: float = _spec(0.0, "height of the fixed layer, a; 0 <= z < Lz", rule=_Range(lo=0.0))

    def _cross_check(self) -> None:
        if self.enabled and self.arrangement == "line" and self.count[1] != 1:
            raise ConfigError(f"fixed_layer.count[1] = {self.count[1]} with "
                              'fixed_layer.arrangement = "line": a line layer needs count[1] == 1 '
                              '(use arrangement = "lattice" for a 2D layer)')

    @property
    def n_fixed(self) -> int:
        """Number of fixed spheres (0 when disabled)."""
        return self.count[0] * self.count[1] if self.enabled else 0


@dataclass(frozen=True)
class PhysicsConfig(_Section):
    """The model: hydrodynamics, driving, inertia, collisions.

    Attributes:
        hydrodynamics: ``"full"`` (far-field periodic RPY mobility plus pairwise lubrication),
            ``"farfield"`` (periodic RPY only) or ``"stokes_drag"`` (no interactions, free
            draining: ``V = u_inf + F``); default ``"full"``.
        lubrication: add pairwise lubrication; only meaningful (and only allowed true) with
            ``hydrodynamics = "full"``; default true.
        u_inf: inflow (superficial) velocity along +z in U0, ``0 <= u_inf < 100``; default 0.3.
            Above 1 a lone sphere is blown away (allowed, e.g. to study elutriation).
        stokes: renormalised Stokes number St >= 0 (thesis 3.130); 0 = pure Stokesian dynamics,
            inertia is on iff ``stokes > 0``; default 10.
        motion: ``"3d"`` or ``"quasi2d"`` (centres move in the x-z plane at fixed ``y = Ly/2``,
            hydrodynamics stays 3D); default ``"quasi2d"``. The generator puts every initial
            position at ``y = Ly/2`` for quasi2d.
        collisions: elastic hard-core collisions between spheres; default true.
        collision_gap: surface gap (a) at which two spheres bounce elastically, ``0 <= gap <=
            0.1``; default 0, the thesis's smooth hard spheres.  A positive gap models surface
            roughness (thesis sec. 3.3: collisions before the lubrication gap closes); it needs
            inertia (``stokes > 0``) and ``collisions = true``.
        gravity: force on each mobile sphere in ``6 pi mu a U0`` (finite); default ``(0, 0, -1)``,
            so a lone sphere settles at ``-U0 e_z``.
    """

    section: ClassVar[str] = "physics"
    hydrodynamics: str = _spec("full", "hydrodynamic interactions",
                               choices=HYDRODYNAMICS)
    lubrication: bool = _spec(True, "pairwise lubrication; requires hydrodynamics = \"full\"")
    u_inf: float = _spec(0.3, "inflow velocity along +z, U0",
                         rule=_Range(lo=0.0, hi=100.0, hi_open=True))
    stokes: float = _spec(10.0, "Stokes number; 0 = no inertia", rule=_Range(lo=0.0))
    motion: str = _spec("quasi2d", "\"3d\", or \"quasi2d\": centres in the x-z plane at y = Ly/2",
                        choices=("3d", "quasi2d"))
    collisions: bool = _spec(True, "elastic hard-core collisions")
    collision_gap: float = _spec(0.0, "surface gap of an elastic bounce (roughness), a",
                                 rule=_Range(lo=0.0, hi=MAX_BOUNCE_GAP))
    gravity: tuple[float, float, float] = _spec(
        (0.0, 0.0, -1.0), "force on each mobile sphere, 6 pi mu a U0")

    def _cross_check(self) -> None:
        # Lubrication corrects the far-field mobility pairwise (R_2B - (M_2B_inf)^-1); without
        # the full model there is nothing consistent to add it to.
        if self.lubrication and self.hydrodynamics != "full":
            raise ConfigError(f"physics.lubrication = true with physics.hydrodynamics = "
                              f"{_fmt(self.hydrodynamics)}: lubrication requires hydrodynamics = "
                              '"full" (set physics.lubrication = false)')
        # the bounce gap is a property of the elastic collision; at St = 0 the hard core is a
        # non-overlap constraint with its own resting gap, so a gap there would be ignored
        if self.collision_gap > 0.0 and (not self.collisions or self.stokes == 0.0):
            raise ConfigError(f"physics.collision_gap = {_fmt(self.collision_gap)} needs "
                              f"elastic collisions: physics.collisions = true and "
                              f"physics.stokes > 0 (got collisions = "
                              f"{_fmt(self.collisions)}, stokes = {_fmt(self.stokes)})")

    @property
    def inertia(self) -> bool:
        """Whether particle inertia is modelled (``stokes > 0``)."""
        return self.stokes > 0.0


@dataclass(frozen=True)
class AccuracyConfig(_Section):
    """Accuracy: one tolerance from which every numerical knob is derived.

    Choosing the Ewald splitting parameter and its truncations separately risks a mismatched pair
    that silently gives nonsense, so each knob below defaults (value 0) to a choice derived from
    ``tol`` by the far-field module; set a knob only to override that choice.

    Attributes:
        tol: requested relative tolerance of the mobility, ``1e-12 <= tol <= 0.1``; default 1e-4.
        ewald_xi: Ewald splitting parameter in 1/a; 0 = automatic, else > 0. Default 0.
        real_cutoff: real-space Ewald cutoff in a; 0 = automatic, else >= 2. Default 0.
        grid: reciprocal-space grid points per axis; 0 = automatic per axis, else >= 4.
            Default ``(0, 0, 0)``.
        support: window support points per axis; 0 = automatic, else ``3 <= support <= 32``.
            Default 0.
        window: far-field spreading window, ``"es"`` (exponential of semicircle) or
            ``"gaussian"``; default ``"es"`` (1.5-2x faster at equal measured error,
            docs/farfield_benchmarks.md).
        precision: floating-point precision of the reciprocal-space far field (grids, FFTs),
            ``"auto"`` (single from tol 1e-5 of the far field on, i.e. accuracy.tol >= 1e-4;
            double below: `farfield.parameters.SINGLE_PRECISION_MIN_TOL`), ``"single"`` or
            ``"double"``; default ``"auto"``.
        lub_cutoff: centre distance in a below which lubrication is added; 0 = automatic, else
            > 2. Default 0.
        solver_tol: relative KSP tolerance; 0 = derived from ``tol``, else
            ``1e-14 <= solver_tol < 1``. Default 0.
    """

    section: ClassVar[str] = "accuracy"
    tol: float = _spec(1e-4, "requested relative tolerance",
                       rule=_Range(lo=1e-12, hi=1e-1))
    ewald_xi: float = _spec(0.0, "Ewald splitting parameter, 1/a",
                            rule=_Range(lo=0.0, lo_open=True, auto_zero=True))
    real_cutoff: float = _spec(0.0, "real-space Ewald cutoff, a",
                               rule=_Range(lo=2.0, auto_zero=True))
    grid: tuple[int, int, int] = _spec((0, 0, 0), "reciprocal-space grid points per axis",
                                       rule=_Range(lo=4, auto_zero=True))
    support: int = _spec(0, "window support points per axis",
                         rule=_Range(lo=3, hi=32, auto_zero=True))
    window: str = _spec("es", "far-field spreading window", choices=WINDOWS)
    precision: str = _spec("auto", "precision of the reciprocal-space far field",
                           choices=PRECISIONS)
    lub_cutoff: float = _spec(0.0, "centre distance below which lubrication is added, a",
                              rule=_Range(lo=2.0, lo_open=True, auto_zero=True))
    solver_tol: float = _spec(0.0, "relative KSP tolerance; 0 = derived from accuracy.tol",
                              rule=_Range(lo=1e-14, hi=1.0, hi_open=True, auto_zero=True))

    def ewald_overrides(self) -> dict:
        """The far-field knobs set by hand here (0 = derived from tol), as keyword arguments
        of `farfield.parameters.choose_parameters`."""
        out: dict = {"window": self.window, "precision": self.precision}
        if self.ewald_xi:
            out["xi"] = float(self.ewald_xi)
        if self.real_cutoff:
            out["real_cutoff"] = float(self.real_cutoff)
        if any(self.grid):
            out["grid"] = tuple(int(g) for g in self.grid)
        if self.support:
            out["support"] = int(self.support)
        return out


@dataclass(frozen=True)
class SolverConfig(_Section):
    """The linear solver for the terminal velocity V.

    Attributes:
        method: ``"auto"`` (chosen from N and the hydrodynamics), ``"fast"`` (sparse near field +
            FFT far field, iterative) or ``"direct"`` (dense, small N, reference); default
            ``"auto"``.
        options: extra PETSc options, e.g. ``"-fb_ksp_type gmres -fb_ksp_monitor"``; applied
            before ``setFromOptions()`` so they override the code's defaults. Default ``""``.
        max_iterations: Krylov iteration limit (int >= 1); default 1000.
        preconditioner: ``"auto"`` (near-field K below 1000 spheres, two-level above),
            ``"near_field"`` or ``"two_level"`` (`solver.terminal`); default ``"auto"``.
        long_wave_modes: n2 of the long-wave correction of K (``solver.long_wave``);
            negative = automatic (on from 50000 spheres), 0 = off; default -1.
        inner_far_tol: far-field tolerance of the two-level inner operator, 1e-12 .. 0.5;
            0 = automatic (0.5); default 0.
        pc_lub_cutoff: centre distance (a, > 2) up to which K holds R_lub (iterations, not the
            answer); 0 = automatic (4 a, capped at the lubrication cut-off); default 0.
        recovery: climb the recovery ladder (refine, zero guess, exact LU, dense) when a solve
            misses its target; default true.
        Together with the accuracy section these make the run's
        `solver.settings.SolverSettings`; PETSc options (``-fb_*``) still override them.
    """

    section: ClassVar[str] = "solver"
    method: str = _spec("auto", "solver method", choices=("auto",) + tuple(
        m for m in METHODS if m != "auto"))
    options: str = _spec("", "extra PETSc options string")
    max_iterations: int = _spec(1000, "Krylov iteration limit", rule=_Range(lo=1))
    preconditioner: str = _spec("auto", "preconditioner of the mobility-form GMRES",
                                choices=PRECONDITIONERS)
    long_wave_modes: float = _spec(-1.0, "long-wave correction n2; negative = automatic, 0 = off",
                                   rule=_Range(lo=-1.0))
    inner_far_tol: float = _spec(0.0, "far-field tolerance of the two-level inner operator",
                                 rule=_Range(lo=1e-12, hi=0.5, auto_zero=True))
    pc_lub_cutoff: float = _spec(0.0, "lubrication cut-off inside the preconditioner K, a",
                                 rule=_Range(lo=2.0, lo_open=True, auto_zero=True))
    recovery: bool = _spec(True, "climb the recovery ladder when a solve misses its target")


@dataclass(frozen=True)
class TimeConfig(_Section):
    """Time stepping (time in a/U0).

    Attributes:
        dt: time step in a/U0, > 0; default 0.1. Steps may be sub-divided (see
            ``max_displacement``); ``dt`` is the nominal step and the output clock.
        t_end: end time in a/U0, ``t_end >= dt``; default 100.
        scheme: ``"exp1"`` (first-order exponential integrator, one solve per step), ``"exp2"``
            (second-order exponential predictor-corrector, two solves per step), ``"exp2ab"``
            (second-order exponential Adams-Bashforth, one solve per step, history in the
            state) or ``"rk4"``; default ``"exp2ab"``: in the thesis cell its position errors
            equal exp2's (2e-5 a rms over T = 2 at dt 0.1) at ~0.7x the time (half the solves,
            but colder Krylov starts; bench/bench_time_step.py, bench/bench_thesis_step.py).
        max_displacement: largest distance in a that any sphere may move in one (sub)step,
            ``0 < max_displacement < 2``; default 0.25. Collisions are resolved exactly
            inside a step whatever its length; the limit bounds the time-integration error of
            fast spheres. Measured (bench/bench_time_step.py, thesis cell, exp2, dt 0.1): with
            1 sub-step per step the position error over T = 2 is 2e-5 a rms (1e-4 a max), the
            limit 0.05 (3 sub-steps) cuts it to 7e-6 a at 3x the cost; both are below what
            the default tol = 1e-4 allows in V (1e-4 relative: up to ~2e-4 a over T = 2).
    """

    section: ClassVar[str] = "time"
    dt: float = _spec(0.1, "time step, a/U0", rule=_Range(lo=0.0, lo_open=True))
    t_end: float = _spec(100.0, "end time, a/U0; t_end >= dt", rule=_Range(lo=0.0, lo_open=True))
    scheme: str = _spec("exp2ab", "time integration scheme",
                        choices=SCHEMES)
    max_displacement: float = _spec(
        0.25, "largest move of a sphere per (sub)step, a",
        rule=_Range(lo=0.0, hi=2.0, lo_open=True, hi_open=True))

    def _cross_check(self) -> None:
        if self.t_end < self.dt:
            raise ConfigError(f"time.t_end = {self.t_end!r} with time.dt = {self.dt!r}: must have "
                              "t_end >= dt (at least one step)")

    @property
    def n_steps(self) -> int:
        """Number of nominal steps of length ``dt`` to reach ``t_end`` (rounded to nearest)."""
        return max(1, round(self.t_end / self.dt))


@dataclass(frozen=True)
class OutputConfig(_Section):
    """Output files.

    Attributes:
        file: HDF5 output path (non-empty); default ``"fluidbed.h5"``.
        every: steps between trajectory frames (int >= 1); default 10.
        checkpoint_every: steps between checkpoints (int >= 1); default 100.
        xdmf: also write an XDMF index for ParaView/VisIt; default true.
        plots: write summary plots at the end; default true.
    """

    section: ClassVar[str] = "output"
    file: str = _spec("fluidbed.h5", "HDF5 output path", nonempty=True)
    every: int = _spec(10, "steps between trajectory frames", rule=_Range(lo=1))
    checkpoint_every: int = _spec(100, "steps between checkpoints", rule=_Range(lo=1))
    xdmf: bool = _spec(True, "write an XDMF index next to the HDF5 file")
    plots: bool = _spec(True, "write summary plots")


# --------------------------------------------------------------------------------------------
# The scene


@dataclass(frozen=True)
class Scene:
    """A complete, validated scene. Defaults are those of the thesis cell (without ``region_z``).

    Attributes:
        box, particles, fixed_layer, physics, accuracy, solver, time, output: the sections, see
            their classes for fields, units and defaults.

    Cross-field checks (errors name both fields): the fixed layer fits the box without overlap;
    ``particles.region_z`` lies inside the box; at least one sphere exists; for ``"random"`` and
    ``"settled"`` init the mobile volume fraction in the placement volume is below
    :data:`MAX_RANDOM_VOLUME_FRACTION`. Within sections: ``init = "file"`` iff ``file`` is given;
    a line layer has ``count[1] == 1``; ``lubrication`` needs ``hydrodynamics = "full"``;
    ``t_end >= dt``.
    """

    box: BoxConfig = field(default_factory=BoxConfig)
    particles: ParticlesConfig = field(default_factory=ParticlesConfig)
    fixed_layer: FixedLayerConfig = field(default_factory=FixedLayerConfig)
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    accuracy: AccuracyConfig = field(default_factory=AccuracyConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    time: TimeConfig = field(default_factory=TimeConfig)
    output: OutputConfig = field(default_factory=OutputConfig)

    def __post_init__(self) -> None:
        hints = typing.get_type_hints(type(self))
        for f in fields(self):
            if not isinstance(getattr(self, f.name), hints[f.name]):
                raise ConfigError(f"{f.name}: expected a {hints[f.name].__name__}, got "
                                  f"{type(getattr(self, f.name)).__name__}")
        self._check_counts()
        self._check_fixed_layer()
        self._check_region()
        self._check_volume_fraction()

    # -- cross-field checks ---------------------------------------------------------------

    def _check_counts(self) -> None:
        if self.particles.n_mobile == 0 and self.n_fixed == 0:
            raise ConfigError("particles.n_mobile = 0 with fixed_layer.enabled = "
                              f"{_fmt(self.fixed_layer.enabled)}: the scene has no spheres; "
                              "n_mobile must be >= 1 unless a fixed layer is present")

    def _check_fixed_layer(self) -> None:
        fl, size = self.fixed_layer, self.box.size
        if not fl.enabled:
            return
        for axis, name in ((0, "Lx"), (1, "Ly")):
            n = fl.count[axis]
            # Spheres of radius 1 on a periodic line of length L with spacing L/n overlap
            # (with each other or across the boundary) iff L/n < 2; a single sphere cannot.
            if n > 1 and size[axis] / n < 2.0:
                raise ConfigError(
                    f"fixed_layer.count[{axis}] = {n} with box.size[{axis}] = {size[axis]!r}: "
                    f"spacing {name}/count[{axis}] = {size[axis] / n:.6g} must be >= 2 (fixed "
                    f"spheres must not overlap), "
                    f"i.e. count[{axis}] <= {math.floor(size[axis] / 2)}")
        if not fl.z < size[2]:
            raise ConfigError(f"fixed_layer.z = {fl.z!r} with box.size[2] = {size[2]!r}: must be "
                              "0 <= z < Lz (height of the fixed layer, a)")

    def _check_region(self) -> None:
        rz, lz = self.particles.region_z, self.box.size[2]
        if rz is not None and rz[1] > lz:
            raise ConfigError(f"particles.region_z = {_fmt(rz)} with box.size[2] = {lz!r}: must "
                              f"satisfy 0 <= zmin < zmax <= Lz = {lz:g} (initial placement, a)")

    def _check_volume_fraction(self) -> None:
        if self.particles.init not in ("random", "settled"):
            return
        phi = self.placement_volume_fraction
        if phi >= MAX_RANDOM_VOLUME_FRACTION:
            where = (f"box.size = {_fmt(self.box.size)}" if self.particles.region_z is None else
                     f"box.size = {_fmt(self.box.size)} and particles.region_z = "
                     f"{_fmt(self.particles.region_z)}")
            raise ConfigError(
                f"particles.n_mobile = {self.particles.n_mobile} in {where}: volume fraction "
                f"N (4/3) pi / V = {phi:.4g} must be < {MAX_RANDOM_VOLUME_FRACTION:g} for "
                f"particles.init = {_fmt(self.particles.init)} (random non-overlapping placement)")

    # -- derived quantities -----------------------------------------------------------------

    @property
    def n_fixed(self) -> int:
        """Number of fixed spheres (0 when the fixed layer is disabled)."""
        return self.fixed_layer.n_fixed

    @property
    def n_total(self) -> int:
        """Number of spheres, mobile plus fixed (the thesis's N)."""
        return self.particles.n_mobile + self.n_fixed

    @property
    def volume_fraction(self) -> float:
        """Solid volume fraction of the cell, ``n_total (4/3) pi / (Lx Ly Lz)`` (dimensionless)."""
        return self.n_total * _SPHERE_VOLUME / self.box.volume

    @property
    def placement_volume_fraction(self) -> float:
        """Volume fraction of the mobile spheres in the initial placement volume.

        ``n_mobile (4/3) pi / V`` with V the box volume, or ``Lx Ly (zmax - zmin)`` when
        ``particles.region_z`` is set. This is what limits random placement.
        """
        lx, ly, lz = self.box.size
        rz = self.particles.region_z
        volume = lx * ly * (lz if rz is None else rz[1] - rz[0])
        return self.particles.n_mobile * _SPHERE_VOLUME / volume

    # -- serialisation ----------------------------------------------------------------------

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Plain nested dict ``{section: {key: value}}`` of bools, ints, floats, strings and lists.

        JSON- and TOML-serialisable; ``scene_from_dict(scene.to_dict()) == scene`` exactly.
        """
        return {f.name: getattr(self, f.name).to_dict() for f in fields(self)}

    def to_toml(self) -> str:
        """The scene as a TOML document; ``scene_from_toml_string(scene.to_toml()) == scene``."""
        lines: list[str] = []
        for section, values in self.to_dict().items():
            lines.append(f"[{section}]")
            lines.extend(f"{key} = {_toml_value(v)}" for key, v in values.items())
            lines.append("")
        return "\n".join(lines)


def _toml_value(v: Any) -> str:
    """A plain value as a TOML literal (floats keep a decimal point or exponent)."""
    if isinstance(v, str):
        # A JSON string without ASCII escaping is a valid TOML basic string, except that TOML
        # forbids a raw DEL character, which JSON leaves alone.
        return json.dumps(v, ensure_ascii=False).replace("\x7f", "\\u007F")
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return _fmt(v)


def _section_classes() -> dict[str, type[_Section]]:
    """Section name -> dataclass, in file order."""
    hints = typing.get_type_hints(Scene)
    return {f.name: hints[f.name] for f in fields(Scene)}


def _suggest(word: str, valid: Iterable[str]) -> str:
    close = difflib.get_close_matches(word, list(valid), n=1, cutoff=0.6)
    return f" (did you mean {close[0]}?)" if close else ""


# --------------------------------------------------------------------------------------------
# Loading


def scene_from_dict(d: Mapping[str, Any]) -> Scene:
    """Build and validate a Scene from a nested mapping ``{section: {key: value}}``.

    Missing sections and keys take their defaults; unknown ones are errors (typo protection) that
    list the valid names. All unknown names are reported before any value is checked, since a
    misspelt key otherwise shows up as a confusing error about its default.
    """
    if not isinstance(d, Mapping):
        raise ConfigError(f"scene: expected a table of sections, got {_type_name(d)}")
    classes = _section_classes()
    for name, values in d.items():
        if name not in classes:
            raise ConfigError(f"unknown section [{name}]{_suggest(name, classes)}; valid sections: "
                              + ", ".join(classes))
        if not isinstance(values, Mapping):
            raise ConfigError(f"{name} = {_fmt(values)}: expected a table [{name}], got "
                              f"{_type_name(values)}")
        valid = [f.name for f in fields(classes[name])]
        for key in values:
            if key not in valid:
                raise ConfigError(f"unknown key {name}.{key}{_suggest(key, valid)}; valid keys in "
                                  f"[{name}]: " + ", ".join(valid))
    return Scene(**{name: cls(**d.get(name, {})) for name, cls in classes.items()})


def scene_from_toml_string(s: str, source: str = "<string>") -> Scene:
    """Parse and validate a scene from TOML text; ``source`` names it in error messages."""
    try:
        data = tomllib.loads(s)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: invalid TOML: {exc}") from exc
    try:
        return scene_from_dict(data)
    except ConfigError as exc:
        if source == "<string>":
            raise
        raise ConfigError(f"{source}: {exc}") from None


def _scenes_dir() -> Any:
    """The shipped scenes folder (a package-data Traversable)."""
    return resources.files(__name__.rpartition(".")[0] + ".scenes")


def list_scenes() -> list[str]:
    """Names of the shipped scenes (``load_scene(name)`` loads one), sorted."""
    return sorted(p.name[:-5] for p in _scenes_dir().iterdir() if p.name.endswith(".toml"))


def load_scene(path_or_name: str | os.PathLike[str] = DEFAULT_SCENE) -> Scene:
    """Load a scene from a TOML file path, or a shipped scene by name (e.g. ``"thesis_cell"``).

    An existing file wins; otherwise a bare name (no directory part, optional ``.toml``) is
    looked up among :func:`list_scenes`. Errors are :class:`ConfigError` prefixed by the source.
    """
    path = Path(path_or_name)
    if path.is_file():
        return scene_from_toml_string(path.read_text(encoding="utf-8"), source=str(path))
    name = path.name[:-5] if path.name.endswith(".toml") else path.name
    shipped = list_scenes()
    if path.parent == Path(".") and name in shipped:
        text = _scenes_dir().joinpath(f"{name}.toml").read_text(encoding="utf-8")
        return scene_from_toml_string(text, source=f"scene {name!r}")
    raise ConfigError(f"scene {str(path_or_name)!r}: no such file, and no shipped scene of that "
                      f"name{_suggest(name, shipped)}; shipped scenes: " + ", ".join(shipped))


def _parse_override_value(key: str, text: str, hint: Any, f: dataclasses.Field) -> Any:
    """Parse an override value as a TOML literal.

    For string fields a bare word that is not TOML is taken as the string itself, so
    ``solver.method=fast`` works without shell-quoting the TOML quotes.
    """
    try:
        data = tomllib.loads(f"value = {text}")
    except tomllib.TOMLDecodeError:
        data = None
    if data is not None and list(data) == ["value"]:
        return data["value"]
    if _unwrap_optional(hint)[0] is str:
        return text
    raise ConfigError(f"override {key}={text}: {text!r} is not a TOML literal; expected "
                      f"{_expected(hint)}; {_field_help(f, hint)}")


def apply_overrides(scene: Scene, overrides: Iterable[str]) -> Scene:
    """A new Scene with ``"section.key=value"`` overrides applied, then validated again.

    Values are TOML literals (``0.2``, ``true``, ``[34.0, 2.0, 50.0]``, ``"name"``); for string
    fields an unquoted word is accepted too. Overrides apply in order (a later one wins) and the
    result is validated once, after all of them, so related fields can change together
    (``time.dt=1 time.t_end=0.5`` fails, ``time.t_end=0.5 time.dt=0.1`` does not).
    Unknown keys are errors listing the valid keys.
    """
    classes = _section_classes()
    data = scene.to_dict()
    for item in overrides:
        key, sep, text = item.partition("=")
        key, text = key.strip(), text.strip()
        if not sep or not text:
            raise ConfigError(f"override {item!r}: expected section.key=value, e.g. "
                              "physics.u_inf=0.2")
        section, _, name = key.partition(".")
        if section not in classes:
            all_keys = [f"{s}.{f.name}" for s, c in classes.items() for f in fields(c)]
            raise ConfigError(f"override {item!r}: unknown key {key}{_suggest(key, all_keys)}; "
                              "valid keys: " + ", ".join(all_keys))
        cls = classes[section]
        by_name = {f.name: f for f in fields(cls)}
        if name not in by_name:
            valid = [f"{section}.{n}" for n in by_name]
            raise ConfigError(f"override {item!r}: unknown key {key}{_suggest(key, valid)}; "
                              "valid keys: " + ", ".join(valid))
        hint = typing.get_type_hints(cls)[name]
        data[section][name] = _parse_override_value(key, text, hint, by_name[name])
    return scene_from_dict(data)
