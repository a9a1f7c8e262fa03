#!/usr/bin/env bash
# The project's test command: lint, import contracts, type check, then the whole pytest suite. Installs what it needs.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
bash scripts/venv.sh
# cyclictest for the qualify test (rt-tests); best effort, the test says so when it is missing
if ! command -v cyclictest >/dev/null && command -v apt-get >/dev/null && [[ $(id -u) == 0 ]]; then
    apt-get install -y -qq rt-tests >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq rt-tests >/dev/null; } ||
        echo "warning: could not install rt-tests: tests/test_qualify.py's qualify run will skip" >&2
fi
.venv/bin/ruff check .
.venv/bin/lint-imports   # the layer contracts of docs/architecture.md ([tool.importlinter] in pyproject.toml)
.venv/bin/mypy           # core, model, control, runtime ([tool.mypy] in pyproject.toml)
# Compile the simulator's plant once before the tests (numba caches it in hil_sim/__pycache__; ~10 s):
# otherwise, on a fresh clone, the first tests that start a simulator process pay the compile inside
# their wall-clock timeouts (a daemon that arms 10-20 s late).
.venv/bin/python -c "from hil_sim.plant_bench import bench; bench(periods=10)"
.venv/bin/python -m pytest -q "$@"
