#!/usr/bin/env bash
# The robust base policy of issue 25 ("a robust policy at full speed"): SA-PPO in the
# perception threat model's geometry plus noise augmentation at the smoothing σ, fine-tuned
# from the shipped policy, three seeds.
#   --sa-threat perception --sa-eps 2.5: the inner PGD moves only the other vehicles' x, y, vx,
#       vy, in metres and m/s, ε_train = 2.5 ≈ 2.3× the budget to defend (the shipped policy's
#       ε50 under perception, 1.09), ramped from 0 over the first 80 % of the updates;
#   --noise-coef 1 --noise-sigma 0.5: the noise-stability regulariser at the smoothing σ
#       (κ_noise = 1: the pilot of experiments/train_smooth.sh kept 24.8 m/s at κ 1, 23.4 at 3);
#   γ 0.95, lr 2e-4 annealed (the shipped curriculum's careful stage);
#   the best checkpoint by the targets themselves on the selection seeds only
#       (>= 25 m/s, <= 5 % crashes; the training's greedy evaluations).
# Held-out judgement: experiments/results/robust_perception/README.md.
# Usage: bash experiments/train_robust_perception.sh [RUNS_DIR] [SEEDS...]
set -euo pipefail
R=${1:-runs/robust_perception}
shift || true
SEEDS=("${@:-0 1 2}")
for s in ${SEEDS[@]}; do
    python -m experiments.train --no-progress --seed "$s" \
        --sa-coef 0.3 --sa-threat perception --sa-eps 2.5 --sa-eps-warmup 0.8 \
        --noise-coef 1 --noise-sigma 0.5 --noise-draws 4 --noise-threat perception \
        --gamma 0.95 --lr 2e-4 --select-min-speed 25 --select-max-crash 0.05 \
        --total-steps 819200 --init-from jaxguard/assets/policy.msgpack --run-dir "$R/s$s"
done
