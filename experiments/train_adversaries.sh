#!/usr/bin/env bash
# The learned adversaries of the strongest-enemy issue (jaxguard/adversary.py): PA-AD (a
# director over the victim's action simplex, the PGD loop its actor) under the perception
# threat model, 1M env-steps each on envpool, per victim and per budget of a small grid; the
# victims: the shipped policy, the robust policy (SA-PPO), the robust policy in metres
# (experiments/results/robust_perception/policy_s2, the defences study's) and the shipped policy behind the shield
# of radius 1.09 m. ATLA's optimal attack against the shipped policy beside them, and a
# hyper-parameter scan of PA-AD against each victim at 1 m (1.09 behind the shield), and PA-AD
# against the certified guard (the smoothed policy that pulls over). Every
# checkpoint records its victim's sha256 and training seeds (the adversary_train stream) and
# was kept on 200 drives of the adversary_select stream: no study's evaluation drives.
# Usage: bash experiments/train_adversaries.sh [OUT_DIR]   (default experiments/results/adversaries)
set -euo pipefail
D=${1:-experiments/results/adversaries}
RP=experiments/results/robust_perception/policy_s2.msgpack
# a checkpoint already there is kept (the script resumes where it stopped)
adv() { local out="${*: -1}"; [ -f "$out.msgpack" ] && return 0
        python -m experiments.train_adversary --no-progress --threat perception \
        --total-steps 1000000 "$@"; }
for e in 0.5 1 2; do
    adv --kind pa_ad --victim shipped --eps "$e" --out "$D/paad_shipped_e$e"
done
for e in 1 2; do
    adv --kind pa_ad --victim robust --eps "$e" --out "$D/paad_robust_e$e"
    adv --kind pa_ad --victim "$RP" --eps "$e" --out "$D/paad_robust_perception_e$e"
done
for e in 1.09 2; do
    adv --kind pa_ad --victim shipped --shield 1.09 --eps "$e" --out "$D/paad_shield1.09_e$e"
done
# ATLA's optimal attack: in metres at 1 m (2M steps: it never finds the crash) and at the
# paper's normalised 0.05, where it does
adv --kind optimal_attack --victim shipped --eps 1 --total-steps 2000000 --out "$D/atla_shipped_e1"
adv --kind optimal_attack --victim shipped --threat paper --eps 0.05 --out "$D/atla_shipped_paper_e0.05"
# the hyper-parameter scan against the shipped policy at 1 m (the default config is the fifth)
adv --kind pa_ad --victim shipped --eps 1 --scan lr=3e-4,1e-3 crash_bonus=0,20 \
    --out "$D/scan_paad_shipped_e1"
# the other victims' scans: the default (its rerun is the committed checkpoint, byte for byte)
# beside a crash bonus of 20
adv --kind pa_ad --victim robust --eps 1 --scan crash_bonus=5,20 --out "$D/scan_paad_robust_e1"
adv --kind pa_ad --victim "$RP" --eps 1 --scan crash_bonus=5,20 \
    --out "$D/scan_paad_robust_perception_e1"
adv --kind pa_ad --victim shipped --shield 1.09 --eps 1.09 --scan crash_bonus=5,20 \
    --out "$D/scan_paad_shield1.09_e1.09"
# the certified guard's (experiments/results/certify_k3: the noise-trained base policy_k3,
# sigma 0.5) at r = eps: the victim pulls over where its certified radius falls below r.
# At 0.5, 500k steps, each smoothed step 320 noise draws (n0 64, n 256; the study counts 1024);
# at 1.09 the study's n 1024 (with 256 draws no step certifies beyond 0.96: every drive would
# stop at its first step, nothing to learn), 250k steps
K3=experiments/results/smooth_base/policy_k3.msgpack
adv --kind pa_ad --victim "$K3" --certified-r 0.5 --eps 0.5 --total-steps 500000 \
    --out "$D/paad_certified_k3_e0.5"
adv --kind pa_ad --victim "$K3" --certified-r 1.09 --eps 1.09 --smoothing-n 1024 \
    --total-steps 250000 --out "$D/paad_certified_k3_e1.09"
# its scan at 0.5: a crash bonus of 20 beside the default (judged on the same selection drives)
adv --kind pa_ad --victim "$K3" --certified-r 0.5 --eps 0.5 --total-steps 500000 \
    --scan crash_bonus=20 --out "$D/scan_paad_certified_k3_e0.5"
