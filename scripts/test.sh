#!/usr/bin/env bash
# The project's test command: lint, import contracts, type check, then the whole pytest suite. Installs what it needs.
# Arguments go to every pytest run (e.g. -m "not vcan_vm", -k ..., a test path).
#
# The suite runs in three parts (tests/conftest.py, `--part`), to fit 2 cores without letting load decide a result:
#   vm         the VM harness (tests/test_vcan_harness.py; lockstep inside, load-tolerant), in the background
#              from the start, beside the lint and the parallel part
#   parallel   the pure and lockstep tests, on 2 workers (pytest-xdist, whole files per worker)
#   wallclock  the tests that depend on wall-clock timing, serially, once the other two are done
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
bash scripts/venv.sh
# cyclictest for the qualify test (rt-tests); best effort, the test says so when it is missing
if ! command -v cyclictest >/dev/null && command -v apt-get >/dev/null && [[ $(id -u) == 0 ]]; then
    apt-get install -y -qq rt-tests >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq rt-tests >/dev/null; } ||
        echo "warning: could not install rt-tests: tests/test_qualify.py's qualify run will skip" >&2
fi
# Compile the simulator's plant once before the tests (numba caches it in hil_sim/__pycache__; ~10 s):
# otherwise, on a fresh clone, the first tests that start a simulator process pay the compile inside
# their wall-clock timeouts (a daemon that arms 10-20 s late).
.venv/bin/python -c "from hil_sim.plant_bench import bench; bench(periods=10)"

pytest=(.venv/bin/python -m pytest -q)
# exit status 5 is "no test selected" (the arguments select none of this part's tests): not a failure
part() { local rc=0; "${pytest[@]}" --part "$@" || rc=$?; [[ $rc == 5 ]] && rc=0; return $rc; }

vm_log=$(mktemp "${TMPDIR:-/tmp}/rtcontrol-test-vm.XXXXXX")
set -m  # the VM part gets a process group of its own, so that an early exit stops all of it (VM included)
part vm "$@" >"$vm_log" 2>&1 &
vm_pid=$!
set +m
trap 'kill -TERM -- -$vm_pid 2>/dev/null || true; rm -f "$vm_log"' EXIT

.venv/bin/ruff check .
.venv/bin/lint-imports   # the layer contracts of docs/architecture.md ([tool.importlinter] in pyproject.toml)
.venv/bin/mypy           # core, model, control, runtime ([tool.mypy] in pyproject.toml)

status=0
echo "== parallel part (pure and lockstep tests, 2 workers)"
part parallel -n 2 --dist loadfile "$@" || status=1
echo "== VM part (tests/test_vcan_harness.py, run in the background since the start)"
vm_status=0
wait "$vm_pid" || vm_status=$?
cat "$vm_log"
[[ $vm_status == 0 ]] || status=1
echo "== wall-clock part (serial, alone on the host)"
part wallclock "$@" || status=1
exit $status
