#!/usr/bin/env bash
# Trains the shipped models for one scenario and evaluates them, as done for the repo's bundles:
# the generic model, then DPM-V1 and DPM-V2 fine-tuned from it (in parallel), then
# `edgeroute evaluate` on the afternoon and evening periods with 5 seeds.
#
#   scripts/train_models.sh                                   # scenarios/default -> bundles/default
#   SCENARIO=scenarios/bench-lust-crop NAME=lust-crop scripts/train_models.sh
#
# Budgets are wall-clock minutes on the 2-core dev machine; override with GENERIC_MIN / PREF_MIN.
# GENERIC_EPISODES / PREF_EPISODES cap the episodes (default 2000, so the budget decides). With
# LR_END set, Adam's step size anneals linearly to it over the gradient steps the episode cap
# allows, so the cap must then be the episodes the run will reach (default: none, a constant step).
# The shipped bundles (feature spec 5, annealed) were trained both scenarios side by side with
#   LR_END=5e-5 GENERIC_EPISODES=270 PREF_EPISODES=90 GENERIC_MIN=90 PREF_MIN=90 scripts/train_models.sh
#   SCENARIO=scenarios/bench-lust-crop NAME=lust-crop LR_END=5e-5 GENERIC_EPISODES=360 PREF_EPISODES=120 \
#     GENERIC_MIN=90 PREF_MIN=90 scripts/train_models.sh
# SKIP_GENERIC=1 reuses runs/$NAME/generic.bundle.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=.venv/bin
SCEN=${SCENARIO:-scenarios/default}
NAME=${NAME:-default}
RUNS=runs/$NAME
GENERIC_MIN=${GENERIC_MIN:-30}
PREF_MIN=${PREF_MIN:-15}
GENERIC_EPISODES=${GENERIC_EPISODES:-2000}
PREF_EPISODES=${PREF_EPISODES:-2000}
LR_END=${LR_END:-none}
LR_ARGS=()
if [ "$LR_END" != none ]; then LR_ARGS=(--learning-rate-end "$LR_END"); fi
mkdir -p "$RUNS"
if [ "${SKIP_GENERIC:-0}" != 1 ]; then
  $BIN/edgeroute train generic --scenario "$SCEN" --out "$RUNS" --episodes "$GENERIC_EPISODES" --time-budget-min "$GENERIC_MIN" --seed 0 "${LR_ARGS[@]}" \
    --no-progress > "$RUNS/generic.log" 2>&1
fi
for model in dpm-v1 dpm-v2; do
  $BIN/edgeroute train preference --scenario "$SCEN" --from "$RUNS/generic.bundle" --model $model --out "$RUNS" \
    --episodes "$PREF_EPISODES" --time-budget-min "$PREF_MIN" --seed 1 "${LR_ARGS[@]}" --no-progress > "$RUNS/$model.log" 2>&1 &
done
wait
$BIN/edgeroute evaluate --scenario "$SCEN" --out "$RUNS/evaluation" --seeds "${EVAL_SEEDS:-5}" \
  --bundles "$RUNS/generic.bundle" "$RUNS/dpm-v1.bundle" "$RUNS/dpm-v2.bundle" > "$RUNS/evaluate.log" 2>&1
mkdir -p "bundles/$NAME" "docs/results/$NAME"
cp "$RUNS"/{generic,dpm-v1,dpm-v2}.bundle "bundles/$NAME/"
cp "$RUNS"/*.curves.csv "$RUNS"/*.curves.png "$RUNS"/*.train.json "docs/results/$NAME/"
rm -rf "docs/results/$NAME/evaluation" && cp -r "$RUNS/evaluation" "docs/results/$NAME/evaluation"
echo "bundles/$NAME and docs/results/$NAME updated"
