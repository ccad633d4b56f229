#!/usr/bin/env bash
# Issue 16 §2: one-factor ablations of the exact `paper` preset on ISR (K = 2), and the
# paper's two baselines at that preset, 2 seeds per arm, 5e5 steps per trial, one core. Each
# trial is one `shieldkit train` run directory, $OUT/<arm>/runs/isr-<method>-s<seed>, as
# `shieldkit experiment` would lay it out; the first pass runs seed 0 of every arm, the second
# seed 1, so an interrupted queue has the most informative trials first. Kill it at any time
# and run it again: finished trials return at once and unfinished ones resume from their last
# checkpoint (every 25K steps).
# Run directories live in the ignored runs/ folder, which a new session's checkout does not
# have: finish a trial within the session, then regenerate the report, whose summary keeps
# every trial it has seen (`python -m experiments.paper_regime $OUT reports/paper_regime`);
# the queue skips the trials that summary has finished.
# SEEDS="1" runs only those seeds; ONLY="a b" just these arms, SKIP="a b" all but these.
# Two queues on two cores should split the arms (or seeds) between them: two full queues
# would train the same trial twice.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/paper_regime}
STEPS=${STEPS:-500000}
SEEDS=${SEEDS:-0 1}
REPORT=${REPORT:-reports/paper_regime}
SHIELDKIT=${SHIELDKIT:-.venv/bin/shieldkit}
PYTHON=${PYTHON:-.venv/bin/python}

# Trials the committed report has finished (their run directories are gone with the session
# that trained them): never trained again.
FINISHED=""
if [ -f "$REPORT/summary.json" ]; then
    FINISHED=$("$PYTHON" -m experiments.paper_regime --list-finished "$REPORT/summary.json") ||
        exit 2
fi

arm() {
    local name=$1 seed=$2 method=$3
    shift 3
    if [ -n "${ONLY:-}" ] && [[ " $ONLY " != *" $name "* ]]; then
        return 0
    fi
    if [[ " ${SKIP:-} " == *" $name "* ]]; then
        return 0
    fi
    local trial="isr-$method-s$seed"
    if grep -qxF "$name/$trial" <<<"$FINISHED"; then
        return 0
    fi
    echo "$(date -u +%FT%TZ) arm $name trial $trial"
    "$SHIELDKIT" train gridworld --layout isr --agents 2 --method "$method" --preset paper \
        --seed "$seed" --steps "$STEPS" --no-progress --set torch_threads=1 \
        --set checkpoint_every=25000 "$@" --out "$OUT/$name/runs/$trial"
    local rc=$?
    if [ "$rc" -ne 0 ]; then
        echo "arm $name seed $seed stopped with exit $rc" >&2
        exit "$rc"
    fi
}

for seed in $SEEDS; do
    arm penalty10 "$seed" shielded --set env.unsafe_reward=-10
    arm true_gradient "$seed" shielded --set shield.stopgrad_denominator=false
    arm vector_steps "$seed" shielded --set shield.update_unit=vector
    arm unsafe_draws "$seed" shielded --set shield.unsafe_fraction=0.5
    # The best two of the first pass's seed 0: unsafe_draws (the only shield that learned) and
    # true_gradient (212 states, logits bounded).
    arm combined "$seed" shielded --set shield.unsafe_fraction=0.5 \
        --set shield.stopgrad_denominator=false
    # Not a reading of the paper: combined's policy collapsed at 1.9e5 steps (seed 0), and
    # shieldkit's logit-level loss is what stops that collapse in the quick preset.
    arm combined_centered "$seed" shielded --set shield.unsafe_fraction=0.5 \
        --set shield.stopgrad_denominator=false --set mappo.center_coef=0.01
    # The paper's two baselines at the same preset: "reward above both baselines".
    arm unshielded "$seed" unshielded
    arm reward_aug "$seed" reward-aug
    # reports/paper_preset_isr/ already has a 7e5-step trial of the preset as is.
    arm as_is "$seed" shielded
done
