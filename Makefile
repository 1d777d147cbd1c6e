# The two commands: `make demo` (fetch MuJoCo if needed, build, run the simulator and the daemon
# in real time for 10 s, print a summary) and `make test` (everything the tests need, then the
# whole suite, formatting and lints).

CARGO ?= cargo
MUJOCO_LIB := third_party/mujoco/lib/libmujoco.so

.PHONY: all setup build demo test lint clean-ipc expert-eval bench shadow-run

all: build

setup: $(MUJOCO_LIB)

$(MUJOCO_LIB):
	tools/setup-mujoco.sh

build: setup
	$(CARGO) build --release --workspace --bins

demo: build
	target/release/gaitd-demo --duration 10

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

# Five minutes of the realtime profile in shadow mode against the simulator, at 330 Hz.
shadow-run: setup
	tools/bench/shadow_run.sh 300
