#!/usr/bin/env bash
# Installs gaitd and gaitd-sim as systemd services: the binaries into $PREFIX/bin, libmujoco
# into $PREFIX/lib/gaitd, the units into $UNITDIR and the configs into $SYSCONFDIR/gaitd (an
# existing config is kept). Run `make build` first, then this as root.
#   PREFIX (/usr/local), SYSCONFDIR (/etc), UNITDIR ($SYSCONFDIR/systemd/system),
#   PROFILE (release: which target/ build to install), DESTDIR (stage under another root).
# systemd is reloaded only for a real install into the default unit directory.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
PREFIX=${PREFIX:-/usr/local}
SYSCONFDIR=${SYSCONFDIR:-/etc}
UNITDIR=${UNITDIR:-$SYSCONFDIR/systemd/system}
PROFILE=${PROFILE:-release}
DESTDIR=${DESTDIR:-}
build="$root/target/$PROFILE"
bins=(gaitd gaitd-sim gaitd-profile gaitd-readiness gaitd-weights)
for b in "${bins[@]}"; do
    [[ -x "$build/$b" ]] || { echo "install: target/$PROFILE/$b is missing: run \`make build\` first" >&2; exit 1; }
done
lib=$(ls "$root"/third_party/mujoco/lib/libmujoco.so.* 2>/dev/null | head -n1 || true)
[[ -n "$lib" ]] || { echo "install: libmujoco is missing: run \`make setup\` first" >&2; exit 1; }
for b in "${bins[@]}"; do
    install -Dm755 "$build/$b" "$DESTDIR$PREFIX/bin/$b"
done
install -Dm644 "$lib" "$DESTDIR$PREFIX/lib/gaitd/$(basename "$lib")"
tmp=$(mktemp)
trap 'rm -f "$tmp"' EXIT
for u in gaitd.service gaitd-sim.service; do
    sed -e "s|/usr/local/|$PREFIX/|g" -e "s|/etc/gaitd/|$SYSCONFDIR/gaitd/|g" \
        "$root/tools/systemd/$u" > "$tmp"
    install -Dm644 "$tmp" "$DESTDIR$UNITDIR/$u"
done
etc="$DESTDIR$SYSCONFDIR/gaitd"
[[ -e "$etc/gaitd.toml" ]] || install -Dm644 "$root/daemon/gaitd.example.toml" "$etc/gaitd.toml"
[[ -e "$etc/sim-stand.toml" ]] || install -Dm644 "$root/sim/scenarios/stand.toml" "$etc/sim-stand.toml"
if [[ -z "$DESTDIR" && "$UNITDIR" == /etc/systemd/system && -d /run/systemd/system ]]; then
    systemctl daemon-reload
    echo "installed; start with: systemctl enable --now gaitd-sim gaitd"
else
    echo "installed into ${DESTDIR:-}$UNITDIR (systemd not reloaded)"
fi
