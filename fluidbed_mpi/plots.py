"""Deprecated: moved to fluidbed_mpi.io (fluidbed_mpi.io.plots); kept so that code written
against the old path still imports. Import from fluidbed_mpi.io.plots."""
from .io.plots import *  # noqa: F401,F403
from .io.plots import __all__  # noqa: F401
