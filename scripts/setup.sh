#!/usr/bin/env bash
# Set up the project in .venv: the CPU build of torch first (never a CUDA one), then the project.
#   scripts/setup.sh          the app and the library
#   scripts/setup.sh --dev    also tests, lint, type checking, the benchmarks' peers, Hugging Face
#                             datasets (a test reads an exported Parquet file with it), Ray (whose
#                             tests run `rune experiment` on a local Ray instance) and dm_control
#                             (the DeepMind Control tasks' tests)
set -euo pipefail
cd "$(dirname "$0")/.."

python=${PYTHON:-python3}
if ! "$python" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
    echo "setup: Python 3.11 or newer is needed (found $("$python" --version 2>&1)); set PYTHON=..." >&2
    exit 1
fi
[ -x .venv/bin/python ] || "$python" -m venv .venv
pip=(.venv/bin/python -m pip install --quiet --disable-pip-version-check)
# torch first, pinned: an unpinned torch may resolve to a multi-GB CUDA build.
.venv/bin/python -c 'import torch' 2>/dev/null || "${pip[@]}" torch==2.13.0
if [ "${1:-}" = "--dev" ]; then
    "${pip[@]}" -e '.[dev,bench,ray,datasets]'
else
    "${pip[@]}" -e .
fi

# System libraries for off-screen rendering (EGL) and, for the browser tests, Chromium.
# ldconfig's list is read whole first: `ldconfig -p | grep -q` stops reading at the first match,
# and under pipefail the writer's SIGPIPE would now and then count a library as missing.
libraries=$(ldconfig -p)
missing=()
grep -q 'libEGL.so.1' <<<"$libraries" || missing+=(libegl1 libgl1-mesa-dri)
grep -q 'libOSMesa' <<<"$libraries" || missing+=(libosmesa6)
[ "${1:-}" = "--dev" ] && ! command -v chromium >/dev/null && missing+=(chromium)
if [ ${#missing[@]} -gt 0 ]; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        apt-get update -qq && apt-get install -y -qq "${missing[@]}" >/dev/null
    else
        echo "setup: also install these system packages: sudo apt-get install -y ${missing[*]}" >&2
    fi
fi
