#!/usr/bin/env bash
# Rebuilds the bundled example store data/leftright-store (left-right world, thesis §2.7):
# 40 trials from each of three behaviour policies.
set -euo pipefail
cd "$(dirname "$0")"
rm -rf leftright-store
seed=1
for p in uniform leftish rightish; do
  isreplay simulate isreplay/LeftRight-v0 --policy "policies/behaviour-$p.json" --trials 40 \
    --store leftright-store --seed "$seed"
  seed=$((seed + 100))
done
