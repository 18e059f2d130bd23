"""Trajectory and checkpoint files: self-describing HDF5, safe against a killed run.

Two files per run, side by side::

    run.h5        the trajectory (frames every ``output.every`` steps), written by
                  :class:`TrajectoryWriter`, read by :func:`open_trajectory`
    run.ckpt.h5   the latest checkpoint (every ``output.checkpoint_every`` steps), read by
                  :func:`read_checkpoint`
    run.xdmf      optional ParaView/VisIt/VTK index of the trajectory (:func:`write_xdmf`)

Units (``docs/physics.md`` section 1; also stored in the files): length in the sphere radius
``a``, velocity in the single-sphere settling speed ``U0``, time in ``a/U0``, force in
``6 pi mu a U0``.

Trajectory layout (T frames, N spheres of which M = N_mobile are mobile)::

    /positions   (T, N, 3) float64   centres of all spheres, a
    /U, /V       (T, M, 3) float64   particle and terminal velocity of the mobile spheres, U0
    /time        (T,) float64        a/U0 (dimension scale of axis 0 of every frame dataset)
    /step        (T,) int64          step number (dimension scale too)
    /E /H /iterations /residual /solves /wall_time /collisions /min_gap   (T,) per-frame
                                     step statistics (``StepStats``), units in each ``units``
    /fixed       (N,) bool           True for the fixed spheres (the distributor)
    /run_status  () S1024            how the run stands or ended (running, finished, stopped,
                                     failed: see TrajectoryWriter.set_status)
    attributes   format, format_version, code_version, run_id, scene_toml, scene_json,
                 solver_info_json, run_info_json (settling record), units_*, n_total,
                 n_mobile, n_fixed, box, created, ...

Every dataset carries ``units`` and ``description`` attributes. All frame datasets are chunked
and extendible along time (``maxshape=(None, ...)``). A reader should take the number of frames
as the shortest of them (:attr:`Trajectory.n_frames`): after a kill the last frame may be only
partly extended. The names, units and descriptions are data in :mod:`.schema`.

One module per concern:

=====================  ========================================================================
:mod:`.schema`         format names and version, units, frame datasets, status strings, helpers
:mod:`.h5repair`       files left by a killed writer: SWMR read, writer alive or killed,
                       clearing HDF5's write flags (``h5clear -s``) for a resume
:mod:`.trajectory`     the reader: :func:`open_trajectory` -> :class:`Trajectory`
:mod:`.checkpoint`     atomic checkpoint write, :func:`read_checkpoint`, :func:`checkpoint_path`
:mod:`.writer`         :class:`TrajectoryWriter`: SWMR frames, checkpoints, resume, MPI gather
:mod:`.xdmf`           :func:`write_xdmf`, the XDMF index
:mod:`.plots`          PNG snapshot strips and E(t), H(t) (matplotlib; not imported here)
=====================  ========================================================================

Public API::

    TrajectoryWriter(path, scene, comm, *, solver_info=None, resume=False, overwrite=False)
        .write_step(state, stats), .write_checkpoint(state), .set_status(text), .close()
        (context manager)
    open_trajectory(path) -> Trajectory           analysis; needs no simulation module
    read_checkpoint(path, state_cls=None) -> (Scene, State)
    checkpoint_path(path) -> Path                 run.h5 -> run.ckpt.h5
    write_xdmf(h5path, xdmf_path=None) -> Path
"""

from .checkpoint import checkpoint_path, read_checkpoint
from .schema import (CHECKPOINT_FORMAT, FORMAT, FORMAT_VERSION, FRAME_ARRAYS, SERIES,
                     STATUS_LENGTH, UNITS)
from .trajectory import Trajectory, open_trajectory
from .writer import TrajectoryWriter
from .xdmf import write_xdmf

__all__ = [
    "FORMAT",
    "CHECKPOINT_FORMAT",
    "FORMAT_VERSION",
    "STATUS_LENGTH",
    "UNITS",
    "FRAME_ARRAYS",
    "SERIES",
    "TrajectoryWriter",
    "Trajectory",
    "open_trajectory",
    "read_checkpoint",
    "checkpoint_path",
    "write_xdmf",
]
