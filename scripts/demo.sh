#!/usr/bin/env bash
# The main job on the embedded default world: generate the synthetic benchmark (once), print
# its statistics, score the random and oracle baselines on val_unseen, then run the sim and
# agent nodes over (loopback) DDS on DEMO_EPISODES episodes with the shipped checkpoint,
# recording every topic to a rosbag2 bag, recompute the metrics from the bag alone, and
# echo the first episode's /progress from the bag.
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

EPISODES="${DEMO_EPISODES:-10}"
"$PY" -m selfmon_ros.evaluate --split "$SPLIT" --max-episodes "$EPISODES" --bag "$OUT/bag"
"$PY" -m selfmon_ros.evaluate --from-bag "$OUT/bag"
echo "demo.sh: /progress of the first episode, from the bag (ros2 topic echo /progress shows the same live):"
"$PY" -m selfmon_ros.bag "$OUT/bag" --topic /progress --count 8

echo "demo.sh: trajectories and the bag in $OUT"
