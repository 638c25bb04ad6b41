#!/usr/bin/env bash
# Starts a one-node Slurm cluster on this machine (munged, slurmctld, slurmd on localhost) for
# the test of the cluster scripts. Needs root and Debian's `slurm-wlm` and `munge` packages.
#
#   export VOLT_SLURM_DIR=/tmp/volt-slurm      # state folder (this is the default)
#   scripts/ci/slurm_up.sh
#   . "$VOLT_SLURM_DIR/env"                    # exports SLURM_CONF for sbatch, squeue, scontrol
#   scripts/ci/slurm_test.sh
#   scripts/ci/slurm_down.sh                   # stops the daemons by the pids recorded here
#
# The configuration is scripts/slurm/ci/slurm.conf, with its @NAME@ placeholders filled in.
# Nothing outside VOLT_SLURM_DIR is written: the munge key, socket and logs are private to it,
# so a system munged or Slurm, if any, is left alone (but their TCP ports must be free).
#
# Knobs (environment):
#   VOLT_SLURM_DIR        state folder                       (default /tmp/volt-slurm)
#   VOLT_SLURM_CPUS       CPUs the node offers               (default max(nproc, 4))
#   VOLT_SLURM_MEMORY_MB  RealMemory of the node in MB       (default 2048)
#   VOLT_SLURM_CTLD_PORT  slurmctld port                     (default 6817)
#   VOLT_SLURM_SLURMD_PORT slurmd port                       (default 6818)
#   VOLT_SLURM_WAIT       seconds each daemon may take to come up (default 60)
#
# Every wait is bounded; when a daemon does not come up this prints why and its log, stops what
# it started and exits 1.
set -euo pipefail

here=$(cd "$(dirname "$0")" && pwd)
repo=$(cd "$here/../.." && pwd)
dir=${VOLT_SLURM_DIR:-/tmp/volt-slurm}
wait_s=${VOLT_SLURM_WAIT:-60}
ctld_port=${VOLT_SLURM_CTLD_PORT:-6817}
slurmd_port=${VOLT_SLURM_SLURMD_PORT:-6818}
memory_mb=${VOLT_SLURM_MEMORY_MB:-2048}
cpus=${VOLT_SLURM_CPUS:-$(nproc)}
if [ -z "${VOLT_SLURM_CPUS:-}" ] && [ "$cpus" -lt 4 ]; then cpus=4; fi
host=$(hostname -s)

say() { echo "slurm_up: $*"; }

show_logs() {
  local f
  for f in "$dir"/munged.log "$dir"/munged.out "$dir"/slurmctld.log "$dir"/slurmctld.out \
    "$dir"/slurmd.log "$dir"/slurmd.out; do
    if [ -s "$f" ]; then
      echo "----- $f (last 40 lines)"
      tail -n 40 "$f"
    fi
  done >&2
}

die() {
  echo "slurm_up: FAILED: $*" >&2
  if [ -n "${SLURM_CONF:-}" ]; then
    echo "----- scontrol show node" >&2
    timeout 10 scontrol show node >&2 2>&1 || true
  fi
  show_logs
  VOLT_SLURM_DIR=$dir "$here/slurm_down.sh" >&2 || true
  exit 1
}

# wait_for NAME PIDFILE SECONDS COMMAND...: polls COMMAND (each try capped at 10 s) until it
# succeeds; fails at once when the daemon exits, or after SECONDS.
wait_for() {
  local name=$1 pidfile=$2 secs=$3
  shift 3
  local start=$SECONDS
  while true; do
    if ! kill -0 "$(cat "$pidfile")" 2>/dev/null; then
      die "$name exited while starting"
    fi
    if timeout 10 "$@" >/dev/null 2>&1; then
      say "$name is up ($((SECONDS - start)) s)"
      return 0
    fi
    if [ $((SECONDS - start)) -ge "$secs" ]; then
      die "$name did not come up within $secs s (waited for: $*)"
    fi
    sleep 0.5
  done
}

port_in_use() { (exec 3<>"/dev/tcp/127.0.0.1/$1") 2>/dev/null; }

# start NAME COMMAND...: runs COMMAND (a daemon in the foreground) in the background, detached
# from our stdin/stdout, and records its pid in $dir/NAME.pid.
start() {
  local name=$1
  shift
  nohup "$@" </dev/null >>"$dir/$name.out" 2>&1 &
  echo $! >"$dir/$name.pid"
  say "started $name (pid $!)"
}

[ "$(id -u)" = 0 ] || die "must run as root (the daemons and the test jobs run as root)"
for b in munged munge unmunge slurmctld slurmd scontrol sinfo sbatch squeue scancel srun; do
  command -v "$b" >/dev/null || die "$b not found: apt-get install -y slurm-wlm munge"
done

# A previous cluster of ours in this folder: stop it first (by its recorded pids).
if compgen -G "$dir/*.pid" >/dev/null; then
  say "stopping the previous cluster in $dir"
  VOLT_SLURM_DIR=$dir "$here/slurm_down.sh"
fi
for p in "$ctld_port" "$slurmd_port"; do
  port_in_use "$p" && die "TCP port $p is in use (another slurmctld/slurmd?); set VOLT_SLURM_CTLD_PORT / VOLT_SLURM_SLURMD_PORT"
done

rm -rf "$dir/ctld" "$dir/slurmd" "$dir/munge" "$dir"/*.log "$dir"/*.out
mkdir -p "$dir/ctld" "$dir/slurmd" "$dir/munge"
chmod 0755 "$dir"
chmod 0711 "$dir/munge"

# --- munge: a fresh key, private socket ---------------------------------------------------
key=$dir/munge/munge.key
sock=$dir/munge/munge.socket.2
if ! mungekey --create --keyfile="$key" >/dev/null 2>&1; then
  dd if=/dev/urandom of="$key" bs=1024 count=1 status=none
fi
chown root:root "$key"
chmod 0400 "$key"
start munged munged --foreground --force --key-file="$key" --socket="$sock" \
  --pid-file="$dir/munge/munged.pid" --log-file="$dir/munged.log" \
  --seed-file="$dir/munge/munged.seed"
wait_for munged "$dir/munged.pid" "$wait_s" bash -c "munge -n -S '$sock' | unmunge -S '$sock'"

# --- slurm.conf from the repository's template ----------------------------------------------
conf=$dir/slurm.conf
sed -e "s|@HOST@|$host|g" -e "s|@CPUS@|$cpus|g" -e "s|@MEMORY@|$memory_mb|g" \
  -e "s|@STATE@|$dir|g" -e "s|@MUNGE_SOCKET@|$sock|g" \
  -e "s|@CTLD_PORT@|$ctld_port|g" -e "s|@SLURMD_PORT@|$slurmd_port|g" \
  "$repo/scripts/slurm/ci/slurm.conf" >"$conf"
if grep -v '^#' "$conf" | grep '@[A-Z_]*@' >/dev/null; then
  die "unfilled placeholders in $conf: $(grep -v '^#' "$conf" | grep -o '@[A-Z_]*@' | sort -u | tr '\n' ' ')"
fi
export SLURM_CONF=$conf
cat >"$dir/env" <<EOF
export SLURM_CONF=$conf
export VOLT_SLURM_DIR=$dir
EOF

# --- slurmctld, then slurmd -----------------------------------------------------------------
start slurmctld slurmctld -D -f "$conf"
wait_for slurmctld "$dir/slurmctld.pid" "$wait_s" bash -c "scontrol ping | grep -q UP"

start slurmd slurmd -D -f "$conf" -N "$host"
wait_for slurmd "$dir/slurmd.pid" "$wait_s" \
  bash -c "sinfo -h -N -n '$host' -o %T | grep -qxE 'idle|mixed|allocated'"
say "node $host is idle ($cpus CPUs, ${memory_mb} MB)"

# --- one job end to end: credentials, slurmstepd, I/O forwarding ------------------------------
out=$(timeout 60 srun --quiet -N1 -n1 -t 1 --mem=16M echo volt-slurm-ok 2>&1) || true
[ "$out" = volt-slurm-ok ] || die "the cluster is up but a test job failed (srun said: $out)"
say "a test job ran; source $dir/env to use the cluster"
