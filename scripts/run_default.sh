#!/usr/bin/env bash
# Install what is missing, then run the main job on its embedded default on 2 MPI ranks:
# the thesis cell (256 mobile + 10 fixed spheres, box 34 x 2 x 100, quasi-2D, St = 10,
# u_inf = 0.3; scene fluidbed_mpi/scenes/thesis_cell.toml), settled first by the model
# itself, then fluidized.  Output in out/: thesis_cell.h5 (trajectory), .ckpt.h5
# (checkpoint; `fluidbed resume out/thesis_cell.h5` continues), .xdmf (ParaView), PNGs.
# T_END (default 400 a/U0, ~3.5 min here: the bed rises as a plug over a growing void, the
# void bursts at t ~ 170, a second bubble rises at t ~ 250-300) sets the duration; extra arguments go to
# `fluidbed run` (e.g. --set physics.u_inf=0.2, or PETSc options like -fb_ksp_monitor).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/setup_env.sh"
NP="${NP:-2}"
T_END="${T_END:-400}"
MPIFLAGS="--oversubscribe"
[ "$(id -u)" = "0" ] && MPIFLAGS="$MPIFLAGS --allow-run-as-root"
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1
cd "$ROOT"
mkdir -p out
exec mpirun $MPIFLAGS -n "$NP" "$ROOT/.venv/bin/fluidbed" run thesis_cell \
  --set "time.t_end=$T_END" --output out/thesis_cell.h5 --overwrite "$@"
