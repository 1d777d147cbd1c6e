# Sourced by the real-time run scripts (tools/bench/shadow_run.sh, tools/profile/realtime_run.sh)
# from the repository root: builds the release binaries of gaitd, gaitd-sim, gaitd-weights and
# the packages in the array $extra_packages, makes random weights of the paper's shapes in $weights, and sets the chrt
# prefixes $rt_daemon (SCHED_FIFO 80) and $rt_sim (70), empty where SCHED_FIFO is not permitted.
make -s setup
packages=(-p gaitd -p gaitd-sim -p gaitd-weights)
for p in "${extra_packages[@]}"; do packages+=(-p "$p"); done
cargo build --release -q "${packages[@]}"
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
