#!/usr/bin/env bash
# SAC of both codes on one dataset, evaluated from the same start states, and the paired table.
#
#   tools/authors_parity/paired_sac.sh AUTHORS_DIR DATA_DIR DATASET_NAME OUT_DIR [SEEDS]
#
# SEEDS default "0 1 2 3 4". The authors' SAC: run_parity.sh (ALGOS=sac), evaluated by their own
# evaluate_policy on the suite's episode seeds (SEED_BASE=100000, the suite's EVAL_SEED). The suite's
# SAC: the paper preset, every seed one thread, then the length sweep (50 episodes, episode seeds
# 100000 + i). Precision: fp32 on both sides (the suite's "auto" is recorded in its config.json).
# Writes OUT_DIR/authors_sweep.csv, OUT_DIR/suite/sweeps/pendulum/length.csv and OUT_DIR/paired.md.
set -euo pipefail
AUTHORS=$(realpath "$1"); DATA=$(realpath "$2"); DS=$3; OUT=$(realpath -m "$4"); SEEDS=${5:-"0 1 2 3 4"}
HERE=$(dirname "$(realpath "$0")")
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
mkdir -p "$OUT"
ALGOS=sac SEED_BASE=100000 bash "$HERE/run_parity.sh" "$AUTHORS" "$DATA/pendulum/$DS" "$OUT" "$SEEDS"
robustbench train sac --preset paper --data-dir "$DATA" --dataset "$DS" --results-dir "$OUT/suite" \
  --seeds "${SEEDS// /,}" --eval-every 1000 --no-progress
robustbench sweep --env pendulum --param length --preset paper --data-dir "$DATA" --results-dir "$OUT/suite" --no-progress
python "$HERE/summarize.py" paired "$OUT/authors_sweep.csv" "$OUT/suite/sweeps/pendulum/length.csv" | tee "$OUT/paired.md"
