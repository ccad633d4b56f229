#!/usr/bin/env bash
# Issue 16 §2: one-factor ablations of the exact `paper` preset on ISR (K = 2), 2 seeds per
# arm, 5e5 steps per trial, one core. Every arm is its own resumable `shieldkit experiment`
# directory under $OUT; the first pass runs seed 0 of every arm, the second adds seed 1, so an
# interrupted queue has the most informative trials first. Kill it at any time and run it
# again: finished trials are skipped and unfinished ones resume from their last checkpoint.
# `as_is` runs last in each pass: reports/paper_preset_isr/ already has a 7e5-step trial of it.
# Both cores: `SKIP="combined as_is" bash experiments/run_paper_regime.sh` and, beside it,
# `ONLY="combined as_is" bash experiments/run_paper_regime.sh`.
# The report is `python -m experiments.paper_regime $OUT reports/paper_regime`.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/paper_regime}
STEPS=${STEPS:-500000}
SHIELDKIT=${SHIELDKIT:-.venv/bin/shieldkit}

arm() {
    local name=$1 trials=$2
    shift 2
    # ONLY="a b" runs just these arms, SKIP="a b" all but these: two queues on two cores
    # split the arms between them (two full queues would wait for each other at every trial).
    if [ -n "${ONLY:-}" ] && [[ " $ONLY " != *" $name "* ]]; then
        return 0
    fi
    if [[ " ${SKIP:-} " == *" $name "* ]]; then
        return 0
    fi
    "$SHIELDKIT" experiment paper --preset paper --steps "$STEPS" --domains isr \
        --methods shielded --trials "$trials" --workers 1 --no-progress \
        --set checkpoint_every=25000 "$@" --out "$OUT/$name"
    local rc=$?
    # 1 is a finished experiment whose shields fail verification: a result, not an error.
    if [ "$rc" -gt 1 ]; then
        echo "arm $name stopped with exit $rc" >&2
        exit "$rc"
    fi
}

for trials in 1 2; do
    arm penalty10 "$trials" --set env.unsafe_reward=-10
    arm true_gradient "$trials" --set shield.stopgrad_denominator=false
    arm vector_steps "$trials" --set shield.update_unit=vector
    arm unsafe_draws "$trials" --set shield.unsafe_fraction=0.5
    # The best two of the first pass's seed 0: unsafe_draws (the only shield that learned) and
    # true_gradient (212 states, logits bounded).
    arm combined "$trials" --set shield.unsafe_fraction=0.5 --set shield.stopgrad_denominator=false
    arm as_is "$trials"
done
