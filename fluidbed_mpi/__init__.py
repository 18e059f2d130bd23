"""fluidbed_mpi: MPI-parallel Stokesian dynamics of the ideal fluidized bed.

Model: K. Ichiki (1996) thesis; formulas in shared/docs/physics.md.
Units throughout: length in sphere radius a, velocity in the single-sphere
settling speed U0, time in a/U0, force in 6 pi mu a U0.

Public API (stable):

* `mobility_matrix(positions, box, *, tol=1e-8, method="auto")` -> (3N, 3N)
* `apply_mobility(positions, box, forces, *, tol=1e-6, method="auto", comm=None)` -> (N, 3)
* `far_field_parameters(positions, box, tol)` -> EwaldParameters (every knob, reported)
* `random_hard_spheres(n, box, seed)` -> (n, 3) centres of an equilibrium hard-sphere sample
* `load_scene(path_or_name)` -> Scene (validated TOML scene description)
* `resistance_functions(s)` -> (X11A, X12A, Y11A, Y12A), s = r/a (Jeffrey & Onishi 1984)
* `terminal_velocity(positions, box, *, forces=None, fixed=None, u_inf=(0, 0, 0),
  lubrication=True, lub_cutoff=None, tol=1e-6, method="auto", comm=None,
  return_info=False)` -> (N_mobile, 3)
* `Simulation(scene, comm=None, writer=None, state=None).run()` -> State (the bed dynamics)
* `TrajectoryWriter`, `open_trajectory`, `read_checkpoint`, `write_xdmf` (HDF5/XDMF output)
"""
from .errors import InputError, SolverError
from .geometry import Box
from .farfield.parameters import EwaldParameters, choose_parameters
from .farfield.mobility import apply_mobility, far_field_parameters, mobility_matrix
from .dynamics.packing import random_hard_spheres, volume_fraction
from .config import ConfigError, Scene, list_scenes, load_scene
from .nearfield.two_sphere import resistance_functions, two_sphere_mobility
from .solver.terminal import terminal_velocity
from .dynamics.simulation import Simulation, State, StepStats
from .dynamics.initial_conditions import initial_state
from .io import TrajectoryWriter, open_trajectory, read_checkpoint, write_xdmf

__all__ = [
    "InputError", "SolverError", "ConfigError", "Box", "EwaldParameters", "choose_parameters",
    "apply_mobility", "mobility_matrix", "far_field_parameters", "random_hard_spheres",
    "volume_fraction", "Scene", "load_scene", "list_scenes", "resistance_functions",
    "two_sphere_mobility", "terminal_velocity", "Simulation", "State", "StepStats", "initial_state",
    "TrajectoryWriter", "open_trajectory", "read_checkpoint", "write_xdmf",
]
__version__ = "0.1.0"
