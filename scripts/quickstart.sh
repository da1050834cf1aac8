#!/usr/bin/env bash
# Set up the environment (first run only) and train the quickstart agent on CartPole-v1.
# Extra arguments go to `simulus fit`, e.g. bash scripts/quickstart.sh --trainer.max_epochs 20
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh "atari,dmc"
exec .venv/bin/simulus fit --config configs/quickstart.yaml "$@"
