#!/bin/sh
# Installs tribo on a rig PC as docs/operations.md describes: the binaries, the plugins,
# the rig's configs, the user, the systemd units and the tmpfiles line. It starts nothing.
# Run as root from the checkout:
#
#     sudo configs/install-rig.sh [BIN_DIR]     # BIN_DIR: target/release by default
#
# The deployment test runs this same script inside a systemd container.
set -eu
here=$(cd "$(dirname "$0")" && pwd)
bin=${1:-$here/../target/release}

install -m 0755 "$bin/tribod" "$bin/triboctl" "$bin/tribo-plant" "$bin/tribo-measure" "$bin/tribo-bridge" /usr/local/bin/
install -d -m 0755 /usr/local/lib/tribo/plugins
install -m 0644 "$bin/libtribo_plugin_coulomb.so" "$bin/libtribo_plugin_stribeck.so" \
    "$bin/libtribo_plugin_neuro_fuzzy.so" /usr/local/lib/tribo/plugins/
install -d -m 0755 /etc/tribo
install -m 0644 "$here/rig/tribod.toml" "$here/rig/tribo-plant.toml" "$here/rig/tribo-bridge.toml" /etc/tribo/
id -u tribo >/dev/null 2>&1 ||
    useradd --system --no-create-home --shell /usr/sbin/nologin tribo
install -m 0644 "$here/systemd/tribod.service" "$here/systemd/tribo-plant.service" \
    "$here/systemd/tribo-bridge.service" /etc/systemd/system/
# user:password lines and their roles (the lab's files), and this bridge's own password:
# kept if present.
[ -e /etc/tribo/zenoh-users ] || install -m 0600 -o tribo /dev/null /etc/tribo/zenoh-users
[ -e /etc/tribo/zenoh-roles.toml ] || install -m 0644 "$here/rig/zenoh-roles.toml" /etc/tribo/
[ -e /etc/tribo/zenoh-password ] || install -m 0600 -o tribo /dev/null /etc/tribo/zenoh-password
install -d -m 0755 /usr/local/share/doc/tribo
install -m 0644 "$here/../docs/operations.md" /usr/local/share/doc/tribo/
# The live view's layout, for the engineers' Foxglove app (docs/live-view.md).
install -d -m 0755 /usr/local/share/tribo/foxglove
install -m 0644 "$here/foxglove/tribo-rig1.json" /usr/local/share/tribo/foxglove/
install -m 0644 "$here/systemd/tribo-tmpfiles.conf" /etc/tmpfiles.d/tribo.conf
systemd-tmpfiles --create tribo.conf      # /tmp/iceoryx2, owned by tribo
systemctl daemon-reload
