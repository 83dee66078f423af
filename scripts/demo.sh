#!/usr/bin/env bash
# The whole IPENS job on a generated rice plant: set up, generate, train ipens-lite, segment
# from the recorded clicks, lift, export organ point clouds and traits, compare with the truth.
# Every run writes new timestamped outputs under demo_data/; nothing is overwritten.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh
export PATH="$PWD/.venv/bin:$PATH"

scene=demo_data/rice
if [ ! -f "$scene/transforms.json" ]; then
  ipens-synth "$scene" --species rice --seed 0 --frames 48 --width 320 --height 240
fi
stamp=$(date +%Y%m%d-%H%M%S)
ns-train ipens-lite --data "$scene" --pipeline.prompts "$scene/prompts.json" \
  --vis tensorboard --output-dir demo_data/runs --timestamp "$stamp"
config="demo_data/runs/rice/ipens-lite/$stamp/config.yml"
export_dir="demo_data/export-$stamp"
ns-export ipens-traits --load-config "$config" --output-dir "$export_dir"
ipens-eval "$export_dir" "$scene" --output "$export_dir/eval"
echo
echo "Organ point clouds: $export_dir/instances/   trait table: $export_dir/traits.csv"
echo "Accuracy against the ground truth: $export_dir/eval/ (scatter plot traits_scatter.png)"
