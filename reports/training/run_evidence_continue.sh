#!/usr/bin/env bash
# Continuation of reports/training/run_evidence.sh (same runs, cramped_room unshielded moved
# before reward-aug for the time budget). The first two items wait for the two runs already
# going, so that at most 2 trainings run at a time.
cd /work/main
ROOT=runs/training
T=".venv/bin/shieldkit train"
Q="--preset quick --no-progress"
{
  echo "while kill -0 22236 2>/dev/null; do sleep 3; done"
  echo "while kill -0 22402 2>/dev/null; do sleep 3; done"
  for seed in 1 2 3 4; do echo "$T gridworld --layout isr --agents 2 --method unshielded --seed $seed --out $ROOT/isr/unshielded-seed$seed $Q"; done
  echo "$T overcooked --layout cramped_room --method unshielded --seed 0 --out $ROOT/cramped_room/unshielded-seed0 $Q"
  for seed in 0 1 2 3 4; do echo "$T gridworld --layout isr --agents 2 --method reward-aug --seed $seed --out $ROOT/isr/reward-aug-seed$seed $Q"; done
} | xargs -P 2 -I{} sh -c '{}'
