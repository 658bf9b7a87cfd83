"""Batched evaluation of a policy under a perturbation, the sweep over perturbation levels, and the sweeps read back.

All episodes of a level run in one vector of envs with one batched policy call per step. Episode i
of every level and every algorithm starts from the reset seed ``EVAL_SEED + i``, so algorithms are
compared on the same initial states. Returns are the env's raw returns (no reward transform).
"""

from __future__ import annotations

import csv
import hashlib
import io
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from robustbench_rl import envs
from robustbench_rl import store
from robustbench_rl.progress import Progress

if TYPE_CHECKING:
    import pandas as pd

    from robustbench_rl.external_policy import ExternalPolicy

EVAL_SEED = 100_000
SWEEP_COLUMNS = ("env", "algo", "seed", "param", "level", "return_mean", "return_std", "episodes")
EPISODE_COLUMNS = ("env", "algo", "seed", "param", "level", "episode", "return")
# written after those where a row is of a selected model (sweep --select); a summary without them is
# of final models only, which spent no online episode
SELECTION_COLUMNS = ("selection", "selected_step", "selection_episodes")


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


def check_first_act(act: Callable[[np.ndarray], np.ndarray], env_key: str, what: str) -> None:
    """The policy's first call as a sweep makes it: on the first observations of the sweep's first two
    episodes (reset seeds EVAL_SEED and EVAL_SEED + 1) on the nominal env, as float32 ``[2, obs_dim]``.
    PolicyError (one line naming ``what`` and what is valid) where it raises, or where its actions
    are not numbers of shape ``[2, act_dim]``, finite and within the env's action space."""
    from robustbench_rl.external_policy import PolicyError, first_line

    made = [envs.make(env_key, None, seed=EVAL_SEED + i) for i in range(2)]
    obs = np.stack([e.reset(seed=EVAL_SEED + i)[0] for i, e in enumerate(made)]).astype(np.float32)
    space = made[0].action_space
    for e in made:
        e.close()
    low, high, shape = space.low, space.high, (2, *space.shape)
    try:
        actions = np.asarray(act(obs))
    except Exception as e:  # noqa: BLE001 - the policy's own failure, whatever it is
        raise PolicyError(f"{what}: fails on {env_key}'s observations (float32 {list(obs.shape)}): "
                          f"{first_line(e)}") from None
    if actions.shape != shape:
        raise PolicyError(f"{what}: returns actions of shape {list(actions.shape)} for observations "
                          f"{list(obs.shape)}; {env_key} takes [N, {space.shape[0]}]")
    if not np.issubdtype(actions.dtype, np.number) or np.iscomplexobj(actions):
        raise PolicyError(f"{what}: returns actions of dtype {actions.dtype}; {env_key} takes real numbers")
    if not np.all(np.isfinite(actions)):
        raise PolicyError(f"{what}: returns non-finite actions {actions.tolist()} on {env_key}'s first observations")
    if np.any(actions < low) or np.any(actions > high):
        box = ", ".join(f"[{lo:g}, {hi:g}]" for lo, hi in zip(low, high))
        raise PolicyError(f"{what}: returns actions {actions.tolist()} outside {env_key}'s action space; valid: "
                          f"{box} per action dimension")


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
    """One evaluation: a trained run (or, with ``external``, a policy the suite did not train) at one
    level of one perturbation. ``key`` is stable across reruns."""

    run_path: str  # the run directory (an external policy's: its source)
    label: str
    seed: int
    env: str
    param: str
    level: float
    episodes: int
    checkpoint_sha256: str
    step: int | None = None  # the kept model a selection chose (sweep --select); None: the final model
    selection: str = "final"
    selection_tag: str = ""  # the selection's part of file names ('' for the final model)
    selection_episodes: int = 0  # online episodes spent choosing the model
    external: ExternalPolicy | None = None  # robustbench evaluate's policy, in place of the run's

    @property
    def name(self) -> str:
        """The run's name as the sweep's files know it: with its selection's tag (an external
        policy's: its name)."""
        if self.external is not None:
            return self.external.name
        return f"{Path(self.run_path).name}{self.selection_tag}"

    @property
    def key(self) -> str:
        return store.job_key(self.name, self.param, self.level, self.episodes)


def run_eval_job(job: EvalJob) -> dict:
    """Evaluate one job; the result holds the summary row and the per-episode returns."""
    from robustbench_rl.policy import Policy

    if job.external is not None:
        policy, run = job.external.load(), job.external.name
    else:
        policy = Policy(Path(job.run_path)) if job.step is None else Policy(Path(job.run_path), job.step)
        run = Path(job.run_path).name
    returns = evaluate(policy, job.env, envs.Perturbation.single(job.param, job.level), job.episodes)
    return {"checkpoint_sha256": job.checkpoint_sha256, "run": run, "level": float(job.level),
            "episodes": job.episodes, "returns": [float(r) for r in returns]}


def job_path(results_dir: Path, job: EvalJob) -> Path:
    return store.jobs_dir(results_dir, job.env, job.param) / f"{job.key}.json"


def load_job_result(path: Path, job: EvalJob) -> dict | None:
    """A finished job's result, or None when absent, unreadable or made by another checkpoint."""
    try:
        result = store.read_json(path)
        store.check_seal(result, path)
    except store.StoreError:  # unreadable, or changed since it was written: evaluated again
        return None
    if result.get("checkpoint_sha256") != job.checkpoint_sha256 or len(result.get("returns", [])) != job.episodes:
        return None
    return result


@dataclass(frozen=True)
class KnownRun:
    """A complete run of the env as the sweep sees it now: its label, seed and checkpoint hash (of a
    selection's choice: the chosen model's, with the episodes spent choosing it)."""

    label: str
    seed: int
    checkpoint_sha256: str
    selection: str = "final"
    selected_step: int | None = None
    selection_episodes: int = 0


def _parse_job_name(name: str, param: str) -> tuple[str, float, int] | None:
    """(run name, level, episodes) of a job file name of ``param`` (``store.job_key`` and .json)."""
    parsed = store.parse_job_key(name[: -len(".json")]) if name.endswith(".json") else None
    if parsed is None or parsed[1] != param:
        return None
    return parsed[0], parsed[2], parsed[3]


def earlier_results(results_dir: Path, env_key: str, param: str, known: dict[str, KnownRun]) -> dict:
    """The finished jobs on disk of (env, param) whose run is still complete with the same checkpoint:
    ``{(run name, level): (episodes, result)}``; of two for one (run, level), the newer file."""
    found: dict[tuple[str, float], tuple[float, int, dict]] = {}
    folder = store.jobs_dir(results_dir, env_key, param)
    for path in sorted(folder.glob("*.json")) if folder.is_dir() else []:
        parsed = _parse_job_name(path.name, param)
        if parsed is None or parsed[0] not in known:
            continue
        run, level, episodes = parsed
        try:
            result = store.read_json(path)
            store.check_seal(result, path)
        except store.StoreError:
            continue
        returns = result.get("returns", [])
        if (result.get("checkpoint_sha256") != known[run].checkpoint_sha256 or len(returns) != episodes
                or not np.all(np.isfinite(returns))):
            continue
        mtime = path.stat().st_mtime
        if (run, level) not in found or mtime > found[(run, level)][0]:
            found[(run, level)] = (mtime, episodes, result)
    return {k: (ep, r) for k, (_, ep, r) in found.items()}


def sweep_runs(
    jobs: Sequence[EvalJob],
    results_dir: Path,
    executor: str = "local",
    workers: int | None = None,
    address: str | None = None,
    progress: bool = True,
    known: dict[str, KnownRun] | None = None,
) -> tuple[Path, Path]:
    """Run every evaluation job not already done, then write the tidy CSV and the episode file.

    Each finished job is saved on its own (atomically) before the next is collected, so a killed
    sweep, rerun, redoes only the jobs that had not finished and gives the same rows.

    The summary is merged, never narrowed: with ``known`` (every complete run of the env, by name),
    it holds this sweep's jobs and every earlier finished job of the same (env, param) whose run is
    still complete with the same checkpoint: other algorithms, other levels, other episode counts
    (for a (run, level) of this sweep, this sweep's job replaces them). A policy that returns a
    non-finite value is an error (StoreError, after the other jobs are saved and the summary
    written without it), never a row.
    """
    from robustbench_rl.executors import execute

    results: dict[str, dict] = {}
    todo = []
    for job in jobs:
        done = load_job_result(job_path(results_dir, job), job)
        if done is None or not np.all(np.isfinite(done["returns"])):
            todo.append(job)
        else:
            results[job.key] = done
    env_key, param = jobs[0].env, jobs[0].param
    bar = Progress(len(jobs), f"sweep {env_key} {param}", enabled=progress, unit="evals")
    bar.update(len(results), force=True)
    broken = []
    for job, result in execute(run_eval_job, todo, executor, workers, address):
        if not np.all(np.isfinite(result["returns"])):
            bad = next(r for r in result["returns"] if not np.isfinite(r))
            broken.append(f"{job.name} at {param}={store.fmt_number(job.level)} returned {bad}")
            continue
        store.atomic_write_json(job_path(results_dir, job), store.sealed(result))
        results[job.key] = result
        bar.update(len(results), {"return": float(np.mean(result["returns"]))})
    bar.close()
    entries = [(job.level, job.label, job.seed, job.episodes, results[job.key],
                (job.selection, job.step, job.selection_episodes)) for job in jobs if job.key in results]
    models = {job.name: _model_record(job.label, job.seed, job.checkpoint_sha256, job.selection, job.step,
                                      job.external is not None) for job in jobs if job.key in results}
    if known:
        here = {(job.name, float(job.level)) for job in jobs}
        for (run, level), (episodes, result) in earlier_results(results_dir, env_key, param, known).items():
            if (run, level) not in here:
                k = known[run]
                entries.append((level, k.label, k.seed, episodes, result,
                                (k.selection, k.selected_step, k.selection_episodes)))
                models.setdefault(run, _model_record(k.label, k.seed, k.checkpoint_sha256, k.selection,
                                                     k.selected_step,
                                                     run.split("@", 1)[0] not in _run_names(results_dir, env_key)))
    rows, episode_rows = [], []
    for level, label, seed, episodes, result, chosen in sorted(entries, key=lambda e: (e[0], e[1], e[2])):
        returns = np.asarray(result["returns"])
        base = {"env": env_key, "algo": label, "seed": seed, "param": param, "level": float(level)}
        rows.append({**base, "return_mean": float(returns.mean()), "return_std": float(returns.std()),
                     "episodes": episodes, **dict(zip(SELECTION_COLUMNS, chosen))})
        episode_rows += [{**base, "episode": i, "return": float(r)} for i, r in enumerate(returns)]
    summary, episodes_path = store.sweep_paths(results_dir, env_key, param)
    selected = any(row["selection"] != "final" for row in rows)
    texts = {summary: _csv(rows, SWEEP_COLUMNS + (SELECTION_COLUMNS if selected else ())),
             episodes_path: _csv(episode_rows, EPISODE_COLUMNS)}
    for path, text in texts.items():
        store.atomic_write_text(path, text)
    store.atomic_write_json(store.sweep_record_path(results_dir, env_key, param), store.sealed({
        "files": {path.name: hashlib.sha256(text.encode()).hexdigest() for path, text in texts.items()},
        "models": models}))
    if broken:
        raise store.StoreError(f"non-finite returns, left out of {summary}: {'; '.join(broken)}; a diverged "
                               f"policy: retrain it (robustbench status lists it)")
    return summary, episodes_path


def _model_record(label: str, seed: int, sha256: str, selection: str, step: int | None, external: bool) -> dict:
    """A run's (or an external policy's) rows in a summary, and the model they are of."""
    return {"label": label, "seed": int(seed), "sha256": sha256, "selection": selection, "step": step,
            "external": external}


def _run_names(results_dir: Path, env_key: str) -> set[str]:
    folder = store.runs_dir(results_dir, env_key)
    return {p.name for p in folder.iterdir()} if folder.is_dir() else set()


def _current_model(results_dir: Path, env_key: str, name: str, model: dict) -> str | None:
    """The hash of the model a summary's rows of ``name`` would be of now (None: gone), to hold
    against the one they were made with."""
    try:
        if model["external"]:
            return store.read_json(store.policy_record(results_dir, env_key, name)).get("sha256")
        run = store.runs_dir(results_dir, env_key) / name.split("@", 1)[0]
        if model["step"] is not None:  # a selection's choice: that kept model, if the run still has it
            return store.kept_checkpoints(run).get(int(model["step"]))
        return store.read_json(run / store.COMPLETE).get("checkpoint_sha256")
    except (store.StoreError, OSError, ValueError, TypeError):
        return None


def _csv(rows: list[dict], columns: Sequence[str]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(columns), extrasaction="ignore")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


# -- reading the sweeps back ----------------------------------------------------------------------
def load_sweeps(results_dir: Path) -> list[tuple[str, str, pd.DataFrame, pd.DataFrame | None]]:
    """Every sweep CSV under results/sweeps as (env, param, summary, episodes-or-None)."""
    out = []
    base = store.sweeps_root(results_dir)
    if not base.is_dir():
        return out
    for env_dir in sorted(p for p in base.iterdir() if p.is_dir()):
        for summary in sorted(env_dir.glob("*.csv")):
            if summary.name.endswith("_episodes.csv") or summary.name.startswith("."):
                continue
            param = summary.stem
            episodes_path = summary.with_name(f"{param}_episodes.csv")
            df = _read_ours(summary, SWEEP_COLUMNS)
            if df is None:
                continue
            ep = _read_ours(episodes_path, EPISODE_COLUMNS) if episodes_path.is_file() else None
            df, ep = _checked(Path(results_dir), env_dir.name, param, summary, df, ep)
            if len(df):
                out.append((env_dir.name, param, df, ep))
    return out


def _checked(results_dir: Path, env_key: str, param: str, summary: Path, df, ep):
    """A summary held to its sweep's record: a file changed since the sweep wrote it is an error (one
    line naming it and the command that writes it again from its job files); rows of a model that is
    no longer its run's (trained again with --force, removed) are left out, with one warning line."""
    record_path = store.sweep_record_path(results_dir, env_key, param)
    command = (f"robustbench sweep --env {env_key} --param {param} --results-dir {results_dir}")
    if not record_path.is_file():
        _warn_once(summary, f"warning: {summary}: no record of the sweep that wrote it (an earlier version's): "
                            f"its rows are not verified; {command} writes it again with one")
        return df, ep
    record = store.read_json(record_path)
    store.check_seal(record, record_path)
    for path in (summary, summary.with_name(f"{param}_episodes.csv")):
        if path.is_file() and store.sha256_file(path) != (record.get("files") or {}).get(path.name):
            raise store.StoreError(f"{path}: changed since robustbench sweep wrote it (its SHA-256 is not the one "
                                   f"in {record_path.name}); {command} writes it again from its job files")
    stale = []
    for name, model in (record.get("models") or {}).items():
        if _current_model(results_dir, env_key, name, model) != model["sha256"]:
            stale.append((name, model))
    for name, model in stale:
        def keep(frame):
            return frame[~((frame["algo"] == model["label"]) & (frame["seed"] == model["seed"]))]
        df = keep(df)
        ep = keep(ep) if ep is not None else None
    if stale:
        names = ", ".join(name for name, _ in stale)
        _warn_once(summary, f"warning: {summary}: rows of {names} left out: not of the model their run has now "
                            f"(trained again, or removed); {command} evaluates it")
    return df, ep


def _warn_once(path: Path, line: str) -> None:
    if (path, line) not in _WARNED:
        _WARNED.add((path, line))
        print(line, file=sys.stderr)


_WARNED: set[Path] = set()


def _read_ours(path: Path, columns) -> pd.DataFrame | None:
    """A CSV that ``robustbench sweep`` wrote, or None with one warning line on stderr (once per file)
    for one it did not: another tool's file, unreadable, or without the sweep's columns."""
    import pandas as pd

    try:
        df = pd.read_csv(path)
        missing = [c for c in columns if c not in df.columns]
    except (OSError, ValueError, pd.errors.ParserError) as e:
        df, missing, why = None, [], f"unreadable ({type(e).__name__})"
    else:
        why = f"no column {', '.join(missing)}" if missing else ""
    if df is not None and not missing:
        return df
    if path not in _WARNED:
        _WARNED.add(path)
        print(f"warning: skipped {path}: not a file robustbench sweep wrote ({why})", file=sys.stderr)
    return None
