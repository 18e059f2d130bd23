"""Tests of the scene description (fluidbed_mpi.config): shipped scenes, round trips, and that
every kind of bad input fails with a ConfigError naming the field and its allowed range."""

from __future__ import annotations

import dataclasses
import json
import math
import re

import pytest

from fluidbed_mpi.config import (
    MAX_RANDOM_VOLUME_FRACTION,
    ConfigError,
    PhysicsConfig,
    Scene,
    apply_overrides,
    list_scenes,
    load_scene,
    scene_from_dict,
    scene_from_toml_string,
)

# name -> (n_mobile, n_fixed, box size, motion): the cells of the thesis and the two extra scenes.
EXPECTED_SCENES = {
    "thesis_cell": (256, 10, (34.0, 2.0, 100.0), "quasi2d"),
    "thesis_cell_rest": (256, 10, (34.0, 2.0, 100.0), "quasi2d"),
    "thesis_tall": (253, 7, (14.0, 2.0, 250.0), "quasi2d"),
    "thesis_short": (256, 10, (34.0, 2.0, 75.0), "quasi2d"),
    "thesis_shorter": (256, 10, (34.0, 2.0, 50.0), "quasi2d"),
    "thesis_wide": (256, 20, (70.0, 2.0, 70.0), "quasi2d"),
    "bed3d": (1000, 100, (20.0, 20.0, 60.0), "3d"),
    "bed3d_1e4": (10240, 1024, (64.0, 64.0, 60.0), "3d"),
    "bed3d_1e5": (100000, 10000, (200.0, 200.0, 60.0), "3d"),
    "sedimentation": (100, 0, (20.0, 20.0, 20.0), "3d"),
}


def with_(**sections: dict) -> dict:
    """The thesis cell as a dict with some keys replaced: {section: {key: value}}."""
    d = load_scene("thesis_cell").to_dict()
    for section, values in sections.items():
        d.setdefault(section, {}).update(values)
    return d


def raises(*fragments: str):
    """pytest.raises(ConfigError) whose message contains every fragment literally, in order."""
    return pytest.raises(ConfigError, match=".*".join(re.escape(f) for f in fragments))


# --- shipped scenes -------------------------------------------------------------------------


def test_list_scenes_has_all_shipped():
    assert sorted(EXPECTED_SCENES) == list_scenes()


@pytest.mark.parametrize("name", sorted(EXPECTED_SCENES))
def test_shipped_scene_loads(name):
    scene = load_scene(name)
    n_mobile, n_fixed, size, motion = EXPECTED_SCENES[name]
    assert scene.particles.n_mobile == n_mobile
    assert scene.n_fixed == n_fixed
    assert scene.n_total == n_mobile + n_fixed
    assert scene.box.size == size
    assert scene.physics.motion == motion
    assert scene.output.file == f"{name}.h5"
    # Same scene by file path and by "name.toml".
    assert load_scene(f"{name}.toml") == scene


def test_thesis_cell_is_the_reference_cell():
    s = load_scene()  # the default scene
    assert s == load_scene("thesis_cell")
    assert s.n_total == 266
    assert (s.physics.u_inf, s.physics.stokes, s.time.dt) == (0.3, 10.0, 0.1)
    assert s.physics.inertia
    assert s.particles.init == "settled"
    fl = s.fixed_layer
    assert (fl.arrangement, fl.count, fl.z) == ("line", (10, 1), 0.0)
    # The defaults are the thesis cell, apart from the scene-specific placement, file name
    # and the explicit lubrication cut-off the thesis scenes choose (docs/solver_benchmarks.md).
    assert s.accuracy.lub_cutoff == 10.0
    assert dataclasses.replace(s, particles=dataclasses.replace(s.particles, region_z=None),
                               output=dataclasses.replace(s.output, file="fluidbed.h5"),
                               accuracy=dataclasses.replace(s.accuracy, lub_cutoff=0.0)) == Scene()


def test_variants_differ_from_thesis_cell_only_where_stated():
    base = load_scene("thesis_cell").to_dict()
    rest = load_scene("thesis_cell_rest").to_dict()
    assert rest["physics"]["u_inf"] == 0.05
    rest["physics"]["u_inf"] = base["physics"]["u_inf"]
    rest["output"]["file"] = base["output"]["file"]
    assert rest == base


def test_sedimentation_scene():
    s = load_scene("sedimentation")
    assert not s.fixed_layer.enabled
    assert (s.physics.hydrodynamics, s.physics.lubrication) == ("farfield", False)
    assert (s.physics.stokes, s.physics.u_inf, s.particles.init) == (0.0, 0.0, "random")
    assert not s.physics.inertia


def test_derived_volume_fractions():
    s = load_scene("thesis_cell")
    sphere = 4.0 / 3.0 * math.pi
    # Exact formulas, so compare to rounding only.
    assert s.volume_fraction == pytest.approx(266 * sphere / (34 * 2 * 100), rel=1e-14)
    assert s.placement_volume_fraction == pytest.approx(256 * sphere / (34 * 2 * 58), rel=1e-14)
    sed = load_scene("sedimentation")
    assert sed.placement_volume_fraction == pytest.approx(100 * sphere / 20**3, rel=1e-14)


def test_load_scene_from_file(tmp_path):
    path = tmp_path / "run.toml"
    path.write_text('[physics]\nu_inf = 0.2\n[output]\nfile = "run.h5"\n')
    s = load_scene(path)
    assert s.physics.u_inf == 0.2 and s.output.file == "run.h5"
    assert s.box == Scene().box  # omitted sections take their defaults


def test_load_scene_unknown_name_lists_scenes():
    with raises("thesis_cel", "did you mean thesis_cell", "shipped scenes:", "bed3d"):
        load_scene("thesis_cel")


def test_error_in_file_names_file_and_field(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[physics]\nstokes = -2\n")
    with raises("bad.toml", "physics.stokes = -2.0", ">= 0"):
        load_scene(path)


def test_config_error_is_a_value_error():
    from fluidbed_mpi.errors import InputError

    assert issubclass(ConfigError, InputError) and issubclass(ConfigError, ValueError)


def test_invalid_toml_syntax():
    with raises("invalid TOML"):
        scene_from_toml_string("[box]\nsize = [1, 2")


# --- round trips ----------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(EXPECTED_SCENES))
def test_round_trip_dict_json_toml(name):
    scene = load_scene(name)
    d = scene.to_dict()
    assert scene_from_dict(d) == scene
    # Stored as JSON in the HDF5 output: must survive it exactly (floats by repr).
    assert scene_from_dict(json.loads(json.dumps(d))) == scene
    assert scene_from_toml_string(scene.to_toml()) == scene


def test_to_dict_is_plain():
    def plain(v):
        if isinstance(v, dict):
            return all(isinstance(k, str) and plain(x) for k, x in v.items())
        if isinstance(v, list):
            return all(plain(x) for x in v)
        return isinstance(v, (bool, int, float, str))

    assert plain(load_scene("thesis_cell").to_dict())
    assert "region_z" not in Scene().to_dict()["particles"]  # unset optional: omitted


def test_ints_for_floats_are_normalised():
    s = scene_from_dict({"box": {"size": [34, 2, 100]}, "physics": {"stokes": 10}})
    assert s.box.size == (34.0, 2.0, 100.0) and isinstance(s.physics.stokes, float)
    assert s == Scene()


def test_direct_construction_is_validated():
    with raises("physics.stokes = -1.0", ">= 0"):
        PhysicsConfig(stokes=-1.0)
    with raises("physics.u_inf", "[0, 100)"):
        dataclasses.replace(Scene().physics, u_inf=100.0)


# --- bad input: each names the dotted field and the allowed range ---------------------------


def test_negative_stokes():
    with raises("physics.stokes = -1.0: must be >= 0", "Stokes number"):
        scene_from_dict(with_(physics={"stokes": -1.0}))


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_nan_or_inf_tol(bad):
    with raises("accuracy.tol", "must be finite", "[1e-12, 0.1]"):
        scene_from_dict(with_(accuracy={"tol": bad}))


def test_nan_rejected_in_every_float_field():
    scene = load_scene("thesis_cell").to_dict()  # has every optional field set
    checked = 0
    for section, values in scene.items():
        for key, value in values.items():
            if isinstance(value, float):
                with raises(f"{section}.{key} = nan", "must be finite"):
                    scene_from_dict({section: {key: math.nan}})
                checked += 1
            elif isinstance(value, list) and isinstance(value[0], float):
                with raises(f"{section}.{key}[0] = nan", "must be finite"):
                    scene_from_dict({section: {key: [math.nan] + value[1:]}})
                checked += 1
    assert checked >= 14


def test_nan_toml_literal():
    with raises("physics.u_inf = nan", "must be finite"):
        scene_from_toml_string("[physics]\nu_inf = nan\n")


def test_tol_out_of_range():
    with raises("accuracy.tol = 0.5", "in [1e-12, 0.1]"):
        scene_from_dict(with_(accuracy={"tol": 0.5}))


def test_box_side_below_two():
    with raises("box.size[1] = 1.5: must be >= 2"):
        scene_from_dict(with_(box={"size": [34.0, 1.5, 100.0]}))


def test_box_wrong_length():
    with raises("box.size = [34.0, 2.0]", "expected an array of 3 numbers", ">= 2"):
        scene_from_dict(with_(box={"size": [34.0, 2.0]}))


def test_unknown_key_with_suggestion_and_list():
    with raises("unknown key physics.stoke", "did you mean stokes", "valid keys in [physics]:",
                "u_inf", "gravity"):
        scene_from_dict(with_(physics={"stoke": 1.0}))


def test_unknown_section_with_suggestion():
    with raises("unknown section [phyiscs]", "did you mean physics", "valid sections:", "output"):
        scene_from_toml_string("[phyiscs]\nstokes = 1.0\n")


@pytest.mark.parametrize("section, key, value, expected", [
    ("physics", "stokes", "ten", "expected a number, got a string"),
    ("particles", "n_mobile", 256.0, "expected an integer, got a float"),
    ("physics", "lubrication", 1, "expected a boolean, got an integer"),
    ("solver", "max_iterations", True, "expected an integer, got a boolean"),
    ("output", "file", 3, "expected a string, got an integer"),
    ("fixed_layer", "count", [10.0, 1], "expected an integer, got a float"),
])
def test_wrong_type(section, key, value, expected):
    with raises(f"{section}.{key}", expected):
        scene_from_dict(with_(**{section: {key: value}}))


def test_section_not_a_table():
    with raises("physics = 3", "expected a table [physics]"):
        scene_from_dict({"physics": 3})


@pytest.mark.parametrize("section, key, value, allowed", [
    ("physics", "motion", "2d", 'one of "3d", "quasi2d"'),
    ("physics", "hydrodynamics", "rpy", '"full", "farfield", "stokes_drag"'),
    ("particles", "init", "rand", '"random", "settled", "lattice", "file"'),
    ("time", "scheme", "euler", '"exp1", "exp2", "exp2ab", "rk4"'),
    ("solver", "method", "lu", '"auto", "fast", "direct"'),
])
def test_bad_choice(section, key, value, allowed):
    with raises(f'{section}.{key} = "{value}"', allowed):
        scene_from_dict(with_(**{section: {key: value}}))


@pytest.mark.parametrize("section, key, value, allowed", [
    ("physics", "u_inf", -0.1, "in [0, 100)"),
    ("physics", "u_inf", 100.0, "in [0, 100)"),
    ("accuracy", "ewald_xi", -1.0, "0 (automatic) or > 0"),
    ("accuracy", "real_cutoff", 1.5, "0 (automatic) or >= 2"),
    ("accuracy", "grid", [0, 3, 0], "0 (automatic) or >= 4"),
    ("accuracy", "support", 33, "0 (automatic) or in [3, 32]"),
    ("accuracy", "lub_cutoff", 2.0, "0 (automatic) or > 2"),
    ("accuracy", "solver_tol", 1.0, "0 (automatic) or in [1e-14, 1)"),
    ("time", "dt", 0.0, "> 0"),
    ("time", "max_displacement", 2.0, "in (0, 2)"),
    ("output", "every", 0, ">= 1"),
    ("output", "file", "", "non-empty"),
    ("particles", "seed", -1, ">= 0"),
    ("fixed_layer", "z", -1.0, ">= 0"),
])
def test_out_of_range(section, key, value, allowed):
    with raises(f"{section}.{key}", allowed):
        scene_from_dict(with_(**{section: {key: value}}))


def test_large_u_inf_allowed():
    # Above 1 a lone sphere is blown away: allowed, only bounded to catch typos.
    assert scene_from_dict(with_(physics={"u_inf": 5.0})).physics.u_inf == 5.0


# --- cross-field checks name both fields ----------------------------------------------------


def test_overlapping_fixed_layer():
    with raises("fixed_layer.count[0] = 20", "box.size[0] = 34.0", "must be >= 2",
                "count[0] <= 17"):
        scene_from_dict(with_(fixed_layer={"count": [20, 1]}))


def test_overlapping_fixed_lattice_in_y():
    with raises("fixed_layer.count[1] = 11", "box.size[1] = 20.0", ">= 2"):
        scene_from_dict(with_(box={"size": [20.0, 20.0, 60.0]},
                              fixed_layer={"arrangement": "lattice", "count": [10, 11]}))


def test_touching_fixed_layer_is_allowed():
    assert scene_from_dict(with_(fixed_layer={"count": [17, 1]})).n_fixed == 17


def test_line_layer_needs_single_row():
    with raises("fixed_layer.count[1] = 2", 'fixed_layer.arrangement = "line"', "count[1] == 1"):
        scene_from_dict(with_(fixed_layer={"count": [10, 2]}))


def test_fixed_layer_above_box():
    with raises("fixed_layer.z = 100.0", "box.size[2] = 100.0", "0 <= z < Lz"):
        scene_from_dict(with_(fixed_layer={"z": 100.0}))


def test_disabled_fixed_layer_is_not_checked_against_box():
    s = scene_from_dict(with_(fixed_layer={"enabled": False, "count": [20, 1]}))
    assert s.n_fixed == 0 and s.n_total == 256


def test_region_outside_box():
    with raises("particles.region_z = [2.0, 120.0]", "box.size[2] = 100.0", "zmax <= Lz"):
        scene_from_dict(with_(particles={"region_z": [2.0, 120.0]}))


def test_region_reversed():
    with raises("particles.region_z = [60.0, 2.0]", "zmin < zmax"):
        scene_from_dict(with_(particles={"region_z": [60.0, 2.0]}))


def test_region_below_zero():
    with raises("particles.region_z[0] = -1.0", ">= 0"):
        scene_from_dict(with_(particles={"region_z": [-1.0, 2.0]}))


def test_farfield_with_lubrication():
    with raises("physics.lubrication = true", 'physics.hydrodynamics = "farfield"', '"full"'):
        scene_from_dict(with_(physics={"hydrodynamics": "farfield"}))


def test_stokes_drag_with_lubrication():
    with raises("physics.lubrication = true", 'physics.hydrodynamics = "stokes_drag"'):
        scene_from_dict(with_(physics={"hydrodynamics": "stokes_drag"}))


def test_volume_fraction_too_high():
    # 600 spheres in 34 x 2 x 58 (the placement region): phi = 0.637.
    with raises("particles.n_mobile = 600", "box.size", "particles.region_z",
                "volume fraction", "= 0.6372", f"< {MAX_RANDOM_VOLUME_FRACTION:g}",
                'particles.init = "settled"'):
        scene_from_dict(with_(particles={"n_mobile": 600}))


def test_volume_fraction_not_checked_for_lattice():
    assert scene_from_dict(with_(particles={"n_mobile": 600, "init": "lattice"})).n_total == 610


def test_init_file_requires_file():
    with raises('particles.init = "file"', "particles.file"):
        scene_from_dict(with_(particles={"init": "file"}))


def test_file_without_init_file():
    with raises('particles.file = "x.npy"', 'particles.init = "settled"'):
        scene_from_dict(with_(particles={"file": "x.npy"}))


def test_init_from_file():
    s = scene_from_dict(with_(particles={"init": "file", "file": "start.h5"}))
    assert s.particles.file == "start.h5"
    with raises('particles.file = "start.txt"', ".npy", ".h5"):
        scene_from_dict(with_(particles={"init": "file", "file": "start.txt"}))


def test_t_end_before_dt():
    with raises("time.t_end = 0.05", "time.dt = 0.1", "t_end >= dt"):
        scene_from_dict(with_(time={"t_end": 0.05}))


def test_no_spheres_at_all():
    with raises("particles.n_mobile = 0", "fixed_layer.enabled = false", ">= 1"):
        scene_from_dict(with_(particles={"n_mobile": 0}, fixed_layer={"enabled": False}))


def test_only_fixed_spheres_is_allowed():
    assert scene_from_dict(with_(particles={"n_mobile": 0})).n_total == 10


# --- overrides ------------------------------------------------------------------------------


def test_overrides_apply_and_validate():
    s = apply_overrides(load_scene("thesis_cell"), [
        "physics.u_inf=0.2", "time.dt = 0.05", "box.size=[34.0, 2.0, 75]",
        "physics.collisions=false",
        'output.file="a.h5"', "solver.method=direct",  # bare word accepted for a string field
    ])
    assert (s.physics.u_inf, s.time.dt, s.box.size) == (0.2, 0.05, (34.0, 2.0, 75.0))
    assert (s.physics.collisions, s.output.file, s.solver.method) == (False, "a.h5", "direct")
    assert apply_overrides(s, []) == s


def test_overrides_validated_after_all_applied():
    s = apply_overrides(Scene(), ["time.t_end=0.5", "time.dt=0.5"])
    assert s.time.n_steps == 1


def test_override_bad_key():
    with raises("physics.stoke", "did you mean physics.stokes", "valid keys:", "physics.u_inf"):
        apply_overrides(Scene(), ["physics.stoke=1"])


def test_override_bad_section_lists_all_keys():
    with raises("phys.u_inf", "valid keys:", "box.size", "output.plots"):
        apply_overrides(Scene(), ["phys.u_inf=0.2"])


def test_override_bad_value():
    with raises("physics.u_inf = -0.1", "in [0, 100)"):
        apply_overrides(Scene(), ["physics.u_inf=-0.1"])
    with raises("physics.u_inf", "not a TOML literal", "expected a number", "[0, 100)"):
        apply_overrides(Scene(), ["physics.u_inf=fast"])
    with raises('solver.method = "slow"', '"auto", "fast", "direct"'):
        apply_overrides(Scene(), ["solver.method=slow"])


def test_override_malformed():
    with raises("section.key=value"):
        apply_overrides(Scene(), ["physics.u_inf"])
