#!/usr/bin/env bash
# The saft-tiny GPU run of assets/vlm/README.md: trains saft-tiny (keeping, of the final weights and two
# snapshots, the one nearest the EPIC aim on the full evaluation sets), then the quick epic and policy
# experiments with those weights. A call returns at most 8 files, so the weights come back as files and
# everything else (logs, reports, results/) as stage.tgz, packed even when a job runs out of time.
#   bash bench/tiny_gpu.sh SECONDS [all | train | experiments | JOB...]
# SECONDS: what the call has left; JOBs as in gpu_job.sh. `train` then `experiments` in two calls on the same
# warm machine bring the weights back before the experiments start, should the machine be taken back.
set -u
left=${1:?seconds left in the call}; shift
final=${OUT:?}
stage=/tmp/stage
rm -rf "$stage" && mkdir -p "$stage"
train_job="saft_warp.tiny:300:--device+cuda:0+--images-per-task+2048+--variants+4+--batch+96+--steps+1000+--snapshots+0.5,0.75+--keep+aim+--sweep-states+48+--quiet+--out+/tmp/tiny/saft-tiny.safetensors"
experiment_jobs=(
  "saft_warp.experiments:170:epic+--quick+--vlm+saft-tiny+--out-dir+@OUT/results+--cache-dir+/tmp/expcache"
  "saft_warp.experiments:170:policy+--quick+--vlm+saft-tiny+--out-dir+@OUT/results+--cache-dir+/tmp/expcache"
)
case "${1:-all}" in
  all) jobs=("$train_job" "${experiment_jobs[@]}") ;;
  train) jobs=("$train_job") ;;
  experiments) jobs=("${experiment_jobs[@]}") ;;
  *) jobs=("$@") ;;
esac
# Leave 20 s to pack what came out.
OUT=$stage timeout $(( left - 20 )) bash "$(dirname "$0")/gpu_job.sh" "${jobs[@]}"
echo "gpu_job rc=$?"
cp /tmp/tiny/*.safetensors "$final/" 2>/dev/null
tar -C "$stage" --exclude='*.safetensors' -czf "$final/stage.tgz" .
ls -la "$final"
