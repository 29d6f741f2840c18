#!/usr/bin/env bash
# Builds here, on the CPU, what a fresh GPU machine would otherwise spend its first minutes on before the SAFT
# runs of bench/issues_gpu.sh: the gt policies of the EPIC sets' policy half (CartPole at 64 worlds and MountainCar
# at 9, the tuned preset, seed 0: the run folders issues_gpu.sh looks for) and the quick EPIC sets of CartPole,
# MountainCar and Reach (Reach's policy half comes from the sets' own short gt run, cached with them). ReposeCube's
# set is the 10,000 cube rotations, computed where it is used. About 15 minutes on 2 cores.
#   bash bench/issues_seed.sh [DEST]      # DEST: default .devwheels/seed (git-ignored), about 1.3 MB
# then carry DEST in the call that runs `SEED=DEST bash bench/issues_gpu.sh SECONDS saft`.
set -euo pipefail
cd "$(dirname "$0")/.."
dest=${1:-.devwheels/seed}
work=${WORK:-/tmp/issues-seed}
python -m saft_warp.experiments gt --cpu --device cpu --tasks cartpole,mountaincar --seeds 0 --presets tuned \
  --out-dir "$work" --cache-dir "$work/cache"
cartpole=$work/gt/runs/cartpole_gt_tuned_n64_s0
mountaincar=$work/gt/runs/mountaincar_gt_tuned_n9_s0
for task in cartpole mountaincar reach; do
  policy=()
  [[ $task == cartpole ]] && policy=(--gt-policy "$cartpole")
  [[ $task == mountaincar ]] && policy=(--gt-policy "$mountaincar")
  python -m saft_warp.eval epic --quick --device cpu --task "$task" --vlm saft-tiny "${policy[@]}" \
    --cache-dir "$work/cache" --out-dir "$work/eval"
done
# Run folders travel without TensorBoard files or locks; the sets and their gt runs as they are.
copy_run() { mkdir -p "$2" && cp "$1"/config.json "$1"/progress.csv "$1"/checkpoint_*.safetensors "$2/"; }
rm -rf "$dest" && mkdir -p "$dest/cache/gt_policies"
for run in "$cartpole" "$mountaincar"; do copy_run "$run" "$dest/gt/runs/$(basename "$run")"; done
for run in "$work"/cache/gt_policies/*/; do copy_run "$run" "$dest/cache/gt_policies/$(basename "$run")"; done
cp -r "$work/cache/eval_sets" "$dest/cache/"
echo "seed for bench/issues_gpu.sh in $dest ($(du -sh "$dest" | cut -f1)); the base model's EPIC here:"
python -c "import json, sys; [print(' ', f, round(json.load(open(f))['epic'], 4)) for f in sys.argv[1:]]" \
  "$work"/eval/eval/epic_*.json
