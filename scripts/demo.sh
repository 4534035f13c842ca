#!/usr/bin/env bash
# Installs dcrl and runs a short real training run of the whole system on this machine: curriculum, learner and
# two actors as separate processes over loopback Zenoh (the embedded default). Extra arguments go to `dcrl train`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
exec .venv/bin/dcrl train --preset single-worker --env FetchReach-v4 --steps 6000 --eval-every 1000 --n-actors 2 "$@"
