#!/usr/bin/env bash
# Packs, into the git-ignored folder .gpu/, what a GPU machine with no network needs to train on one
# dataset: the wheels of the project and of those of its Python dependencies that a CUDA image with
# PyTorch usually lacks (it has torch, numpy, pandas, scipy, matplotlib, h5py and the like), and a
# copy of the dataset.
#
#   tools/gpu/prepare.sh DATASET_DIR            e.g. datasets/pendulum/td350000_eps0.5_n1000000_seed0_authors
#
# Run it with the project's virtual environment on PATH; then copy the working tree with .gpu/ in it
# to the GPU machine and run tools/gpu/train.sh there, from the repository's root. The versions are
# the ones installed here, so the GPU machine runs what the tests ran here.
set -euo pipefail
ROOT=$(git -C "$(dirname "$0")" rev-parse --show-toplevel)
DATASET=$(cd "$1" && pwd)
[ -f "$DATASET/manifest.json" ] || { echo "$DATASET: no manifest.json, not a dataset" >&2; exit 2; }
ENV_KEY=$(basename "$(dirname "$DATASET")")
PACK=$ROOT/.gpu
pinned() { python -m pip freeze | grep -i -E "^($(sed 's/-/[-_]/g' <<< "$1"))==" ; }   # - or _ alike
# What a CUDA image with PyTorch usually lacks: d3rlpy and the envs' packages, and the CLI's typer
# with what this typer needs (pydantic among them). Pure Python but pydantic-core, which comes for
# each Python from 3.11 to 3.13 so that one pack serves the GPU machine's Python.
PURE='d3rlpy|gymnasium|gym-notices|farama-notifications|structlog|dataclasses-json|marshmallow|typer|annotated-doc|pydantic|annotated-types|typing-inspection|typing-extensions'
rm -rf "$PACK"; mkdir -p "$PACK/whl" "$PACK/datasets/$ENV_KEY"
python -m pip download -q --no-deps --only-binary=:all: -d "$PACK/whl" $(pinned "$PURE")
for py in 3.11 3.12 3.13; do
  python -m pip download -q --no-deps --only-binary=:all: --python-version "$py" \
    --platform manylinux2014_x86_64 -d "$PACK/whl" "$(pinned pydantic-core)"
done
python -m pip wheel -q --no-deps -w "$PACK/whl" "$(pinned 'gym')" "$ROOT"   # gym 0.26.2 is a source archive only
{ pinned "$PURE|pydantic-core|gym"; echo robustbench-rl; } > "$PACK/requirements.txt"
cp -r "$DATASET" "$PACK/datasets/$ENV_KEY/"
du -sh "$PACK"/* | sed "s|$ROOT/||"
