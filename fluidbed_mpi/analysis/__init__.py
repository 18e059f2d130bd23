"""Analysis of trajectories: the chapter-4 observables and the fits to them.

``observables``  the estimators (time averages with errors, bubbles, velocity fluctuations,
                 self-diffusion, effective viscosity, flow state) and summarize(trajectory)
``fits``         the fits across runs (bubble period, energy, rise velocity, viscosity) and
                 the thesis figures

The names below are imported on first use (PEP 562), so importing one module of this
subpackage does not import the others (and no import cycle runs through here).
"""
from importlib import import_module

_EXPORTS = {
    "summarize": "observables",
    "flatten_summary": "observables",
    "format_summary": "observables",
    "Estimate": "observables",
    "FitResult": "fits",
    "plot_thesis_figures": "fits",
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
