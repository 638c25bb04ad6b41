#!/usr/bin/env bash
# Stops the one-node cluster that scripts/ci/slurm_up.sh started: cancels the jobs still in it,
# then stops slurmd, slurmctld and munged by the pids recorded in VOLT_SLURM_DIR (default
# /tmp/volt-slurm). Only those pids are signalled, and only while they still run the program
# recorded (a recycled pid is left alone). Safe to run twice; exits 0 when nothing runs.
set -uo pipefail

dir=${VOLT_SLURM_DIR:-/tmp/volt-slurm}

# running PID NAME: the process exists, is not a zombie and runs NAME.
running() {
  local pid=$1 name=$2 st
  [ -r "/proc/$pid/stat" ] || return 1
  st=$(awk '{print $3}' "/proc/$pid/stat" 2>/dev/null) || return 1
  [ "$st" != Z ] || return 1
  [ "$(cat "/proc/$pid/comm" 2>/dev/null)" = "$name" ]
}

stop() {
  local name=$1 f=$dir/$1.pid pid
  [ -f "$f" ] || return 0
  pid=$(cat "$f")
  if [ -n "$pid" ] && running "$pid" "$name"; then
    kill -TERM "$pid" 2>/dev/null
    for _ in $(seq 1 50); do
      running "$pid" "$name" || break
      sleep 0.2
    done
    if running "$pid" "$name"; then
      echo "slurm_down: $name (pid $pid) ignored SIGTERM for 10 s; sending SIGKILL"
      kill -KILL "$pid" 2>/dev/null
      sleep 0.5
    fi
    echo "slurm_down: stopped $name (pid $pid)"
  fi
  rm -f "$f"
}

# Cancel what is left in the queue, so that no job's processes outlive slurmd.
if [ -f "$dir/slurm.conf" ] && [ -f "$dir/slurmctld.pid" ] &&
  running "$(cat "$dir/slurmctld.pid")" slurmctld; then
  export SLURM_CONF=$dir/slurm.conf
  if [ -n "$(timeout 10 squeue -h -o %i 2>/dev/null)" ]; then
    echo "slurm_down: cancelling the jobs left in the queue"
    timeout 10 scancel --user="$(id -un)" 2>/dev/null
    for _ in $(seq 1 40); do
      [ -z "$(timeout 10 squeue -h -o %i 2>/dev/null)" ] && break
      sleep 0.5
    done
  fi
fi

stop slurmd
stop slurmctld
stop munged
exit 0
