#!/usr/bin/env bash
# End-to-end demo of what exists so far: generate the synthetic worlds (once), print their
# statistics, then run and score the random and oracle baselines on val_unseen.
# Results go to $DEMO_OUT (default: a new temporary folder, printed at the end).
set -euo pipefail

cd "$(dirname "${BASH_SOURCE[0]}")/.."

scripts/setup_env.sh
# shellcheck source=scripts/ros_env.sh
source scripts/ros_env.sh

PY=.venv/bin/python
SPLIT=val_unseen
OUT="${DEMO_OUT:-$(mktemp -d -t selfmon_demo.XXXXXX)}"
mkdir -p "$OUT"

"$PY" -m graph_sim generate --if-absent
"$PY" -m graph_sim stats

for baseline in random oracle; do
    "$PY" -m graph_sim "$baseline" --split "$SPLIT" --out "$OUT/$baseline.json"
    "$PY" -m graph_sim eval --split "$SPLIT" "$OUT/$baseline.json"
done

echo "demo.sh: trajectories in $OUT"
