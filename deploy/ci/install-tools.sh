#!/usr/bin/env bash
# Tools the tests run (Debian packages): `prometheus` and `promtool`, Docker Compose v1's
# `docker-compose` (it reads and checks compose files without a Docker engine), and `chromium`,
# the headless browser tests/services/learner/console drives through Playwright (Debian's build, never
# `playwright install`). A no-op when they are on PATH; otherwise apt-get (needs root, as on CI).
set -euo pipefail
missing=()
command -v prometheus >/dev/null 2>&1 && command -v promtool >/dev/null 2>&1 || missing+=(prometheus)
command -v docker-compose >/dev/null 2>&1 || missing+=(docker-compose)
command -v chromium >/dev/null 2>&1 || missing+=(chromium)
if [[ ${#missing[@]} -eq 0 ]]; then
    exit 0
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
command -v prometheus >/dev/null && command -v promtool >/dev/null && command -v docker-compose >/dev/null
command -v chromium >/dev/null
echo "installed ${missing[*]}"
