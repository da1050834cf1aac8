#!/usr/bin/env bash
# Create (or reuse) .venv and install Simulus with the given extras, pinned for CPU.
# Usage: bash scripts/setup_env.sh "dev,atari,dmc"
set -euo pipefail
cd "$(dirname "$0")/.."
extras="${1:-atari,dmc}"
python="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
    "$python" -m venv .venv
fi
stamp=".venv/.simulus-installed-$(echo "$extras" | tr ',' '-')"
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ] || [ constraints-cpu.txt -nt "$stamp" ]; then
    .venv/bin/python -m pip install -q --upgrade pip setuptools wheel
    # constraints-cpu.txt pins the CPU build of torch; the package itself asks for a range.
    .venv/bin/python -m pip install -q -c constraints-cpu.txt -e ".[${extras}]"
    touch "$stamp"
fi
