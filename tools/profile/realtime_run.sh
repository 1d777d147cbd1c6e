#!/usr/bin/env bash
# A real-time run profiled: the simulator and the daemon (shadow mode, realtime planner
# profile, random weights of the paper's shapes) set up as in tools/bench/shadow_run.sh, with
# gaitd-profile recording the daemon's telemetry for SECONDS.
# Usage: tools/profile/realtime_run.sh [SECONDS] [OUT_DIR] [gaitd-profile args...]
#   e.g. tools/profile/realtime_run.sh 300 target/profile-5min
#        tools/profile/realtime_run.sh 300 target/profile-now --compare target/profile-5min/profile.json
# Exits with gaitd-profile's exit code (1: a regression against --compare).
set -euo pipefail
cd "$(dirname "$0")/../.."
secs="${1:-300}"
out="${2:-target/profile}"
shift 2 || shift $#
extra_packages=(gaitd-profile)
source tools/bench/realtime_setup.sh
prefix="gaitd-profile-$$"
logs="$out/logs"
mkdir -p "$logs"
# The profiler's ports exist before the daemon's: a port connecting later makes iceoryx2
# allocate inside the daemon's loop, which the daemon would (rightly) count. The peers outlive
# the profiler's recording; a signal then stops each cleanly.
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
