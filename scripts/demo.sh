#!/usr/bin/env bash
# The whole IPENS job on a generated rice plant, scored against the scene's truth twice from one trained field:
#   1. masks grown from the recorded clicks by the weight-free segmenter (no checkpoint needed), lifted;
#   2. the scene's true 2D masks through the `masks` segmenter, lifted: what a perfect 2D segmenter such as
#      SAM2 would feed the pipeline;
# and beside them the trait estimators alone, on the scene's true organ points (3D IoU 1 by construction).
# Set up, generate, train ipens-lite and segment + lift (1), lift again (2), export organ point clouds and
# traits of both, score both, print them side by side. Every run writes new timestamped outputs under
# demo_data/; nothing is overwritten.
set -euo pipefail
cd "$(dirname "$0")/.."
started=$(date +%s)
bash scripts/setup_env.sh
export PATH="$PWD/.venv/bin:$PATH"
stage() { echo "demo: $1 ($(( $(date +%s) - started )) s since start)"; }

scene=demo_data/rice
if [ ! -f "$scene/transforms.json" ]; then
  ipens-synth "$scene" --species rice --seed 0 --frames 48 --width 320 --height 240
fi
stamp=$(date +%Y%m%d-%H%M%S)
runs=demo_data/runs
common=(--data "$scene" --pipeline.prompts "$scene/prompts.json" --vis tensorboard --output-dir "$runs")
stage "training ipens-lite, then segmenting from the clicks and lifting"
ns-train ipens-lite "${common[@]}" --timestamp "$stamp-clicks"
stage "lifting the true masks into the same field"
ns-train ipens-lite "${common[@]}" --timestamp "$stamp-true-masks" \
  --load-dir "$runs/rice/ipens-lite/$stamp-clicks/nerfstudio_models" \
  --pipeline.segmenter masks --pipeline.masks-dir "$scene/gt/masks"
rows=()
for row in clicks true-masks; do
  stage "exporting and scoring the $row run"
  export_dir="demo_data/export-$stamp-$row"
  ns-export ipens-traits --load-config "$runs/rice/ipens-lite/$stamp-$row/config.yml" --output-dir "$export_dir"
  ipens-eval "$export_dir" "$scene" --output "$export_dir/eval" --quiet
  rows+=("$row=$export_dir/eval")
done
stage "scoring the trait estimators on the scene's true organ points"
ipens-eval "$scene/gt/surface.ply" "$scene" --output "demo_data/true-points-$stamp/eval" --quiet
rows+=("true-points=demo_data/true-points-$stamp/eval")
echo
echo "Columns: masks grown from the clicks; the true 2D masks; the scene's true 3D organ points (traits only)."
ipens-compare "$scene" "${rows[@]}"
echo
stage "done"
echo "Organ point clouds and trait tables: demo_data/export-$stamp-{clicks,true-masks}/ (instances/, traits.csv);"
echo "scatter plots of predicted against true traits: demo_data/export-$stamp-*/eval/traits_scatter.png"
