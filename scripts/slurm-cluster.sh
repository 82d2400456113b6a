#!/usr/bin/env bash
# A throw-away single-node Slurm cluster (Slurm 22.05 on Debian/Ubuntu) for testing demcal's Slurm
# backend on one machine.
#
#   scripts/slurm-cluster.sh start  DIR   install the packages if missing (root), write DIR/slurm.conf,
#                                         start munged, slurmctld and slurmd, wait until the node is idle
#   scripts/slurm-cluster.sh stop   DIR   cancel every job, shut the daemons down (by their pids)
#   scripts/slurm-cluster.sh status DIR   say what runs (exit 0 when the cluster is up, 3 when not)
#
# Everything lives under DIR: slurm.conf, state/, spool/, log/, the pid files of the three daemons and
# a private munged socket (munge/), so the cluster touches no system-wide Slurm or munge setup.
# Clients find the cluster through SLURM_CONF; `start` and `status` print the line to export.
# The controller listens on port $SLURM_CLUSTER_PORT (default 6817), slurmd on the next port.
set -euo pipefail

PACKAGES=(slurmctld slurmd slurm-client munge)
START_TIMEOUT=${SLURM_CLUSTER_TIMEOUT:-30}   # seconds to wait for an idle node
PORT=${SLURM_CLUSTER_PORT:-6817}

# Exit codes: 1 the cluster did not start or stop, 2 usage, 3 (status) not running,
# 4 not root, 5 Slurm is missing and cannot be installed.
die() { echo "slurm-cluster: $*" >&2; exit "${EXIT:-1}"; }

usage() { echo "usage: $0 start|stop|status DIR" >&2; exit 2; }

[ $# -eq 2 ] || usage
ACTION=$1
case $ACTION in start|stop|status) ;; *) usage ;; esac
if [ "$ACTION" = start ]; then
  mkdir -p "$2" 2>/dev/null || die "cannot create $2"
elif [ ! -d "$2" ]; then
  echo "slurm-cluster: no cluster in $2 (no such folder)" >&2
  [ "$ACTION" = stop ] && exit 0
  exit 3
fi
DIR=$(cd "$2" && pwd)
CONF=$DIR/slurm.conf
MUNGE_DIR=$DIR/munge
SOCKET=$MUNGE_DIR/munge.socket
export SLURM_CONF=$CONF

# pid of daemon NAME from pid file FILE if that process is alive and is NAME; else nothing.
live_pid() {
  local file=$1 name=$2 pid
  [ -s "$file" ] || return 0
  pid=$(tr -dc 0-9 <"$file")
  [ -n "$pid" ] && [ -r "/proc/$pid/comm" ] && [ "$(cat "/proc/$pid/comm")" = "$name" ] && echo "$pid"
  return 0
}

ctld_pid() { live_pid "$DIR/slurmctld.pid" slurmctld; }
slurmd_pid() { live_pid "$DIR/slurmd.pid" slurmd; }
munged_pid() { live_pid "$MUNGE_DIR/munged.pid" munged; }

now() { date +%s.%N; }
elapsed() { awk -v a="$1" -v b="$(now)" 'BEGIN { printf "%.2f", b - a }'; }

# Wait up to $2 seconds for every pid in $1 (space-separated) to exit; kill -9 what is left.
wait_gone() {
  local pids=$1 limit=$2 pid left i
  for ((i = 0; i < limit * 10; i++)); do
    left=""
    for pid in $pids; do [ -d "/proc/$pid" ] && left="$left $pid"; done
    [ -z "$left" ] && return 0
    sleep 0.1
  done
  echo "slurm-cluster: pids$left did not stop within $limit s; killing them" >&2
  for pid in $left; do kill -9 "$pid" 2>/dev/null || true; done
}

need_root() {
  [ "$(id -u)" = 0 ] || EXIT=4 die "must run as root to $1 a cluster (the daemons run as root and munged as user munge)"
}

install_packages() {
  local missing=()
  command -v slurmctld >/dev/null || missing+=(slurmctld)
  command -v slurmd >/dev/null || missing+=(slurmd)
  command -v sbatch >/dev/null || missing+=(slurm-client)
  command -v munged >/dev/null || missing+=(munge)
  [ ${#missing[@]} -eq 0 ] && return 0
  command -v apt-get >/dev/null || EXIT=5 die "Slurm is not installed (${missing[*]}) and there is no apt-get to install it"
  echo "slurm-cluster: installing ${PACKAGES[*]} (missing: ${missing[*]})" >&2
  local log
  log=$(mktemp)
  if ! { apt-get update -qq && DEBIAN_FRONTEND=noninteractive \
           apt-get install -y -qq --no-install-recommends "${PACKAGES[@]}"; } >"$log" 2>&1; then
    tail -n 20 "$log" >&2
    rm -f "$log"
    EXIT=5 die "installing ${PACKAGES[*]} failed (output above)"
  fi
  rm -f "$log"
  # Post-install scripts try to start the services; without an init system they are refused, which
  # is harmless: this script starts the daemons itself.
  command -v slurmctld >/dev/null && command -v munged >/dev/null || EXIT=5 die "packages installed but the daemons are missing"
}

port_in_use() { (exec 3<>"/dev/tcp/127.0.0.1/$1") 2>/dev/null; }

write_conf() {
  local cpus mem_mb
  cpus=$(nproc)
  # slurmd drains a node that claims more memory than it has: declare 90% of it.
  mem_mb=$(awk '/^MemTotal:/ { printf "%d", $2 / 1024 * 0.9 }' /proc/meminfo)
  cat >"$CONF" <<EOF
# Single-node test cluster written by scripts/slurm-cluster.sh; everything lives under $DIR.
ClusterName=demcaltest
SlurmctldHost=localhost
SlurmctldPort=$PORT
SlurmdPort=$((PORT + 1))
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$SOCKET
StateSaveLocation=$DIR/state
SlurmdSpoolDir=$DIR/spool
SlurmctldPidFile=$DIR/slurmctld.pid
SlurmdPidFile=$DIR/slurmd.pid
SlurmctldLogFile=$DIR/log/slurmctld.log
SlurmdLogFile=$DIR/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/filetxt
JobCompLoc=$DIR/log/jobcomp.txt
MpiDefault=none
SchedulerType=sched/backfill
SchedulerParameters=batch_sched_delay=0
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
MinJobAge=3600
ReturnToService=2
NodeName=localhost NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem_mb State=UNKNOWN
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP
EOF
}

print_export() { echo "export SLURM_CONF=$CONF"; }

start_munged() {
  mkdir -p "$MUNGE_DIR"
  chown munge:munge "$MUNGE_DIR"
  chmod 0755 "$MUNGE_DIR"
  runuser -u munge -- test -x "$MUNGE_DIR" ||
    die "user munge cannot reach $MUNGE_DIR: every folder above DIR must be searchable by others (chmod o+x)"
  [ -r /etc/munge/munge.key ] || runuser -u munge -- mungekey -c >/dev/null ||
    die "no /etc/munge/munge.key and mungekey -c failed"
  rm -f "$SOCKET" "$SOCKET.lock" "$MUNGE_DIR/munged.pid"
  runuser -u munge -- /usr/sbin/munged --socket="$SOCKET" --pid-file="$MUNGE_DIR/munged.pid" \
    --log-file="$MUNGE_DIR/munged.log" --seed-file="$MUNGE_DIR/munged.seed" ||
    die "munged did not start (see $MUNGE_DIR/munged.log)"
  munge -S "$SOCKET" -n | unmunge -S "$SOCKET" >/dev/null || die "munged does not answer on $SOCKET"
}

stop_daemons() {
  local ctld slurmd munged
  ctld=$(ctld_pid)
  slurmd=$(slurmd_pid)
  if [ -n "$ctld" ]; then
    # Jobs outlive slurmd by design; cancel them so that no task keeps running after the cluster.
    local jobs
    jobs=$(squeue -h -o %A 2>/dev/null | sort -u | tr '\n' ' ')
    if [ -n "${jobs// /}" ]; then
      # shellcheck disable=SC2086
      scancel $jobs 2>/dev/null || true
      for ((i = 0; i < 150; i++)); do
        [ -z "$(squeue -h -t PD,R,CG,S,CF -o %A 2>/dev/null)" ] && break
        sleep 0.1
      done
    fi
    scontrol shutdown >/dev/null 2>&1 || kill "$ctld" 2>/dev/null || true
  elif [ -n "$slurmd" ]; then
    kill "$slurmd" 2>/dev/null || true
  fi
  wait_gone "$ctld $slurmd" 15
  # slurmd leaves without the controller only through a signal.
  slurmd=$(slurmd_pid)
  [ -n "$slurmd" ] && { kill "$slurmd" 2>/dev/null || true; wait_gone "$slurmd" 10; }
  munged=$(munged_pid)
  if [ -n "$munged" ]; then
    kill "$munged" 2>/dev/null || true
    wait_gone "$munged" 10
  fi
}

cmd_start() {
  need_root start
  install_packages
  if [ -n "$(ctld_pid)" ] && [ -n "$(slurmd_pid)" ] && [ -n "$(munged_pid)" ]; then
    echo "slurm-cluster: already running in $DIR (slurmctld $(ctld_pid), slurmd $(slurmd_pid), munged $(munged_pid))" >&2
    print_export
    return 0
  fi
  # A half-started cluster (one daemon died): stop the rest and start afresh.
  stop_daemons
  local p
  for p in "$PORT" "$((PORT + 1))"; do
    port_in_use "$p" && die "port $p is in use (another Slurm?); choose others with SLURM_CLUSTER_PORT=N (uses N and N+1)"
  done
  local t0
  t0=$(now)
  chmod 0755 "$DIR"
  # Leftover state of another cluster makes slurmctld exit ("CLUSTER NAME MISMATCH"): start clean.
  rm -rf "$DIR/state" "$DIR/spool"
  mkdir -p "$DIR/state" "$DIR/spool" "$DIR/log"
  write_conf
  start_munged
  slurmctld || { stop_daemons; die "slurmctld did not start (see $DIR/log/slurmctld.log)"; }
  slurmd -N localhost || { stop_daemons; die "slurmd did not start (see $DIR/log/slurmd.log)"; }
  local state="" i
  for ((i = 0; i < START_TIMEOUT * 10; i++)); do
    state=$(sinfo -h -o %t 2>/dev/null || true)
    [ "$state" = idle ] && break
    sleep 0.1
  done
  if [ "$state" != idle ]; then
    tail -n 5 "$DIR/log/slurmctld.log" "$DIR/log/slurmd.log" >&2 || true
    stop_daemons
    die "the node was not idle within $START_TIMEOUT s (state: ${state:-none}); logs above"
  fi
  echo "slurm-cluster: started in $(elapsed "$t0") s in $DIR (slurmctld $(ctld_pid), slurmd $(slurmd_pid), munged $(munged_pid)), $(nproc) CPUs" >&2
  print_export
}

cmd_stop() {
  need_root stop
  if [ -z "$(ctld_pid)$(slurmd_pid)$(munged_pid)" ]; then
    echo "slurm-cluster: not running in $DIR" >&2
    return 0
  fi
  stop_daemons
  echo "slurm-cluster: stopped ($DIR)" >&2
}

cmd_status() {
  local ctld slurmd munged
  ctld=$(ctld_pid)
  slurmd=$(slurmd_pid)
  munged=$(munged_pid)
  echo "slurmctld: ${ctld:-not running}; slurmd: ${slurmd:-not running}; munged: ${munged:-not running}"
  if [ -n "$ctld" ] && [ -n "$slurmd" ] && [ -n "$munged" ]; then
    sinfo -h -o 'node %N: %t, %c CPUs, partition %P' 2>/dev/null || echo "sinfo does not answer"
    print_export
    return 0
  fi
  return 3
}

"cmd_$ACTION"
