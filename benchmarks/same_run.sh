#!/usr/bin/env bash
# Trains the same short serial run with two installs of dcrl side by side and compares their metrics.csv, every
# column but the wall time: a change that must keep behaviour bit for bit (a refactor) leaves them identical.
#   bash benchmarks/same_run.sh OLD_DCRL NEW_DCRL [OUT_DIR [FLAG...]]   e.g. /tmp/old-venv/bin/dcrl .venv/bin/dcrl
# FLAGs go to both runs' `dcrl train`, e.g. `--precision fp32` where the two installs' defaults differ.
set -euo pipefail
old=$1; new=$2; out=${3:-$(mktemp -d)}
mkdir -p "$out"
args=(train --serial --env FetchPush-v4 --strategy dcrl --preset single-worker --steps 3000 --eval-every 1000
      --seed 3 --progress-interval 30 "${@:4}")
"$old" "${args[@]}" --run-dir "$out/old" > "$out/old.log" 2>&1 &
"$new" "${args[@]}" --run-dir "$out/new" > "$out/new.log" 2>&1
wait
columns() { python3 -c "import csv,sys; r=list(csv.DictReader(open(sys.argv[1]))); [print({k: v for k, v in row.items() if k not in ('wall_seconds', 'episodes_per_second', 'updates_per_second')}) for row in r]" "$1"; }
if diff <(columns "$out/old/metrics.csv") <(columns "$out/new/metrics.csv"); then
  echo "identical: $(($(wc -l < "$out/new/metrics.csv") - 1)) epochs of metrics.csv (all but the wall time and rates)"
  columns "$out/new/metrics.csv"
else
  echo "DIFFERENT"; exit 1
fi
