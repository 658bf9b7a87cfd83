"""Offline training of runs (env, algo, delta, seed) into their run directories.

The seeds of one (env, algo, delta) train together, as one vectorized model where the algorithm
has a seed axis. Each run directory is assembled in a staging directory and renamed into place
when complete, so a killed run leaves no half-written run behind. It holds ``config.json`` (the full resolved config),
``metrics.csv`` (step, wall time, losses), ``checkpoint.pt``, ``training_time.json`` and the
``COMPLETE`` marker, written last. Meanwhile a resume checkpoint lets a killed job continue where
it was (:func:`train_seeds`).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import glob
import io
import json
import math
import numbers
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import numpy as np
import torch

from robustbench_rl.algorithms import ALGORITHMS, AlgoSpec
from robustbench_rl.algorithms.common import Batch, save_state
from robustbench_rl import store
from robustbench_rl.datasets import REWARD_TRANSFORMS, Dataset, library_versions, unit_actions
from robustbench_rl.doctor import environment, suite_revision
from robustbench_rl.loggers import Loggers
from robustbench_rl.policy import to_env_action
from robustbench_rl.presets import EnvPreset
from robustbench_rl.progress import Progress
from robustbench_rl.resume import global_rng_state, set_global_rng_state
from robustbench_rl.runtime import share_cores


def build_config(spec: AlgoSpec, preset: EnvPreset, delta: float | None, overrides: dict | None = None):
    """The algorithm's config: its defaults, the preset's fields it takes, the radius ``delta``, the
    preset's options for this algorithm, then the user's overrides; fields an entry pins come last."""
    fields = {f.name for f in dataclasses.fields(spec.config_cls)}
    unknown = [name for name in spec.preset_fields if not hasattr(preset, name)]
    if unknown:
        valid = ", ".join(f.name for f in dataclasses.fields(preset))
        raise ValueError(f"algorithm {spec.name} takes {', '.join(unknown)} from the preset, which has no such "
                         f"field; the preset's fields: {valid}")
    values = {name: getattr(preset, name) for name in spec.preset_fields}
    if spec.robust and delta is not None:
        values[spec.radius_field] = delta
    values.update(preset.algo_options.get(spec.name, {}))
    for k, v in (overrides or {}).items():
        if k not in fields:
            raise ValueError(f"unknown option '{k}' for {spec.name}; valid: {', '.join(sorted(fields))}")
        values[k] = v
    values.update(dict(spec.fixed))
    return spec.config_cls(**values)


def tensors_from_dataset(ds: Dataset, reward_transform: str | None, timeouts_as_terminals: bool = False) -> Batch:
    """The whole dataset as tensors: actions normalized to [-1, 1], the preset's reward transform."""
    rewards = ds.rewards if reward_transform is None else REWARD_TRANSFORMS[reward_transform](ds.rewards)
    terminals = ds.terminated | ds.truncated if timeouts_as_terminals else ds.terminated
    t = lambda x: torch.as_tensor(np.ascontiguousarray(x, dtype=np.float32))  # noqa: E731
    return Batch(
        observations=t(ds.observations),
        actions=t(unit_actions(ds)).clamp(-1.0, 1.0),
        rewards=t(rewards).reshape(-1, 1),
        next_observations=t(ds.next_observations),
        terminals=t(terminals).reshape(-1, 1),
    )


def support_check(env_key: str, data: Batch, circle_tolerance: float = 0.01):
    """``outside(states [..., D]) -> bool [...]``: a state outside the data's support, i.e. outside
    the dataset's per-dimension range of states and next states, or, for an env's (cos, sin) pairs,
    off the unit circle by more than ``circle_tolerance`` (relative, in cos^2 + sin^2)."""
    from robustbench_rl import envs

    states = torch.cat([data.observations, data.next_observations])
    low, high = states.min(0).values, states.max(0).values
    circles = envs.get_spec(env_key).unit_circle_dims

    def outside(x: torch.Tensor) -> torch.Tensor:
        out = ((x < low) | (x > high)).any(-1)
        for i, j in circles:
            out |= (x[..., i].pow(2) + x[..., j].pow(2) - 1.0).abs() > circle_tolerance
        return out

    return outside


class BatchSampler:
    """Uniform minibatches with replacement, from a seeded generator of the run's own."""

    def __init__(self, data: Batch, batch_size: int, seed: int) -> None:
        self.data, self.batch_size = data, batch_size
        self.n = data.rewards.shape[0]
        self.generator = torch.Generator().manual_seed(10_007 * seed + 1)

    def indices(self) -> torch.Tensor:
        return torch.randint(self.n, (self.batch_size,), generator=self.generator)

    def sample(self) -> Batch:
        idx = self.indices().to(self.data.rewards.device)  # drawn on the CPU: the same rows on every device
        return Batch(*(x[idx] for x in self.data))


LOG_EVERY = 100  # gradient steps between the rows of metrics.csv


def train_seeds(
    runs: list[tuple[Path, dict]],
    dataset: Dataset,
    preset: EnvPreset,
    steps: int,
    overrides: dict | None = None,
    log_every: int = LOG_EVERY,
    progress: bool = True,
    eval_episodes: int | None = None,
    eval_every: int | None = None,
    timeouts_as_terminals: bool | None = None,
    checkpoint_every: int = 1000,
    checkpoint_seconds: float = 300.0,
    loggers: Loggers | None = None,
) -> list[Path]:
    """Train runs that differ only in their seed for ``steps`` gradient steps, one run directory each.

    ``timeouts_as_terminals`` (default: the preset's) marks a time-out as done in the Q target, as
    the authors' data does; otherwise only true terminal states are.

    ``runs`` pairs each run directory with its run config (env, algo, delta, seed, preset, options,
    recorded as is). Each trained policy is then evaluated on the nominal env (``eval_episodes``,
    default the preset's; 0 skips it) into ``evaluation.json``: the unperturbed return of Tables 5, 6.

    Algorithms with a seed axis (``AlgoSpec.seed_vectorized``) train all the seeds as one model, each
    seed with its own minibatch order, initialization, optimizer state and noise: the same numbers
    as training each seed alone, for a fraction of the time. Other algorithms train one seed after
    another.

    ``eval_every`` N: every N gradient steps (and at the end) each seed's policy is evaluated on the
    nominal env (``eval_episodes`` or the preset's episodes, batched) into ``eval/return_mean`` and
    ``eval/return_std`` of metrics.csv: the learning curve. ``wall_time`` counts training only, the
    time spent evaluating and checkpointing excluded, so that curves against wall-clock time show
    training cost. A run config with ``keep_checkpoints`` also keeps the model at each of these
    points: ``checkpoints/step_<i>.pt`` in the run directory, each hash in its COMPLETE marker
    (``kept_checkpoints``), for ``sweep --select`` to choose from. Keeping them changes no number.

    Resuming: every ``checkpoint_every`` gradient steps or ``checkpoint_seconds`` seconds, whichever
    comes first, and after the last step, the job writes a resume checkpoint (``store.resume_path``):
    the model's whole state (parameters, optimizer states, the algorithm's random generators), the
    samplers' generators, the global RNGs, the metrics so far and the training time. Trained again
    with the same settings, the job continues from there, bit for bit: the same metrics.csv (but
    ``wall_time``), checkpoint.pt and evaluation.json as an uninterrupted run, with the same number
    of threads. A checkpoint of other settings (see :func:`_fingerprint`) or an unreadable one is not
    used: training starts from step 0 and replaces it. It is deleted once the run directories are complete.

    ``loggers``: the backends that get every row of metrics.csv besides it, as it is logged (after
    the resume checkpoint's rows, each backend's run started afresh: robustbench_rl.loggers); they
    are closed before the run directories are written, and change none of their bytes.

    Divergence: a step with a non-finite ``train/*`` metric, or a non-finite tensor in the model's
    state (checked at the logging steps only; a d3rlpy model's state is its own checkpoint bytes,
    seen through its losses), stops the whole job. Each diverged seed's run directory gets
    config.json, metrics.csv up to that step and a ``DIVERGED`` marker, never ``COMPLETE``; the other
    seeds of a vectorized model are not written, and the job trains again as a whole. Raises
    store.Diverged.
    """
    spec = ALGORITHMS[runs[0][1]["algo"]]
    if len(runs) > 1 and not spec.seed_vectorized:
        return [train_seeds([run], dataset, preset, steps, overrides, log_every, progress, eval_episodes,
                            eval_every, timeouts_as_terminals, checkpoint_every, checkpoint_seconds, loggers)[0]
                for run in runs]
    if checkpoint_every < 1 or not checkpoint_seconds > 0:
        raise ValueError("checkpoint_every must be >= 1 and checkpoint_seconds > 0")
    seeds = [int(rc["seed"]) for _, rc in runs]
    config = build_config(spec, preset, runs[0][1].get("delta"), overrides)
    if timeouts_as_terminals is None:
        timeouts_as_terminals = preset.timeouts_as_terminals
    data = tensors_from_dataset(dataset, preset.reward_transform, timeouts_as_terminals)
    obs_dim, act_dim = data.observations.shape[1], data.actions.shape[1]
    vectorized = len(runs) > 1
    algo = spec.cls(obs_dim, act_dim, config, seed=seeds if vectorized else seeds[0])
    data = Batch(*(x.to(algo.device) for x in data))  # where the model trains    algo.offer_support(lambda: support_check(runs[0][1]["env"], data))
    samplers = [BatchSampler(data, algo.batch_size, s) for s in seeds]
    pretrain = spec.cls.pretrain_steps(config)
    total = steps + pretrain
    low = np.asarray(dataset.manifest["action_low"], dtype=np.float32)
    high = np.asarray(dataset.manifest["action_high"], dtype=np.float32)
    curve_episodes = eval_episodes or preset.episodes
    keep = bool(runs[0][1].get("keep_checkpoints"))
    if keep and not eval_every:
        raise ValueError("keep_checkpoints keeps the model at each evaluation point: it needs eval_every")

    def curve_point() -> list[dict]:
        from robustbench_rl.evaluation import evaluate

        points = []
        for k in range(len(seeds)):
            pick = (lambda a, k=k: a[k]) if vectorized else (lambda a: a)
            returns = evaluate(lambda obs: to_env_action(pick(algo.act(obs)), low, high), runs[0][1]["env"], None,
                               curve_episodes)
            points.append({"eval/return_mean": float(returns.mean()), "eval/return_std": float(returns.std())})
        return points

    plugin = ALGORITHMS.package(spec.name)  # (distribution, version) of a plugin's algorithm
    update = algo.update if plugin is None else _checked_update(algo, spec.name, plugin, len(seeds))
    if plugin is not None:  # its actions, before any step: the shape and finiteness the suite relies on
        from robustbench_rl.evaluation import check_first_act

        pick = (lambda a: a[0]) if vectorized else (lambda a: a)
        check_first_act(lambda obs: to_env_action(pick(algo.act(obs)), low, high), runs[0][1]["env"],
                        f"plugin algorithm {spec.name} ({plugin[0]} {plugin[1]})")

    draw = None
    if algo.uses_mdp_dataset:  # d3rlpy's algorithms: its MDPDataset and transition picker
        from robustbench_rl.datasets import to_mdp_dataset

        draw = algo.minibatches(to_mdp_dataset(dataset, preset.reward_transform, timeouts_as_terminals))

    share_cores()  # its share of the cores among the robustbench processes running now
    job = ",".join(path.name for path, _ in runs)
    for path, _ in runs:
        _note_diverged(path)
    resume = store.resume_path([path for path, _ in runs])
    _remove_leftovers([path for path, _ in runs], resume)
    fingerprint = _fingerprint(runs, steps, config, dataset, preset, log_every, eval_episodes, eval_every,
                               timeouts_as_terminals)
    kept = kept_dir(resume)
    rows: list[list[dict]] = [[] for _ in seeds]
    keys: list[str] = []
    start, seconds = 0, 0.0
    recovery = store.recovery_path(resume)
    state, saved = _read_resume(resume, fingerprint, job), resume
    if state is None and recovery.is_file():  # saved there when the results directory could not take it
        state, saved = _read_resume(recovery, fingerprint, job), recovery
    if state is not None:
        algo.load_state_dict(state["algo"])
        for sampler, g in zip(samplers, state["samplers"]):
            sampler.generator.set_state(g)
        rows, keys, start, seconds = state["rows"], state["keys"], state["step"], state["seconds"]
        set_global_rng_state(state["rngs"])
        sys.stderr.write(f"resume: {job} from step {start} of {total}\n")
        sys.stderr.flush()
    else:  # kept models of another job's settings, or of a run given up: not this run's
        shutil.rmtree(kept, ignore_errors=True)
    loggers = loggers if loggers is not None else Loggers()
    loggers.start(runs, rows, json.dumps(fingerprint, sort_keys=True))
    # the rate leaves out the VAE pre-training, the first step (a compiled step compiles there) and
    # the steps of an earlier process
    bar = Progress(total, f"train {spec.name} seed{'s' if vectorized else ''} {','.join(map(str, seeds))}",
                   enabled=progress, warmup=max(pretrain, start) + 1)

    t0 = time.perf_counter() - seconds
    paused = 0.0  # evaluating and checkpointing, left out of the training time
    last_save = time.perf_counter()
    for i in range(start + 1, total + 1):
        if vectorized:
            idx = torch.stack([s.indices() for s in samplers]).to(data.rewards.device)  # [S, B]: a minibatch per seed
            per_seed = update(Batch(*(x[idx] for x in data)))
        elif draw is not None:
            per_seed = [update(draw())]
        else:
            per_seed = [update(samplers[0].sample())]
        share_cores(min_interval=1.0)  # another robustbench process may have started or ended
        bad = [{k: v for k, v in m.items() if k.startswith("train/") and not math.isfinite(v)} for m in per_seed]
        at_eval = bool(eval_every) and (i % eval_every == 0 or i == total)
        if i % log_every == 0 or i == total or at_eval or any(bad):
            wall = round(time.perf_counter() - t0 - paused, 4)
            if at_eval and not any(bad):
                te = time.perf_counter()
                per_seed = [{**m, **pt} for m, pt in zip(per_seed, curve_point())]
                if keep:
                    _keep_models(kept, runs, algo, vectorized, i)
                paused += time.perf_counter() - te
            for k, metrics in enumerate(per_seed):
                row = {"step": i, "wall_time": wall, **metrics}
                keys.extend(key for key in row if key not in keys)
                rows[k].append(row)
                loggers.log(k, row)
            bar.update(i, {k: v for k, v in per_seed[0].items()
                           if k in ("train/q_loss", "train/vae_loss", "eval/return_mean")})
            if not any(bad):
                bad = _nonfinite_parameters(algo, len(seeds))
        if any(bad):
            bar.close()
            _write_diverged(runs, bad, i, rows, keys, config, total, dataset, preset, steps, timeouts_as_terminals,
                            obs_dim, act_dim)
            resume.unlink(missing_ok=True)
            raise store.Diverged(_diverged_message(runs, bad, i))
        if i % checkpoint_every == 0 or i == total or time.perf_counter() - last_save >= checkpoint_seconds:
            ts = time.perf_counter()
            saved = _save_resume(resume, recovery, {
                "fingerprint": fingerprint, "step": i, "seconds": ts - t0 - paused, "algo": algo.state_dict(),
                "samplers": [s.generator.get_state() for s in samplers], "rngs": global_rng_state(),
                "rows": rows, "keys": keys, "loggers": loggers.backends})
            last_save = time.perf_counter()
            paused += last_save - ts
    seconds = time.perf_counter() - t0 - paused
    bar.close()
    models = [algo.member(k) for k in range(len(seeds))] if vectorized else [algo]
    evaluations = [_evaluate(model, runs[0][1]["env"], preset, eval_episodes, low, high) for model in models]
    bad = [{} if e is None or math.isfinite(e["return_mean"]) else {"eval/return_mean": f"{e['return_mean']:g}"}
           for e in evaluations]
    if any(bad):  # a policy whose return is not a number is never a complete run
        _write_diverged(runs, bad, total, rows, keys, config, total, dataset, preset, steps, timeouts_as_terminals,
                        obs_dim, act_dim)
        resume.unlink(missing_ok=True)
        raise store.Diverged(_diverged_message(runs, bad, total))
    loggers.close()  # every point in its backends before the runs are complete
    # every run directory staged first, then all renamed into place at once: a kill while they are
    # written leaves none of them
    try:
        with contextlib.ExitStack() as stack:
            for (run_path, run_config), model, seed_rows, evaluation in zip(runs, models, rows, evaluations):
                full_config = _full_config({**run_config, "timeouts_as_terminals": timeouts_as_terminals}, config,
                                           total, dataset, preset, steps, obs_dim, act_dim)
                _write_run(stack.enter_context(store.staging_dir(run_path)), full_config, model, seed_rows, keys,
                           seconds, total, len(seeds), evaluation, kept / run_path.name if keep else None)
    except OSError as e:  # a full disk or a lost permission after the checks: the training is kept
        where = f" ({e.filename})" if e.filename else ""
        raise store.StoreError(
            f"could not write the runs of {job}: {e.strerror or e}{where}; the trained job is saved in {saved}: "
            f"make room (or fix the permission) and rerun the same command, which finishes from it") from None
    resume.unlink(missing_ok=True)
    recovery.unlink(missing_ok=True)
    shutil.rmtree(kept, ignore_errors=True)
    return [run_path for run_path, _ in runs]


def kept_dir(resume: Path) -> Path:
    """Where a training job keeps its models at the evaluation points until its runs are written:
    beside its resume checkpoint, one folder per run."""
    return resume.with_name(resume.stem + ".kept")


def kept_name(step: int) -> str:
    return f"step_{step}.pt"


class PluginError(store.StoreError):
    """A plugin's algorithm that raised, or returned what the contract does not allow: one line naming
    it and its package; the run stays resumable from its last checkpoint, never complete."""


def _checked_update(algo, name: str, package: tuple[str, str], n_seeds: int):
    """``algo.update`` of a plugin, its exceptions and its results turned into a PluginError."""
    what = f"plugin algorithm {name} ({package[0]} {package[1]})"

    def update(batch):
        from robustbench_rl.external_policy import first_line

        try:
            out = algo.update(batch)
        except Exception as e:  # noqa: BLE001 - the plugin's own failure, whatever it is
            raise PluginError(f"{what}: update raised at step {algo.step + 1}: {first_line(e)}; its run is not "
                              f"complete, and resumes from its last checkpoint once the plugin is fixed") from None
        metrics = out if n_seeds > 1 else [out]
        if not (isinstance(metrics, list) and len(metrics) == n_seeds and all(
                isinstance(m, dict) and all(isinstance(k, str) and isinstance(v, numbers.Real) and not
                                            isinstance(v, bool) for k, v in m.items()) for m in metrics)):
            shape = "a list of one dict a seed" if n_seeds > 1 else "a dict"
            raise PluginError(f"{what}: update returned {type(out).__name__}, where the contract takes {shape} of "
                              f"metric names to floats (algorithms.protocol)")
        return out

    return update


def _state_bytes(model, policy_only: bool = False) -> bytes:
    # through a buffer: torch.save names the archive inside a file after the file (here a random
    # temporary name); this way the same state gives the same bytes
    buf = io.BytesIO()
    save_state(model.policy_state_dict() if policy_only else model.state_dict(), buf)
    return buf.getvalue()


def _keep_models(kept: Path, runs, algo, vectorized: bool, step: int) -> None:
    """Each seed's model at gradient step ``step``, as its run's checkpoint.pt would hold it."""
    for k, (run_path, _) in enumerate(runs):
        model = algo.member(k) if vectorized else algo
        folder = kept / Path(run_path).name
        folder.mkdir(parents=True, exist_ok=True)
        data = _state_bytes(model)
        store.atomic_write(folder / kept_name(step), lambda p, data=data: p.write_bytes(data))


def _evaluate(algo, env: str, preset: EnvPreset, eval_episodes: int | None, low, high) -> dict | None:
    n_eval = preset.episodes if eval_episodes is None else eval_episodes
    if n_eval <= 0:
        return None
    from robustbench_rl.evaluation import evaluate

    returns = evaluate(lambda obs: to_env_action(algo.act(obs), low, high), env, None, n_eval)
    return {"return_mean": float(returns.mean()), "return_std": float(returns.std()), "episodes": n_eval}


def _full_config(run_config, config, total, dataset, preset, steps, obs_dim, act_dim) -> dict:
    """A run's config.json: its run config, steps, the resolved algorithm config, the dataset (a
    Minari dataset's id and the checksum of its files too), versions and the machine (doctor's facts)."""
    source = {"path": str(dataset.path), "name": dataset.path.name, "sha256": dataset.manifest["sha256"],
              "transitions": len(dataset)}
    if "minari" in dataset.manifest:
        source["minari"] = {k: dataset.manifest["minari"][k] for k in ("id", "sha256")}
    return {
        **run_config,
        "steps": steps,
        "gradient_steps": total,
        "algo_config": dataclasses.asdict(config),
        "reward_transform": preset.reward_transform,
        "dataset": source,
        "obs_dim": obs_dim,
        "act_dim": act_dim,
        "action_low": dataset.manifest["action_low"],
        "action_high": dataset.manifest["action_high"],
        "versions": versions(run_config["algo"]),
        "environment": _machine(),
        "format_version": store.RUN_FORMAT_VERSION,
    }


def _machine() -> dict:
    """The machine as robustbench doctor reports it (versions, CPU flags, the precision auto resolves
    to, CUDA, extras), but for what changes while it runs: the threads the cores' sharing gives are
    left out, the settings that bound them kept, so that a resumed run writes the same config.json."""
    machine = environment()
    machine["threads"] = {k: machine["threads"].get(k) for k in ("cores_usable", "OMP_NUM_THREADS", "ROBUSTBENCH_THREADS")}
    return machine


def versions(algo: str) -> dict:
    """The library versions a run records, with the version of the package that added ``algo`` where
    a plugin did."""
    package = ALGORITHMS.package(algo)
    return {**library_versions(), **dict([package] if package else [])}


def _metrics_csv(rows: list[dict], keys: list[str]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=keys, restval="")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def provenance() -> dict:
    """Where a run came from, beyond its settings (config.json): the suite's commit (and whether its
    files differed from it), the command as typed, and when. Kept apart from config.json, which a
    resumed run writes as the uninterrupted one did."""
    import datetime
    import os

    return {**suite_revision(), "command": os.environ.get("ROBUSTBENCH_COMMAND"),
            "written": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}


def _write_run(tmp: Path, full_config, algo, rows, keys, seconds, total, seeds_in_model, evaluation,
               kept: Path | None = None) -> None:
    store.atomic_write_json(tmp / store.CONFIG_FILE, full_config)
    store.atomic_write_json(tmp / store.PROVENANCE_FILE, provenance())
    store.atomic_write_text(tmp / store.METRICS_FILE, _metrics_csv(rows, keys))
    data = _state_bytes(algo)
    store.atomic_write(tmp / store.CHECKPOINT_FILE, lambda p: p.write_bytes(data))
    policy = _state_bytes(algo, policy_only=True)
    store.atomic_write(tmp / store.POLICY_FILE, lambda p: p.write_bytes(policy))
    marker = {"checkpoint_sha256": store.sha256_file(tmp / store.CHECKPOINT_FILE),
              "policy_sha256": store.sha256_file(tmp / store.POLICY_FILE),
              "config_sha256": store.sha256_file(tmp / store.CONFIG_FILE)}
    if kept is not None:  # the models at the evaluation points, by gradient step
        steps = [int(r["step"]) for r in rows if r.get("eval/return_mean", "") != ""]
        (tmp / store.KEPT_DIR).mkdir()
        hashes = {}
        for step in steps:
            target = tmp / store.KEPT_DIR / kept_name(step)
            shutil.copyfile(kept / kept_name(step), target)
            hashes[str(step)] = store.sha256_file(target)
        marker["kept_checkpoints"] = hashes
    # seeds trained as one model share its wall-clock time
    store.atomic_write_json(
        tmp / store.TRAINING_TIME_FILE,
        {"seconds": round(seconds, 6), "minutes": round(seconds / 60, 8), "gradient_steps": total,
         "steps_per_s": round(total / seconds, 3) if seconds > 0 else None,
         "seeds_in_model": seeds_in_model},
    )
    if evaluation is not None:
        store.atomic_write_json(tmp / store.EVALUATION_FILE, evaluation)
    store.atomic_write_json(tmp / store.COMPLETE, marker)


# -- resuming ---------------------------------------------------------------------------------------
RESUME_FORMAT_VERSION = 1


def preset_of_algo(preset: EnvPreset, algo: str) -> EnvPreset:
    """The preset as ``algo``'s training reads it: the other algorithms' steps and options left out,
    so that a change to them leaves this algorithm's resume checkpoints valid."""
    steps = {k: v for k, v in preset.train_steps.items() if k in ("default", algo)}
    options = {k: v for k, v in preset.algo_options.items() if k == algo}
    return dataclasses.replace(preset, train_steps=MappingProxyType(steps), algo_options=MappingProxyType(options))


def _fingerprint(runs, steps, config, dataset, preset, log_every, eval_episodes, eval_every, timeouts) -> dict:
    """What a resume checkpoint continues (as JSON): the runs and their configs, the steps, the
    resolved algorithm config, the dataset's hashes, the preset (as this algorithm reads it), the
    logging and evaluation settings, the time-out convention and the library versions."""
    algo = runs[0][1]["algo"]
    return json.loads(json.dumps({
        "format": RESUME_FORMAT_VERSION, "runs": [[Path(path).name, cfg] for path, cfg in runs], "steps": steps,
        "algo_config": dataclasses.asdict(config), "dataset_sha256": dataset.manifest["sha256"],
        "preset": repr(preset_of_algo(preset, algo)), "log_every": log_every, "eval_episodes": eval_episodes,
        "eval_every": eval_every,
        "timeouts_as_terminals": timeouts, "versions": versions(algo),
    }, sort_keys=True, default=str))


def _write_resume(path: Path, state: dict) -> None:
    buf = io.BytesIO()
    torch.save(state, buf)
    store.atomic_write_checked(path, buf.getvalue())


def _save_resume(resume: Path, recovery: Path, state: dict) -> Path:
    """Write the resume checkpoint; where the results directory cannot take it (full, or no longer
    writable), to its recovery location (``store.recovery_path``). Where it went."""
    try:
        _write_resume(resume, state)
        recovery.unlink(missing_ok=True)
        return resume
    except OSError:
        _write_resume(recovery, state)
        return recovery


def _read_resume(path: Path, fingerprint: dict, job: str, quiet: bool = False) -> dict | None:
    """The resume checkpoint at ``path`` if it is intact and of these settings; else None, with one
    line on stderr where there was one (unless ``quiet``)."""
    if not path.is_file():
        return None
    try:
        state = store.load_tensors(store.read_checked(path), str(path))
        if state["fingerprint"] == fingerprint:
            return state
        why = f"{path}: a resume checkpoint of other settings"
    except Exception as e:  # a checkpoint that does not load is not trusted, whatever the reason
        why = str(e) if isinstance(e, store.StoreError) else f"{path}: unreadable ({type(e).__name__}: {e})"
    if not quiet:
        sys.stderr.write(f"warning: {why}; training {job} from step 0\n")
        sys.stderr.flush()
    return None


def resume_point(job: "TrainJob", dataset: Dataset) -> int:
    """The gradient step at which training ``job`` continues: that of its resume checkpoint (or the
    checkpoint's recovery copy) where it is intact and of the job's settings, as :func:`train_seeds`
    finds it; else 0. Reads the checkpoint and trains nothing: a plan counts the steps left by it."""
    from robustbench_rl.presets import get_preset

    runs = [(Path(path), cfg) for path, cfg in job.runs]
    spec = ALGORITHMS[runs[0][1]["algo"]]
    preset = get_preset(job.preset, runs[0][1]["env"])
    config = build_config(spec, preset, runs[0][1].get("delta"), job.overrides)
    timeouts = preset.timeouts_as_terminals if job.timeouts_as_terminals is None else job.timeouts_as_terminals
    fingerprint = _fingerprint(runs, job.steps, config, dataset, preset, LOG_EVERY, job.eval_episodes,
                               job.eval_every, timeouts)
    resume = store.resume_path([path for path, _ in runs])
    for path in (resume, store.recovery_path(resume)):
        state = _read_resume(path, fingerprint, job.key, quiet=True)
        if state is not None:
            return int(state["step"])
    return 0


def _remove_leftovers(run_paths: list[Path], resume: Path) -> None:
    """What a killed process of this job left: temporary copies of its resume checkpoint, staging
    directories of its runs (see store.atomic_write, store.staging_dir)."""
    for tmp in resume.parent.glob(f".{glob.escape(resume.name)}.*.tmp"):
        tmp.unlink(missing_ok=True)
    for run in run_paths:
        for tmp in run.parent.glob(f".{glob.escape(run.name)}.*.tmp"):
            shutil.rmtree(tmp, ignore_errors=True)


# -- divergence -------------------------------------------------------------------------------------
def _nonfinite_tensors(state, prefix: str = "") -> list[str]:
    """The names of the floating-point tensors of a nested state dict that hold a NaN or an infinity."""
    if isinstance(state, torch.Tensor):
        return [prefix] if state.is_floating_point() and not bool(torch.isfinite(state).all()) else []
    items = state.items() if isinstance(state, dict) else enumerate(state) if isinstance(state, (list, tuple)) else ()
    return [name for k, v in items for name in _nonfinite_tensors(v, f"{prefix}.{k}" if prefix else str(k))]


def _nonfinite_parameters(algo, n_seeds: int) -> list[dict]:
    """Per seed, ``{tensor name: "non-finite"}`` for the non-finite tensors of the model's state (a
    vectorized model's seeds told apart through ``member``)."""
    names = _nonfinite_tensors(algo.state_dict())
    if not names:
        return [{} for _ in range(n_seeds)]
    per_seed = [_nonfinite_tensors(algo.member(k).state_dict()) for k in range(n_seeds)] if n_seeds > 1 else [names]
    if not any(per_seed):
        per_seed = [names] * n_seeds
    return [{name: "non-finite" for name in seed_names} for seed_names in per_seed]


def _write_diverged(runs, bad, step, rows, keys, config, total, dataset, preset, steps, timeouts, obs_dim,
                    act_dim) -> None:
    for (run_path, run_config), seed_bad, seed_rows in zip(runs, bad, rows):
        if not seed_bad:
            continue
        full_config = _full_config({**run_config, "timeouts_as_terminals": timeouts}, config, total, dataset,
                                   preset, steps, obs_dim, act_dim)
        with store.staging_dir(run_path) as tmp:
            store.atomic_write_json(tmp / store.CONFIG_FILE, full_config)
            store.atomic_write_text(tmp / store.METRICS_FILE, _metrics_csv(seed_rows, keys))
            store.atomic_write_json(tmp / store.DIVERGED, {"step": step, "values": {
                k: v if isinstance(v, str) else f"{v:g}" for k, v in seed_bad.items()}})


def _diverged_message(runs, bad, step: int) -> str:
    (first, what), *others = [(path, seed_bad) for (path, _), seed_bad in zip(runs, bad) if seed_bad]
    shown = ", ".join(f"{k}={v:g}" if not isinstance(v, str) else f"{k} {v}" for k, v in list(what.items())[:3])
    also = f" (and {', '.join(p.name for p, _ in others)})" if others else ""
    return (f"{first} diverged at step {step} ({shown}){also}; its metrics.csv and a {store.DIVERGED} marker "
            f"are there and no run of this job is complete: train it again with other settings")


def _note_diverged(run_path: Path) -> None:
    """One line on stderr where the run diverged when last trained: it trains again, from step 0."""
    marker = Path(run_path) / store.DIVERGED
    if marker.is_file() and not store.is_complete(run_path):
        try:
            step = store.read_json(marker).get("step", "?")
        except store.StoreError:
            step = "?"
        sys.stderr.write(f"note: {run_path} diverged at step {step} when last trained; training it again\n")


@dataclass(frozen=True)
class TrainJob:
    """One unit of a training grid: the runs of one (env, algo, delta) that train together (all its
    seeds for an algorithm with a seed axis, else one seed). Plain data, so that any executor can
    ship it to a worker, which loads (and verifies) the dataset itself."""

    runs: tuple[tuple[str, dict], ...]  # (run directory, run config)
    dataset: str  # a dataset directory, or minari:ID (minari_datasets.open_dataset)
    preset: str
    steps: int
    overrides: dict
    eval_episodes: int | None
    eval_every: int | None
    progress: bool
    timeouts_as_terminals: bool | None = None
    checkpoint_every: int = 1000  # resume checkpoints: every N gradient steps or T seconds, whichever first
    checkpoint_seconds: float = 300.0
    loggers: tuple[str, ...] = ("csv",)  # where metrics.csv's rows also go (robustbench_rl.loggers)

    @property
    def key(self) -> str:
        return ",".join(Path(path).name for path, _ in self.runs)


_LOADED: dict[str, Dataset] = {}  # datasets this process has loaded and verified, by path


def run_train_job(job: TrainJob) -> list[str]:
    from robustbench_rl.minari_datasets import open_dataset
    from robustbench_rl.presets import get_preset

    if job.dataset not in _LOADED:
        _LOADED[job.dataset] = open_dataset(job.dataset, job.runs[0][1]["env"])
    dataset = _LOADED[job.dataset]
    preset = get_preset(job.preset, job.runs[0][1]["env"])
    runs = [(Path(path), cfg) for path, cfg in job.runs]
    with Loggers(job.loggers) as loggers:
        paths = train_seeds(runs, dataset, preset, job.steps, job.overrides, progress=job.progress,
                            eval_episodes=job.eval_episodes, eval_every=job.eval_every,
                            timeouts_as_terminals=job.timeouts_as_terminals, checkpoint_every=job.checkpoint_every,
                            checkpoint_seconds=job.checkpoint_seconds, loggers=loggers)
    return [str(p) for p in paths]
