#!/usr/bin/env bash
# Tools tests/deploy runs (Debian packages): `prometheus` and `promtool`, and Docker Compose v1's
# `docker-compose` (it reads and checks compose files without a Docker engine). A no-op when
# they are on PATH; otherwise apt-get (needs root, as on CI).
set -euo pipefail
missing=()
command -v prometheus >/dev/null 2>&1 && command -v promtool >/dev/null 2>&1 || missing+=(prometheus)
command -v docker-compose >/dev/null 2>&1 || missing+=(docker-compose)
if [[ ${#missing[@]} -eq 0 ]]; then
    exit 0
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
command -v prometheus >/dev/null && command -v promtool >/dev/null && command -v docker-compose >/dev/null
echo "installed ${missing[*]}"
