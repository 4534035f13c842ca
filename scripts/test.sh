#!/usr/bin/env bash
# Installs dcrl with its development tools and runs the default test suite (the slow learning tests are left out:
# `scripts/test.sh -m slow` runs them). Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
exec .venv/bin/python -m pytest "$@"
