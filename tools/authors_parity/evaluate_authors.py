"""Evaluate policies trained by the authors' code with their own evaluation, at several lengths.

    python tools/authors_parity/evaluate_authors.py AUTHORS_DIR OUT_CSV RUN_DIR[:label] ... \
        [--levels 1.0,1.1,...] [--episodes 50] [--param length] [--seed-base 0] [--episodes-csv FILE] \
        -- HYDRA_OVERRIDES...

Each RUN_DIR is a Hydra output directory of ``run_authors.py`` (it holds ``models/SAC_model/PV1``).
The overrides are those the run was trained with (env, robust, seed...): the agent is built from
the same config. Each level's env is their ``ParameterShiftedPendulum`` and each episode their
``evaluate_policy`` (deterministic actions), on episode seeds seed-base + 0..episodes-1 for every run
and level: ``--seed-base 100000`` gives the start states of the suite's sweeps (its ``EVAL_SEED``), so
that both codes' policies are evaluated from the same states, episode by episode. ``--episodes-csv``
appends every episode's return.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys


def main() -> None:
    from split_args import split_args  # beside this script

    own, overrides = split_args()
    p = argparse.ArgumentParser()
    p.add_argument("authors_dir")
    p.add_argument("out_csv")
    p.add_argument("runs", nargs="+")
    p.add_argument("--levels", default="1.0,1.1,1.2,1.3,1.4,1.5,1.6")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--param", default="length", choices=["length", "mass", "gravity"])
    p.add_argument("--seed-base", type=int, default=0)
    p.add_argument("--episodes-csv", default=None)
    args = p.parse_args(own)
    authors = os.path.abspath(args.authors_dir)
    sys.path.insert(0, authors)
    import gymnasium as gym
    import numpy as np
    import torch
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    import environment_modifiers  # noqa: F401  (registers ParameterShiftedPendulum-v1)
    from sac import SAC_continuous
    from utils import evaluate_policy

    torch.set_num_threads(1)
    levels = [float(x) for x in args.levels.split(",")]
    rows, episodes = [], []
    for spec in args.runs:
        run_dir, _, label = spec.partition(":")
        run_overrides = overrides + [o for o in label.split(";") if "=" in o]
        label = label.split(";")[0] if label else os.path.basename(run_dir)
        with initialize_config_dir(config_dir=os.path.join(authors, "config"), version_base=None):
            cfg = compose(config_name="sac_config", overrides=run_overrides)
        opt = {k: v for k, v in OmegaConf.to_container(cfg, resolve=False).items() if k != "hydra"}
        env = gym.make(opt["env_name"])
        opt.update(state_dim=env.observation_space.shape[0], max_state=env.observation_space.high.tolist(),
                   action_dim=env.action_space.shape[0], max_action=env.action_space.high.tolist(),
                   min_action=env.action_space.low.tolist(), max_e_steps=env._max_episode_steps,
                   device="cpu", data_size=1)
        agent = SAC_continuous(**opt)
        model_dir = os.path.join(run_dir, "models", "SAC_model", "PV1")
        agent.actor.load_state_dict(torch.load(os.path.join(model_dir, "actor.pth"), map_location="cpu",
                                               weights_only=True))
        for level in levels:
            env = gym.make("ParameterShiftedPendulum-v1", **{f"{args.param}_factor": level})
            seeds = [args.seed_base + i for i in range(args.episodes)]
            scores = [evaluate_policy(env, agent, turns=1, seeds_list=[s]) for s in seeds]
            episodes += [{"code": "authors", "run": label, "seed": opt["seed"], "param": args.param, "level": level,
                          "episode_seed": s, "return": r} for s, r in zip(seeds, scores)]
            rows.append({"code": "authors", "run": label, "seed": opt["seed"], "param": args.param,
                         "level": level, "return_mean": float(np.mean(scores)),
                         "return_std": float(np.std(scores)), "episodes": len(scores)})
            print(f"{label} {args.param} x{level}: {np.mean(scores):.1f} +- {np.std(scores):.1f}", flush=True)
    for path, table in ((args.out_csv, rows), (args.episodes_csv, episodes)):
        if path is None:
            continue
        new = not os.path.exists(path)
        with open(path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(table[0]))
            if new:
                w.writeheader()
            w.writerows(table)


if __name__ == "__main__":
    main()
