#!/bin/bash
# The scaling study of docs/scaling.md on a cluster (Slurm): bench/bench_scaling.py inside one
# allocation, each (case, rank count) its own `srun -n R` step, strong scaling over RANKS and weak
# scaling through the wideK / 3dN families.  Copy, edit the #SBATCH lines for your machine (nodes,
# tasks per node, time; account and partition on the sbatch command line or in SBATCH_ACCOUNT /
# SBATCH_PARTITION), then:   sbatch scaling_study.slurm
# Prints the Markdown tables into the job's output and writes every record to scaling_<jobid>.json
# (re-print later: python bench/bench_scaling.py --json-in scaling_<jobid>.json --alpha A --beta B).
# Environment: FLUIDBED_ROOT (the source tree, default the submit directory), FLUIDBED_PYTHON,
# FLUIDBED_SRUN (e.g. "srun --mpi=pmix"), RANKS (default 1 2 4 ... up to SLURM_NTASKS), CASES,
# STEPS (timed dynamics steps per case), ALPHA / BETA (the model's network latency s, bandwidth B/s),
# EXTRA (PETSc options, e.g. "-fb_ksp_monitor").
#SBATCH --job-name=fluidbed-scaling
#SBATCH --nodes=16
#SBATCH --ntasks-per-node=64
#SBATCH --cpus-per-task=1
#SBATCH --time=06:00:00
#SBATCH --exclusive
#SBATCH --output=fluidbed-scaling_%j.out
set -u
ROOT=${FLUIDBED_ROOT:-$SLURM_SUBMIT_DIR}
PYTHON=${FLUIDBED_PYTHON:-python3}
NT=${SLURM_NTASKS:-1}
if [ -z "${RANKS:-}" ]; then
  RANKS=""; r=1
  while [ "$r" -le "$NT" ]; do RANKS="$RANKS $r"; r=$((r * 2)); done
fi
# strong scaling: fixed N on every rank count; weak: wideK on K ranks against thesis_cell on 1,
# 3dN on R ranks against 3d(N/R) on 1 (the tables pair them up themselves)
CASES=${CASES:-"thesis_cell thesis_wide wide2 wide4 wide8 3d1000 3d10000 3d100000 3d1000000"}
STEPS=${STEPS:-5}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} OPENBLAS_NUM_THREADS=${OPENBLAS_NUM_THREADS:-1}
# one FFTW wisdom file per job: every rank plans from the same measurements (farfield/fft.py)
export FLUIDBED_FFTW_WISDOM=${FLUIDBED_FFTW_WISDOM:-$SLURM_SUBMIT_DIR/fftw_wisdom_scaling.txt}
cd "$ROOT" || exit 2
echo "=== $(date -u +%FT%TZ) job ${SLURM_JOB_ID:-?}: $NT tasks on ${SLURM_JOB_NUM_NODES:-?} nodes; ranks $RANKS"
# shellcheck disable=SC2086  # RANKS, CASES and EXTRA are lists
"$PYTHON" bench/bench_scaling.py --mpirun "${FLUIDBED_SRUN:-srun} --exclusive" --ranks $RANKS \
  --cases $CASES --steps "$STEPS" --predict-ranks 64 128 256 512 1024 \
  ${ALPHA:+--alpha $ALPHA} ${BETA:+--beta $BETA} \
  --json-out "$SLURM_SUBMIT_DIR/scaling_${SLURM_JOB_ID:-0}.json" ${EXTRA:-}
rc=$?
echo "=== $(date -u +%FT%TZ) exit status $rc"
exit $rc
