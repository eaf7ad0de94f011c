#!/usr/bin/env bash
# `make demo`: the whole flow on this machine, with the commands a crew runs.
# Simulate a field run with a reference tracker over loopback, record it, build a dataset that
# mixes it with synthetic samples, train a short model, replay the run with it in Rerun.
set -euo pipefail
BIN=${BIN:-.venv/bin}
OUT=${DEMO_OUT:-demo-output}
DURATION=${DEMO_DURATION:-30}
PORT=${DEMO_PORT:-7410}  # 0: a free one
RECIPE=${DEMO_RECIPE:-configs/dataset/demo.yaml}
TRAIN=${DEMO_TRAIN:-configs/train/demo.yaml}
START=$SECONDS
rm -rf "$OUT" && mkdir -p "$OUT"
step() { printf '\n\033[1m[%3ds] %s\033[0m\n' $((SECONDS - START)) "$*"; }
wait_ready() {  # the recorder's ready file (docs/log-format.md) appears once it listens
  for _ in $(seq 300); do
    [ -e "$1" ] && return 0
    kill -0 "$RECORDER" 2>/dev/null || { echo "the recorder stopped before it was listening" >&2; exit 1; }
    sleep 0.1
  done
  echo "the recorder is not listening after 30 s" >&2
  exit 1
}

step "1/5 recording a ${DURATION} s field run (simulated robot -> UDP on loopback -> MCAP)"
READY="$OUT/recorder-ready.json"
"$BIN/recorder" record --out "$OUT/logs" --udp-port "$PORT" --bridge DEMO --cables C1,C2 --note "make demo" --no-status \
    --ready-file "$READY" &
RECORDER=$!
trap 'kill $RECORDER 2>/dev/null || true' EXIT
wait_ready "$READY"
PORT=$("$BIN/python" -c 'import json, sys; print(json.load(open(sys.argv[1]))["listen"][0]["port"])' "$READY")
"$BIN/recorder" simulate --to "127.0.0.1:${PORT}" --trajectory walk --duration "$DURATION"
kill -INT $RECORDER && wait $RECORDER
trap - EXIT
LOG=$(ls "$OUT"/logs/*.mcap | head -1)
"$BIN/recorder" info "$LOG"

step "2/5 building a dataset: the run's samples with reference pose + synthetic ones ($RECIPE)"
DATASET=$("$BIN/pipeline" build-dataset "$RECIPE" --log "$LOG" --store "$OUT/datasets")

step "3/5 training the pose network ($TRAIN) and promoting it"
MODEL=$("$BIN/training" fit --dataset "$DATASET" --config "$TRAIN" --store "$OUT/datasets" \
    --registry "$OUT/models" --logs "$OUT/training-logs" --promote --no-progress)

step "4/5 replaying the run through the network alone, the cascade and the random-start baseline"
# the simulated encoders: 1 tick of noise and 3 of bias (100,000 ticks/m), inclinometers 0.001 deg
"$BIN/replay" run "$LOG" --model champion --registry "$OUT/models" --out "$OUT/replay" --baseline \
    --length-noise-mm 0.032 --anchor-noise-mm 0.032 --inclination-noise-deg 0.001

step "5/5 the published experiment with this model"
"$BIN/replay" paper-experiment --registry "$OUT/models" --out "$OUT/paper" > /dev/null

step "done in $((SECONDS - START)) s"
cat <<DONE
  log            $LOG                  (Foxglove, or: $BIN/recorder info)
  dataset        $DATASET
  model          $MODEL                (registry $OUT/models: $BIN/training show champion --registry $OUT/models)
  recording      $OUT/replay/replay.rrd          open with: $BIN/rerun $OUT/replay/replay.rrd
  estimates      $OUT/replay/estimates.mcap      (Foxglove: overlay /squad/estimated_pose on /squad/reference_pose)
  per sample     $OUT/replay/samples.parquet
  summary        $OUT/replay/summary.json
  figure         $OUT/replay/errors.png
  paper report   $OUT/paper/report.md
DONE
