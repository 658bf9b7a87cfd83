#!/usr/bin/env bash
# The DR-SAC authors' code against this project on the same dataset and seeds (Pendulum).
#
#   tools/authors_parity/run_parity.sh AUTHORS_DIR DATASET_DIR OUT_DIR [SEEDS]
#
# AUTHORS_DIR: a checkout of the authors' repository (branch `submission`), outside this project,
# with a Python of its own that has torch, gymnasium 1.0, hydra-core, scipy and tqdm: set
# AUTHORS_PYTHON (default: python3). DATASET_DIR: a robustbench dataset (gen-data). SEEDS default
# "0 1 2"; ALGOS (default "sac drsac") limits the algorithms. Each job runs on one thread; completed
# runs are skipped, so a rerun continues where a killed one stopped. What it writes under OUT_DIR:
#   data/dataset/*.npy            the dataset in the authors' buffer format
#   patch_{on,off}.json, patch.txt  the check that the speed patch changes no number (100 steps)
#   authors/{sac,drsac}_seed*/    the authors' runs (their Hydra output directories)
#   authors_sweep.csv             every completed run of theirs at lengths x1.0..x1.6, their
#                                 evaluation, 50 episodes (episode seeds SEED_BASE + 0..49; SEED_BASE
#                                 default 0, 100000 for the suite's start states)
#   authors_episodes.csv          each of those episodes' return
set -euo pipefail
AUTHORS=$(realpath "$1"); DATASET=$(realpath "$2"); OUT=$(realpath -m "$3"); SEEDS=${4:-"0 1 2"}
ALGOS=${ALGOS:-"sac drsac"}
PY=${AUTHORS_PYTHON:-python3}
HERE=$(dirname "$(realpath "$0")")
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
mkdir -p "$OUT/authors"
[ -f "$OUT/data/dataset/dw.npy" ] || python "$HERE/export_dataset.py" "$DATASET" "$OUT/data"
COMMON=(env/sac=pendulum device=cpu "data_path=$OUT/data")
ROBUST=(robust=true delta=0.5 max_train_steps=15000)   # 5k VAE steps (gen_steps) + 10k policy steps
SAC=(robust=false max_train_steps=10000)

if [[ " $ALGOS " == *" drsac "* ]] && [ ! -f "$OUT/patch.txt" ]; then   # 1000 VAE steps, then 100 policy steps with and without the patch
  for mode in on off; do
    flag=(); [ $mode = off ] && flag=(--no-patch)
    $PY "$HERE/run_authors.py" "$AUTHORS" "${flag[@]}" --fingerprint "$OUT/patch_$mode.json" --steps 100 -- \
      "${COMMON[@]}" robust=true delta=0.5 gen_steps=1000 max_train_steps=1100 seed=0 save_model=false \
      "hydra.run.dir=$OUT/check_patch_$mode" > "$OUT/check_patch_$mode.log" 2>&1
  done
  python "$HERE/check_patch.py" "$OUT/patch_on.json" "$OUT/patch_off.json" | tee "$OUT/patch.txt"
fi

for seed in $SEEDS; do
  for algo in $ALGOS; do
    dir="$OUT/authors/${algo}_seed$seed"
    [ -f "$dir/models/SAC_model/PV1/actor.pth" ] && grep -q "TRAINING COMPLETED" "$dir/summary.log" 2>/dev/null && continue
    if [ $algo = sac ]; then args=("${SAC[@]}"); else args=("${ROBUST[@]}"); fi
    $PY "$HERE/run_authors.py" "$AUTHORS" -- "${COMMON[@]}" "${args[@]}" seed=$seed "hydra.run.dir=$dir" \
      > "$OUT/authors/${algo}_seed$seed.log" 2>&1
  done
done

# every completed run under OUT/authors, whichever invocation trained it
runs=()
for dir in "$OUT"/authors/*_seed*/; do
  name=$(basename "$dir"); algo=${name%_seed*}; seed=${name##*_seed}
  grep -q "TRAINING COMPLETED" "$dir/summary.log" 2>/dev/null || continue
  if [ "$algo" = sac ]; then runs+=("${dir%/}:sac;seed=$seed;robust=false")
  else runs+=("${dir%/}:drsac;seed=$seed;robust=true;delta=0.5"); fi
done
tmp="$OUT/authors_sweep.csv.tmp.$$"   # per invocation: two invocations may evaluate at once
rm -f "$tmp.episodes"
$PY "$HERE/evaluate_authors.py" "$AUTHORS" "$tmp" "${runs[@]}" --seed-base "${SEED_BASE:-0}" \
  --episodes-csv "$tmp.episodes" -- "${COMMON[@]}"
mv "$tmp" "$OUT/authors_sweep.csv"
mv "$tmp.episodes" "$OUT/authors_episodes.csv"
