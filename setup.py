"""Install fluidbed_mpi.

The numerical stack (PETSc/petsc4py, mpi4py, FFTW via mpi4py-fft, h5py, numba)
comes from Debian packages (see scripts/setup_env.sh); this file installs only
the pure-Python package into a venv created with --system-site-packages.
"""
from setuptools import find_packages, setup

setup(
    name="fluidbed_mpi",
    version="0.1.0",
    description="MPI-parallel Stokesian dynamics of the ideal fluidized bed (Ichiki 1996)",
    packages=find_packages(include=["fluidbed_mpi", "fluidbed_mpi.*"]),
    package_data={"fluidbed_mpi": ["data/*.json", "scenes/*.toml"],
                  "fluidbed_mpi.campaign": ["campaigns/*.toml"]},
    python_requires=">=3.11",
    entry_points={"console_scripts": ["fluidbed=fluidbed_mpi.cli:main"]},
)
