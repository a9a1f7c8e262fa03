#!/usr/bin/env bash
# The project's test command: lint, then the whole pytest suite. Installs what it needs.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
bash scripts/venv.sh
.venv/bin/ruff check .
.venv/bin/python -m pytest -q "$@"
