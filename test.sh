#!/usr/bin/env bash
# Install into .venv (created if missing) and run the whole test suite, CPU only:   bash test.sh
# VENV=DIR uses another venv (.ci/run: a fresh .ci-venv); extra arguments go to pytest (e.g. -x, -k NAME).
set -euo pipefail
cd "$(dirname "$0")"
VENV=${VENV:-.venv}
bash install.sh "$VENV"
. "$VENV/bin/activate"
ruff check .                              # the style: pyproject.toml [tool.ruff], line length 110
MUJOCO_GL=egl python -m pytest -q "$@"
