#!/usr/bin/env bash
# Trains an algorithm on a GPU machine, one process a seed, evaluates the runs there over a sweep
# of PARAM, and packs everything but the checkpoints into $OUT/results.tar.gz (the checkpoints,
# about 33 MB a seed for FQI, are too big to send back). Needs .gpu/ from tools/gpu/prepare.sh.
#
#   tools/gpu/train.sh ALGO SEEDS PARAM       e.g. tools/gpu/train.sh fqi 0,1,2,3,4 length
#
# PRESET (default paper) and DEVICE (default cuda) may be set; DEVICE=cpu PRESET=quick runs the same
# path on a machine without a GPU. OUT defaults to ./gpu-out. BUDGET_S (default 540) bounds training
# and the sweep, so that the results are packed inside a call's time limit whatever happens.
set -euo pipefail
ALGO=$1; SEEDS=$2; PARAM=$3
PRESET=${PRESET:-paper}; DEVICE=${DEVICE:-cuda}; OUT=${OUT:-$PWD/gpu-out}
PACK=$PWD/.gpu; RES=${RESULTS:-/tmp/gpu-results}; SITE=/tmp/gpu-site
BUDGET_S=${BUDGET_S:-540}
mkdir -p "$OUT" "$RES"
trap 'tar -czf "$OUT/results.tar.gz" --exclude checkpoint.pt --exclude ".resume-*" --exclude .locks -C "$RES" .' EXIT
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$SITE" \
  --find-links "$PACK/whl" -r "$PACK/requirements.txt"   # pip picks the wheels of this Python
export PYTHONPATH=$SITE${PYTHONPATH:+:$PYTHONPATH}
ENV_KEY=$(ls "$PACK/datasets"); DS=$(ls "$PACK/datasets/$ENV_KEY")
{ nvidia-smi -L 2>/dev/null || true; python3 -c "import torch; print('torch', torch.__version__, 'cuda', torch.cuda.is_available())"; } | tee "$OUT/machine.txt"
cd "$RES"   # away from the working tree, whose robustbench_rl/ would shadow the installed package
start=$(date +%s)
IFS=, read -ra PICK <<< "$SEEDS"
pids=()
for seed in "${PICK[@]}"; do    # one process a seed, so that the seeds share the card
  OMP_NUM_THREADS=2 timeout $(( BUDGET_S * 3 / 4 )) python3 -m robustbench_rl.cli train "$ALGO" --env "$ENV_KEY" --preset "$PRESET" --data-dir "$PACK/datasets" --dataset "$DS" \
    --results-dir "$RES" --seeds "$seed" --device "$DEVICE" > "$RES/train_seed$seed.log" 2>&1 &
  pids+=($!)
done
status=0; for pid in "${pids[@]}"; do wait "$pid" || status=1; done
echo "training: $(( $(date +%s) - start )) s, exit $status" | tee -a "$OUT/machine.txt"
tail -n 2 "$RES"/train_seed*.log   # a progress line every 10 s: the last rate
if [ "$status" = 0 ]; then
  timeout $(( BUDGET_S / 4 )) python3 -m robustbench_rl.cli sweep --env "$ENV_KEY" --param "$PARAM" --algos "$ALGO" --preset "$PRESET" --data-dir "$PACK/datasets" \
    --results-dir "$RES" --no-progress 2>&1 | tee "$RES/sweep.log" || status=1
  echo "with the sweep: $(( $(date +%s) - start )) s, exit $status" | tee -a "$OUT/machine.txt"
fi
exit $status
