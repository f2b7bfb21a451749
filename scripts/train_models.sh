#!/usr/bin/env bash
# Retrain the shipped learned checkpoints with the exact commands recorded in their cards.
# The training world is the synthetic world of seed 1 (the demo's world is seed 0, so the demo
# evaluates the shipped models on data they never saw). Store: $LT3D_STORE (default ./data).
# Usage: scripts/train_models.sh [LT3D=.venv/bin/lt3d]
set -euo pipefail
LT3D=${LT3D:-.venv/bin/lt3d}
STORE=${LT3D_STORE:-data}
export LT3D_STORE=$STORE
WORLD=build/worlds/synth-seed1  # outside the store: its sources/ folder is the pipeline's
if [ ! -d "$STORE/datasets/synth-seed1" ]; then
  $LT3D synth "$WORLD" --scenes 10 --samples-per-scene 20 --seed 1
  $LT3D ingest nuscenes "$WORLD" --version v1.0-mini --name synth-seed1
fi
rm -rf build/models/centerpoint-lt3d
$LT3D train lidar centerpoint-lt3d --dataset synth-seed1 --split mini_train --val-split mini_val \
  --seed 0 --threads 2 --out build/models/centerpoint-lt3d
mkdir -p lt3d/models/weights/centerpoint-lt3d
cp build/models/centerpoint-lt3d/model.safetensors build/models/centerpoint-lt3d/card.json \
  lt3d/models/weights/centerpoint-lt3d/
rm -rf build/models/centernet-2d
$LT3D train camera-2d centernet-2d --dataset synth-seed1 --split mini_train --val-split mini_val \
  --seed 0 --threads 2 --out build/models/centernet-2d
mkdir -p lt3d/models/weights/centernet-2d
cp build/models/centernet-2d/model.safetensors build/models/centernet-2d/card.json \
  lt3d/models/weights/centernet-2d/
