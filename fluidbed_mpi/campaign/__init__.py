"""Campaigns: parameter sweeps of a scene (``fluidbed sweep``).

``spec``       the campaign file (TOML): Campaign, Point, load_campaign, list_campaigns
``directory``  the campaign directory: one folder per point, the lock, the summary table
``runner``     the local runner (Sweep) and the ``fluidbed sweep`` command line
``emit``       job-array scripts (SLURM / PBS) for the same directory layout
``campaigns/`` the shipped campaign files (data)

The names below are imported on first use (PEP 562, `fluidbed_mpi.lazy_exports`), so
importing one module of this subpackage does not import the others (and no import cycle runs
through here).
"""
from ..lazy_exports import lazy_exports

_EXPORTS = {
    "Campaign": "spec",
    "Point": "spec",
    "load_campaign": "spec",
    "list_campaigns": "spec",
    "campaign_from_dict": "spec",
    "prepare_directory": "directory",
    "write_summary": "directory",
    "Sweep": "runner",
    "sweep_command": "runner",
    "emit_slurm": "emit",
    "emit_pbs": "emit",
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
