"""The bed dynamics: the time stepping of the spheres and how a run starts.

``simulation``          Simulation (the time loop), State, StepStats
``integrator``          the time-stepping schemes (exponential integrators, RK4) and sub-steps
``collisions``          contacts: elastic collisions and the non-overlap projection
``placement``           the fixed layer and the placement of the mobile spheres
``packing``             random hard-sphere samples and the equilibrium (Percus-Yevick) theory
``settling``            the settling stage before a run (and its on-disk cache)
``initial_conditions``  initial_positions / initial_state: a scene's starting State

The names below are imported on first use (PEP 562, `fluidbed_mpi.lazy_exports`), so
importing one module of this subpackage does not import the others (and no import cycle runs
through here).
"""
from ..lazy_exports import lazy_exports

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
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
