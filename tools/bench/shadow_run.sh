#!/usr/bin/env bash
# The planner's real-time acceptance run: the simulator and the daemon (shadow mode, the
# realtime profile, random weights of the paper's shapes) as separate processes at 330 Hz.
# Usage: tools/bench/shadow_run.sh [SECONDS] [extra gaitd args...]
# Each process is pinned to its own core and, where permitted, given SCHED_FIFO priority
# (daemon 80, simulator 70); the daemon's loop summary is printed at the end.
set -euo pipefail
cd "$(dirname "$0")/../.."
secs="${1:-300}"
shift || true
extra_packages=()
source tools/bench/realtime_setup.sh
prefix="gaitd-shadow-$$"
taskset -c 0 "${rt_sim[@]}" target/release/gaitd-sim --prefix "$prefix" \
    --scenario sim/scenarios/stand.toml --duration "$((secs + 5))" > /dev/null &
sim=$!
trap 'kill $sim 2>/dev/null || true; wait $sim 2>/dev/null || true' EXIT
taskset -c 1 "${rt_daemon[@]}" target/release/gaitd --prefix "$prefix" --mode shadow \
    --weights "$weights" --duration "$secs" "$@"
