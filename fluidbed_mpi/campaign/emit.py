"""Cluster job scripts of a campaign: ``fluidbed sweep CAMPAIGN --out DIR --emit slurm|pbs``.

Writes, for the point folders that :func:`fluidbed_mpi.campaign.directory.prepare_directory` made::

    DIR/slurm/array.sbatch    one array task per point (index = the point's place in
                              DIR/campaign.toml's [[resolved.points]])
    DIR/slurm/collect.sbatch  the aggregation job: fluidbed sweep --collect --out DIR
    DIR/slurm/submit.sh       submits the array, then the aggregation job after it (afterany)
    DIR/slurm/logs/           scheduler output

(``pbs/`` with ``array.pbs``, ``collect.pbs``, ``submit.sh`` for PBS Pro / OpenPBS.)

Each array task does what a local sweep does for one point: skip it if its last attempt ended
with exit status 0 (done), else ``fluidbed resume run.h5`` when it has a checkpoint, else
``fluidbed run scene.toml``, on R ranks (``srun``; ``mpirun -n R`` under PBS), recording the
attempt in the point's ``attempts.jsonl`` and ``log.txt`` exactly as the local sweep does, so
``--collect`` (and a later local ``fluidbed sweep``) read the same state.

Stopping before the wall-time limit: under Slurm ``--signal=USR1@300`` has SIGUSR1 sent to the
run 300 s before the limit; under PBS the run is wrapped in ``timeout -s USR1`` set 300 s short
of the wall time. The run checkpoints and exits 75; a Slurm task then requeues itself
(``scontrol requeue``, with ``--requeue``), a PBS task ends and re-submitting ``submit.sh``
resumes it (finished points end at once). No account, partition or queue is written into the
scripts: give them to sbatch/qsub (``SBATCH_ACCOUNT``, ``SBATCH_PARTITION``, ``qsub -q``).
``FLUIDBED_PYTHON`` overrides the interpreter (default: the one that emitted the scripts),
``FLUIDBED_SRUN`` / ``FLUIDBED_MPIRUN`` the launcher (e.g. ``"srun --mpi=pmix"``).
"""

from __future__ import annotations

import re
import shlex
import stat
import sys
from pathlib import Path

from .spec import (ATTEMPTS_FILE, CHECKPOINT_FILE, LOG_FILE, POINTS_DIR, SCENE_FILE,
                       TRAJECTORY_FILE, Campaign)
from ..errors import EXIT_INTERRUPTED, InputError

__all__ = ["emit", "check_walltime", "walltime_seconds", "SIGNAL_LEAD_S"]

#: Seconds before the wall-time limit at which a run is told to checkpoint and stop.
SIGNAL_LEAD_S = 300


def walltime_seconds(text: str) -> int:
    """``[D-]HH:MM:SS`` (or ``MM:SS``) in seconds."""
    m = re.fullmatch(r"(?:(\d+)-)?(?:(\d+):)?(\d+):(\d+)", text.strip())
    if not m:
        raise InputError(f"--walltime {text!r}: expected HH:MM:SS (or D-HH:MM:SS)")
    d, h, mi, s = (int(x) if x else 0 for x in m.groups())
    if mi >= 60 or s >= 60:
        raise InputError(f"--walltime {text!r}: minutes and seconds must be < 60")
    return ((d * 24 + h) * 60 + mi) * 60 + s


def check_walltime(text: str) -> None:
    """InputError unless the wall time leaves room for the checkpoint lead (> 2 x 300 s)."""
    if walltime_seconds(text) <= 2 * SIGNAL_LEAD_S:
        raise InputError(f"--walltime {text!r}: must be longer than {2 * SIGNAL_LEAD_S} s (each "
                         f"run is told to checkpoint {SIGNAL_LEAD_S} s before the limit)")


def _hms(seconds: int) -> str:
    return f"{seconds // 3600:02d}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"


def _task_body(out: Path, campaign: Campaign, launch: str, requeue: str) -> str:
    """The scheduler-independent part of an array task: pick the point, skip / resume / run,
    record the attempt. ``launch``: the command prefix of the run; ``requeue``: what to do on
    exit status 75."""
    ids = "\n".join(f"  {shlex.quote(p.id)}" for p in campaign.points)
    return f"""set -u
DIR={shlex.quote(str(out))}
PYTHON="${{FLUIDBED_PYTHON:-{sys.executable}}}"
POINTS=(
{ids}
)
if [ "$INDEX" -lt 0 ] || [ "$INDEX" -ge ${{#POINTS[@]}} ]; then
  echo "array index $INDEX outside 0..$(( ${{#POINTS[@]}} - 1 ))" >&2; exit 2
fi
ID=${{POINTS[$INDEX]}}
cd "$DIR/{POINTS_DIR}/$ID" || exit 2
now() {{ date -u +%Y-%m-%dT%H:%M:%S+00:00; }}
# Done already (the last attempt ended with exit status 0): nothing to do.
if [ -f {ATTEMPTS_FILE} ] && tail -n 1 {ATTEMPTS_FILE} | grep -q '"event": "end"' \\
   && tail -n 1 {ATTEMPTS_FILE} | grep -Eq '"exit_status": 0[,}}]'; then
  echo "point $ID: done already"; exit 0
fi
if [ -f {CHECKPOINT_FILE} ] && [ -f {TRAJECTORY_FILE} ]; then
  ACTION=(resume {TRAJECTORY_FILE})
else
  ACTION=(run {SCENE_FILE} --output {TRAJECTORY_FILE} --overwrite)
fi
printf '\\n=== attempt: %s at %s on %s (job %s)\\n' "${{ACTION[*]}}" "$(now)" "$(hostname)" \\
  "$JOB" >> {LOG_FILE}
printf '{{"action": "%s", "at": "%s", "event": "start", "host": "%s", "job": "%s", "pid": %d}}\\n' \\
  "${{ACTION[0]}}" "$(now)" "$(hostname)" "$JOB" $$ >> {ATTEMPTS_FILE}
SECONDS=0
{launch} "$PYTHON" -m fluidbed_mpi.cli "${{ACTION[@]}}" >> {LOG_FILE} 2>&1
rc=$?
printf '{{"at": "%s", "event": "end", "exit_status": %d, "wall_time_s": %d}}\\n' \\
  "$(now)" $rc $SECONDS >> {ATTEMPTS_FILE}
echo "point $ID: ${{ACTION[0]}} exited $rc after $SECONDS s"
if [ $rc -eq {EXIT_INTERRUPTED} ]; then
{requeue}
fi
exit $rc
"""


def _write(path: Path, text: str, executable: bool = False) -> None:
    path.write_text(text, encoding="utf-8")
    if executable:
        path.chmod(path.stat().st_mode | stat.S_IXUSR | stat.S_IXGRP | stat.S_IXOTH)


def _python_line(out: Path) -> str:
    return f'"${{FLUIDBED_PYTHON:-{sys.executable}}}" -m fluidbed_mpi.cli sweep --collect ' \
           f"--out {shlex.quote(str(out))}"


def emit_slurm(campaign: Campaign, out: Path, ranks: int, walltime: str) -> Path:
    folder = out / "slurm"
    (folder / "logs").mkdir(parents=True, exist_ok=True)
    n = len(campaign.points)
    logs = shlex.quote(str(folder / "logs"))
    array = f"""#!/bin/bash
# Job array of campaign {campaign.name!r}: {n} point(s), one array task each, written by
# `fluidbed sweep --emit slurm`. A task skips a done point, resumes a point that has a
# checkpoint, or runs it, on {ranks} rank(s) through srun. SIGUSR1 {SIGNAL_LEAD_S} s before the wall
# time makes the run checkpoint and exit {EXIT_INTERRUPTED}; the task then requeues itself.
# Account/partition: sbatch -A ... -p ... or SBATCH_ACCOUNT / SBATCH_PARTITION.
#SBATCH --job-name={campaign.name}
#SBATCH --array=0-{n - 1}
#SBATCH --ntasks={ranks}
#SBATCH --cpus-per-task=1
#SBATCH --time={walltime}
#SBATCH --signal=USR1@{SIGNAL_LEAD_S}
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output={folder / "logs"}/%A_%a.out
INDEX=${{SLURM_ARRAY_TASK_ID:?not run as a Slurm array task}}
JOB="${{SLURM_ARRAY_JOB_ID:-}}_${{SLURM_ARRAY_TASK_ID}}"
export OMP_NUM_THREADS=${{OMP_NUM_THREADS:-1}} OPENBLAS_NUM_THREADS=${{OPENBLAS_NUM_THREADS:-1}}
""" + _task_body(out, campaign, "${FLUIDBED_SRUN:-srun}",
                 '  scontrol requeue "$JOB" && exit 0')
    collect = f"""#!/bin/bash
# Aggregation of campaign {campaign.name!r}: rebuilds {out}/summary.csv from the point folders.
#SBATCH --job-name={campaign.name}-collect
#SBATCH --ntasks=1
#SBATCH --time=01:00:00
#SBATCH --output={folder / "logs"}/collect_%j.out
{_python_line(out)}
"""
    submit = f"""#!/bin/bash
# Submit campaign {campaign.name!r}: the array ({n} task(s)), then the aggregation after it.
# Re-running this after an interruption resumes: done points end at once.
set -euo pipefail
HERE={shlex.quote(str(folder))}
jid=$(sbatch --parsable "$@" "$HERE/array.sbatch")
jid=${{jid%%;*}}
cid=$(sbatch --parsable "$@" --dependency=afterany:$jid "$HERE/collect.sbatch")
echo "submitted array job $jid ({n} task(s)) and aggregation job ${{cid%%;*}}; logs in {logs}"
"""
    _write(folder / "array.sbatch", array)
    _write(folder / "collect.sbatch", collect)
    _write(folder / "submit.sh", submit, executable=True)
    return folder / "submit.sh"


def emit_pbs(campaign: Campaign, out: Path, ranks: int, walltime: str) -> Path:
    folder = out / "pbs"
    (folder / "logs").mkdir(parents=True, exist_ok=True)
    n = len(campaign.points)
    limit = walltime_seconds(walltime)
    # PBS Pro refuses an array of one subjob: a single point is a plain job (index 0).
    array_line = f"#PBS -J 0-{n - 1}\n" if n > 1 else ""
    array = f"""#!/bin/bash
# Job array of campaign {campaign.name!r}: {n} point(s), one subjob each, written by
# `fluidbed sweep --emit pbs` (PBS Pro / OpenPBS; Torque: PBS_ARRAYID is read too). A subjob
# skips a done point, resumes a point that has a checkpoint, or runs it, on {ranks} rank(s)
# through mpirun. The run gets SIGUSR1 {SIGNAL_LEAD_S} s before the wall time (timeout), checkpoints
# and exits {EXIT_INTERRUPTED}; re-submitting submit.sh resumes it. Queue/account: qsub -q ... -A ...
#PBS -N {campaign.name}
{array_line}#PBS -l select=1:ncpus={ranks}:mpiprocs={ranks}
#PBS -l walltime={_hms(limit)}
#PBS -j oe
#PBS -o {folder / "logs"}/
#PBS -r y
INDEX=${{PBS_ARRAY_INDEX:-${{PBS_ARRAYID:-0}}}}
JOB="${{PBS_JOBID:-}}"
export OMP_NUM_THREADS=${{OMP_NUM_THREADS:-1}} OPENBLAS_NUM_THREADS=${{OPENBLAS_NUM_THREADS:-1}}
""" + _task_body(out, campaign,
                 f"timeout --preserve-status -s USR1 -k {SIGNAL_LEAD_S // 2} "
                 f"{limit - SIGNAL_LEAD_S} ${{FLUIDBED_MPIRUN:-mpirun}} -n {ranks}",
                 "  echo \"interrupted: re-submit to resume\"")
    collect = f"""#!/bin/bash
# Aggregation of campaign {campaign.name!r}: rebuilds {out}/summary.csv from the point folders.
#PBS -N {campaign.name}-collect
#PBS -l select=1:ncpus=1
#PBS -l walltime=01:00:00
#PBS -j oe
#PBS -o {folder / "logs"}/
{_python_line(out)}
"""
    dep = "afterany:$jid"
    submit = f"""#!/bin/bash
# Submit campaign {campaign.name!r}: the array ({n} subjob(s)), then the aggregation after it.
# Re-running this after an interruption resumes: done points end at once.
set -euo pipefail
HERE={shlex.quote(str(folder))}
jid=$(qsub "$@" "$HERE/array.pbs")
cid=$(qsub "$@" -W depend={dep} "$HERE/collect.pbs")
echo "submitted array job $jid ({n} subjob(s)) and aggregation job $cid; logs in {folder / 'logs'}"
"""
    _write(folder / "array.pbs", array)
    _write(folder / "collect.pbs", collect)
    _write(folder / "submit.sh", submit, executable=True)
    return folder / "submit.sh"


def emit(campaign: Campaign, out: Path, kind: str, *, ranks: int = 1,
         walltime: str = "24:00:00") -> Path:
    """Write the job scripts of ``kind`` ("slurm" or "pbs") under DIR; returns submit.sh."""
    check_walltime(walltime)
    if ranks < 1:
        raise InputError(f"--ranks {ranks}: must be >= 1 (MPI ranks per run)")
    if kind == "slurm":
        return emit_slurm(campaign, out, ranks, walltime)
    if kind == "pbs":
        return emit_pbs(campaign, out, ranks, walltime)
    raise InputError(f"--emit {kind!r}: must be slurm or pbs")
