#!/usr/bin/env bash
# Create or refresh .venv at the repo root and install the project into it (idempotent).
# Re-installs only when pyproject.toml changed since the last install.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
if ! python3 -c 'import venv, ensurepip' >/dev/null 2>&1; then
    apt-get update -qq && apt-get install -y -qq python3-venv
fi
# The optional compiled cyclic CAN path (setup.py, drivers/canopen402/_cyclic.c) needs a C compiler and
# Python's headers; install them only when missing. Without them the install still succeeds (the
# extension is optional) and the driver runs its pure-Python path.
if ! command -v cc >/dev/null 2>&1 || \
        ! python3 -c 'import os, sysconfig; assert os.path.exists(sysconfig.get_paths()["include"] + "/Python.h")' \
        >/dev/null 2>&1; then
    { apt-get update -qq && apt-get install -y -qq gcc python3-dev; } >/dev/null 2>&1 || \
        echo "venv.sh: no C compiler or Python headers: the cyclic CAN path runs as pure Python" >&2
fi
[[ -x .venv/bin/python ]] || python3 -m venv .venv
# re-install (and rebuild the extension) when the project's metadata or the C source changed
stamp=.venv/.installed-$(cat pyproject.toml setup.py drivers/canopen402/_cyclic.c | sha256sum | cut -c1-16)
if [[ ! -f $stamp ]]; then
    .venv/bin/python -m pip install -q --upgrade pip
    .venv/bin/python -m pip install -q -e ".[test]"
    rm -f .venv/.installed-*
    touch "$stamp"
fi
