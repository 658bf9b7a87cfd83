"""Batched evaluation of a policy under a perturbation, and the sweep over perturbation levels.

All episodes of a level run in one vector of envs with one batched policy call per step. Episode i
of every level and every algorithm starts from the reset seed ``EVAL_SEED + i``, so algorithms are
compared on the same initial states. Returns are the env's raw returns (no reward transform).
"""

from __future__ import annotations

import csv
import io
from collections.abc import Callable, Sequence
from dataclasses import dataclass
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


@dataclass(frozen=True)
class EvalJob:
    """One evaluation: a trained run at one level of one perturbation. ``key`` is stable across reruns."""

    run_path: str
    label: str
    seed: int
    env: str
    param: str
    level: float
    episodes: int
    checkpoint_sha256: str

    @property
    def key(self) -> str:
        return f"{Path(self.run_path).name}__{self.param}={store.fmt_number(self.level)}__ep{self.episodes}"


def run_eval_job(job: EvalJob) -> dict:
    """Evaluate one job; the result holds the summary row and the per-episode returns."""
    from robustbench_rl.training import Policy

    returns = evaluate(Policy(Path(job.run_path)), job.env, envs.Perturbation.single(job.param, job.level), job.episodes)
    return {"checkpoint_sha256": job.checkpoint_sha256, "returns": [float(r) for r in returns]}


def job_path(results_dir: Path, job: EvalJob) -> Path:
    return Path(results_dir) / "sweeps" / job.env / ".jobs" / job.param / f"{job.key}.json"


def load_job_result(path: Path, job: EvalJob) -> dict | None:
    """A finished job's result, or None when absent, unreadable or made by another checkpoint."""
    try:
        result = store.read_json(path)
    except store.StoreError:
        return None
    if result.get("checkpoint_sha256") != job.checkpoint_sha256 or len(result.get("returns", [])) != job.episodes:
        return None
    return result


def sweep_runs(
    jobs: Sequence[EvalJob],
    results_dir: Path,
    executor: str = "local",
    workers: int | None = None,
    address: str | None = None,
    progress: bool = True,
) -> tuple[Path, Path]:
    """Run every evaluation job not already done, then write the tidy CSV and the episode file.

    Each finished job is saved on its own (atomically) before the next is collected, so a killed
    sweep, rerun, redoes only the jobs that had not finished and gives the same rows.
    """
    from robustbench_rl.executors import execute

    results: dict[str, dict] = {}
    todo = []
    for job in jobs:
        done = load_job_result(job_path(results_dir, job), job)
        if done is None:
            todo.append(job)
        else:
            results[job.key] = done
    env_key, param = jobs[0].env, jobs[0].param
    bar = Progress(len(jobs), f"sweep {env_key} {param}", enabled=progress, unit="evals")
    bar.update(len(results), force=True)
    for job, result in execute(run_eval_job, todo, executor, workers, address):
        store.atomic_write_json(job_path(results_dir, job), result)
        results[job.key] = result
        bar.update(len(results), {"return": float(np.mean(result["returns"]))})
    bar.close()
    rows, episode_rows = [], []
    for job in sorted(jobs, key=lambda j: (j.level, j.label, j.seed)):
        returns = np.asarray(results[job.key]["returns"])
        base = {"env": job.env, "algo": job.label, "seed": job.seed, "param": job.param, "level": float(job.level)}
        rows.append({**base, "return_mean": float(returns.mean()), "return_std": float(returns.std()),
                     "episodes": job.episodes})
        episode_rows += [{**base, "episode": i, "return": float(r)} for i, r in enumerate(returns)]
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
