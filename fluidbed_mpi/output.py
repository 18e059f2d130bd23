"""Deprecated: moved to fluidbed_mpi.io; kept so that code written against the old path still
imports (``from fluidbed_mpi.output import open_trajectory``). Import from fluidbed_mpi.io."""
from .io import *  # noqa: F401,F403
from .io import __all__  # noqa: F401
