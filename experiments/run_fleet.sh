#!/bin/sh
# The six training runs of reports/fleet (3 seeds x {shielded, unshielded}), in the background
# (about 45 min here with all six sharing 2 cores);
# logs and run directories under runs/fleet/. Then, for each seed S:
#   .venv/bin/python -m experiments.fleet_report evaluate --seed S
cd "$(dirname "$0")/.." || exit 2
mkdir -p runs/fleet
for seed in 0 1 2; do
  for mode in shielded unshielded; do
    flag=""; [ "$mode" = unshielded ] && flag="--unshielded"
    # One profiled run: cProfile slows the Python-level rollout, so the others run without it.
    [ "$mode-s$seed" = shielded-s0 ] && flag="--profile runs/fleet/shielded-s0.prof"
    nohup nice -n 5 .venv/bin/python examples/train_fleet.py --out runs/fleet/$mode-s$seed \
      --agents 32 --envs 8 --steps 100000 --rollout-steps 100 --batch-sequences 8 --updates 96 \
      --lr 3e-4 --shield-lr 3e-4 --entropy 0.01 --progress-reward 0.1 --seed $seed $flag \
      > runs/fleet/$mode-s$seed.log 2>&1 &
  done
done
