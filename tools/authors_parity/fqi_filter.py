"""The authors' FQI's state filter on a dataset, before any critic step.

    python tools/authors_parity/fqi_filter.py DATASET_DIR [--preset paper] [--seeds 0,1,2] [--batches 5]

Per seed: the state VAE's ``state_vae_steps`` updates of the preset's FQI (PQL-BCQ), on the run's
own minibatches, then the filter's weights sigmoid(100 (score - filter_beta)) on ``--batches``
fresh minibatches of next states: their mean, quantiles and the share above 0.99. A weight near 0
replaces the bootstrap of that transition by vmin. One thread; Pendulum's paper preset takes about
ten minutes a seed on a 2-core CPU.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from robustbench_rl.algorithms.fqi import FILTER_SHARPNESS, FQI, FQIConfig
from robustbench_rl.datasets import load_dataset
from robustbench_rl.presets import get_preset
from robustbench_rl.training import BatchSampler, tensors_from_dataset


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--batches", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(1)
    ds = load_dataset(args.dataset)
    p = get_preset(args.preset, ds.manifest["env"])
    data = tensors_from_dataset(ds, p.reward_transform, p.timeouts_as_terminals)
    cfg = FQIConfig(**dict(p.algo_options["fqi"]))
    obs_dim, act_dim = data.observations.shape[1], data.actions.shape[1]
    print("| seed | state-VAE loss at the end | mean score | mean weight | weight q10 / q50 / q90 | weights above 0.99 | seconds |")
    print("|---|---|---|---|---|---|---|")
    for seed in map(int, args.seeds.split(",")):
        algo = FQI(obs_dim, act_dim, cfg, seed=seed)
        sampler = BatchSampler(data, cfg.batch_size, seed)
        start = time.perf_counter()
        for _ in range(cfg.state_vae_steps):
            metrics = algo.update(sampler.sample())
        seconds = time.perf_counter() - start
        scores = torch.cat([algo.state_vae.score(sampler.sample().next_observations, cfg.n_target_actions, algo.generator)
                            for _ in range(args.batches)])
        w = torch.sigmoid(FILTER_SHARPNESS * (scores - cfg.filter_beta))
        q = np.quantile(w.numpy(), [0.1, 0.5, 0.9])
        print(f"| {seed} | {metrics['train/state_vae_loss']:.3f} | {scores.mean():.3f} | {w.mean():.3f} | "
              f"{q[0]:.3f} / {q[1]:.3f} / {q[2]:.3f} | {(w > 0.99).float().mean():.1%} | {seconds:.0f} |", flush=True)


if __name__ == "__main__":
    main()
