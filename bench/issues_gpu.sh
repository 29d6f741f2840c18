#!/usr/bin/env bash
# The GPU runs of the learning, SAFT-effect and trust issues, in phases that each fit one call, on one warm
# machine (after the bundle's parts: bench/README.md). Runs live in /tmp/exp (kept between calls on the machine),
# so a phase cut short by its time limit resumes in the next call: finished runs are reused, interrupted ones
# resumed from their last checkpoint. Each call packs what exists so far into $OUT/results.tgz.
#   bash bench/issues_gpu.sh SECONDS learn   # experiments gt (every task, 3 seeds), bench/concurrency.py
#   bash bench/issues_gpu.sh SECONDS saft    # experiments epic (5 seeds), sweep (saft-tiny's lr); SOAK=1: soak.py
#   bash bench/issues_gpu.sh SECONDS more    # experiments policy and labels
# SEED=DIR fills /tmp/exp from a carried folder first (gt policies, EPIC sets); SWEEP_TASKS: see the saft phase.
# DRY=1 runs each phase tiny on the CPU (checks the script here).
set -u
left=${1:?seconds left in the call}
phase=${2:?learn, saft or more}
here=$(cd "$(dirname "$0")" && pwd)
start=$(date +%s)
final=${OUT:-/tmp/out}
mkdir -p "$final"
if [[ ${DRY:-0} == 1 ]]; then
  size=(--tiny --device cpu); jobs=2; soak=(--device cpu --quick --env-steps 64 --out /tmp/exp/soak.json)
  concurrency=(--device cpu --quick --out /tmp/exp/concurrency.json)
  python=(python); root=$(cd "$here/.." && pwd)
else
  size=(--quick --device cuda:0); jobs=${JOBS:-6}; soak=(--device cuda:0 --out /tmp/exp/soak.json)
  concurrency=(--device cuda:0 --out /tmp/exp/concurrency.json)
  OUT=/tmp/layout bash "$here/gpu_job.sh" > /dev/null 2>&1  # lays the package out under /tmp/src, checks imports
  export PYTHONPATH=/tmp/src${PYTHONPATH:+:$PYTHONPATH}
  python=(python); root=/tmp/src
fi
export PYTHONUNBUFFERED=1
common=(--out-dir /tmp/exp --cache-dir /tmp/exp/cache --jobs "$jobs")  # the cache moves with the runs
find_gt_policies() {  # the gt experiment's seed-0 runs (paper world count, else 1024): the EPIC sets' policy half
  gt_policies=()
  local pair task n run
  for pair in cartpole:64 cartpole:1024 mountaincar:9 mountaincar:1024 reach:1024; do
    task=${pair%%:*}; n=${pair##*:}
    [[ ${DRY:-0} == 1 ]] && n=4
    [[ " ${gt_policies[*]} " == *" $task="* ]] && continue
    run=/tmp/exp/gt/runs/${task}_gt_tuned_n${n}_s0
    [[ -n $(ls "$run"/checkpoint_*.safetensors 2>/dev/null) ]] && gt_policies+=(--gt-policy "$task=$run")
  done
}

remaining() { echo $(( left - ($(date +%s) - start) - 25 )); }  # 25 s to pack
job() {  # NAME ARGS...: one experiment or benchmark under what time is left, its log beside the results
  local name=$1; shift
  local limit; limit=$(remaining)
  if (( limit < 20 )); then echo "=== $name: no time left"; return; fi
  echo "=== $name (limit ${limit}s) $*"
  (cd "$root" && timeout "$limit" "${python[@]}" "$@") > "/tmp/exp/$name.log" 2>&1
  echo "rc=$? after $(( $(date +%s) - start ))s"; tail -n 12 "/tmp/exp/$name.log"
}
# A lent machine can still hold an earlier session's /tmp/exp: runs of other code must not be reused or resumed.
code=$(cd "$here/.." && find saft_warp kernels -name '*.py' | LC_ALL=C sort | xargs cat | sha1sum | cut -c1-16)
if [[ -d /tmp/exp && $(cat /tmp/exp/code.sha1 2>/dev/null) != "$code" ]]; then
  echo "/tmp/exp holds runs of other code: moved to /tmp/exp.old.$(date +%s)"; mv /tmp/exp "/tmp/exp.old.$(date +%s)"
fi
mkdir -p /tmp/exp && echo "$code" > /tmp/exp/code.sha1
# SEED=DIR (a carried folder laid out like /tmp/exp: gt/runs/..., cache/eval_sets/...) fills in what the machine
# lacks, e.g. gt policies and EPIC sets built on a CPU, so a fresh machine spends its minutes on the SAFT runs.
if [[ -n ${SEED:-} ]]; then cp -rn "$SEED"/. /tmp/exp/ && echo "seeded /tmp/exp from $SEED: $(du -sh "$SEED" | cut -f1)"; fi
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null | tee /tmp/exp/gpu.txt
find_gt_policies
case $phase in
  learn)  # GT_WORLDS=1024: only the 1024-world cells (the paper's world counts of CartPole and MountainCar run on a CPU)
    # GT_TASKS=reach,repose: only those tasks
    worlds=(); [[ -n ${GT_WORLDS:-} ]] && worlds=(--worlds "$GT_WORLDS")
    [[ -n ${GT_TASKS:-} ]] && worlds+=(--tasks "$GT_TASKS")
    job gt -m saft_warp.experiments gt "${size[@]}" "${common[@]}" "${worlds[@]}"
    job concurrency "$here/concurrency.py" "${concurrency[@]}" ;;
  saft)  # epic with the sweep's rates where a sweep finished (else saft_warp.rl.models.ADAPTER_LR), then the sweep
    # SAFT_TASKS=reach,repose: only those tasks; CONCURRENCY=1: bench/concurrency.py first (a short one);
    # SWEEP_TASKS=reach,repose: the sweep on those tasks first, so that epic runs with its rates (the other tasks
    # keep their defaults), and no sweep after; SWEEP=0: epic only
    tasks=(); [[ -n ${SAFT_TASKS:-} ]] && tasks=(--tasks "$SAFT_TASKS")
    [[ ${CONCURRENCY:-0} == 1 ]] && job concurrency "$here/concurrency.py" "${concurrency[@]}" --runs 1,4,8 --iterations 5 --timeout 90
    [[ -n ${SWEEP_TASKS:-} ]] && job sweep -m saft_warp.experiments sweep "${size[@]}" --vlm saft-tiny "${common[@]}" --tasks "$SWEEP_TASKS" "${gt_policies[@]}"
    lrs=(); [[ -f /tmp/exp/sweep/sweep.json ]] && lrs=(--adapter-lrs /tmp/exp/sweep/sweep.json)
    job epic -m saft_warp.experiments epic "${size[@]}" --vlm saft-tiny "${common[@]}" "${tasks[@]}" "${gt_policies[@]}" "${lrs[@]}"
    [[ -z ${SWEEP_TASKS:-} && ${SWEEP:-1} == 1 ]] && job sweep -m saft_warp.experiments sweep "${size[@]}" --vlm saft-tiny "${common[@]}" "${tasks[@]}" "${gt_policies[@]}"
    [[ ${SOAK:-0} == 1 ]] && job soak "$here/soak.py" "${soak[@]}" --budget "$(( $(remaining) - 30 ))" ;;
  more)  # SAFT_TASKS=reach,repose: only those tasks; MORE="labels policy": these experiments, in this order
    lrs=(); [[ -f /tmp/exp/sweep/sweep.json ]] && lrs=(--adapter-lrs /tmp/exp/sweep/sweep.json)
    tasks=(); [[ -n ${SAFT_TASKS:-} ]] && tasks=(--tasks "$SAFT_TASKS")
    for experiment in ${MORE:-policy labels}; do  # every word checked before any experiment starts
      case $experiment in policy|labels) ;; *) echo "MORE: $experiment is not policy or labels" >&2; exit 2 ;; esac
    done
    for experiment in ${MORE:-policy labels}; do
      job "$experiment" -m saft_warp.experiments "$experiment" "${size[@]}" --vlm saft-tiny "${common[@]}" "${tasks[@]}" "${gt_policies[@]}" "${lrs[@]}"
    done ;;
  *) echo "unknown phase $phase" >&2; exit 2 ;;
esac
# Everything but checkpoints, TensorBoard files and caches comes back in one file: the runs' progress.csv and
# config.json too, so that a phase cut short still brings back the curves it has.
tar -C /tmp/exp --exclude='*.safetensors' --exclude='events.out.tfevents*' --exclude='cache' --exclude='*.lock' \
  -czf "$final/results.tgz" . && ls -la "$final"
