#!/usr/bin/env bash
# Set up the environment (first run only, with every extra) and run the default test suite.
# Extra arguments go to pytest, e.g. bash scripts/test.sh -m slow
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh "dev,atari,dmc,craftax,minigrid,pixels,video"
export MUJOCO_GL="${MUJOCO_GL:-disabled}"
exec .venv/bin/python -m pytest -q "$@"
