#!/usr/bin/env bash
# The live node's rate, drops and latency: `stepp play` -> `stepp node` in a private
# loopback-only network namespace (root and `unshare -n`), at the recorded rate, queue of one.
# Usage: scripts/live_latency.sh MODEL [node flags...]   e.g.
#   scripts/live_latency.sh weights/all_ViT_small_input_700_big_nn_checkpoint_20240827-1935.pth \
#       --seeded-weights --size 224 --backend onnx
# Prints the node's summary (stdout); its status lines are in $OUT/node.err.
# The walk: a 60-frame 640x480 synthetic one at 10 Hz (made once, in $OUT, default /tmp/stepp-live).
set -euo pipefail
cd "$(dirname "$0")/.."
model=$1
shift
out=${OUT:-/tmp/stepp-live}
mkdir -p "$out"
cargo build -q --release
stepp=$PWD/target/release/stepp
[ -f "$out/walk640.mcap" ] || "$stepp" --quiet synth --frames 60 --size 640x480 --out "$out/walk640.mcap"
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp}"
unshare -n bash -c '
  set -eu
  ip link set lo up
  "$0" node --model "$1" "${@:3}" --image-topic /camera/image_raw \
    --depth-topic /camera/depth/image_raw --odom-topic /odom --status-s 2 2> "$2/node.err" &
  node=$!
  sleep 2
  "$0" --quiet play "$2/walk640.mcap" > /dev/null 2>&1
  sleep 3
  kill -INT $node
  wait $node
' "$stepp" "$model" "$out" "$@"
