"""The package layout (issue 14): one subpackage per concern, each exporting its public names;
the flat modules of before are gone (no shims), the top-level API is unchanged."""
import importlib

import pytest

import fluidbed_mpi as fb

SUBPACKAGES = ("farfield", "nearfield", "solver", "dynamics", "campaign", "analysis", "io")
#: the flat modules the subpackages replaced
MOVED = ("farfield_direct", "farfield_real", "farfield_reciprocal", "farfield_reciprocal_planar",
         "ewald_parameters", "windows", "slab_fft", "resistance_functions", "lubrication",
         "resistance_solve", "solver_settings", "preconditioner_long_wave", "simulation",
         "integrator", "collisions", "placement", "settling", "initial_conditions", "packing",
         "campaign_directory", "campaign_runner", "campaign_emit", "analysis_fits")


@pytest.mark.parametrize("name", SUBPACKAGES)
def test_subpackage_documents_and_exports_its_names(name):
    pkg = importlib.import_module(f"fluidbed_mpi.{name}")
    assert pkg.__doc__ and len(pkg.__doc__.strip()) > 40
    assert pkg.__all__
    for attr in pkg.__all__:
        obj = getattr(pkg, attr)
        assert not isinstance(obj, type(importlib)), (name, attr)   # a name, not a submodule
        assert attr in dir(pkg)
    with pytest.raises(AttributeError):
        getattr(pkg, "no_such_name")


@pytest.mark.parametrize("old", MOVED)
def test_flat_modules_are_gone(old):
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module(f"fluidbed_mpi.{old}")


def test_top_level_api_and_its_homes():
    assert fb.Simulation is importlib.import_module("fluidbed_mpi.dynamics.simulation").Simulation
    assert fb.terminal_velocity is importlib.import_module("fluidbed_mpi.solver").terminal_velocity
    assert fb.mobility_matrix is importlib.import_module("fluidbed_mpi.farfield").mobility_matrix
    assert fb.resistance_functions is importlib.import_module(
        "fluidbed_mpi.nearfield").resistance_functions
    for name in fb.__all__:
        getattr(fb, name)

