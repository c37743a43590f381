#!/usr/bin/env bash
# A throwaway single-node SLURM on this machine, for testing the pipeline's SLURM profile.
#
#   .ci/local_slurm.sh start    # install slurm-wlm + munge if missing, start munged, slurmctld,
#                               # slurmd; wait until the node is idle (fails with the logs if not)
#   .ci/local_slurm.sh stop     # stop exactly the daemons `start` started (by their pid files),
#                               # restore /etc/slurm/slurm.conf; idempotent, safe after a failed start
#   .ci/local_slurm.sh status   # daemons, sinfo, squeue
#
# Callers: `trap '.ci/local_slurm.sh stop' EXIT; .ci/local_slurm.sh start` (trap first: stop
# also cleans up after a start that failed midway). Needs root.
# No accounting database: jobs are only visible to squeue (so snakemake's SLURM executor runs
# with --slurm-status-command squeue --slurm-no-account; see workflow/profiles/slurm).
set -euo pipefail

RUN=${MIXEDPLATOON_SLURM_RUN:-/run/mixedplatoon-slurm}   # state, spool, logs, pid files
CONF=/etc/slurm/slurm.conf        # srun inside a job reads this path, not SLURM_CONF: write it here
BACKUP=$CONF.mixedplatoon-backup  # a pre-existing slurm.conf, put back by stop
MARK="# written by mixedplatoon .ci/local_slurm.sh"
DAEMONS=(slurmd slurmctld munged) # the order stop uses; start goes the other way
WAIT_S=${MIXEDPLATOON_SLURM_WAIT_S:-60}

say() { echo "local_slurm: $*" >&2; }
pidfile() { if [[ $1 == munged ]]; then echo "$RUN/munge/munged.pid"; else echo "$RUN/$1.pid"; fi; }
pid_of() { cat "$(pidfile "$1")" 2>/dev/null || true; }
# Running, and still that daemon (a stale pid file's pid may belong to something else by now).
alive() { local p; p=$(pid_of "$1"); [[ -n $p && $(cat "/proc/$p/comm" 2>/dev/null) == "$1" ]]; }

install_missing() {
    command -v slurmctld >/dev/null && command -v slurmd >/dev/null \
        && command -v sbatch >/dev/null && command -v munged >/dev/null && return 0
    say "installing slurm-wlm and munge (apt-get)"
    export DEBIAN_FRONTEND=noninteractive
    # The packages must not start their own daemons (we start ours, with our pid files): where
    # the image has no policy-rc.d forbidding that, put one there until this script ends.
    if [[ ! -e /usr/sbin/policy-rc.d ]]; then
        printf '#!/bin/sh\nexit 101\n' >/usr/sbin/policy-rc.d && chmod +x /usr/sbin/policy-rc.d
        trap 'rm -f /usr/sbin/policy-rc.d' EXIT
    fi
    apt-get update -qq
    apt-get install -y -qq --no-install-recommends slurm-wlm munge >/dev/null
}

write_conf() {
    local host cpus mem
    host=$(hostname -s)
    cpus=$(nproc)
    mem=$(( $(free -m | awk '/^Mem:/ {print $2}') * 9 / 10 ))  # below MemTotal, or the node drains
    mkdir -p /etc/slurm
    if [[ -e $CONF ]] && ! grep -qxF "$MARK" "$CONF"; then
        [[ -e $BACKUP ]] && { say "both $CONF and $BACKUP exist and neither is ours"; exit 1; }
        say "backing up $CONF to $BACKUP"
        mv "$CONF" "$BACKUP"
    fi
    cat >"$CONF" <<EOF
$MARK
# A single-node test cluster without accounting; its stop removes this file.
ClusterName=mixedplatoon
SlurmctldHost=$host(127.0.0.1)   # loopback only: no name lookup, no traffic off this machine
SlurmUser=root
AuthType=auth/munge
StateSaveLocation=$RUN/state
SlurmdSpoolDir=$RUN/spool
SlurmctldPidFile=$RUN/slurmctld.pid
SlurmdPidFile=$RUN/slurmd.pid
SlurmctldLogFile=$RUN/slurmctld.log
SlurmdLogFile=$RUN/slurmd.log
MpiDefault=none
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
ReturnToService=2
# finished jobs stay visible to squeue this long: the plugin's squeue status checks need it
MinJobAge=300
MailProg=/bin/true
NodeName=$host NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=debug Nodes=$host Default=YES MaxTime=INFINITE State=UP
EOF
}

start() {
    install_missing
    mkdir -p "$RUN/state" "$RUN/spool" "$RUN/munge"
    write_conf
    # munge: Debian's postinst normally makes the key; make one if it did not.
    [[ -s /etc/munge/munge.key ]] || { say "creating a munge key"; mungekey --create --force; }
    chown munge:munge /etc/munge/munge.key "$RUN/munge" && chmod 0400 /etc/munge/munge.key
    install -d -o munge -g munge -m 0755 /run/munge /var/lib/munge /var/log/munge
    # Each daemon forks into the background and writes its own pid file (munged, as user munge,
    # into a folder of its own).
    alive munged || runuser -u munge -- munged --pid-file="$(pidfile munged)"
    alive slurmctld || slurmctld
    alive slurmd || slurmd
    local t0=$SECONDS state=""
    while (( SECONDS - t0 < WAIT_S )); do
        state=$(sinfo -h -N -n "$(hostname -s)" -o %T 2>/dev/null || true)
        [[ $state == idle ]] && { say "node $(hostname -s) idle after $(( SECONDS - t0 ))s"; return 0; }
        sleep 1
    done
    say "node not idle after ${WAIT_S}s (state: '${state:-no answer}'); daemons and logs follow"
    status || true
    for f in "$RUN"/slurmctld.log "$RUN"/slurmd.log /var/log/munge/munged.log; do
        [[ -e $f ]] && { echo "----- $f"; tail -n 40 "$f"; } >&2
    done
    exit 1
}

stop() {
    local d p
    # Cancel what is still queued or running, so no job step outlives slurmd.
    if alive slurmctld && [[ -n $(squeue -h -o %i 2>/dev/null) ]]; then
        say "cancelling the jobs still in the queue"
        scancel --partition=debug || true
        for _ in $(seq 1 20); do [[ -z $(squeue -h -t R,CG -o %i 2>/dev/null) ]] && break; sleep 0.5; done
    fi
    for d in "${DAEMONS[@]}"; do
        p=$(pid_of "$d")
        if alive "$d"; then
            kill -TERM "$p"
            for _ in $(seq 1 30); do kill -0 "$p" 2>/dev/null || break; sleep 0.5; done
            kill -0 "$p" 2>/dev/null && { say "$d ($p) ignored TERM, killing"; kill -KILL "$p" || true; }
            say "stopped $d ($p)"
        fi
        rm -f "$(pidfile "$d")"
    done
    rm -rf "$RUN/state" "$RUN/spool"   # the next start begins with an empty queue; logs stay
    if [[ -e $CONF ]] && grep -qxF "$MARK" "$CONF"; then rm -f "$CONF"; fi
    if [[ -e $BACKUP && ! -e $CONF ]]; then mv "$BACKUP" "$CONF"; say "restored $CONF"; fi
}

status() {
    local d
    for d in munged slurmctld slurmd; do
        if alive "$d"; then echo "$d: running ($(pid_of "$d"))"; else echo "$d: not running"; fi
    done
    if alive slurmctld; then sinfo -N -l; squeue -a; fi
}

case ${1:-} in
    start) start ;;
    stop) stop ;;
    status) status ;;
    *) echo "usage: $0 start|stop|status" >&2; exit 2 ;;
esac
