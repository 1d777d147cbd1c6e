#!/usr/bin/env bash
# Creates the virtual environment of the JAX reference planner at target/jax-venv (relative to
# the repository root) and installs tools/bench/jax/requirements.txt into it from PyPI.
# Idempotent: does nothing when the venv already holds exactly these requirements (their
# sha256 is recorded in target/jax-venv/.requirements.sha256 after a successful install).
# PYTHON selects the interpreter (default python3.11, else python3; 3.11 is what is pinned for).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../../.." && pwd)"
cd "$root"
venv=target/jax-venv
req=tools/bench/jax/requirements.txt
stamp="$venv/.requirements.sha256"
hash="$(sha256sum "$req" | cut -d' ' -f1)"
if [[ -x "$venv/bin/python" && -f "$stamp" && "$(cat "$stamp")" == "$hash" ]]; then
    exit 0
fi
if [[ -n "${PYTHON:-}" ]]; then
    python="$PYTHON"
elif command -v python3.11 >/dev/null; then
    python=python3.11
else
    python=python3
fi
command -v "$python" >/dev/null || { echo "jax setup: $python not found" >&2; exit 1; }
echo "jax setup: creating $venv with $("$python" --version 2>&1)" >&2
rm -f "$stamp"
mkdir -p target
"$python" -m venv "$venv"
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$req"
echo "$hash" >"$stamp"
echo "jax setup: installed $(grep -cvE '^\s*(#|$)' "$req") pinned packages into $venv" >&2
