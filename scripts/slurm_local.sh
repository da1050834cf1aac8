#!/usr/bin/env bash
# A one-node SLURM cluster on this machine, for tests/test_slurm.py (issue 47).
#
#   bash scripts/slurm_local.sh start    # install (apt-get, as root) if needed, configure, start, wait for idle
#   bash scripts/slurm_local.sh stop     # stop slurmd, slurmctld and munged; no daemon is left running
#   bash scripts/slurm_local.sh status   # sinfo, or why there is no cluster
#   bash scripts/slurm_local.sh env      # the line to source: export SLURM_CONF=...
#
# Everything (config, munge key and socket, state, spool, logs, pid files) lives under
# $SIMULUS_SLURM_DIR (default /tmp/simulus-slurm), on ports of its own ($SIMULUS_SLURM_PORT and the
# next one, default 16817), so it never touches a system SLURM or munge. Client commands (sbatch,
# squeue, srun, scontrol) find it through SLURM_CONF=$SIMULUS_SLURM_DIR/slurm.conf.
#
# The node has this machine's CPUs and memory; SelectType=select/cons_tres with CR_Core, so jobs of
# one CPU each share the node. Two partitions: `debug` (the default) and `high`, whose jobs preempt
# debug's by requeue (PreemptType=preempt/partition_prio, PreemptMode=REQUEUE). `debug` refuses the
# account `refused` (DenyAccounts), so that a refused account can be tested without slurmdbd. No
# accounting database: sacct answers nothing here (squeue and scontrol do).
#
# Exit status of start: 0 running, 3 cannot run here (not root, no apt-get, install failed); the
# last line of stdout says why. Anything else: it tried and failed (logs under $SIMULUS_SLURM_DIR/log).
set -euo pipefail

DIR="${SIMULUS_SLURM_DIR:-/tmp/simulus-slurm}"
PORT="${SIMULUS_SLURM_PORT:-16817}"
CONF="$DIR/slurm.conf"
PACKAGES=(slurm-wlm munge)   # slurm-wlm brings slurmctld, slurmd and the client commands (22.05 on bookworm)

say() { echo "slurm_local: $*"; }
cannot() { say "SKIP: $*"; exit 3; }

pid_of() { [[ -s "$1" ]] && kill -0 "$(cat "$1")" 2>/dev/null && cat "$1"; }

install_packages() {
    if command -v slurmctld >/dev/null && command -v slurmd >/dev/null && command -v munged >/dev/null \
        && command -v sbatch >/dev/null; then
        return 0
    fi
    [[ "$(id -u)" == 0 ]] || cannot "SLURM is not installed and this is not root (apt-get install ${PACKAGES[*]} needs root)"
    command -v apt-get >/dev/null || cannot "SLURM is not installed and there is no apt-get to install ${PACKAGES[*]}"
    say "installing ${PACKAGES[*]} (apt-get)"
    export DEBIAN_FRONTEND=noninteractive
    if ! apt-get install -y --no-install-recommends "${PACKAGES[@]}" >"$DIR/apt.log" 2>&1; then
        apt-get update >>"$DIR/apt.log" 2>&1 || true
        apt-get install -y --no-install-recommends "${PACKAGES[@]}" >>"$DIR/apt.log" 2>&1 \
            || cannot "apt-get install ${PACKAGES[*]} failed (see $DIR/apt.log)"
    fi
}

node_line() {
    # this machine's CPUs (nproc: what this process may use) and memory (/proc/meminfo), with
    # slurmd -C's topology when it sees the same CPUs. GNU nproc answers OMP_NUM_THREADS when it is
    # set (the tests run at OMP_NUM_THREADS=1: a 1-CPU node, which refuses srun --ntasks 2)
    local host cpus mem_mb detected
    host="$(hostname -s)"
    cpus="$(env -u OMP_NUM_THREADS -u OMP_THREAD_LIMIT nproc)"
    mem_mb="$(awk '/^MemTotal:/ {print int($2 / 1024)}' /proc/meminfo)"
    detected="$(slurmd -C 2>/dev/null | head -1 || true)"
    local det_cpus det_mem
    det_cpus="$(sed -n 's/.* CPUs=\([0-9]*\).*/\1/p' <<<"$detected")"
    det_mem="$(sed -n 's/.* RealMemory=\([0-9]*\).*/\1/p' <<<"$detected")"
    [[ -n "$det_mem" && "$det_mem" -lt "$mem_mb" ]] && mem_mb="$det_mem"
    mem_mb=$(( mem_mb * 95 / 100 ))   # a node that reports less than RealMemory is drained
    if [[ "$det_cpus" == "$cpus" ]]; then
        local topo
        topo="$(grep -o 'Boards=[0-9]* SocketsPerBoard=[0-9]* CoresPerSocket=[0-9]* ThreadsPerCore=[0-9]*' <<<"$detected" || true)"
        echo "NodeName=$host NodeAddr=127.0.0.1 CPUs=$cpus $topo RealMemory=$mem_mb State=UNKNOWN"
    else
        echo "NodeName=$host NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem_mb State=UNKNOWN"
    fi
}

write_config() {
    local host
    host="$(hostname -s)"
    mkdir -p "$DIR"/{state,spool,log,munge}
    chmod 700 "$DIR/munge"
    cat >"$CONF" <<EOF
# Written by scripts/slurm_local.sh: a one-node test cluster; everything under $DIR.
ClusterName=simulus-test
SlurmctldHost=$host(127.0.0.1)
SlurmctldPort=$PORT
SlurmdPort=$((PORT + 1))
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$DIR/munge/munge.socket,cred_expire=10
StateSaveLocation=$DIR/state
SlurmdSpoolDir=$DIR/spool
SlurmctldPidFile=$DIR/slurmctld.pid
SlurmdPidFile=$DIR/slurmd.pid
SlurmctldLogFile=$DIR/log/slurmctld.log
SlurmdLogFile=$DIR/log/slurmd.log
SlurmctldDebug=info
SlurmdDebug=info
# no cgroups (containers): processes tracked by their parents, no task binding
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
MpiDefault=none
SwitchType=switch/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SchedulerType=sched/backfill
SchedulerParameters=sched_interval=2,bf_interval=2
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
ReturnToService=2
# fast turnaround for the tests: SIGKILL 10 s after SIGTERM, a job is killed at its time limit
# (no overtime), the controller notices time limits and signals often, ended jobs stay visible to
# squeue / scontrol for 10 minutes
KillWait=10
OverTimeLimit=0
MessageTimeout=10
SlurmctldTimeout=30
SlurmdTimeout=30
InactiveLimit=0
MinJobAge=600
JobRequeue=1
# partition limits and AllowAccounts / DenyAccounts refuse a job at sbatch, not leave it pending
EnforcePartLimits=ALL
PreemptType=preempt/partition_prio
PreemptMode=REQUEUE
$(node_line)
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP PriorityTier=1 PreemptMode=REQUEUE GraceTime=30 DenyAccounts=refused
PartitionName=high Nodes=ALL Default=NO MaxTime=INFINITE State=UP PriorityTier=2 PreemptMode=OFF
EOF
}

start_munge() {
    if pid_of "$DIR/munge/munged.pid" >/dev/null; then return 0; fi
    if [[ ! -s "$DIR/munge/munge.key" ]]; then
        if command -v mungekey >/dev/null; then
            mungekey --create --keyfile="$DIR/munge/munge.key" --force >/dev/null 2>&1
        else
            dd if=/dev/urandom of="$DIR/munge/munge.key" bs=1024 count=1 status=none
        fi
        chmod 400 "$DIR/munge/munge.key"
    fi
    munged --force --key-file="$DIR/munge/munge.key" --socket="$DIR/munge/munge.socket" \
        --pid-file="$DIR/munge/munged.pid" --log-file="$DIR/log/munged.log" --seed-file="$DIR/munge/munged.seed"
}

wait_idle() {
    local deadline=$((SECONDS + ${SIMULUS_SLURM_START_TIMEOUT:-60})) state=""
    while (( SECONDS < deadline )); do
        state="$(SLURM_CONF="$CONF" sinfo -h -N -o '%T' 2>/dev/null | head -1 || true)"
        if [[ "$state" == "idle" || "$state" == "mixed" || "$state" == "allocated" ]]; then
            return 0
        fi
        sleep 0.5
    done
    say "the node did not become idle within ${SIMULUS_SLURM_START_TIMEOUT:-60} s (last state: ${state:-none}); logs in $DIR/log"
    tail -n 5 "$DIR/log/slurmctld.log" "$DIR/log/slurmd.log" 2>/dev/null || true
    return 1
}

start() {
    local t0=$SECONDS
    mkdir -p "$DIR"
    install_packages
    write_config
    start_munge
    if ! pid_of "$DIR/slurmctld.pid" >/dev/null; then
        # -c: clear the state an earlier run of this cluster saved (its jobs, and the node's state: a
        # recovered "idle" would show before slurmd has registered the node's CPUs)
        slurmctld -f "$CONF" -c
    fi
    if ! pid_of "$DIR/slurmd.pid" >/dev/null; then
        slurmd -f "$CONF" -N "$(hostname -s)"
    fi
    wait_idle
    say "running: $(SLURM_CONF="$CONF" sinfo -h -N -o '%N %T %c CPUs %m MB' | head -1), started in $((SECONDS - t0)) s"
    echo "export SLURM_CONF=$CONF"
}

stop_one() {  # stop_one NAME PIDFILE: SIGTERM, then SIGKILL after 10 s
    local name="$1" file="$2" pid i
    pid="$(pid_of "$file" || true)"
    [[ -n "$pid" ]] || { rm -f "$file"; return 0; }
    kill "$pid" 2>/dev/null || true
    for i in $(seq 1 100); do
        kill -0 "$pid" 2>/dev/null || { rm -f "$file"; return 0; }
        sleep 0.1
    done
    say "$name (pid $pid) did not stop on SIGTERM: killed"
    kill -9 "$pid" 2>/dev/null || true
    rm -f "$file"
}

stop() {
    local i
    if [[ -f "$CONF" ]] && command -v scancel >/dev/null && pid_of "$DIR/slurmctld.pid" >/dev/null; then
        SLURM_CONF="$CONF" scancel --quiet --user="$(id -un)" 2>/dev/null || true
        for i in $(seq 1 60); do   # let slurmd end the job steps it runs (KillWait is 10 s)
            [[ -z "$(SLURM_CONF="$CONF" squeue -h -t PD,R,CG,S -o %i 2>/dev/null)" ]] && break
            sleep 0.5
        done
    fi
    stop_one slurmd "$DIR/slurmd.pid"
    stop_one slurmctld "$DIR/slurmctld.pid"
    for i in $(seq 1 50); do   # a slurmstepd outlives slurmd for a moment while its step ends
        pgrep -x slurmstepd >/dev/null 2>&1 || break
        sleep 0.2
    done
    stop_one munged "$DIR/munge/munged.pid"
    say "stopped"
}

status() {
    if [[ -f "$CONF" ]] && pid_of "$DIR/slurmctld.pid" >/dev/null; then
        SLURM_CONF="$CONF" sinfo
    else
        say "not running ($DIR)"
        return 1
    fi
}

case "${1:-}" in
    start) start ;;
    stop) stop ;;
    status) status ;;
    env) echo "export SLURM_CONF=$CONF" ;;
    *) echo "usage: $0 start|stop|status|env" >&2; exit 2 ;;
esac
