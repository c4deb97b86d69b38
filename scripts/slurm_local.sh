#!/usr/bin/env bash
# A real single-node Slurm cluster on localhost, for CI and for trying `clothcap slurm` on a
# laptop (Debian/Ubuntu, root: Slurm and munge from apt).
#
#   scripts/slurm_local.sh install     apt-get install slurmctld slurmd slurm-client munge
#   scripts/slurm_local.sh start       configure under $SLURM_BASE and start munged, slurmctld,
#                                      slurmd; waits until the node is idle
#   scripts/slurm_local.sh stop        stop the daemons it started (by the PIDs it recorded)
#   scripts/slurm_local.sh env         print `export SLURM_CONF=...` for the clients
#
# SLURM_BASE (default ${TMPDIR:-/tmp}/clothcap_slurm) holds config, state, logs and sockets.
# SLURM_CPUS advertises that many CPUs (default 4, so that a few array tasks run at once on a
# 2-core machine). No accounting daemon: sbatch, squeue and scontrol work, sacct does not.
# Pitfalls handled: munged wants its key dir private and its socket dir o+x; the node is named
# "localhost" whatever the hostname; no cgroups (proctrack/linuxproc, task/none); RealMemory a
# bit under the real value or the node drains; daemons delete their pid files on exit, so the
# PIDs are copied aside and only those are stopped.
set -euo pipefail

BASE=${SLURM_BASE:-${TMPDIR:-/tmp}/clothcap_slurm}
CPUS=${SLURM_CPUS:-4}
PORT=${SLURM_PORT_BASE:-6817}
export SLURM_CONF=$BASE/etc/slurm.conf
SOCK=$BASE/munge/munge.socket.2

say() { printf '[slurm_local %(%H:%M:%S)T] %s\n' -1 "$*" >&2; }
fail() {
  say "FAIL: $*"
  for f in "$BASE"/log/*.log; do [ -f "$f" ] && { echo "--- $f" >&2; tail -20 "$f" >&2; }; done
  exit 1
}
wait_until() {  # wait_until SECONDS WHAT CMD...
  local end=$(( $(date +%s) + $1 )) what=$2; shift 2
  until "$@" >/dev/null 2>&1; do
    [ "$(date +%s)" -lt "$end" ] || fail "timed out waiting for $what"; sleep 0.2
  done
}
alive() { [ -r "/proc/$1/stat" ] && [ "$(sed 's/^.*) //' "/proc/$1/stat" | cut -d' ' -f1)" != Z ]; }
keep_pid() { wait_until 15 "$1 pid file" test -s "$2"; cp "$2" "$BASE/pids/$1"; }

install() {
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  # the packages' postinst cannot start services without systemd; harmless, we start them
  apt-get install -y -qq --no-install-recommends -o DPkg::Lock::Timeout=300 \
    slurmctld slurmd slurm-client munge >/dev/null
  say "installed $(slurmctld -V)"
}

configure() {
  for f in "$BASE"/pids/*; do
    [ -f "$f" ] && alive "$(cat "$f")" && fail "daemons of an earlier start still run: stop first"
  done
  rm -rf "$BASE"
  mkdir -p "$BASE"/{etc,log,run,state/ctld,state/d,munge,pids}
  chmod 755 "$BASE" "$BASE/munge"
  mkdir -m 700 "$BASE/munge/key"
  dd if=/dev/urandom of="$BASE/munge/key/munge.key" bs=1024 count=1 status=none
  chmod 400 "$BASE/munge/key/munge.key"
  local mem
  mem=$(slurmd -C | sed -n 's/.*RealMemory=\([0-9]*\).*/\1/p'); mem=$(( mem * 9 / 10 ))
  cat > "$SLURM_CONF" <<EOF
ClusterName=clothcap
SlurmctldHost=localhost
SlurmctldPort=$PORT
SlurmdPort=$((PORT + 1))
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$SOCK
StateSaveLocation=$BASE/state/ctld
SlurmdSpoolDir=$BASE/state/d
SlurmctldPidFile=$BASE/run/slurmctld.pid
SlurmdPidFile=$BASE/run/slurmd.pid
SlurmctldLogFile=$BASE/log/slurmctld.log
SlurmdLogFile=$BASE/log/slurmd.log
MailProg=/bin/true
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
MpiDefault=none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SchedulerType=sched/backfill
SchedulerParameters=batch_sched_delay=0
ReturnToService=2
MinJobAge=600
SlurmdParameters=config_overrides
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
NodeName=localhost NodeAddr=127.0.0.1 CPUs=$CPUS Sockets=1 CoresPerSocket=$CPUS ThreadsPerCore=1 RealMemory=$mem State=UNKNOWN
PartitionName=debug Nodes=localhost Default=YES MaxTime=INFINITE State=UP
EOF
}

start() {
  command -v slurmctld >/dev/null || fail "Slurm is not installed: run '$0 install' first"
  configure
  munged --key-file="$BASE/munge/key/munge.key" --socket="$SOCK" \
    --pid-file="$BASE/munge/munged.pid" --log-file="$BASE/log/munged.log" \
    --seed-file="$BASE/munge/key/munged.seed"
  keep_pid munged "$BASE/munge/munged.pid"
  wait_until 15 "munge" sh -c "munge -S '$SOCK' -n | unmunge -S '$SOCK'"
  slurmctld
  keep_pid slurmctld "$BASE/run/slurmctld.pid"
  slurmd -N localhost
  keep_pid slurmd "$BASE/run/slurmd.pid"
  wait_until 60 "node localhost idle" sh -c 'sinfo -h -n localhost -o %t | grep -qx idle'
  say "cluster up: $(sinfo -h -o '%P %D %c %t' | head -1); SLURM_CONF=$SLURM_CONF"
}

stop() {
  local name pid
  [ -d "$BASE/pids" ] || return 0
  if [ -f "$BASE/pids/slurmctld" ] && alive "$(cat "$BASE/pids/slurmctld")"; then
    squeue -h -o %A 2>/dev/null | sort -u | xargs -r scancel 2>/dev/null || true
  fi
  for name in slurmd slurmctld munged; do
    [ -f "$BASE/pids/$name" ] || continue
    pid=$(cat "$BASE/pids/$name")
    if alive "$pid" && tr '\0' ' ' < "/proc/$pid/cmdline" | grep -q "$name"; then
      kill -TERM "$pid" 2>/dev/null || true
      for _ in $(seq 1 100); do alive "$pid" || break; sleep 0.2; done
      alive "$pid" && kill -KILL "$pid" 2>/dev/null || true
      say "stopped $name ($pid)"
    fi
    rm -f "$BASE/pids/$name"
  done
}

case "${1:-}" in
  install) install ;;
  start) start ;;
  stop) stop ;;
  env) echo "export SLURM_CONF=$SLURM_CONF" ;;
  *) echo "usage: $0 install|start|stop|env" >&2; exit 2 ;;
esac
