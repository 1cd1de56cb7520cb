#!/usr/bin/env bash
# Stage the results of finished training runs in git, so that a protocol longer than a session survives on machines
# that keep only what is committed (runs/ is ignored, so this uses git add -f):
#
#   experiments/keep.sh runs/paper runs/sweep1m runs/ppo_v1 && git commit -m "runs: ..."
#
# For every run dir that holds a finished training (its `done` file) it stages every file but the trainer's
# checkpoint and the full CROP archive (properties.json, about 27 MB); a ppo_crop seed-0 run keeps the archive's last
# 20 episodes as properties_last20.json instead, which is what experiments/ship.sh installs. The top-level JSON files
# of each RUNS dir (experiment.json, cost_limits.json) are staged too. A run kept this way is skipped by the runner
# (or, if its verification or evaluation was not written yet, continued from there); a run not finished is left out
# and trained again from the start.
set -euo pipefail
[ $# -gt 0 ] || { echo "usage: experiments/keep.sh RUNS..." >&2; exit 2; }
for runs in "$@"; do
    [ -d "$runs" ] || { echo "experiments/keep.sh: no such dir: $runs" >&2; exit 2; }
    find "$runs" -maxdepth 1 -name '*.json' -exec git add -f {} +
    find "$runs" -name done -type f | while read -r done; do
        run=$(dirname "$done")
        if [ -f "$run/properties.json" ] && [ "$(basename "$run")" = seed0 ] \
            && [ "$(basename "$(dirname "$run")")" = ppo_crop ] && [ ! -f "$run/properties_last20.json" ]; then
            tmp=$(mktemp -d)
            crop-verify properties export "$run" --format json --out "$tmp" --last-episodes 20 > /dev/null
            mv "$tmp"/*.json "$run/properties_last20.json"
            rm -r "$tmp"
        fi
        find "$run" -maxdepth 1 -type f ! -name checkpoint.pt ! -name properties.json ! -name '.*' \
            -exec git add -f {} +
    done
done
git diff --cached --stat | tail -1
