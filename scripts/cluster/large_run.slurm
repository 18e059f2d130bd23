#!/bin/bash
# One large MPI run of fluidbed on many nodes (Slurm): by default a 3D bed of 10^6 mobile spheres
# above a 100 x 100 fixed lattice (the bed3d scene scaled by 10 in every direction: box
# 200 x 200 x 600 a, placement volume fraction 0.18). Copy, edit the #SBATCH lines for your
# machine (nodes, tasks per node, time; account and partition on the sbatch command line or in
# SBATCH_ACCOUNT / SBATCH_PARTITION), then:   sbatch large_run.slurm
# The run is told to stop 600 s before the wall-time limit (SIGUSR1): it writes a checkpoint
# and exits 75, and the job requeues itself; the requeued job resumes from the checkpoint.
# Environment: SCENE, SET (overrides), OUT (trajectory), FLUIDBED_PYTHON, FLUIDBED_SRUN
# (e.g. "srun --mpi=pmix"), EXTRA (PETSc options, e.g. "-fb_ksp_monitor").
#SBATCH --job-name=fluidbed-large
#SBATCH --nodes=16
#SBATCH --ntasks-per-node=64
#SBATCH --cpus-per-task=1
#SBATCH --time=24:00:00
#SBATCH --signal=USR1@600
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=fluidbed-large_%j.out
set -u
SCENE=${SCENE:-bed3d}
SET="box.size=[200.0,200.0,600.0] particles.n_mobile=1000000 particles.region_z=[2.0,598.0] fixed_layer.count=[100,100] particles.init=random time.t_end=100.0"
SET=${FLUIDBED_SET:-$SET}
OUT=${OUT:-$SLURM_SUBMIT_DIR/large.h5}
PYTHON=${FLUIDBED_PYTHON:-python3}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} OPENBLAS_NUM_THREADS=${OPENBLAS_NUM_THREADS:-1}
if [ -f "${OUT%.h5}.ckpt.h5" ]; then
  ACTION=(resume "$OUT")
else
  # shellcheck disable=SC2086  # SET is a list of overrides
  ACTION=(run "$SCENE" --set $SET --output "$OUT")
fi
echo "=== $(date -u +%FT%TZ) job ${SLURM_JOB_ID:-?}: fluidbed ${ACTION[*]} on ${SLURM_NTASKS:-?} ranks"
# shellcheck disable=SC2086
${FLUIDBED_SRUN:-srun} "$PYTHON" -m fluidbed_mpi.cli "${ACTION[@]}" ${EXTRA:-}
rc=$?
echo "=== $(date -u +%FT%TZ) exit status $rc"
if [ $rc -eq 75 ]; then                 # checkpointed before the limit: continue in a new job
  scontrol requeue "$SLURM_JOB_ID" && exit 0
fi
exit $rc
