#!/usr/bin/env bash
# A base policy for randomized smoothing (the certified guard, python -m experiments.certify):
# one `experiments.train` stage on envpool fine-tuned from the shipped policy with the
# noise-stability regulariser κ_noise · E_η KL(sg π(x) ‖ π(x + η)) (jaxguard/sappo.py), η the
# smoothing noise of the perception threat model at σ = 0.5 m and m/s (the certify study's
# default), 4 draws per state; as the shipped curriculum's careful stage otherwise (γ 0.95,
# entropy 0.01, lr 2e-4 annealed). κ_noise = 3 from a pilot of 204 800 steps each at κ = 1
# (selection states: 1.6 % abstain, 96.4 % certified at r = 0.1; greedy evaluation 4.3 %
# crashes, 24.8 m/s) and κ = 10 (0.4 %, 98.9 %; but 26 % crashes, 23.0 m/s): the PILOT lines.
# The best checkpoint is picked on the selection seeds as every run's (>= 23.5 m/s, <= 6 %):
# k3's is 245 760 steps in (5.9 % crashes, 23.5 m/s on the selection seeds).
# 2 cores shared with other long runs: see experiments/results/smooth_base/README.md for the
# wall times.
# Usage: bash experiments/train_smooth.sh [RUNS_DIR] [pilot]   (default runs/smooth)
set -euo pipefail
R=${1:-runs/smooth}
NOISE=(--noise-sigma 0.5 --noise-draws 4 --noise-threat perception)
train() { nice -n 10 python -m experiments.train --no-progress "${NOISE[@]}" --gamma 0.95 \
    --lr 2e-4 --init-from jaxguard/assets/policy.msgpack "$@"; }
if [[ "${2:-}" == pilot ]]; then  # PILOT
    for k in 1 10; do  # PILOT
        train --noise-coef "$k" --total-steps 204800 --run-dir "$R/pilot_k$k"  # PILOT
    done  # PILOT
fi
train --noise-coef 3 --total-steps 819200 --run-dir "$R/k3"
# the same at κ = 6 (run beside k3, in parallel): where the trade-off goes with a stronger pull
train --noise-coef 6 --total-steps 819200 --run-dir "$R/k6"
