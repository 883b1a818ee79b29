#!/usr/bin/env bash
# A Ballista cluster of separate hosts on this machine, for benchmarks: each host a network
# namespace with its own address on one bridge (10.213.240.0/24; this namespace, where the
# client runs, is .1), its own loopback and its own executor work directory; files stay shared,
# as a job directory on a shared file system is. Needs root (or CAP_NET_ADMIN) and iproute2.
#
#   scripts/cluster-hosts.sh start N [BINARY]   scheduler on 10.213.240.2, N executors of one
#                                               slot on .3, .4, ...; prints the --cluster URL
#   scripts/cluster-hosts.sh stop               stops the processes, removes the hosts
#   scripts/cluster-hosts.sh stages             task-seconds per job and stage (RUST_LOG=info)
#
# State (pids, logs, work directories) lives in ${CAIAC_HOSTS_DIR:-/tmp/caiac-hosts}; stop
# removes only what start wrote there.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
STATE="${CAIAC_HOSTS_DIR:-/tmp/caiac-hosts}"
NET=10.213.240
BRIDGE=caiacbr0

stop() {
    if [[ -f "$STATE/pids" ]]; then
        while read -r pid; do kill "$pid" 2>/dev/null || true; done < "$STATE/pids"
        # A namespace and its veth go only once its last process has exited.
        while read -r pid; do
            for _ in $(seq 1 100); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
        done < "$STATE/pids"
        rm -f "$STATE/pids"
    fi
    if [[ -f "$STATE/hosts" ]]; then
        while read -r ns; do
            ip netns del "$ns" 2>/dev/null || true
            ip link del "caiacv${ns#caiac-host}" 2>/dev/null || true
        done < "$STATE/hosts"
        rm -f "$STATE/hosts"
    fi
    if [[ -f "$STATE/bridge" ]]; then
        ip link del "$(cat "$STATE/bridge")" 2>/dev/null || true
        rm -f "$STATE/bridge"
    fi
    if [[ -f "$STATE/work-dirs" ]]; then
        while read -r d; do rm -rf -- "$d"; done < "$STATE/work-dirs"
        rm -f "$STATE/work-dirs"
    fi
}

wait_port() {
    for _ in $(seq 1 600); do
        (exec 3<>"/dev/tcp/$1/$2") 2>/dev/null && return 0
        sleep 0.1
    done
    echo "$3 does not listen on $1:$2 after 60 s" >&2
    exit 1
}

start() {
    local n="$1" bin="${2:-${CARGO_TARGET_DIR:-$HOME/.cache/caiac/target}/debug/caiac}"
    [[ -x "$bin" ]] || { echo "no caiac binary at $bin; build it (cargo build -p caiac) or pass its path" >&2; exit 2; }
    [[ "$n" =~ ^[0-9]+$ && "$n" -ge 1 && "$n" -le 200 ]] || { echo "N must be 1..200 executors" >&2; exit 2; }
    mkdir -p "$STATE"
    stop
    ip link add "$BRIDGE" type bridge
    echo "$BRIDGE" > "$STATE/bridge"
    ip link set "$BRIDGE" up
    ip addr add "$NET.1/24" dev "$BRIDGE"
    for i in $(seq 0 "$n"); do
        local ns="caiac-host$i" veth="caiacv$i"
        ip netns add "$ns"
        echo "$ns" >> "$STATE/hosts"
        ip -n "$ns" link set lo up
        ip link add "$veth" type veth peer name eth0 netns "$ns"
        ip link set "$veth" master "$BRIDGE"
        ip link set "$veth" up
        ip -n "$ns" addr add "$NET.$((i + 2))/24" dev eth0
        ip -n "$ns" link set eth0 up
    done
    ip netns exec caiac-host0 "$bin" cluster scheduler --bind 0.0.0.0 --external-host "$NET.2" --port 50080 \
        > "$STATE/scheduler.log" 2>&1 &
    echo $! >> "$STATE/pids"
    wait_port "$NET.2" 50080 "the scheduler ($STATE/scheduler.log)"
    for i in $(seq 1 "$n"); do
        local addr="$NET.$((i + 2))" work="$STATE/work-host$i"
        mkdir -p "$work"
        echo "$work" >> "$STATE/work-dirs"
        ip netns exec "caiac-host$i" "$bin" cluster executor --scheduler "$NET.2:50080" --bind "$addr" \
            --vcores 1 --work-dir "$work" > "$STATE/executor$i.log" 2>&1 &
        echo $! >> "$STATE/pids"
    done
    # Ready when every executor's Flight port answers.
    for i in $(seq 1 "$n"); do
        wait_port "$NET.$((i + 2))" 50051 "executor $i ($STATE/executor$i.log)"
    done
    echo "df://$NET.2:50080"
}

# Task-seconds per Ballista job and stage from the executors' logs (start with RUST_LOG=info):
# each executor logs `Finished task : [TID JOB/STAGE.ATTEMPT/PARTITION.ATTEMPT] in TIME`.
stages() {
    sed 's/\x1b\[[0-9;]*m//g' "$STATE"/executor*.log | awk '
        match($0, /Finished task : \[TID [^]]*\] in [0-9.]+(s|ms|µs|ns)/) {
            split(substr($0, RSTART, RLENGTH), f, /[][ ]+/)
            split(f[5], id, "/"); split(id[2], st, "."); t = f[7]
            if (t ~ /ms$/) v = t / 1e3; else if (t ~ /µs$/) v = t / 1e6; else if (t ~ /ns$/) v = t / 1e9; else v = t + 0
            key = id[1] " stage " st[1]; sum[key] += v; n[key]++; job[id[1]] += v; all += v
        }
        END {
            for (k in sum) printf "%s: %.2f task-seconds over %d tasks\n", k, sum[k], n[k]
            for (j in job) printf "job %s: %.2f task-seconds\n", j, job[j]
            printf "all jobs: %.2f task-seconds\n", all
        }' | sort
}

case "${1:-}" in
    start) start "${2:?start N [BINARY]}" "${3:-}" ;;
    stop) stop ;;
    stages) stages ;;
    *) echo "usage: $0 start N [BINARY] | stop | stages   (from $ROOT)" >&2; exit 2 ;;
esac
