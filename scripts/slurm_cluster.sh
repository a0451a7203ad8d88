#!/usr/bin/env bash
# A single-node SLURM cluster on this machine, for the real-cluster test (tests/test_slurm.py).
#
#   sudo bash scripts/slurm_cluster.sh          # start (or check) the cluster; idempotent
#   sudo bash scripts/slurm_cluster.sh stop     # stop slurmd, slurmctld and munged
#
# Needs root. Installs `slurm-wlm` and `munge` through apt when missing (one `apt-get update`
# first), writes a minimal /etc/slurm/slurm.conf (this host, CPUs=2 or fewer, RealMemory from
# /proc/meminfo, one partition `debug`, no cgroups: proctrack/linuxproc, task/none,
# select/cons_tres), creates the munge key, starts munged, `slurmctld -c` (clean state) and slurmd,
# and waits until `sinfo` shows the node idle. When the cluster already answers with an idle node
# it does nothing. Exit status: 0 = cluster up; 3 = Slurm could not be installed (no apt, no
# network, no package); 1 = installed but did not come up (logs: /var/log/slurm/).
set -euo pipefail

CONF_DIR=/etc/slurm
CONF=$CONF_DIR/slurm.conf
LOG_DIR=/var/log/slurm
STATE_DIR=/var/spool/slurmctld
SPOOL_DIR=/var/spool/slurmd

say() { echo "slurm_cluster: $*" >&2; }

stop() {
  for d in slurmd slurmctld munged; do
    if pid=$(pgrep -x "$d" | head -n1) && [ -n "$pid" ]; then kill "$pid" || true; fi
  done
}

if [ "${1:-}" = "stop" ]; then stop; exit 0; fi
if [ "$(id -u)" != 0 ]; then say "needs root (apt, munge key, daemons)"; exit 3; fi

node_idle() { sinfo -h -N -o "%t" 2>/dev/null | grep -qE '^idle'; }

if command -v sinfo >/dev/null && pgrep -x slurmctld >/dev/null && pgrep -x slurmd >/dev/null && node_idle; then
  say "already up: $(sinfo -h -N -o '%N %P %t %c CPUs %m MB')"
  exit 0
fi

# --- install ---------------------------------------------------------------------------------
if ! command -v slurmctld >/dev/null || ! command -v slurmd >/dev/null || ! command -v munged >/dev/null; then
  if ! command -v apt-get >/dev/null; then say "no apt-get: cannot install slurm-wlm/munge"; exit 3; fi
  say "installing slurm-wlm and munge through apt"
  export DEBIAN_FRONTEND=noninteractive
  if ! apt-get update -qq || ! apt-get install -y -qq --no-install-recommends slurm-wlm munge >/dev/null; then
    say "apt could not install slurm-wlm/munge"; exit 3
  fi
fi

# --- configuration ---------------------------------------------------------------------------
host=$(hostname -s)
cpus=$(nproc); [ "$cpus" -gt 2 ] && cpus=2
# RealMemory in MB, a little under the machine's so that slurmd's own check passes.
mem_mb=$(awk '/MemTotal/ {printf "%d", $2 / 1024 * 0.9}' /proc/meminfo)
mkdir -p "$CONF_DIR" "$LOG_DIR" "$STATE_DIR" "$SPOOL_DIR"
slurm_user=root
cat >"$CONF.new" <<CONF
# Written by scripts/slurm_cluster.sh: a single-node test cluster (no cgroups, no accounting).
ClusterName=acslwl
SlurmctldHost=$host
SlurmUser=$slurm_user
SlurmdUser=root
AuthType=auth/munge
StateSaveLocation=$STATE_DIR
SlurmdSpoolDir=$SPOOL_DIR
SlurmctldPidFile=/run/slurmctld.pid
SlurmdPidFile=/run/slurmd.pid
SlurmctldLogFile=$LOG_DIR/slurmctld.log
SlurmdLogFile=$LOG_DIR/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
SchedulerType=sched/backfill
ReturnToService=2
MpiDefault=none
SlurmctldTimeout=60
SlurmdTimeout=60
InactiveLimit=0
KillWait=5
MinJobAge=60
NodeName=$host CPUs=$cpus RealMemory=$mem_mb State=UNKNOWN
PartitionName=debug Nodes=$host Default=YES MaxTime=INFINITE State=UP
CONF
changed=1
if [ -f "$CONF" ] && cmp -s "$CONF" "$CONF.new"; then changed=0; fi
mv "$CONF.new" "$CONF"

# --- munge -----------------------------------------------------------------------------------
mkdir -p /etc/munge /var/lib/munge /var/log/munge /run/munge
if [ ! -s /etc/munge/munge.key ]; then
  dd if=/dev/urandom of=/etc/munge/munge.key bs=1 count=1024 status=none
fi
chown -R munge:munge /etc/munge /var/lib/munge /var/log/munge /run/munge 2>/dev/null || true
chmod 0700 /etc/munge; chmod 0400 /etc/munge/munge.key
if ! pgrep -x munged >/dev/null; then
  if id munge >/dev/null 2>&1; then
    su -s /bin/sh munge -c "munged" || munged --force
  else
    munged --force
  fi
fi
for _ in $(seq 20); do munge -n >/dev/null 2>&1 && break; sleep 0.5; done
munge -n | unmunge >/dev/null || { say "munge does not work"; exit 1; }

# --- daemons ---------------------------------------------------------------------------------
if [ "$changed" = 1 ]; then stop_slurm=1; else stop_slurm=0; fi
if [ "$stop_slurm" = 1 ]; then
  for d in slurmd slurmctld; do
    if pid=$(pgrep -x "$d" | head -n1) && [ -n "$pid" ]; then kill "$pid" || true; sleep 1; fi
  done
fi
pgrep -x slurmctld >/dev/null || slurmctld -c
pgrep -x slurmd >/dev/null || slurmd

for _ in $(seq 60); do
  if node_idle; then
    say "up: $(sinfo -h -N -o '%N %P %t %c CPUs %m MB')"
    exit 0
  fi
  # A node left DOWN/DRAIN by an earlier run comes back with an explicit resume.
  if sinfo -h -N -o "%t" 2>/dev/null | grep -qE '^(down|drain)'; then
    scontrol update NodeName="$host" State=RESUME 2>/dev/null || true
  fi
  sleep 1
done
say "the node did not become idle: $(sinfo -N 2>&1 | tail -n +2)"
tail -n 20 "$LOG_DIR/slurmctld.log" "$LOG_DIR/slurmd.log" >&2 || true
exit 1
