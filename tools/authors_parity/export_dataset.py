"""Write a robustbench dataset in the DR-SAC authors' replay-buffer format.

    python tools/authors_parity/export_dataset.py DATASET_DIR OUT_DIR

OUT_DIR/dataset/ gets ``size.npy``, ``s.npy``, ``a.npy`` (the env's own action space), ``r.npy``
(raw rewards: their loader applies the reward transform), ``s_next.npy`` and ``dw.npy``. Their data
marks a time-out as done, so ``dw = terminated | truncated``; pass the authors' ``data_path=OUT_DIR``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from robustbench_rl.datasets import load_dataset


def export(dataset_dir: Path, out_dir: Path) -> Path:
    ds = load_dataset(dataset_dir)
    target = Path(out_dir) / "dataset"
    target.mkdir(parents=True, exist_ok=True)
    np.save(target / "size.npy", np.array([len(ds)]))
    np.save(target / "s.npy", ds.observations.astype(np.float32))
    np.save(target / "a.npy", ds.actions.astype(np.float32))
    np.save(target / "r.npy", ds.rewards.astype(np.float32).reshape(-1, 1))
    np.save(target / "s_next.npy", ds.next_observations.astype(np.float32))
    np.save(target / "dw.npy", (ds.terminated | ds.truncated).reshape(-1, 1))
    return target


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    print(export(Path(sys.argv[1]), Path(sys.argv[2])))
