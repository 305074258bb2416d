#!/usr/bin/env bash
# Ship trained policies: export the actor of each run's best.pt to baselines/policies/, evaluate them as Table 3
# (100 episodes per seed, seed s = the model trained with seed s), then write the model cards with that evaluation.
#
#   bash scripts/ship_policies.sh MODEL RUN_PREFIX SEED [SEED ...]
#   bash scripts/ship_policies.sh scalar runs/scalar_fast_s 0 1 2      # runs/scalar_fast_s0/best.pt, ...
#
# Writes baselines/policies/{MODEL}_s{SEED}.pt and .md, eval/results/{MODEL}.json and .md. Extra arguments for
# baselines/export_policy.py (e.g. --commit for runs that predate td3.py recording it) go in EXPORT_ARGS.
set -euo pipefail
cd "$(dirname "$0")/.."
model=$1 prefix=$2
shift 2
py=.venv/bin/python
for seed in "$@"; do
  # shellcheck disable=SC2086
  $py baselines/export_policy.py "${prefix}${seed}/best.pt" "baselines/policies/${model}_s${seed}" ${EXPORT_ARGS:-}
done
$py eval/evaluate.py --policy "baselines/policies/${model}_s{seed}.pt" --episodes "${EPISODES:-100}" --seeds "$@" \
  --json "eval/results/${model}.json" --md "eval/results/${model}.md"
for seed in "$@"; do
  # shellcheck disable=SC2086
  $py baselines/export_policy.py "${prefix}${seed}/best.pt" "baselines/policies/${model}_s${seed}" \
    --eval "eval/results/${model}.json" ${EXPORT_ARGS:-}
done
