"""Campaigns: parameter sweeps of a scene (``fluidbed sweep``).

``spec``       the campaign file (TOML): Campaign, Point, load_campaign, list_campaigns
``directory``  the campaign directory: one folder per point, the lock, the summary table
``runner``     the local runner (Sweep) and the ``fluidbed sweep`` command line
``emit``       job-array scripts (SLURM / PBS) for the same directory layout
``campaigns/`` the shipped campaign files (data)

The names below are imported on first use (PEP 562), so importing one module of this
subpackage does not import the others (and no import cycle runs through here).
"""
from importlib import import_module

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
