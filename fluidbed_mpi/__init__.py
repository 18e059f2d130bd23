"""fluidbed_mpi: MPI-parallel Stokesian dynamics of the ideal fluidized bed.

Model: K. Ichiki (1996) thesis; formulas in shared/docs/physics.md.
Units throughout: length in sphere radius a, velocity in the single-sphere
settling speed U0, time in a/U0, force in 6 pi mu a U0.

Public API (stable):

* `mobility_matrix(positions, box, *, tol=1e-8, method="auto")` -> (3N, 3N)
* `apply_mobility(positions, box, forces, *, tol=1e-6, method="auto", comm=None)` -> (N, 3)
* `far_field_parameters(positions, box, tol)` -> EwaldParameters (every knob, reported)
* `random_hard_spheres(n, box, seed)` -> (n, 3) non-overlapping centres
* `load_scene(path_or_name)` -> Scene (validated TOML scene description)
"""
from .errors import InputError, SolverError
from .geometry import Box
from .ewald_parameters import EwaldParameters, choose_parameters
from .farfield import apply_mobility, far_field_parameters, mobility_matrix
from .packing import random_hard_spheres, volume_fraction
from .config import ConfigError, Scene, list_scenes, load_scene

__all__ = [
    "InputError", "SolverError", "ConfigError", "Box", "EwaldParameters", "choose_parameters",
    "apply_mobility", "mobility_matrix", "far_field_parameters", "random_hard_spheres",
    "volume_fraction", "Scene", "load_scene", "list_scenes",
]
__version__ = "0.1.0"
