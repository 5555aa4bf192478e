#!/bin/sh
# Install Debian's headless-capable Chromium for the browser test (tests/reliability/test_browser.py).
# Idempotent: does nothing when a chromium binary is already on PATH. Needs root (CI runs as root).
# Usage: scripts/install-chromium.sh        (exit 0 when chromium is available afterwards)
set -eu
for b in chromium chromium-browser; do
    if command -v "$b" >/dev/null 2>&1; then
        echo "install-chromium: $(command -v "$b") already installed"
        exit 0
    fi
done
if [ "$(id -u)" != "0" ]; then
    echo "install-chromium: chromium is missing and this is not root; run as root: apt-get install -y chromium" >&2
    exit 1
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq --no-install-recommends chromium fonts-dejavu-core >/dev/null
command -v chromium >/dev/null 2>&1 || { echo "install-chromium: chromium still not on PATH" >&2; exit 1; }
echo "install-chromium: $(command -v chromium) installed ($(chromium --version 2>/dev/null || echo '?'))"
