"""The bed dynamics: the time stepping of the spheres and how a run starts.

``simulation``          Simulation (the time loop), State, StepStats
``integrator``          the time-stepping schemes (exponential integrators, RK4) and sub-steps
``collisions``          contacts: elastic collisions and the non-overlap projection
``placement``           the fixed layer and the placement of the mobile spheres
``packing``             random hard-sphere samples and the equilibrium (Percus-Yevick) theory
``settling``            the settling stage before a run (and its on-disk cache)
``initial_conditions``  initial_positions / initial_state: a scene's starting State

The names below are imported on first use (PEP 562), so importing one module of this
subpackage does not import the others (and no import cycle runs through here).
"""
from importlib import import_module

_EXPORTS = {
    "Simulation": "simulation",
    "State": "simulation",
    "StepStats": "simulation",
    "CollisionError": "collisions",
    "resolve_collisions": "collisions",
    "min_gap": "collisions",
    "fixed_layer_positions": "placement",
    "placed_positions": "placement",
    "random_hard_spheres": "packing",
    "volume_fraction": "packing",
    "settle_bed": "settling",
    "initial_positions": "initial_conditions",
    "initial_state": "initial_conditions",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name):
    try:
        module = _EXPORTS[name]
    except KeyError:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    value = getattr(import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
