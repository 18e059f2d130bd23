#!/bin/bash
# A one-node Slurm cluster on this machine, for testing the job scripts of `fluidbed sweep
# --emit slurm` against a real scheduler (tests/test_campaign_slurm.py).
#
#   bash scripts/slurm_local.sh start [STATE_DIR]   # munged + slurmctld + slurmd; prints the
#                                                   # line to export SLURM_CONF
#   bash scripts/slurm_local.sh stop  [STATE_DIR]
#   bash scripts/slurm_local.sh status [STATE_DIR]
#
# Everything (config, munge key and socket, spool, logs, pid files) lives in STATE_DIR
# (default /tmp/fluidbed-slurm); nothing under /etc is changed and no system service is used,
# so it can run beside anything else. Ports 16817/16818 (not Slurm's defaults). One node named
# after this host with all its cores, one partition "debug", no cgroups (proctrack/linuxproc);
# cred_expire=10 and sched_interval=2 so that a requeued job starts ~10 s later, not minutes.
# Needs root (slurmd runs jobs as their submitting user) and Debian's packages:
#   apt-get install --no-install-recommends slurm-wlm munge
set -euo pipefail

ACTION=${1:-start}
STATE=${2:-/tmp/fluidbed-slurm}
CONF=$STATE/slurm.conf
NODE=$(hostname -s)
CPUS=$(getconf _NPROCESSORS_ONLN)   # (not nproc: it honours OMP_NUM_THREADS)

need() {
  for exe in munged slurmctld slurmd sbatch scontrol sinfo; do
    command -v "$exe" > /dev/null || {
      echo "slurm_local.sh: $exe not found; install: apt-get install --no-install-recommends slurm-wlm munge" >&2
      exit 3
    }
  done
  [ "$(id -u)" -eq 0 ] || { echo "slurm_local.sh: must run as root" >&2; exit 3; }
}

stop() {
  for name in slurmd slurmctld munged; do
    if [ -f "$STATE/$name.pid" ]; then
      pid=$(cat "$STATE/$name.pid")
      if kill -0 "$pid" 2> /dev/null; then
        kill "$pid"
        for _ in $(seq 50); do kill -0 "$pid" 2> /dev/null || break; sleep 0.1; done
      fi
      rm -f "$STATE/$name.pid"
    fi
  done
}

start() {
  need
  stop
  mkdir -p "$STATE"/{munge,ctld,spool,log}
  chmod 700 "$STATE/munge"
  if [ ! -f "$STATE/munge/munge.key" ]; then
    dd if=/dev/urandom of="$STATE/munge/munge.key" bs=1024 count=1 status=none
    chmod 400 "$STATE/munge/munge.key"
  fi
  munged --force --key-file="$STATE/munge/munge.key" --socket="$STATE/munge/munge.socket" \
    --pid-file="$STATE/munged.pid" --seed-file="$STATE/munge/munged.seed" \
    --log-file="$STATE/log/munged.log"
  cat > "$CONF" <<EOF
# One-node test cluster written by scripts/slurm_local.sh
ClusterName=fluidbed-local
SlurmctldHost=$NODE
SlurmctldPort=16817
SlurmdPort=16818
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$STATE/munge/munge.socket,cred_expire=10
StateSaveLocation=$STATE/ctld
SlurmdSpoolDir=$STATE/spool
SlurmctldPidFile=$STATE/slurmctld.pid
SlurmdPidFile=$STATE/slurmd.pid
SlurmctldLogFile=$STATE/log/slurmctld.log
SlurmdLogFile=$STATE/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
MpiDefault=pmix
SchedulerType=sched/builtin
SchedulerParameters=sched_interval=2
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
KillWait=30
MinJobAge=300
NodeName=$NODE CPUs=$CPUS State=UNKNOWN
PartitionName=debug Nodes=$NODE Default=YES MaxTime=INFINITE State=UP OverSubscribe=NO
EOF
  export SLURM_CONF=$CONF
  slurmctld -f "$CONF"
  slurmd -f "$CONF" -N "$NODE"
  for _ in $(seq 100); do
    if sinfo -h -o %T 2> /dev/null | grep -Eq '^(idle|mixed|allocated)'; then
      echo "export SLURM_CONF=$CONF"
      return 0
    fi
    sleep 0.2
  done
  echo "slurm_local.sh: the node did not come up; logs in $STATE/log" >&2
  sinfo >&2 || true
  exit 4
}

case "$ACTION" in
  start) start ;;
  stop) stop ;;
  status) SLURM_CONF=$CONF sinfo ;;
  *) echo "usage: $0 start|stop|status [STATE_DIR]" >&2; exit 2 ;;
esac
