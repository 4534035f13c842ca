#!/usr/bin/env bash
# A one-node Slurm cluster on this machine, for tests/test_slurm.py (docs/experiments.md, "A Slurm cluster here").
#
#   scripts/slurm-cluster.sh         # install slurm-wlm if missing, write the config, start munged, slurmctld,
#                                    # slurmd, wait until sinfo shows the node idle (again: nothing new to do)
#   scripts/slurm-cluster.sh stop    # stop the daemons this script started
#
# Needs root (apt-get, /etc/slurm, the daemons). The node offers SLURM_CPUS (default 2) CPUs. A job's time limit is
# exact (OverTimeLimit=0) and a job has KillWait=30 s between SIGTERM and SIGKILL; a job runs at the nice value of
# the sbatch that submitted it (PropagatePrioProcess=1), so `nice pytest` keeps its jobs nice. No accounting
# (slurmdbd): sacct answers with an error and `squeue` alone knows the jobs, as on a cluster without accounting.
set -euo pipefail

STATE=/run/dcrl-slurm              # the pids of the daemons this script started
CPUS=${SLURM_CPUS:-2}
MEMORY_MB=${SLURM_MEMORY_MB:-20000}
HOST=$(hostname)
CHANGED=0                          # the config differs from the one the running daemons read

say() { echo "slurm-cluster: $*"; }

install() {
    if command -v slurmctld >/dev/null && command -v slurmd >/dev/null && command -v munged >/dev/null; then
        return
    fi
    say "installing slurm-wlm"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -q
    apt-get install -y -q slurm-wlm >/dev/null
}

write_config() {
    mkdir -p /etc/slurm /var/spool/slurmctld /var/spool/slurmd /var/log/slurm "$STATE"
    cat >/etc/slurm/slurm.conf.new <<EOF
# Written by scripts/slurm-cluster.sh: one node, this machine.
ClusterName=dcrl
SlurmctldHost=$HOST
SlurmUser=root
AuthType=auth/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
ReturnToService=2
SlurmctldPidFile=/run/slurmctld.pid
SlurmdPidFile=/run/slurmd.pid
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldLogFile=/var/log/slurm/slurmctld.log
SlurmdLogFile=/var/log/slurm/slurmd.log
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
JobAcctGatherType=jobacct_gather/none
OverTimeLimit=0
KillWait=30
MinJobAge=600
PropagatePrioProcess=1
NodeName=$HOST CPUs=$CPUS RealMemory=$MEMORY_MB State=UNKNOWN
PartitionName=debug Nodes=$HOST Default=YES MaxTime=INFINITE State=UP
EOF
    if cmp -s /etc/slurm/slurm.conf.new /etc/slurm/slurm.conf; then
        rm /etc/slurm/slurm.conf.new
    else
        mv /etc/slurm/slurm.conf.new /etc/slurm/slurm.conf
        CHANGED=1
    fi
}

running() {  # the daemon of this name that this script started is alive
    local pid
    pid=$(cat "$STATE/$1.pid" 2>/dev/null) || return 1
    kill -0 "$pid" 2>/dev/null && [[ $(cat "/proc/$pid/comm" 2>/dev/null) == "$1" ]]
}

start_munge() {
    if munge -n 2>/dev/null | unmunge >/dev/null 2>&1; then
        return
    fi
    mkdir -p /run/munge /var/log/munge /var/lib/munge /etc/munge
    chown munge:munge /run/munge /var/log/munge /var/lib/munge
    if [[ ! -f /etc/munge/munge.key ]]; then
        mungekey -c
        chown munge:munge /etc/munge/munge.key
    fi
    runuser -u munge -- /usr/sbin/munged
    sleep 1
    pgrep -u munge -x munged -n >"$STATE/munged.pid"
    munge -n | unmunge >/dev/null
}

start_daemon() {  # slurmctld or slurmd, in the background (each forks itself), its pid file kept
    local name=$1
    if running "$name"; then
        return
    fi
    "/usr/sbin/$name"
    local pid_file=/run/$name.pid
    for _ in $(seq 50); do
        [[ -s $pid_file ]] && break
        sleep 0.2
    done
    cp "$pid_file" "$STATE/$name.pid"
}

wait_idle() {
    for _ in $(seq 60); do
        if [[ $(sinfo -h -N -n "$HOST" -o %T 2>/dev/null) == idle* ]]; then
            say "node $HOST idle ($CPUS CPUs); sbatch is ready"
            return
        fi
        sleep 1
    done
    sinfo -N || true
    say "node $HOST not idle after 60 s; see /var/log/slurm/"
    exit 1
}

stop() {
    local name pid
    for name in slurmd slurmctld munged; do
        if running "$name"; then
            pid=$(cat "$STATE/$name.pid")
            kill "$pid"
            for _ in $(seq 50); do
                kill -0 "$pid" 2>/dev/null || break
                sleep 0.2
            done
            say "stopped $name (pid $pid)"
        fi
        rm -f "$STATE/$name.pid"
    done
}

case "${1:-start}" in
    start)
        install
        write_config
        start_munge
        start_daemon slurmctld
        start_daemon slurmd
        if [[ $CHANGED == 1 ]]; then
            scontrol reconfigure
        fi
        wait_idle
        ;;
    stop) stop ;;
    *)
        echo "usage: $0 [start|stop]" >&2
        exit 2
        ;;
esac
