#!/usr/bin/env bash
# Install what fluidbed_mpi needs, idempotently:
#   1. Debian packages (PETSc/petsc4py, mpi4py, Open MPI, FFTW/mpi4py-fft, HDF5/h5py, numba, ...)
#   2. a virtual environment at .venv/ made from /usr/bin/python3 --system-site-packages
#   3. fluidbed_mpi installed (editable) into it
#   4. test extras where possible: a one-node Slurm, EGL for offscreen VTK, VTK (PyPI) in .venv
#   5. the warm-up (python -m fluidbed_mpi.warmup): the numba kernels compiled into their caches
#      and the Ewald choice's ES window tables, next to the sources, so that a user's first
#      run does not build them (~1 min once; then a stamp check, ~1 s)
# Without root (and with packages missing) it prints what to install and stops.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PKGS="python3-petsc4py python3-mpi4py petsc-dev libfftw3-dev python3-mpi4py-fft python3-h5py-mpi \
openmpi-bin python3-numba python3-scipy python3-matplotlib python3-pytest python3-venv python3-setuptools \
python3-psutil"

missing=""
for p in $PKGS; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing="$missing $p"
done
if [ -n "$missing" ]; then
  if [ "$(id -u)" != "0" ]; then
    echo "fluidbed_mpi: missing Debian packages:$missing" >&2
    echo "Install them as root, then run this command again:" >&2
    echo "  apt-get update && apt-get install -y$missing" >&2
    exit 1
  fi
  echo "[setup] installing Debian packages:$missing"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -q $missing >/dev/null
fi

# The one-node Slurm cluster of tests/test_campaign_slurm.py (scripts/slurm_local.sh), and the
# EGL/Mesa runtime that lets VTK render offscreen without a display or GPU
# (tests/test_xdmf_reader.py; without it that test draws its picture with matplotlib): only
# where we can install as root; without them those tests are skipped with the reason.
TEST_PKGS="slurm-wlm munge libegl1 libegl-mesa0 libgl1-mesa-dri"
tmissing=""
for p in $TEST_PKGS; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || tmissing="$tmissing $p"
done
if [ -n "$tmissing" ] && [ "$(id -u)" = "0" ]; then
  echo "[setup] installing Debian packages (test Slurm cluster, offscreen rendering):$tmissing"
  export DEBIAN_FRONTEND=noninteractive
  [ -n "$missing" ] || apt-get update -qq
  apt-get install -y -q --no-install-recommends $tmissing >/dev/null
fi

VENV="$ROOT/.venv"
if [ ! -x "$VENV/bin/python" ]; then
  echo "[setup] creating $VENV (system site packages)"
  /usr/bin/python3 -m venv --system-site-packages "$VENV"
fi
# (checked from / so the source tree on the current directory does not count)
if ! (cd / && "$VENV/bin/python" -c "import fluidbed_mpi, sys; sys.exit(0 if fluidbed_mpi.__file__.startswith('$ROOT/') else 1)") 2>/dev/null; then
  echo "[setup] installing fluidbed_mpi into $VENV"
  (cd "$ROOT" && "$VENV/bin/python" -m pip install -q --no-deps --no-build-isolation -e . )
fi
# VTK with its XDMF reader, for tests/test_xdmf_reader.py (the run's .xdmf opened by a real
# reader): PyPI's wheel, as Debian 12's python3-vtk9 (VTK 9.1) is built without the Xdmf
# modules. 140 MB download, 565 MB installed; optional: if it cannot be installed, that test
# skips with the reason.
VTK_VERSION="9.7.2"
if ! (cd / && "$VENV/bin/python" -c "import vtkmodules.vtkIOXdmf2") 2>/dev/null; then
  echo "[setup] installing vtk $VTK_VERSION (PyPI) into $VENV for the XDMF reader test"
  "$VENV/bin/python" -m pip install -q --no-deps "vtk==$VTK_VERSION" \
    || echo "[setup] vtk not installed: tests/test_xdmf_reader.py will skip" >&2
fi
(cd / && "$VENV/bin/python" -c "import petsc4py, mpi4py, mpi4py_fft, numba, h5py, fluidbed_mpi") \
  || { echo "fluidbed_mpi: environment check failed" >&2; exit 1; }
(cd / && OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 "$VENV/bin/python" -m fluidbed_mpi.warmup) \
  || { echo "fluidbed_mpi: warm-up failed (python -m fluidbed_mpi.warmup --force to retry)" >&2; exit 1; }
