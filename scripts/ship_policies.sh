#!/usr/bin/env bash
# Ship trained policies: export the actor of each run's best.pt to baselines/policies/, evaluate them as Table 3
# (100 episodes per seed, seed s = the model trained with seed s), then write the model cards with that evaluation.
#
#   bash scripts/ship_policies.sh MODEL RUN_PREFIX SEED [SEED ...] [-- EXPORT_ARGS ...]
#   bash scripts/ship_policies.sh scalar runs/scalar_fast_s 0 1 2      # runs/scalar_fast_s0/best.pt, ...
#
# Writes baselines/policies/{MODEL}_s{SEED}.pt and .md, results/{MODEL}.json and .md. Arguments after -- go
# to every baselines/export_policy.py call (e.g. --commit for runs that predate td3.py recording it, --note).
# EPISODES (default 100) sets the episodes per seed.
set -euo pipefail
cd "$(dirname "$0")/.."
model=$1 prefix=$2
shift 2
seeds=()
while [[ $# -gt 0 && $1 != "--" ]]; do seeds+=("$1"); shift; done
[[ $# -gt 0 ]] && shift
extra=("$@")
py=.venv/bin/python
for seed in "${seeds[@]}"; do
  $py baselines/export_policy.py "${prefix}${seed}/best.pt" "baselines/policies/${model}_s${seed}" "${extra[@]}"
done
$py eval/evaluate.py --policy "baselines/policies/${model}_s{seed}.pt" --episodes "${EPISODES:-100}" \
  --seeds "${seeds[@]}" --json "results/${model}.json" --md "results/${model}.md"
for seed in "${seeds[@]}"; do
  $py baselines/export_policy.py "${prefix}${seed}/best.pt" "baselines/policies/${model}_s${seed}" \
    --eval "results/${model}.json" "${extra[@]}"
done
