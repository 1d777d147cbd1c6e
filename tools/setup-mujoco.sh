#!/usr/bin/env bash
# Fetches libmujoco 3.17.0 from the PyPI wheel `mujoco==3.17.0` into third_party/mujoco/lib
# (ignored by git). The build finds it through .cargo/config.toml (MUJOCO_DYNAMIC_LINK_DIR) and
# the binaries through an $ORIGIN-relative rpath, so no variable has to be set by the user.
# Idempotent: does nothing when the library is already there.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
version=3.17.0
lib="$root/third_party/mujoco/lib"
if [[ -f "$lib/libmujoco.so.$version" && -L "$lib/libmujoco.so" ]]; then
    exit 0
fi
python=${PYTHON:-python3}
command -v "$python" >/dev/null || { echo "setup-mujoco: python3 with pip is needed to fetch the MuJoCo wheel" >&2; exit 1; }
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
echo "setup-mujoco: fetching mujoco==$version from PyPI" >&2
"$python" -m pip download --quiet --no-deps --only-binary=:all: \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
    --python-version 3.11 --implementation cp \
    "mujoco==$version" -d "$tmp"
wheel=$(ls "$tmp"/mujoco-"$version"-*.whl)
"$python" - "$wheel" "$tmp/out" "$version" <<'PY'
import sys, zipfile, pathlib
wheel, out, version = sys.argv[1], pathlib.Path(sys.argv[2]), sys.argv[3]
name = f"mujoco/libmujoco.so.{version}"
out.mkdir(parents=True)
with zipfile.ZipFile(wheel) as z:
    (out / f"libmujoco.so.{version}").write_bytes(z.read(name))
PY
mkdir -p "$lib.partial"
mv "$tmp/out/libmujoco.so.$version" "$lib.partial/"
ln -sf "libmujoco.so.$version" "$lib.partial/libmujoco.so"
rm -rf "$lib"
mv "$lib.partial" "$lib"
echo "setup-mujoco: libmujoco $version in third_party/mujoco/lib" >&2
