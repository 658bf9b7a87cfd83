"""Batched evaluation of a policy under a perturbation, and the sweep over perturbation levels.

All episodes of a level run in one vector of envs with one batched policy call per step. Episode i
of every level and every algorithm starts from the reset seed ``EVAL_SEED + i``, so algorithms are
compared on the same initial states. Returns are the env's raw returns (no reward transform).
"""

from __future__ import annotations

import csv
import io
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

import envs
from robustbench_rl import store
from robustbench_rl.progress import Progress

EVAL_SEED = 100_000
SWEEP_COLUMNS = ("env", "algo", "seed", "param", "level", "return_mean", "return_std", "episodes")


def evaluate(
    policy: Callable[[np.ndarray], np.ndarray],
    env_key: str,
    perturbation: envs.Perturbation | None,
    episodes: int,
    seed: int = EVAL_SEED,
) -> np.ndarray:
    """Undiscounted returns of ``episodes`` episodes, all stepped together: ``[episodes]``."""
    vec = [envs.make(env_key, perturbation, seed=seed + i) for i in range(episodes)]
    obs = np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(vec)])
    returns = np.zeros(episodes)
    active = np.ones(episodes, dtype=bool)
    while active.any():
        idx = np.flatnonzero(active)
        actions = policy(obs[idx])
        for j, i in enumerate(idx):
            o, r, term, trunc, _ = vec[i].step(actions[j])
            returns[i] += r
            obs[i] = o
            if term or trunc:
                active[i] = False
    for e in vec:
        e.close()
    return returns


def level_label(spec: envs.EnvSpec, param: str) -> tuple[str, bool]:
    """The x-axis text of a parameter and whether its levels are factors (shown as % change)."""
    if param in envs.PERTURBATION_KINDS:
        return {"obs_noise": "Gaussian observation noise std", "obs_cauchy": "Cauchy noise scale",
                "random_action": "random action probability"}[param], False
    p = spec.param(param)
    if p.unit == "factor":
        return f"{param} change (%)", True
    return f"{param}", False


def sweep_runs(
    runs: Sequence[tuple[str, int, Callable]],
    env_key: str,
    param: str,
    levels: Sequence[float],
    episodes: int,
    results_dir: Path,
    progress: bool = True,
) -> tuple[Path, Path]:
    """Evaluate every (algo label, seed, policy) at each level; write the tidy CSV and episode file."""
    rows, episode_rows = [], []
    bar = Progress(len(runs) * len(levels), f"sweep {env_key} {param}", enabled=progress, unit="evals")
    done = 0
    for level in levels:
        perturbation = envs.Perturbation.single(param, float(level))
        for label, seed, policy in runs:
            returns = evaluate(policy, env_key, perturbation, episodes)
            rows.append({"env": env_key, "algo": label, "seed": seed, "param": param, "level": float(level),
                         "return_mean": float(returns.mean()), "return_std": float(returns.std()),
                         "episodes": episodes})
            episode_rows += [{"env": env_key, "algo": label, "seed": seed, "param": param, "level": float(level),
                              "episode": i, "return": float(r)} for i, r in enumerate(returns)]
            done += 1
            bar.update(done, {"return": float(returns.mean())})
    bar.close()
    summary, episodes_path = store.sweep_paths(results_dir, env_key, param)
    store.atomic_write_text(summary, _csv(rows, SWEEP_COLUMNS))
    store.atomic_write_text(episodes_path, _csv(episode_rows, ("env", "algo", "seed", "param", "level", "episode", "return")))
    return summary, episodes_path


def _csv(rows: list[dict], columns: Sequence[str]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(columns))
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()
