#!/usr/bin/env bash
# The paper's tables and Figure 3, one command each; sweep flags after the name pass through to every sweep:
#   bash experiments/reproduce.sh table1                 # here, 2 jobs at a time, 1 thread each
#   bash experiments/reproduce.sh all --cluster slurm --workers 40 --slurm-partition cpu
# Every job trains then evaluates into results/sweeps/paper/<job>/; a rerun skips what is complete, so an
# interrupted reproduction goes on where it stopped. The tables go to results/tables/ (markdown, JSON, PNG).
# Beyond the paper (not in `all`): `detector` (trident_mixture.py against the default, docs/detector.md) and
# `tasks` (Hopper, Walker2d, Ant: one 1M-step TRIDENT run each).
set -euo pipefail
cd "$(dirname "$0")/.."
what=${1:?usage: reproduce.sh table1|ablation|detection|figure3|all|detector|tasks [sweep flags]}
shift
MAIN="main=--attack fgsm none --episodes 200"                      # eps 0.15, p 0.3: the training attack
FIG3="fig3=--attack fgsm --episodes 10 --eps $(seq -s ' ' 0.01 0.01 0.20)"
ATTACKS="fgsm pgd random mad gaussian none"                           # every attack, for the repairs
BEYOND=("$MAIN" "noise=--attack random gaussian --episodes 200" "strong=--attack pgd mad adaptive --episodes 50"
        "project=--attack $ATTACKS --episodes 20 --correct project"
        "predict=--attack $ATTACKS --episodes 20 --correct predict"
        "noisecal=--attack fgsm pgd random mad gaussian none --episodes 20 --calibration-noise"  # noisy threshold
        "project_adaptive=--attack adaptive --episodes 20 --correct project"   # the repairs against the attack
        "predict_adaptive=--attack adaptive --episodes 20 --correct predict")  # that evades the detector
PIECES=()                                     # a piece removed or added: the detection goals (no repairs)
for e in "${BEYOND[@]}"; do case ${e%%=*} in main|noise|strong|noisecal) PIECES+=("$e") ;; esac; done
sweep() { python experiments/sweep.py --name paper "$@"; }
tables() { [[ " ${SWEEP_FLAGS} " == *" --dry-run "* ]] || python experiments/aggregate.py results/sweeps/paper "$@"; }
SWEEP_FLAGS="$*"

if [[ $what == table1 || $what == all ]]; then      # Table 1: TRIDENT 5 seeds, SB3 PPO 3 seeds
    sweep --scripts trident_ppo_lstm.py sb3_baseline.py --seeds 1 2 3 --evals "$MAIN" "$@"
    sweep --scripts trident_ppo_lstm.py --seeds 4 5 --evals "$MAIN" "$@"
    tables --only trident_ppo_lstm sb3_baseline --seeds 1 2 3 4 5 --labels main --out results/tables/table1 \
        --compare trident_ppo_lstm:sb3_baseline --curves
fi
if [[ $what == ablation || $what == all ]]; then    # Tables 2-3: TRIDENT vs the feed-forward ablation, 5 seeds
    sweep --scripts trident_ppo_lstm.py ff_ablation.py --seeds 1 2 3 4 5 --evals "$MAIN" "$@"
    tables --only trident_ppo_lstm ff_ablation --seeds 1 2 3 4 5 --labels main --out results/tables/table2 \
        --compare trident_ppo_lstm:ff_ablation --curves
fi
if [[ $what == detection || $what == all ]]; then   # 6.5.2: TRIDENT vs no detection head, 10 seeds
    sweep --scripts trident_ppo_lstm.py nodetect_ablation.py --seeds 1 2 3 4 5 6 7 8 9 10 --evals "$MAIN" "$@"
    tables --only trident_ppo_lstm nodetect_ablation --seeds 1 2 3 4 5 6 7 8 9 10 --labels main \
        --out results/tables/detection_head --compare trident_ppo_lstm:nodetect_ablation --curves
fi
if [[ $what == figure3 || $what == all ]]; then     # Figure 3: Table 1's models over eval eps 0.01..0.20
    sweep --scripts trident_ppo_lstm.py sb3_baseline.py --seeds 1 2 3 --evals "$MAIN" "$FIG3" "$@"
    sweep --scripts trident_ppo_lstm.py --seeds 4 5 --evals "$MAIN" "$FIG3" "$@"
    tables --only trident_ppo_lstm sb3_baseline --seeds 1 2 3 4 5 --labels fig3 --out results/tables/figure3 \
        --figure3 fig3
fi
if [[ $what == detector ]]; then    # beyond: the mixture against the default (Table 1's seeds 1-3); pieces off, on
    sweep --scripts trident_ppo_lstm.py --seeds 1 2 3 --evals "${BEYOND[@]}" "$@"
    python experiments/sweep.py --name detector --scripts trident_mixture.py --seeds 1 2 3 --evals "${BEYOND[@]}" "$@"
    for piece in attacks=fgsm eps-range=None noise-prob=0 attacks=fgsm+pgd+random+mad+adaptive; do  # 1 removed/added
        python experiments/sweep.py --name detector --scripts trident_mixture.py --grid $piece --seeds 1 \
            --evals "${PIECES[@]}" "$@"
    done
    [[ " ${SWEEP_FLAGS} " == *" --dry-run "* ]] || python experiments/aggregate.py results/sweeps/paper \
        results/sweeps/detector --only trident_ppo_lstm trident_mixture --seeds 1 2 3 --labels "${BEYOND[@]%%=*}" \
        --out results/tables/detector_seeds --compare trident_mixture__HalfCheetah-v5__default:trident_ppo_lstm
    D=results/sweeps/detector/trident_mixture__HalfCheetah-v5    # the side-by-side table: every model, then per arm
    [[ " ${SWEEP_FLAGS} " == *" --dry-run "* ]] || python experiments/detector_table.py \
        results/sweeps/paper/trident_ppo_lstm__HalfCheetah-v5__default__seed[123] ${D}__default__seed[123] \
        ${D}__{attacks,eps-range,noise-prob}=*__seed1 --out results/tables/detector
fi
if [[ $what == tasks ]]; then       # beyond: the terminating MuJoCo tasks, one 1M-step run each
    python experiments/sweep.py --name tasks --scripts trident_ppo_lstm.py --env-ids Hopper-v5 Walker2d-v5 Ant-v5 \
        --grid total-timesteps=1000000 --seeds 1 --evals "$MAIN" "$@"
    [[ " ${SWEEP_FLAGS} " == *" --dry-run "* ]] || python experiments/aggregate.py results/sweeps/tasks \
        --out results/tables/tasks
fi
