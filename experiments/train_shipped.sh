#!/usr/bin/env bash
# The shipped policy, as it was trained: a discount curriculum of five `experiments.train` runs on
# envpool (about 8 M env-steps, 77 minutes on 2 cores shared with other jobs). Each stage starts
# from the previous stage's last policy (--init-from: actor and critic, fresh optimiser).
#   1-2  fast and careless: γ 0.9, no entropy bonus, constant lr            (22.5 m/s, ~9 % crashes)
#   3    careful: γ 0.95, entropy 0.01, lr 2e-4 annealed to 0                 (22.2 m/s,  3 %)
#   4    faster again: γ 0.85, no entropy bonus, constant lr                 (25.9 m/s, 22 %)
#   5    careful again, exported: as stage 3                                  (26.0 m/s,  6 %)
# Usage: bash experiments/train_shipped.sh [RUNS_DIR]   (default runs/)
set -euo pipefail
R=${1:-runs}
train() { python -m experiments.train --no-progress "$@"; }
train --gamma 0.9 --ent-coef 0 --no-anneal-lr --total-steps 3000000 --run-dir "$R/e0g09"
# stage 2 was stopped by hand at 983 040 steps; with a constant lr that equals this shorter run
train --gamma 0.9 --ent-coef 0 --no-anneal-lr --total-steps 983040 \
    --init-from "$R/e0g09/last.msgpack" --run-dir "$R/e0g09b"
train --gamma 0.95 --lr 2e-4 --total-steps 1500000 --init-from "$R/e0g09b/last.msgpack" \
    --run-dir "$R/ft095"
train --gamma 0.85 --ent-coef 0 --no-anneal-lr --total-steps 1000000 \
    --init-from "$R/ft095/last.msgpack" --run-dir "$R/s1g085"
train --gamma 0.95 --lr 2e-4 --total-steps 1500000 --init-from "$R/s1g085/last.msgpack" \
    --run-dir "$R/s2g095" --export jaxguard/assets/policy.msgpack --export-which last
