"""Shared test set-up: the `mpi` marker and collective clean-up after each test.

Tests marked ``mpi`` are run a second time by scripts/test.sh under
``mpirun -n 2``; every assertion in them is evaluated identically on every
rank (no rank-dependent asserts around collectives).
"""
import gc

import numpy as np
import pytest
from mpi4py import MPI
from petsc4py import PETSc


def pytest_configure(config):
    config.addinivalue_line("markers", "mpi: test is also run under mpirun -n 2")


@pytest.fixture(autouse=True)
def _collective_cleanup():
    yield
    gc.collect()
    PETSc.garbage_cleanup()
    MPI.COMM_WORLD.Barrier()


def rsa_positions(n, L, seed, min_gap=0.0):
    """Random sequential addition in a periodic box (slow, simple: test use only)."""
    from fluidbed_mpi import random_hard_spheres
    return random_hard_spheres(n, L, seed=seed, min_gap=min_gap)


@pytest.fixture
def comm():
    return PETSc.COMM_WORLD


def rel_err(a, b):
    return float(np.linalg.norm(np.ravel(a) - np.ravel(b)) / np.linalg.norm(np.ravel(b)))
