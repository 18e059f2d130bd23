#!/usr/bin/env bash
# Install what is missing, then run the test suite serially and under `mpirun -n 2`.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/setup_env.sh"
PY="$ROOT/.venv/bin/python"
cd "$ROOT"
export OMPI_MCA_rmaps_base_oversubscribe=1 OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1
MPIFLAGS="--oversubscribe"
[ "$(id -u)" = "0" ] && MPIFLAGS="$MPIFLAGS --allow-run-as-root"
echo "=== serial tests ==="
"$PY" -m pytest -q -p no:cacheprovider tests "$@"
echo "=== parallel tests: mpirun -n 2 (tests marked mpi) ==="
mpirun $MPIFLAGS -n 2 "$PY" -m pytest -q -p no:cacheprovider -m mpi tests "$@"
