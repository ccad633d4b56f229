#!/bin/sh
# The training runs of reports/fleet, in the background; logs and run directories under runs/.
#   sh experiments/run_fleet.sh          phases 1-2 and unshielded MAPPO, 3 seeds (runs/fleet/;
#                                        about 45 min here with all six sharing 2 cores)
#   sh experiments/run_fleet.sh tune     phase 3 after it: 1.28e6 agent-steps more of each run,
#                                        the shielded ones inside their fixed certified shields
#                                        (runs/fleet_tuned/)
#   sh experiments/run_fleet.sh free     phases 1-2 with free moves (runs/fleet_free/, the
#                                        unshielded runs linked from runs/fleet/)
# Then, for each folder R and seed S:
#   .venv/bin/python -m experiments.fleet_report evaluate --seed S --runs R
cd "$(dirname "$0")/.." || exit 2
common="--agents 32 --envs 8 --rollout-steps 100 --batch-sequences 8 --updates 96 --lr 3e-4 \
  --entropy 0.01 --progress-reward 0.1"
case "${1:-train}" in
  train)
    mkdir -p runs/fleet
    for seed in 0 1 2; do
      for mode in shielded unshielded; do
        flag=""; [ "$mode" = unshielded ] && flag="--unshielded"
        # One profiled run: cProfile slows the Python-level rollout, so the others run without it.
        [ "$mode-s$seed" = shielded-s0 ] && flag="--profile runs/fleet/shielded-s0.prof"
        nohup nice -n 5 .venv/bin/python examples/train_fleet.py --out runs/fleet/$mode-s$seed \
          $common --steps 100000 --shield-lr 3e-4 --seed $seed $flag \
          > runs/fleet/$mode-s$seed.log 2>&1 &
      done
    done ;;
  tune)
    mkdir -p runs/fleet_tuned
    for seed in 0 1 2; do
      nohup nice -n 5 .venv/bin/python examples/train_fleet.py --out runs/fleet_tuned/shielded-s$seed \
        $common --steps 40000 --seed $seed \
        --init-policy runs/fleet/shielded-s$seed/policy.safetensors \
        --fixed-shield runs/fleet/shielded-s$seed/shield.safetensors \
        > runs/fleet_tuned/shielded-s$seed.log 2>&1 &
      nohup nice -n 5 .venv/bin/python examples/train_fleet.py --out runs/fleet_tuned/unshielded-s$seed \
        $common --steps 40000 --seed $seed --unshielded \
        --init-policy runs/fleet/unshielded-s$seed/policy.safetensors \
        > runs/fleet_tuned/unshielded-s$seed.log 2>&1 &
    done ;;
  free)
    mkdir -p runs/fleet_free
    for seed in 0 1 2; do
      ln -sfn ../fleet/unshielded-s$seed runs/fleet_free/unshielded-s$seed
      nohup nice -n 5 .venv/bin/python examples/train_fleet.py --out runs/fleet_free/shielded-s$seed \
        $common --steps 100000 --shield-lr 3e-4 --free-moves --seed $seed \
        > runs/fleet_free/shielded-s$seed.log 2>&1 &
    done ;;
  *) echo "usage: sh experiments/run_fleet.sh [train|tune|free]" >&2; exit 2 ;;
esac
