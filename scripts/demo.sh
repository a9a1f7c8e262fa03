#!/usr/bin/env bash
# The demo: installs what it needs, then runs `rtcontrol demo`.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
bash scripts/venv.sh
exec .venv/bin/rtcontrol demo "$@"
