# The two commands: `make demo` (fetch MuJoCo if needed, build, run the simulator and the daemon
# in real time for 20 s: stand up, then WALK with the trained weights in mppi mode on a speed
# ramp 0 -> 1.5 m/s, print per second and a summary) and `make test` (everything the tests need, then the
# whole suite, formatting and lints).

CARGO ?= cargo
MUJOCO_LIB := third_party/mujoco/lib/libmujoco.so

.PHONY: all setup build demo test lint clean-ipc expert-eval bench shadow-run profile readiness fuzz train

all: build

setup: $(MUJOCO_LIB)

$(MUJOCO_LIB):
	tools/setup-mujoco.sh

build: setup
	$(CARGO) build --release --workspace --bins

demo: build
	target/release/gaitd-demo

# Without incremental caches (2 GB on a fresh clone, of no use to a one-off run).
test: export CARGO_INCREMENTAL := 0
test: setup
	$(CARGO) fmt --all --check
	$(CARGO) build --workspace --bins
	$(CARGO) build -p gaitd-schema --no-default-features
	$(CARGO) test --workspace
	$(CARGO) clippy --workspace --all-targets -- -D warnings

# The expert's acceptance evaluation (about 7 minutes on 2 cores): tables, CSV and figures
# in tools/expert/results.
expert-eval: setup
	$(CARGO) build --release -p gaitd-expert
	target/release/gaitd-expert eval --out tools/expert/results

lint: setup
	$(CARGO) fmt --all --check
	$(CARGO) clippy --workspace --all-targets -- -D warnings

# The planner benchmarks in one table (FMA peaks, MLP kernels, plan latency of both profiles,
# the JAX reference on the same core); installs JAX into target/jax-venv the first time.
bench: setup
	tools/bench/jax/setup.sh
	$(CARGO) build --release -p gaitd-bench
	target/release/gaitd-bench --out tools/bench/results/bench.md

# The planner's real-time acceptance run: five minutes of the calibrated realtime profile in
# shadow mode against the simulator at 330 Hz, profiled (the same run as `make profile`):
# report in target/shadow-run, misses split by the stall probe.
shadow-run: setup
	tools/profile/realtime_run.sh 300 target/shadow-run

# Every cargo-fuzz target for FUZZ_SECONDS each (nightly and `cargo install cargo-fuzz`; see
# tools/fuzz/README.md). New inputs go to tools/fuzz/target/corpus; the committed seeds stay.
FUZZ_CARGO ?= cargo +nightly
FUZZ_SECONDS ?= 60
FUZZ_TARGETS := message_validation daemon_config weights_manifest weights_load

fuzz:
	$(FUZZ_CARGO) fuzz build --fuzz-dir tools/fuzz
	for t in $(FUZZ_TARGETS); do \
		mkdir -p tools/fuzz/target/corpus/$$t && \
		$(FUZZ_CARGO) fuzz run --fuzz-dir tools/fuzz $$t $(CURDIR)/tools/fuzz/target/corpus/$$t \
			$(CURDIR)/tools/fuzz/corpus/$$t -- -max_total_time=$(FUZZ_SECONDS) || exit 1; \
	done

# Five minutes of the daemon (shadow mode) and the simulator in real time, recorded by
# gaitd-profile: report, CSV and figures in target/profile.
profile: setup
	tools/profile/realtime_run.sh 300 target/profile

# The hardware-in-the-loop readiness suite against the real processes (release build): report in
# target/readiness (readiness.md, readiness.json); exits non-zero if a check fails. Where
# SCHED_FIFO is permitted the processes run as the units run them: daemon FIFO 80 on CPU 1,
# simulator FIFO 79 on CPU 0. Deadlines lost while the stall probe saw the machine itself stall
# are excused, and reported as such; the controller's own misses all count.
readiness: setup
	$(CARGO) build --release -p gaitd -p gaitd-sim -p gaitd-weights -p gaitd-readiness
	target/release/gaitd-readiness --out target/readiness --excuse-stalls \
	    $$(chrt -f 80 true 2>/dev/null && echo --rt-priority 80 --daemon-cpu 1 --sim-cpu 0)

# Trains the dreamer from scratch (collect, behaviour cloning, DAgger, dynamics, reward, value,
# export, report) into a new directory, TRAIN_OUT (default target/train/run-<unix time>); it
# never touches the committed weights/trained. See tools/train/README.md. It ends within
# TRAIN_BUDGET_MIN minutes of its start, the build included: on a slower machine the DAgger
# rounds stop where one more and the stages after them would not fit (0: every round).
TRAIN_STAMP := $(shell date +%s)
TRAIN_OUT ?= target/train/run-$(TRAIN_STAMP)
TRAIN_BUDGET_MIN ?= 60
train: setup
	$(CARGO) build --release -p gaitd-train -p gaitd -p gaitd-sim
	target/release/gaitd-train run --preset full --out $(TRAIN_OUT) \
	    $(if $(filter-out 0,$(TRAIN_BUDGET_MIN)),--deadline $$(( $(TRAIN_STAMP) + 60 * $(TRAIN_BUDGET_MIN) )))
	target/release/gaitd-train evaluate --run $(TRAIN_OUT)
