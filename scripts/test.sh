#!/usr/bin/env bash
# Lint, format check, type check and the whole test suite (about 8 minutes on 2 cores; the ten
# slowest tests are listed at the end, to keep it under 10).
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=${MUJOCO_GL:-egl}
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/mypy
.venv/bin/python -m pytest "$@"
