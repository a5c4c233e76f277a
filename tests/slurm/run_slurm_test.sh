#!/usr/bin/env bash
# End-to-end test of the Slurm profile (profiles/slurm) on a private single-node Slurm cluster.
#
#   make test-slurm                      # or, as root: tests/slurm/run_slurm_test.sh
#
# Needs root on Debian 12 (checked with Slurm 22.05.8, munge 0.5.15, plugin 2.8.0) and the
# project's virtualenv (`make venv`). Steps:
#  1. installs slurm-wlm, slurm-client and munge if missing (one `apt-get update`; services are
#     not started by the install), and snakemake-executor-plugin-slurm into the venv if missing;
#  2. creates one temporary directory that holds ALL configuration, the munge key, state, logs,
#     sockets and pid files; starts munged, slurmctld and slurmd from it (SLURM_CONF, -f, -D,
#     munged --socket/--key-file/--pid-file/--log-file/--seed-file); every daemon binds to the
#     loopback address only; nothing is written to /etc, /run or /var;
#  3. snapshots the repository (tracked and untracked non-ignored files, what a clean clone
#     holds) into two working copies and runs the smoke workflow (config/smoke.yaml) in one with
#     `--cores 2` and in the other through `--profile profiles/slurm`;
#  4. checks that every expected output exists, that every HDF5 dataset and attribute
#     (provenance aside) and every CSV is identical between the two runs, and that every planned
#     job ran on Slurm, in partition `debug`, with the reconstructions as array jobs
#     (tests/slurm/slurm_check.py);
#  5. on exit (success, failure, Ctrl-C) cancels the cluster's jobs, stops every daemon it
#     started by its PID and deletes the temporary directory.
#
# Environment: VENV (default .venv), SLURM_TEST_TIMEOUT (seconds per workflow run, default 1800),
# SLURM_TEST_CORES (cores of the local run, default 2), KEEP_SLURM_TEST_DIR=1 (keep the
# temporary directory for inspection; the daemons are stopped anyway).
# Last line on success: "== slurm-test [<t> s] PASSED in <s> s (local <s> s, slurm <s> s)".
set -euo pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
VENV=${VENV:-$ROOT/.venv}
[[ $VENV == /* ]] || VENV=$ROOT/$VENV
BIN=$VENV/bin
PARTITION=debug             # the profile's partition (profiles/slurm/partitions.yaml)
ARRAY_RULES=(reconstruct)   # rules that must run as array jobs (slurm-array-jobs in the profile)
TIMEOUT=${SLURM_TEST_TIMEOUT:-1800}
CORES=${SLURM_TEST_CORES:-2}
SMOKE=(--configfile config/smoke.yaml)
START=$(date +%s)

say() { printf '== slurm-test [%4d s] %s\n' "$(($(date +%s) - START))" "$*"; }
fail() { say "FAILED: $*"; exit 1; }

# wait_until SECONDS COMMAND...: poll COMMAND every 0.2 s until it succeeds
wait_until() {
    local n=$(($1 * 5)); shift
    while ((n-- > 0)); do
        "$@" >/dev/null 2>&1 && return 0
        sleep 0.2
    done
    return 1
}

gone() { ! kill -0 "$1" 2>/dev/null; }
no_active_jobs() { [[ -z $(squeue -h -t PENDING,RUNNING,COMPLETING,CONFIGURING 2>/dev/null) ]]; }

# stop_pid NAME PID [GRACE]: SIGTERM, GRACE s (default 15) to exit, then SIGKILL to PID and
# to its direct children (timeout's child snakemake)
stop_pid() {
    local name=$1 pid=$2 grace=${3:-15} children
    gone "$pid" && return 0
    children=$(pgrep -P "$pid" || true)
    kill -TERM "$pid" 2>/dev/null || true
    if ! wait_until "$grace" gone "$pid"; then
        say "$name (pid $pid) still running ${grace} s after SIGTERM; SIGKILL"
        # shellcheck disable=SC2086  # word splitting of the pid list is intended
        kill -KILL "$pid" $children 2>/dev/null || true
    fi
    wait "$pid" 2>/dev/null || true
}

# ----------------------------------------------------------------------------- checks
[[ $(id -u) -eq 0 ]] || fail "run as root (it starts munged, slurmctld and slurmd)"
[[ -x $BIN/snakemake ]] || fail "no $BIN/snakemake: run 'make venv' first"
command -v git >/dev/null || fail "git is needed to snapshot the repository"

NODE=$(hostname -s)
ADDR=$(getent ahostsv4 "$NODE" | awk 'NR == 1 {print $1}')
[[ $ADDR == 127.* ]] || fail "host name '$NODE' resolves to '${ADDR:-nothing}', not a loopback address;" \
    "Slurm binds to what the host name resolves to and this test binds to loopback only" \
    "(Debian's default /etc/hosts has '127.0.1.1 $NODE')"

# --------------------------------------------------------------------------- packages
missing=()
for p in slurmctld slurmd slurm-client munge; do
    dpkg-query -W -f='${db:Status-Status}' "$p" 2>/dev/null | grep -qx installed || missing+=("$p")
done
if ((${#missing[@]})); then
    command -v apt-get >/dev/null || fail "packages missing (${missing[*]}) and no apt-get"
    say "installing slurm-wlm slurm-client munge (missing: ${missing[*]})"
    # a policy-rc.d that refuses service starts keeps the packages' postinst from starting the
    # system-wide munge/slurm services (removed right after; an existing one is left alone)
    policy=/usr/sbin/policy-rc.d
    own_policy=0
    if [[ ! -e $policy ]]; then
        printf '#!/bin/sh\nexit 101\n' > "$policy" && chmod 755 "$policy" && own_policy=1
    fi
    rc=0
    { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
        --no-install-recommends slurm-wlm slurm-client munge; } || rc=$?
    ((own_policy)) && rm -f "$policy"
    ((rc == 0)) || fail "apt-get failed ($rc)"
fi
for tool in munged mungekey setpriv slurmctld slurmd sbatch squeue scancel sinfo srun; do
    command -v "$tool" >/dev/null || fail "'$tool' not found after installing the packages"
done
if ! "$BIN/python" -c 'import snakemake_executor_plugin_slurm' 2>/dev/null; then
    say "installing snakemake-executor-plugin-slurm into $VENV (pyproject extra 'slurm')"
    "$BIN/python" -m pip install --quiet snakemake-executor-plugin-slurm
fi
PLUGIN=$("$BIN/python" -c 'from importlib.metadata import version as v; print(v("snakemake-executor-plugin-slurm"))')

# ------------------------------------------------------------- temporary directory, cleanup
T=$(mktemp -d "${TMPDIR:-/tmp}/ecmfate-slurm.XXXXXX")
chmod 755 "$T"   # munged runs as user munge and must reach its socket directory
mkdir -p "$T/etc" "$T/bin" "$T/log" "$T/munge" "$T/state/ctld" "$T/state/d"
export SLURM_CONF=$T/etc/slurm.conf
MUNGE_SOCKET=$T/munge/munge.socket.2
MUNGED_PID="" SLURMCTLD_PID="" SLURMD_PID="" RUN_PID=""

dump_logs() {
    local f
    for f in "$T/slurm.log" "$T/local.log" "$T/log/slurmctld.log" "$T/log/slurmd.log" "$T/log/munged.out"; do
        [[ -s $f ]] && { echo "---- tail $f"; tail -n 40 "$f"; }
    done
    if [[ -d $T/slurm/.snakemake/slurm_logs ]]; then
        find "$T/slurm/.snakemake/slurm_logs" -name '*.log' -type f | head -n 3 | while read -r f; do
            echo "---- tail $f"; tail -n 30 "$f"
        done
    fi
}

cleanup() {
    local rc=$? pid p
    trap - EXIT INT TERM HUP
    set +e
    if [[ -n $SLURMCTLD_PID ]] && kill -0 "$SLURMCTLD_PID" 2>/dev/null; then
        # SLURM_CONF points at the private cluster: this cancels nothing anywhere else
        scancel --quiet --user=root 2>/dev/null
        wait_until 30 no_active_jobs
    fi
    # snakemake answers SIGTERM by waiting for its running jobs (cancelled just above)
    [[ -n $RUN_PID ]] && stop_pid snakemake "$RUN_PID" 20
    [[ -n $SLURMD_PID ]] && stop_pid slurmd "$SLURMD_PID"
    [[ -n $SLURMCTLD_PID ]] && stop_pid slurmctld "$SLURMCTLD_PID"
    [[ -n $MUNGED_PID ]] && stop_pid munged "$MUNGED_PID"
    # anything still carrying this run's SLURM_CONF (job steps orphaned by a failure) is ours
    for p in /proc/[0-9]*; do
        pid=${p#/proc/}
        [[ $pid == "$$" || $pid == "$BASHPID" ]] && continue
        if tr '\0' '\n' 2>/dev/null < "$p/environ" | grep -qxF "SLURM_CONF=$SLURM_CONF"; then
            say "stopping leftover process $pid ($(tr '\0' ' ' 2>/dev/null < "$p/cmdline" | cut -c1-80))"
            kill -KILL "$pid" 2>/dev/null
        fi
    done
    ((rc == 0)) || dump_logs
    if [[ ${KEEP_SLURM_TEST_DIR:-0} == 1 ]]; then
        say "kept $T (daemons stopped)"
    else
        rm -rf "$T"
    fi
    exit "$rc"
}
trap cleanup EXIT
trap 'say "interrupted (SIGINT)"; exit 130' INT
trap 'say "terminated (SIGTERM)"; exit 143' TERM
trap 'say "hung up (SIGHUP)"; exit 129' HUP

# ------------------------------------------------------------------------ configuration
read -r PORT_CTLD PORT_SLURMD < <("$BIN/python" - <<'EOF'
import socket
socks = [socket.socket() for _ in range(2)]
for s in socks:
    s.bind(("127.0.0.1", 0))
print(*(s.getsockname()[1] for s in socks))
EOF
)
MEM_MB=$(awk '/^MemTotal:/ {printf "%d", $2 / 1024 * 0.9}' /proc/meminfo)
NCPU=$(nproc)
: > "$T/etc/plugstack.conf"
cat > "$SLURM_CONF" <<EOF
# private test cluster of tests/slurm/run_slurm_test.sh (deleted with $T)
ClusterName=ecmfatetest
SlurmctldHost=$NODE($ADDR)
SlurmctldPort=$PORT_CTLD
SlurmdPort=$PORT_SLURMD
# bind to the address the host name resolves to (checked above: loopback), never to INADDR_ANY
CommunicationParameters=NoCtldInAddrAny,NoInAddrAny
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$MUNGE_SOCKET
SlurmUser=root
SlurmdUser=root
StateSaveLocation=$T/state/ctld
SlurmdSpoolDir=$T/state/d
SlurmctldPidFile=$T/state/slurmctld.pid
SlurmdPidFile=$T/state/slurmd.pid
SlurmctldLogFile=$T/log/slurmctld.log
SlurmdLogFile=$T/log/slurmd.log
PlugStackConfig=$T/etc/plugstack.conf
# no cgroups needed
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
MpiDefault=none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SchedulerType=sched/backfill
# no slurmdbd: the profile's 'slurm-status-command: squeue' needs finished jobs kept long
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/none
MinJobAge=86400
ReturnToService=2
KillWait=5
NodeName=$NODE NodeAddr=$ADDR NodeHostname=$NODE CPUs=$NCPU RealMemory=$MEM_MB State=UNKNOWN
# the default partition is NOT the profile's one: a job that loses its partition lands in
# 'other' and the job check fails
PartitionName=other Nodes=ALL Default=YES MaxTime=INFINITE State=UP
PartitionName=$PARTITION Nodes=ALL Default=NO MaxTime=INFINITE State=UP
EOF
# The jobstep plugin (slurm-jobstep 0.6) drops every SLURM_* variable, SLURM_CONF included,
# before it calls srun inside a job; on a real cluster srun then finds /etc/slurm/slurm.conf.
# This wrapper, first on the jobs' PATH, gives srun the private configuration back.
printf '#!/bin/sh\nSLURM_CONF=%s exec %s "$@"\n' "$SLURM_CONF" "$(command -v srun)" > "$T/bin/srun"
chmod 755 "$T/bin/srun"

# -------------------------------------------------------------------------- daemons
chown munge:munge "$T/munge"
chmod 755 "$T/munge"
if ! mungekey --create --keyfile="$T/munge/munge.key" 2>/dev/null; then
    dd if=/dev/urandom of="$T/munge/munge.key" bs=1024 count=1 status=none
fi
chown munge:munge "$T/munge/munge.key"
chmod 600 "$T/munge/munge.key"
setpriv --reuid=munge --regid=munge --init-groups \
    munged --foreground --socket="$MUNGE_SOCKET" --key-file="$T/munge/munge.key" \
    --pid-file="$T/munge/munged.pid" --log-file="$T/log/munged.log" --seed-file="$T/munge/munged.seed" \
    --origin="$ADDR" > "$T/log/munged.out" 2>&1 &
MUNGED_PID=$!
munge_ok() { kill -0 "$MUNGED_PID" && munge -n -S "$MUNGE_SOCKET" | unmunge -S "$MUNGE_SOCKET"; }
wait_until 15 munge_ok || fail "munged did not come up"

slurmctld -D -f "$SLURM_CONF" > "$T/log/slurmctld.out" 2>&1 &
SLURMCTLD_PID=$!
ctld_ok() { kill -0 "$SLURMCTLD_PID" && scontrol ping | grep -q UP; }
wait_until 30 ctld_ok || fail "slurmctld did not come up"

slurmd -D -f "$SLURM_CONF" -N "$NODE" > "$T/log/slurmd.out" 2>&1 &
SLURMD_PID=$!
node_ok() { kill -0 "$SLURMD_PID" && sinfo -h -p "$PARTITION" -o %t | grep -qx idle; }
wait_until 60 node_ok || fail "slurmd did not register (sinfo: $(sinfo -h -o '%P %t' | tr '\n' ' '))"

out=$(timeout 60 srun -p "$PARTITION" -n1 hostname) || fail "srun hostname failed"
[[ $out == "$NODE" ]] || fail "srun hostname printed '$out', expected '$NODE'"
if command -v ss >/dev/null; then
    listen=$(ss -ltnpH 2>/dev/null | grep -E "pid=($MUNGED_PID|$SLURMCTLD_PID|$SLURMD_PID)," || true)
    [[ -n $listen ]] || fail "no listening socket of slurmctld/slurmd found with ss"
    if awk '{print $4}' <<<"$listen" | grep -qv '^127\.'; then
        fail "a daemon listens on a non-loopback address: $listen"
    fi
fi
say "cluster up: Slurm $(sinfo -V | awk '{print $2}'), node $NODE ($ADDR, $NCPU CPUs), ports" \
    "$PORT_CTLD/$PORT_SLURMD, partitions $(sinfo -h -o %P | tr '\n' ' '); plugin $PLUGIN; dir $T"

# ------------------------------------------------------------------ working copies
[[ ! -e $T/local && ! -e $T/slurm ]] || fail "bug: $T/local or $T/slurm exists before the copy"
mkdir "$T/src"
(cd "$ROOT" && git ls-files -co --exclude-standard -z |
    while IFS= read -r -d '' f; do [[ -f $f ]] && printf '%s\0' "$f"; done |
    tar --null -T - -cf -) | tar -xf - -C "$T/src"
cp -a "$T/src" "$T/local"
cp -a "$T/src" "$T/slurm"

# run_workflow NAME EXTRA_PATH SNAKEMAKE_ARGS...: run in $T/NAME, log to $T/NAME.log, set SECONDS_<NAME>
run_workflow() {
    local name=$1 extra_path=$2 dir=$T/$1 t0 rc=0
    shift 2
    t0=$(date +%s)
    # each copy imports its own snapshot of src/ (PYTHONPATH precedes the venv's editable install),
    # so both runs use identical code even while the repository is being edited
    (cd "$dir" && exec env PATH="$extra_path$BIN:$PATH" PYTHONPATH="$dir/src" MPLBACKEND=Agg \
        NUMBA_CACHE_DIR="$dir/.numba_cache" timeout --kill-after=30 "$TIMEOUT" "$BIN/snakemake" "$@") \
        > "$T/$name.log" 2>&1 &
    RUN_PID=$!
    wait "$RUN_PID" || rc=$?
    RUN_PID=""
    printf -v "SECONDS_${name^^}" '%d' $(($(date +%s) - t0))
    local secs_var="SECONDS_${name^^}"
    ((rc == 0)) || fail "$name run failed (exit $rc after ${!secs_var} s; 124/137: timeout), log $T/$name.log"
    say "$name run done in ${!secs_var} s"
}

say "local run: snakemake --cores $CORES ${SMOKE[*]}"
run_workflow local "" --cores "$CORES" "${SMOKE[@]}"
say "slurm run: snakemake --profile profiles/slurm ${SMOKE[*]} --slurm-no-account"
run_workflow slurm "$T/bin:" --profile profiles/slurm "${SMOKE[@]}" --slurm-no-account

# ---------------------------------------------------------------------------- checks
squeue --states=all -h -o '%i|%P|%k|%T' > "$T/jobs.txt"
"$BIN/python" "$T/src/tests/slurm/slurm_check.py" jobs "$T/jobs.txt" "$T/slurm.log" "$PARTITION" "${ARRAY_RULES[@]}" ||
    fail "Slurm job check"
"$BIN/python" "$T/src/tests/slurm/slurm_check.py" outputs "$T/local" "$T/slurm" ||
    fail "the Slurm run's outputs differ from the local run's"
say "PASSED in $(($(date +%s) - START)) s (local $SECONDS_LOCAL s, slurm $SECONDS_SLURM s)"
