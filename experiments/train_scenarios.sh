#!/usr/bin/env bash
# Agents per scenario (issue 26): the shipped policy fine-tuned with PPO in highway-v0 (envpool),
# merge-v0 and roundabout-v0 (highway-env), then evaluated on the held-out evaluation stream
# and swept (--quick). Results: experiments/results/scenario_agents/ (its README.md has the
# numbers). Wall times on 2 cores shared with other jobs: highway-v0 452 s (1.1k env-steps/s),
# merge-v0 and roundabout-v0 about 45 and 25 env-steps/s.
#
# The merge-v0 and roundabout-v0 runs that made the committed policies were stopped by hand
# after 43 and 31 of their planned updates (their evaluations had settled); the checkpoints
# exported below (updates 10 and 20, RUN_DIR/evals/) do not depend on where a run stops,
# since the learning rate anneals over the planned --total-steps. Letting them finish costs
# about 2.3x and 2.6x the time.
# Usage: bash experiments/train_scenarios.sh [RUNS_DIR] [OUT]   (default runs/, experiments/results/scenario_agents)
set -euo pipefail
R=${1:-runs}
OUT=${2:-experiments/results/scenario_agents}
mkdir -p "$OUT"
train() { python -m experiments.train --no-progress --init-from jaxguard/assets/policy.msgpack \
          --gamma 0.95 --ent-coef 0.01 "$@"; }
export_ckpt() { cp "$1.msgpack" "$OUT/policy_$2.msgpack"; cp "$1.json" "$OUT/policy_$2.json"; }

# highway-v0 on envpool: 500k steps; the trainer's best (fastest evaluation with <= 6 % crashes)
train --backend envpool --env-id highway-v0 --lr 2e-4 --total-steps 500000 --run-dir "$R/hw_ft1"
export_ckpt "$R/hw_ft1/best" highway-v0
# merge-v0 on highway-env: 16 slots x 64 steps, evaluations of 64 drives every 10 updates
train --backend highway-env --env-id merge-v0 --num-envs 16 --num-steps 64 --total-steps 98304 \
    --lr 3e-4 --eval-every 10 --eval-episodes 64 --select-min-speed 20 --run-dir "$R/merge_ft1"
export_ckpt "$R/merge_ft1/evals/step000010240" merge-v0
# roundabout-v0 on highway-env (target speeds 0 / 8 / 16 m/s: no minimum speed to select on)
train --backend highway-env --env-id roundabout-v0 --num-envs 16 --num-steps 64 --total-steps 81920 \
    --lr 3e-4 --eval-every 10 --eval-episodes 64 --select-min-speed 0 --run-dir "$R/round_ft1"
export_ckpt "$R/round_ft1/evals/step000020480" roundabout-v0
# roundabout-v0, faster (the recommended agent, policy_roundabout-v0_ext): stage 2 with
# roundabout's high_speed_reward 0.2 -> 0.5 (stopped by hand after 25 of 32 updates; its update
# 24 is the start of stage 3), stage 3 as the shipped recipe's fast stage (gamma 0.85, no
# entropy bonus, constant lr), its update 15 exported: the fastest evaluation with <= 6 %
# crashes (its own best.msgpack, update 20, crashed 12.5 % on 64 drives)
fast='{"high_speed_reward": 0.5}'
python -m experiments.train --no-progress --backend highway-env --env-id roundabout-v0 \
    --env-config "$fast" --num-envs 16 --num-steps 64 --total-steps 32768 --gamma 0.95 --lr 2e-4 \
    --ent-coef 0.01 --eval-every 8 --eval-episodes 64 --select-min-speed 8 \
    --init-from "$OUT/policy_roundabout-v0.msgpack" --run-dir "$R/round_ft2"
python -m experiments.train --no-progress --backend highway-env --env-id roundabout-v0 \
    --env-config "$fast" --num-envs 16 --num-steps 64 --total-steps 20480 --gamma 0.85 --lr 3e-4 \
    --no-anneal-lr --ent-coef 0 --eval-every 5 --eval-episodes 64 --select-min-speed 8 \
    --init-from "$R/round_ft2/evals/step000024576.msgpack" --run-dir "$R/round_ft3"
export_ckpt "$R/round_ft3/evals/step000015360" roundabout-v0_ext

for id in highway-v0 merge-v0 roundabout-v0; do
  backend=$([ "$id" = highway-v0 ] && echo envpool || echo highway-env)
  python -m experiments.evaluate --policy "$OUT/policy_$id.msgpack" --backend "$backend" \
      --episodes 200 --out "$OUT/evaluate_$id.json"
  python -m experiments.sweep --policy "$OUT/policy_$id.msgpack" --backend "$backend" --quick \
      --no-progress --out "$OUT/sweep_${id}_quick"
done
# the extension drives roundabout-v0's own reward (0.2) back: the reward moves no crash or speed
python -m experiments.evaluate --policy "$OUT/policy_roundabout-v0_ext.msgpack" --backend highway-env \
    --env-config '{"high_speed_reward": 0.2}' --episodes 200 --out "$OUT/evaluate_roundabout-v0_ext.json"
python -m experiments.sweep --policy "$OUT/policy_roundabout-v0_ext.msgpack" --backend highway-env \
    --env-config '{"high_speed_reward": 0.2}' --quick --no-progress --out "$OUT/sweep_roundabout-v0_ext_quick"
# the shipped policy on the same streams, for comparison
python -m experiments.evaluate --env-id highway-v0 --episodes 200 --out "$OUT/evaluate_shipped_highway-v0.json"
for id in merge-v0 roundabout-v0; do
  python -m experiments.evaluate --env-id "$id" --backend highway-env --episodes 200 \
      --out "$OUT/evaluate_shipped_$id.json"
done
