"""Analysis of trajectories: the chapter-4 observables and the fits to them.

``voids``        bubbles as voids of the coarse-grained volume fraction (3D and quasi-2D),
                 followed in time (the thesis's 3D question, sec. 5.2)
``observables``  the estimators (time averages with errors, bubbles, velocity fluctuations,
                 self-diffusion, effective viscosity, flow state) and summarize(trajectory)
``fits``         the fits across runs (bubble period, energy, rise velocity, viscosity) and
                 the thesis figures

The names below are imported on first use (PEP 562, `fluidbed_mpi.lazy_exports`), so
importing one module of this subpackage does not import the others (and no import cycle runs
through here).
"""
from ..lazy_exports import lazy_exports

_EXPORTS = {
    "summarize": "observables",
    "flatten_summary": "observables",
    "format_summary": "observables",
    "Estimate": "observables",
    "FitResult": "fits",
    "plot_thesis_figures": "fits",
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
