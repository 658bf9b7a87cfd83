#!/usr/bin/env bash
# This project's side of the fidelity comparison (Pendulum, paper preset), on one thread per job.
#
#   tools/authors_parity/run_project.sh DATA_DIR DATASET_NAME RESULTS_DIR [SEEDS] [WHAT]
#
# SEEDS default 0,1,2 (trained as one vectorized model). WHAT (default "parity"):
#   parity     SAC and DR-SAC as the paper preset runs them (the authors' settings), learning curves
#              every 1000 steps and DR-SAC's diagnostics every 500, then the length sweep x1.0..x1.6
#   sac-facts  SAC with none of the authors' settings, then with each one alone
#   diagnosis  DR-SAC with SAC's target (oracle), with the VAE samples' mean (nominal_vae), at
#              delta 0.01, with the authors' VAE loss (vae_means), then facts-off
#   facts-off  DR-SAC with each of the authors' settings switched off in turn (time-outs as done,
#              EDAC init and clamp, AdamW, g's learning rate, 10k policy steps), then all of them
#   figure1a   Figure 1(a)'s four algorithms (SAC, DR-SAC, FQI, DDPG) on SEEDS (e.g. 0,1,2,3,4),
#              final policies only, then the length sweep x1.0..x1.6; ALGOS (default all four,
#              comma-separated) picks some, e.g. ALGOS=drsac to add DR-SAC's seeds to a sweep
# Completed runs are skipped, so a rerun continues where a killed one stopped.
set -euo pipefail
DATA=$1; DS=$2; RES=$3; SEEDS=${4:-0,1,2}; WHAT=${5:-parity}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
train() { robustbench train "$@" --preset paper --data-dir "$DATA" --dataset "$DS" --results-dir "$RES" \
            --seeds "$SEEDS" --eval-every 1000 --no-progress; }
OFF_ADAMW=(--option weight_decay=0)
OFF_INIT=(--option init=pytorch --option log_std_min=-5)
OFF_TIMEOUTS=(--timeouts-apart)
OFF_DUAL_LR=(--option dual_lr=5e-5)   # the paper's Table 2 value of g's learning rate
OFF_STEPS=(--steps 15000)             # max_train_steps read as policy steps (the VAE's 5k on top)
DIAG=(--option diagnose_every=500)
case $WHAT in
  parity)
    train sac
    train drsac "${DIAG[@]}"
    robustbench sweep --env pendulum --param length --preset paper --data-dir "$DATA" --results-dir "$RES" --no-progress
    ;;
  sac-facts)
    train sac "${OFF_ADAMW[@]}" "${OFF_INIT[@]}" "${OFF_TIMEOUTS[@]}"
    train sac "${OFF_ADAMW[@]}" "${OFF_INIT[@]}"          # time-outs as done only
    train sac "${OFF_INIT[@]}" "${OFF_TIMEOUTS[@]}"       # AdamW only
    train sac "${OFF_ADAMW[@]}" "${OFF_TIMEOUTS[@]}"      # EDAC init and clamp only
    ;;
  diagnosis)
    train drsac "${DIAG[@]}" --option target=oracle
    train drsac "${DIAG[@]}" --option target=nominal_vae
    train drsac "${DIAG[@]}" --delta 0.01
    train drsac "${DIAG[@]}" --option generative_model=vae_means
    bash "$0" "$DATA" "$DS" "$RES" "$SEEDS" facts-off
    ;;
  facts-off)
    train drsac "${DIAG[@]}" "${OFF_TIMEOUTS[@]}"
    train drsac "${DIAG[@]}" "${OFF_INIT[@]}"
    train drsac "${DIAG[@]}" "${OFF_ADAMW[@]}"
    train drsac "${DIAG[@]}" "${OFF_DUAL_LR[@]}"
    # the step count names no run: 15k-step runs go to a results directory of their own
    RES=$RES/steps15000 train drsac "${DIAG[@]}" "${OFF_STEPS[@]}"
    RES=$RES/steps15000 train drsac "${DIAG[@]}" "${OFF_TIMEOUTS[@]}" "${OFF_INIT[@]}" "${OFF_ADAMW[@]}" \
      "${OFF_DUAL_LR[@]}" "${OFF_STEPS[@]}"
    for dir in "$RES" "$RES/steps15000"; do
      robustbench sweep --env pendulum --param length --preset paper --data-dir "$DATA" --results-dir "$dir" --no-progress
    done
    ;;
  figure1a)
    IFS=, read -ra PICK <<< "${ALGOS:-sac,drsac,fqi,ddpg}"
    for algo in "${PICK[@]}"; do
      robustbench train "$algo" --preset paper --data-dir "$DATA" --dataset "$DS" --results-dir "$RES" \
        --seeds "$SEEDS" --no-progress
    done
    robustbench sweep --env pendulum --param length --preset paper --data-dir "$DATA" --results-dir "$RES" --no-progress
    ;;
  *) echo "WHAT: parity | sac-facts | diagnosis | facts-off | figure1a" >&2; exit 2 ;;
esac
