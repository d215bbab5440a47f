#!/usr/bin/env bash
# The robust (SA-PPO) policy's training recipe (issue 13): three stages of `experiments.train`
# on envpool from the shipped policy, each with SA-PPO's smoothness regulariser
# (κ = --sa-coef 0.3, ε_train = --sa-eps 0.05, 10 inner ℓ2 PGD steps; jaxguard/sappo.py), after
# the discount curriculum that made the shipped policy fast (experiments/train_shipped.sh):
#   R1  robustify: γ 0.95, lr 2e-4 annealed, ε_train ramped from 0 over the first half
#   R2  fast: γ 0.85, no entropy bonus, constant lr, full ε_train
#   R3  careful: as R1 at full ε_train; its best checkpoint (the fastest greedy evaluation
#       with >= 23.5 m/s and <= 6 % crashes on the selection seeds) is the candidate
# About 3.5 M env-steps: R1 1926 s (2 cores shared with a test suite and highway-env runs),
# R2 800 s, R3 539 s. The shipped robust.msgpack is R3's best checkpoint (20 480 steps into R3).
# Usage: bash experiments/train_robust.sh [RUNS_DIR]   (default runs/)
set -euo pipefail
R=${1:-runs}
SA=(--sa-coef 0.3 --sa-eps 0.05)
train() { python -m experiments.train --no-progress "${SA[@]}" "$@"; }
train --gamma 0.95 --lr 2e-4 --sa-eps-warmup 0.5 --total-steps 1000000 \
    --init-from jaxguard/assets/policy.msgpack --run-dir "$R/r1"
train --gamma 0.85 --ent-coef 0 --no-anneal-lr --sa-eps-warmup 0 --total-steps 1000000 \
    --init-from "$R/r1/last.msgpack" --run-dir "$R/r2"
train --gamma 0.95 --lr 2e-4 --sa-eps-warmup 0 --total-steps 1500000 \
    --init-from "$R/r2/last.msgpack" --run-dir "$R/r3" \
    --export jaxguard/assets/robust.msgpack --export-which best
