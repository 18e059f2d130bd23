#!/usr/bin/env bash
# Install what is missing, then run the main job on its embedded default on 2 ranks.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/setup_env.sh"
NP="${NP:-2}"
MPIFLAGS="--oversubscribe"
[ "$(id -u)" = "0" ] && MPIFLAGS="$MPIFLAGS --allow-run-as-root"
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1
cd "$ROOT"
exec mpirun $MPIFLAGS -n "$NP" "$ROOT/.venv/bin/python" drivers/sedimentation.py "$@"
