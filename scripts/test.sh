#!/usr/bin/env bash
# Set up the environment (first run only, with every extra) and run the default test suite.
# Extra arguments go to pytest, e.g. bash scripts/test.sh -m slow
# The test files run in parallel (pytest-xdist, one file per worker at a time, so a module's
# fixtures are built once): one worker per CPU, at most 4 (each worker holds its own torch,
# and the tests run at one thread each: tests/conftest.py). SIMULUS_TEST_WORKERS=0 runs them
# in this process instead (e.g. for pdb).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh "dev,atari,dmc,craftax,minigrid,pixels,video"
export MUJOCO_GL="${MUJOCO_GL:-disabled}"
cpus="$(nproc 2>/dev/null || echo 1)"
workers="${SIMULUS_TEST_WORKERS:-$(( cpus < 4 ? cpus : 4 ))}"
exec .venv/bin/python -m pytest -q -n "$workers" --dist loadfile "$@"
