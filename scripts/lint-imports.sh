#!/usr/bin/env bash
# Checks the import contracts in pyproject.toml ([tool.importlinter]; docs/architecture.md, "Invariants").
# import-linter reads a package's files from where it is imported, and services/ and protocol/ become
# dcrl/services and dcrl/protocol only in an installed package (pyproject.toml's package-dir), so the check runs on
# a copy of the sources laid out as pip installs them.
set -euo pipefail
cd "$(dirname "$0")/.."
layout=$(mktemp -d)
trap 'rm -rf "$layout"' EXIT
cp -r dcrl "$layout/dcrl"
cp -r services "$layout/dcrl/services"
cp -r protocol "$layout/dcrl/protocol"
# From the copy: import-linter puts the working directory first on the path, and here it holds the sources.
root=$PWD
cd "$layout"
PYTHONPATH="$layout" "$root/.venv/bin/lint-imports" --no-cache "$root/pyproject.toml"
