#!/usr/bin/env bash
# The paper's results from scratch, one command, resumable (run it again after a stop and it goes on):
#
#   experiments/paper.sh [RUNS]          # RUNS defaults to runs/
#
# 1. the protocol (experiments/paper.toml: 80 runs, trained, verified, evaluated) into RUNS/paper;
# 2. the penalty-coefficient sweep and the shipped plain-PPO runs (experiments/pilots.sh) into RUNS/sweep1m and
#    RUNS/ppo_v1;
# 3. models/, the CROP property sets, the GIFs and reports/paper/ from them (experiments/ship.sh).
# JOBS (default 2) runs that many trainings at once; about 4 h with 2 on a 2-core machine (benchmarks/README.md).
set -euo pipefail
runs=${1:-runs}
jobs=${JOBS:-2}
cd "$(dirname "$0")/.."
crop-verify experiment experiments/paper.toml --jobs "$jobs" --out "$runs/paper"
JOBS=$jobs experiments/pilots.sh "$runs/sweep1m" "$runs/ppo_v1"
experiments/ship.sh "$runs/paper" "$runs/sweep1m" "$runs/ppo_v1"
