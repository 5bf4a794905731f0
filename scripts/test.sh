#!/usr/bin/env bash
# Lint, format check, type check and the whole test suite, on two pytest workers (PYTEST_WORKERS),
# each taking whole files so that a module's shared app and page stay in one process, longest
# first (tests/durations.json; `scripts/test.sh --record-durations` rewrites it); the ten slowest
# tests are listed at the end, to keep the suite under 10 minutes on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=${MUJOCO_GL:-egl}
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/mypy
.venv/bin/python -m pytest -n "${PYTEST_WORKERS:-2}" --dist loadfile --no-loadscope-reorder "$@"
