#!/usr/bin/env bash
# Install the project into a venv as the README says (torch==2.13.0 first, then the project with the
# test, LIBERO and video extras), creating it if missing:   bash install.sh [VENV_DIR, default .venv]
# quickstart.sh and test.sh run this first. The install is redone until one has finished (a stamp
# file), so an interrupted install is never mistaken for a working one.
set -euo pipefail
cd "$(dirname "$0")"
VENV=${1:-.venv}
STAMP="$VENV/.vla-moe-installed"
if [ ! -f "$STAMP" ] || [ pyproject.toml -nt "$STAMP" ]; then
    [ -x "$VENV/bin/python" ] || python3 -m venv "$VENV"
    "$VENV/bin/pip" install -q --upgrade pip
    "$VENV/bin/pip" install -q torch==2.13.0           # first: the CPU build we test with (any torch >= 2.4 works)
    "$VENV/bin/pip" install -q -e ".[test,libero,video]"
    touch "$STAMP"
fi
