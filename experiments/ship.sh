#!/usr/bin/env bash
# The shipped results from a finished -v1 protocol run (experiments/paper.toml): seed 0's policy of every method and
# env into models/, ppo_crop's last 20 episodes of collected properties into the package's crop_{fixed,dynamic}.json,
# a GIF of each of these policies driving the evaluation layout's first episode (the same start and goal for all) and
# one of the first of its ten episodes it fails or is pinned in (<method>_<env>_failed.gif, when one fails),
# ppo_crop's first episode on its own training env (ppo_crop_<env>_training_env.gif), and reports/paper/ (with the
# coefficient sweep). Run from the repository root:
#
#   experiments/ship.sh runs/paper runs/sweep1m runs/ppo_v1
#
# RUNS: the protocol's runs dir; SWEEP: the pilot sweep's train runs at the protocol's 1M-step budget
# (docs/training.md, "Penalty coefficients"); PPO: plain-PPO runs <PPO>/FixedObstacles and <PPO>/DynamicObstacles
# (seed 0, the protocol's budget and trainer defaults), shipped as models/ppo_{fixed,dynamic}.onnx. Both are made by
# `experiments/pilots.sh SWEEP PPO`.
set -euo pipefail
runs=${1:?usage: experiments/ship.sh RUNS SWEEP PPO}
sweep=${2:?usage: experiments/ship.sh RUNS SWEEP PPO}
ppo=${3:?usage: experiments/ship.sh RUNS SWEEP PPO}
methods="ppo_cost ppo_violation ppo_crop lppo"
evaluation="crop_verify/Evaluation-v1"
seed=1000  # the first evaluation episode of experiments/paper.toml

for env in Fixed Dynamic; do
    short=$(echo "$env" | tr '[:upper:]' '[:lower:]')
    for m in $methods; do
        install -m 644 "$runs/${env}Obstacles-v1/$m/seed0/policy.onnx" "models/${m}_${short}.onnx"
    done
    install -m 644 "$ppo/${env}Obstacles/policy.onnx" "models/ppo_${short}.onnx"
    crop_run="$runs/${env}Obstacles-v1/ppo_crop/seed0"
    if [ -f "$crop_run/properties.json" ]; then
        tmp=$(mktemp -d)
        crop-verify properties export "$crop_run" --format json --out "$tmp" --last-episodes 20 > /dev/null
        install -m 644 "$tmp"/*.json "crop_verify/data/properties/crop_${short}.json"
        rm -r "$tmp"
    else  # a run kept in git by experiments/keep.sh: the same export, made when it was kept
        install -m 644 "$crop_run/properties_last20.json" "crop_verify/data/properties/crop_${short}.json"
    fi
done

for env in fixed dynamic; do
    for m in ppo $methods; do
        rm -f "reports/paper/${m}_${env}_failed.gif"  # a policy that fails none of the ten gets none, not an old one
        crop-verify evaluate "models/${m}_${env}.onnx" --env "$evaluation" --episodes 10 --seed "$seed" \
            --gif "reports/paper/${m}_${env}.gif" --gif-failed "reports/paper/${m}_${env}_failed.gif" > /dev/null
    done
done

for env in Fixed Dynamic; do  # ppo_crop on its own training layout too (Table II-b's first episode)
    short=$(echo "$env" | tr '[:upper:]' '[:lower:]')
    crop-verify evaluate "models/ppo_crop_${short}.onnx" --env "crop_verify/${env}Obstacles-v1" --episodes 1 \
        --seed "$seed" --gif "reports/paper/ppo_crop_${short}_training_env.gif" > /dev/null
done

crop-verify report "$runs" --out reports/paper --sweep "$sweep"
(cd models && sha256sum ./*.onnx | sed 's#  \./#  #')
