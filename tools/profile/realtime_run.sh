#!/usr/bin/env bash
# A real-time run profiled (`make profile`, `make shadow-run`): the simulator and the daemon
# as separate processes at 330 Hz, the daemon in shadow mode (the realtime planner profile,
# its budget calibrated at start-up, on random weights of the paper's shapes), each pinned to
# its own core with SCHED_FIFO where permitted (daemon 80 on CPU 1, simulator 70 on CPU 0),
# and gaitd-profile recording the daemon's telemetry for SECONDS beside a stall probe.
# Usage: tools/profile/realtime_run.sh [SECONDS] [OUT_DIR] [gaitd-profile args...]
#   e.g. tools/profile/realtime_run.sh 300 target/profile-5min
#        tools/profile/realtime_run.sh 300 target/profile-now --compare target/profile-5min/profile.json
#        GAITD_PLANNER_KERNEL=glam tools/profile/realtime_run.sh 300 target/shadow-glam
# Exits with gaitd-profile's exit code (1: a regression against --compare).
set -euo pipefail
cd "$(dirname "$0")/../.."
secs="${1:-300}"
out="${2:-target/profile}"
shift 2 || shift $#
make -s setup
cargo build --release -q -p gaitd -p gaitd-sim -p gaitd-weights -p gaitd-profile
weights=target/weights-random
if [ ! -f "$weights/manifest.toml" ]; then
    target/release/gaitd-weights random --out "$weights"
fi
rt_daemon=() rt_sim=()
if chrt -f 80 true 2>/dev/null; then
    rt_daemon=(chrt -f 80) rt_sim=(chrt -f 70)
else
    echo "$(basename "$0"): SCHED_FIFO not permitted here; running at normal priority" >&2
fi
prefix="gaitd-profile-$$"
logs="$out/logs"
mkdir -p "$logs"
# The profiler's ports exist before the daemon's: its LowCmd subscriber connecting later would
# make iceoryx2 allocate inside the daemon's loop, which the daemon would (rightly) count
# (telemetry subscribers do not: the daemon's telemetry thread owns that port). The peers
# outlive the profiler's recording; a signal then stops each cleanly.
target/release/gaitd-profile --prefix "$prefix" --duration "$secs" --out "$out" --wait-secs 30 "$@" &
profiler=$!
sleep 1
taskset -c 0 "${rt_sim[@]}" target/release/gaitd-sim --prefix "$prefix" \
    --scenario sim/scenarios/stand.toml --duration "$((secs + 60))" > "$logs/sim.log" 2>&1 &
sim=$!
taskset -c 1 "${rt_daemon[@]}" target/release/gaitd --prefix "$prefix" --mode shadow \
    --weights "$weights" --duration "$((secs + 40))" > "$logs/gaitd.log" 2>&1 &
daemon=$!
trap 'kill $profiler $daemon $sim 2>/dev/null || true; wait $profiler $daemon $sim 2>/dev/null || true' EXIT
rc=0
wait $profiler || rc=$?
kill -INT $daemon 2>/dev/null || true
wait $daemon || true
kill -INT $sim 2>/dev/null || true
wait $sim || true
trap - EXIT
echo "--- the daemon's own loop summary ($logs/gaitd.log)"
sed -n '/gaitd loop summary/,/rejected messages/p' "$logs/gaitd.log"
exit $rc
