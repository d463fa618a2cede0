#!/usr/bin/env bash
# Make `prometheus` and `promtool` available for tests/deploy (Debian's package). A no-op when
# both are already on PATH; otherwise apt-get (needs root, as on CI).
set -euo pipefail
if command -v prometheus >/dev/null 2>&1 && command -v promtool >/dev/null 2>&1; then
    exit 0
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq --no-install-recommends prometheus >/dev/null
command -v prometheus >/dev/null && command -v promtool >/dev/null
echo "installed $(prometheus --version 2>&1 | head -n 1)"
