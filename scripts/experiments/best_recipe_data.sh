#!/usr/bin/env bash
# Rebuild the best recipe's inputs on a fresh machine (docs/TRAINING.md §34–§42): the touch-guided expert's
# demonstrations with DART noise on the elastic gel, the hybrid manifest, the frozen tactile W_φ and the fine RGB
# trunk, all under data/cpu_touch_elastic. Every step is resumable and skips what is already there.
#
#     bash scripts/experiments/best_recipe_data.sh        # from the repository root; ~60 min on 2 cores
#
# Then `fit_aux.py --cells act,base` and `main_tables.py` train and evaluate the tables' rows.
set -euo pipefail
cd "$(dirname "$0")/../.."
export MUJOCO_GL="${MUJOCO_GL:-egl}"
PY=.venv/bin/python
D=data/cpu_touch_elastic
G=(--task all --seed 0 --preset cpu --out "$D" --workers 2 --dart-sigma-mm 5 --expert-sigma-mm 5,2
   --expert-search touch --gel shear+normal)
$PY -m dtlib generate --engine mujoco --episodes 100 "${G[@]}"
$PY -m dtlib generate --engine pybullet --episodes 25 "${G[@]}"
test -f "$D/hybrid.json" || $PY -m dtlib hybrid --sim "$D" --real "$D" --out "$D/hybrid.json"
test -f "$D/world_model_tactile/encoder.pt" ||
  $PY -m dtlib pretrain-world-model --preset cpu --data "$D" --out "$D/world_model_tactile" --skip-forecaster
test -f "$D/rgb_trunk_fine/resnet18.pt" ||
  $PY -m dtlib pretrain-rgb --preset cpu --data "$D/hybrid.txt" --out "$D/rgb_trunk_fine" --fine-mm 3
echo "best-recipe data ready in $D"
