#!/usr/bin/env bash
# The training runs that experiments/ship.sh needs besides the protocol's (experiments/paper.toml), on pilot seed
# 101 for the sweep and seed 0 for the shipped plain-PPO policies, two at a time, resumable:
#
#   experiments/pilots.sh runs/sweep1m runs/ppo_v1
#
# SWEEP: the penalty-coefficient sweep of docs/training.md ("Penalty coefficients"): plain PPO as the reference,
# ppo_cost at cost_coef 0.3 / 1 / 3 and ppo_crop at violation_coef 0.3 / 1 / 3, FixedObstacles-v1, 1M steps.
# PPO: plain PPO on each training env, seed 0, 1M steps (models/ppo_{fixed,dynamic}.onnx).
# A finished run (its `done` file) is skipped; a started one continues from its checkpoint (--resume).
set -euo pipefail
sweep=${1:?usage: experiments/pilots.sh SWEEP PPO}
ppo=${2:?usage: experiments/pilots.sh SWEEP PPO}
jobs=${JOBS:-2}
steps=${STEPS:-1000000}  # STEPS=4096 for a quick check of the script
fixed="crop_verify/FixedObstacles-v1"

runs() {  # one line per run: OUT then the train options
    echo "$sweep/ppo --env $fixed --method ppo --seed 101"
    for c in 0.3 1 3; do
        echo "$sweep/ppo_cost_$c --env $fixed --method ppo_cost --cost-coef $c --seed 101"
        echo "$sweep/ppo_crop_$c --env $fixed --method ppo_crop --violation-coef $c --seed 101"
    done
    for env in Fixed Dynamic; do
        echo "$ppo/${env}Obstacles --env crop_verify/${env}Obstacles-v1 --method ppo --seed 0"
    done
}

train() {  # OUT OPTIONS...: skip a finished run, resume a started one
    out=$1; shift
    if [ -e "$out/done" ]; then echo "skip $out"; return; fi
    resume=(); [ -e "$out/config.json" ] && resume=(--resume)
    crop-verify train "$@" --steps "$steps" --out "$out" --quiet "${resume[@]}" && echo "done $out"
}
export -f train; export steps

runs | xargs -P "$jobs" -L 1 bash -c 'train "$@"' _
