"""The planning layer between the command line and the work.

A command's checked values and the preset resolve here into what it does: one frozen
:class:`RunSpec` per run of ``train`` (its env, algorithm, radius, seed, steps, resolved config,
options, dataset, evaluation and time-out convention, run directory), grouped into the jobs that
train together (:func:`group_jobs`); the evaluation jobs of ``sweep`` (and of ``evaluate``, a sweep
of one policy the suite did not train); the stages of ``reproduce``.
The command line parses, calls these, prints and exits; training and evaluation do the work.

Bad input found while planning is a :class:`BadInput` whose message is one line. Messages that
suggest the command again get its full command line from ``rerun(**changes)``, a function of the
caller's (parameter name -> new value), so that this module knows nothing of the command-line parser.

torch, gymnasium and d3rlpy load inside the functions that use them.
"""

from __future__ import annotations

import dataclasses
import functools
import shlex
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

from robustbench_rl import store
from robustbench_rl.options import check_choice, parse_floats
from robustbench_rl.presets import PRESET_NAMES, EnvPreset, get_preset
from robustbench_rl.selection import cached_choice, choose, parse_selection, saved_selections

Rerun = Callable[..., str]  # (parameter name -> value) -> the running command's line with those changes
Say = Callable[..., None]  # say(line, err=False): one line on stdout, or on stderr
T = TypeVar("T")


class BadInput(Exception):
    """Input that cannot be planned: the message is one line naming the valid choices or the command to run."""


def fail(message: str) -> None:
    raise BadInput(message)


# -- names the command line takes ------------------------------------------------------------------
def algorithm_name(name: str) -> str:
    """A registered algorithm's name; else bad input saying why a plugin of that name is left out,
    or naming the valid algorithms."""
    from robustbench_rl.algorithms import ALGORITHMS

    if name in ALGORITHMS.unavailable:
        fail(ALGORITHMS.unavailable[name])
    return check_choice(name, ALGORITHMS, "algorithm")


def algorithm_names(text: str) -> list[str]:
    """``--algos a,b``: registered names (plugins included), each checked as :func:`algorithm_name` does."""
    names = [algorithm_name(a.strip()) for a in text.split(",") if a.strip()]
    if not names:
        fail("--algos names no algorithm; e.g. --algos sac,drsac (see `robustbench algos`)")
    return names


def env_key(key: str) -> str:
    from robustbench_rl import envs

    return check_choice(key, envs.ENVS, "env")


def preset_of(preset: str, env: str) -> EnvPreset:
    check_choice(preset, PRESET_NAMES, "preset")
    try:
        return get_preset(preset, env)
    except ValueError as e:
        fail(str(e))


# -- command lines a message suggests --------------------------------------------------------------
def command_line(*words, preset: str | None = None, data_dir: Path | None = None,
                 results_dir: Path | None = None) -> str:
    """A full ``robustbench`` command line: ``words``, then those of --preset, --data-dir and
    --results-dir that differ from their defaults, quoted for a shell."""
    out = ["robustbench", *(str(w) for w in words)]
    if preset is not None and preset != "paper":
        out += ["--preset", preset]
    if data_dir is not None and Path(data_dir) != Path("datasets"):
        out += ["--data-dir", str(data_dir)]
    if results_dir is not None and Path(results_dir) != Path("results"):
        out += ["--results-dir", str(results_dir)]
    return " ".join(shlex.quote(w) for w in out)


def gen_data_command(env: str, preset: str, data_dir: Path, seed: int = 0) -> str:
    return command_line("gen-data", env, *(["--seed", seed] if seed else []), preset=preset, data_dir=data_dir)


def first_training(env: str, algo: str, preset: str, data_dir: Path, results_dir: Path, seeds: str | None = None) -> str:
    """The commands that make a first trained run of ``algo`` on ``env``: gen-data where the preset's
    dataset (or any dataset of the env) is not there yet, then train."""
    from robustbench_rl.datasets import find_datasets

    p = get_preset(preset, env)
    train_cmd = command_line("train", algo, "--env", env, *(["--seeds", seeds] if seeds else []), preset=preset,
                             data_dir=data_dir, results_dir=results_dir)
    if (preset_dataset(data_dir, env, p) / store.MANIFEST_FILE).is_file() or len(find_datasets(data_dir, env)) == 1:
        return train_cmd
    return f"{gen_data_command(env, preset, data_dir)} && {train_cmd}"


# -- datasets --------------------------------------------------------------------------------------
def preset_dataset(data_dir: Path, env: str, preset: EnvPreset, seed: int = 0) -> Path:
    """Where the preset's dataset of ``env`` lives (it may not exist yet)."""
    return store.DatasetSpec.of_preset(env, preset, seed).path(data_dir)


def resolve_dataset(data_dir: Path, env: str, preset: EnvPreset, dataset: str | None, seed: int | None,
                    preset_name: str, rerun: Rerun, missing_ok: bool = False) -> Path | None:
    """The dataset a training uses; with ``missing_ok``, None where the preset's is still to be made.
    Without ``dataset``: the preset's dataset of ``seed`` (None: seed 0, or else the env's one dataset,
    whatever its settings); a ``seed`` given is that dataset or an error, never another."""
    from robustbench_rl.datasets import find_datasets

    if dataset is not None:
        path = Path(dataset)
        if not path.is_dir():
            path = store.dataset_dir(data_dir, env, dataset)
        if not (path / store.MANIFEST_FILE).is_file():
            available = ", ".join(p.name for p in find_datasets(data_dir, env)) or "none"
            fail(f"no dataset at '{dataset}' (datasets of {env} under {data_dir}: {available})")
        return path
    path = preset_dataset(data_dir, env, preset, seed or 0)
    if (path / store.MANIFEST_FILE).is_file():
        return path
    found = find_datasets(data_dir, env)
    if seed is not None and not missing_ok:
        fail(f"no dataset of seed {seed} for {env} under {data_dir} ({path.name}; datasets of {env}: "
             f"{', '.join(p.name for p in found) or 'none'}); run: "
             f"{gen_data_command(env, preset_name, data_dir, seed)} && {rerun()}")
    if seed is not None:
        return None
    if len(found) == 1:
        return found[0]
    if not found:
        if missing_ok:
            return None
        fail(f"no dataset for {env} under {data_dir}; run: {gen_data_command(env, preset_name, data_dir, 0)} "
             f"&& {rerun()}")
    fail(f"several datasets for {env} under {data_dir}, none named {path.name}; choose one with --dataset: "
         + ", ".join(p.name for p in found) + f"; e.g. {rerun(dataset=found[0].name)}")
    return path


def is_minari(dataset: str | None) -> bool:
    from robustbench_rl.minari_datasets import PREFIX

    return dataset is not None and dataset.startswith(PREFIX)


def need_minari(what: str) -> None:
    from robustbench_rl.minari_datasets import INSTALL

    try:
        import minari  # noqa: F401
    except ImportError:
        fail(f"{what} needs Minari; install it with: {INSTALL}")


def minari_dataset(dataset: str, env: str | None):
    """The dataset of ``--dataset minari:ID``, read as env ``env`` or the one its env spec names."""
    from robustbench_rl.minari_datasets import PREFIX, load

    need_minari(f"--dataset {dataset}")
    return load(dataset[len(PREFIX):], None if env is None else env_key(env))


# -- training --------------------------------------------------------------------------------------
def group_jobs(seed_vectorized: bool, runs: Sequence[T]) -> list[list[T]]:
    """The jobs of the runs of one (env, algo, delta) that differ only in their seed: all of them as
    one job (one vectorized model) where the algorithm has a seed axis, else one job per run."""
    if not runs:
        return []
    return [list(runs)] if seed_vectorized else [[run] for run in runs]


PLACEMENT = ("device",)  # config fields that say where a run trains, not what: they name no run


def run_options(overrides: dict, timeouts_as_terminals: bool | None, preset: EnvPreset) -> tuple[dict, bool]:
    """The options a run is named and labelled by, and its time-out convention: the config overrides
    but PLACEMENT, plus ``timeouts_as_terminals`` where it departs from the preset's (the algorithm's
    config takes the overrides alone)."""
    name_options = {k: v for k, v in overrides.items() if k not in PLACEMENT}
    if timeouts_as_terminals is not None and timeouts_as_terminals != preset.timeouts_as_terminals:
        name_options["timeouts_as_terminals"] = timeouts_as_terminals
    return name_options, preset.timeouts_as_terminals if timeouts_as_terminals is None else timeouts_as_terminals


def run_differences(run_path: Path, steps: int, manifest: dict, dataset_name: str, config,
                    eval_every: int | None = None, timeouts_as_terminals: bool | None = None,
                    keep_checkpoints: bool = False) -> list[str]:
    """What differs between the complete run at ``run_path`` and the one these settings would train
    on the dataset of ``manifest``: 'steps 2000 -> 50', 'backend fast-compiled -> fast', ...; empty
    when they are the same."""
    import json

    try:
        cfg = store.read_json(Path(run_path) / store.CONFIG_FILE)
    except store.StoreError:
        return ["config.json unreadable"]
    as_json = json.loads(json.dumps(dataclasses.asdict(config)))  # tuples as JSON lists, like config.json
    out = [f"{what} {old} -> {new}" for what, old, new in (
        ("steps", cfg.get("steps"), steps), ("eval_every", cfg.get("eval_every"), eval_every),
        ("timeouts_as_terminals", cfg.get("timeouts_as_terminals"), timeouts_as_terminals),
        ("keep_checkpoints", bool(cfg.get("keep_checkpoints")), keep_checkpoints)) if old != new]
    # the arrays a run trained on; the behavior policy's file is not one of them (it was d3rlpy's
    # pickled .d3 before it became behavior_policy.pt: a dataset made again is the same data)
    def arrays(hashes) -> dict:
        return {k: v for k, v in (hashes or {}).items() if k.endswith(".npy")}

    if arrays(cfg.get("dataset", {}).get("sha256")) != arrays(manifest["sha256"]):
        out.append(f"dataset {cfg.get('dataset', {}).get('name')} -> {dataset_name} (another sha256)")
    old_algo = cfg.get("algo_config") or {}
    # a field added to the config after a run was made, at its default, is that run's behaviour
    defaults = {f.name: json.loads(json.dumps(f.default)) for f in dataclasses.fields(config)
                if f.default is not dataclasses.MISSING}
    for k in sorted((set(old_algo) | set(as_json)) - set(PLACEMENT)):  # a run trained elsewhere is the same run
        if k not in old_algo and k in defaults and as_json.get(k) == defaults[k]:
            continue
        if old_algo.get(k) != as_json.get(k):
            out.append(f"{k} {old_algo.get(k)} -> {as_json.get(k)}")
    return out


@dataclass(frozen=True)
class RunSpec:
    """One run, resolved: everything that decides what it trains and where it is written."""

    path: Path  # its run directory
    env: str
    algo: str
    delta: float | None  # the KL radius of a robust algorithm, else None
    seed: int
    preset: str
    options: dict  # what the run is named and labelled by: the config overrides, a departing time-out convention
    steps: int  # gradient steps of the algorithm's own training
    gradient_steps: int  # with its pre-training steps (a VAE's)
    config: object  # the resolved algorithm config
    reward_transform: str | None
    eval_episodes: int  # nominal-env episodes after training (0: none)
    eval_every: int | None  # the learning curve's period in gradient steps
    timeouts_as_terminals: bool
    keep_checkpoints: bool = False  # the model at each evaluation point, for sweep --select

    def run_config(self) -> dict:
        """What a training job records of the run as given (the head of its ``config.json``)."""
        kept = {"keep_checkpoints": True} if self.keep_checkpoints else {}  # absent: none kept, as older runs
        return {"env": self.env, "algo": self.algo, "delta": self.delta, "seed": self.seed, "preset": self.preset,
                "options": dict(self.options), "eval_every": self.eval_every, **kept}

    def planned_config(self) -> dict:
        """What the run's ``config.json`` will record of its settings, before it trains."""
        return {**self.run_config(), "timeouts_as_terminals": self.timeouts_as_terminals, "steps": self.steps,
                "gradient_steps": self.gradient_steps, "reward_transform": self.reward_transform,
                "eval_episodes": self.eval_episodes, "algo_config": dataclasses.asdict(self.config)}


@dataclass(frozen=True)
class TrainRequest:
    """The values of a ``train`` command, each checked on its own; :func:`plan_train` resolves the rest."""

    algo: str
    env: str | None
    deltas: tuple[float, ...] | None  # None: the preset's radius (and a non-robust algorithm's)
    steps: int | None
    seeds: tuple[int, ...]
    dataset: str | None
    dataset_seed: int | None  # None: not given (the preset's seed 0, or the env's one dataset)
    overrides: dict
    force: bool
    eval_episodes: int | None
    eval_every: int | None
    timeouts_as_terminals: bool | None
    executor: str
    workers: int | None
    address: str | None
    dry_run: bool
    checkpoint_every: int
    preset: str
    data_dir: Path
    results_dir: Path
    progress: bool
    keep_checkpoints: bool = False
    loggers: tuple[str, ...] = ("csv",)  # where metrics.csv's rows also go; they name no run


@dataclass(frozen=True)
class TrainGrid:
    """A ``train`` command, planned: the runs it trains, grouped into jobs, and the dataset they train on."""

    request: TrainRequest
    env: str
    preset: EnvPreset
    deltas: tuple[float | None, ...]
    dataset: object  # the loaded and verified Dataset; None in a dry run whose dataset is still to be made
    dataset_ref: str | None  # its directory, or minari:ID
    dataset_text: str  # the dataset as a dry run shows it
    steps: int
    pretrain_steps: int
    timeouts_as_terminals: bool
    jobs: tuple[tuple[RunSpec, ...], ...]

    @property
    def algo(self) -> str:
        return self.request.algo

    @functools.cached_property
    def resumes(self) -> tuple[int, ...]:
        """The gradient step each job continues from (0: the start), read from its resume checkpoint."""
        from robustbench_rl.training import resume_point

        if self.dataset is None:  # a dry run whose dataset is still to be made: nothing trained on it yet
            return (0,) * len(self.jobs)
        return tuple(resume_point(job, self.dataset) for job in train_jobs(self))

    def estimate(self):
        """The time of the steps left: a job that resumes is timed from its checkpoint's step."""
        from robustbench_rl import costs

        r, p = self.request, self.preset
        spec = _spec(r.algo)
        total_steps = self.steps + self.pretrain_steps
        n_eval = p.episodes if r.eval_episodes is None else r.eval_episodes
        estimate = costs.Estimate()
        for job, start in zip(self.jobs, self.resumes):
            estimate += costs.train_estimate(self.env, r.algo, r.preset, total_steps - start,
                                             len(job) if spec.seed_vectorized else 1, n_eval,
                                             costs.curve_points(total_steps, r.eval_every, start),
                                             costs.options_key(r.overrides))
        return estimate

    def headline(self) -> str:
        """The plan line printed before the work."""
        from robustbench_rl import costs

        n_seeds, n_deltas = len(self.request.seeds), len(self.deltas)
        what = f"{self.algo}, {n_seeds} seed{'s' if n_seeds > 1 else ''} x {n_deltas} delta" \
            f"{'s' if n_deltas > 1 else ''}, {self.steps + self.pretrain_steps:,} gradient steps each"
        resumed = [start for start in self.resumes if start]
        if len(self.jobs) == 1 and resumed:
            what += f"; resumes at step {resumed[0]:,}"
        elif resumed:
            what += f"; {len(resumed)} of the {len(self.jobs)} jobs resume from their checkpoints"
        estimate, device = self.estimate(), self.request.overrides.get("device", "cpu")
        if device != "cpu":
            what += f", on {device}"
            if estimate.caveat:  # no run on the device timed yet
                estimate.caveat = f"CPU rates: on {device} it takes far less"
        return costs.plan_line(f"train {self.algo} on {self.env}", self.request.preset, len(self.jobs), what,
                               estimate)

    def describe(self) -> list[str]:
        """A dry run's lines: every run's resolved config, then every job."""
        lines = []
        for job in self.jobs:
            for run in job:
                lines += [f"run {run.path}: would train", f"  dataset: {self.dataset_text}"]
                for key, value in run.planned_config().items():
                    if key == "algo_config":
                        value = ", ".join(f"{k}={v}" for k, v in value.items())
                    lines.append(f"  {key}: {value}")
        for i, job in enumerate(self.jobs, 1):
            seeds_text = ",".join(str(run.seed) for run in job)
            d = job[0].delta
            start = self.resumes[i - 1]
            lines.append(f"job {i}/{len(self.jobs)}: {self.algo} {self.env}{'' if d is None else f' delta {d:g}'} "
                         f"seeds {seeds_text}{' (one vectorized model)' if len(job) > 1 else ''}: "
                         f"{self.steps + self.pretrain_steps:,} gradient steps"
                         f"{f', resumes at step {start:,}' if start else ''}")
        return lines


def _spec(algo: str):
    from robustbench_rl.algorithms import ALGORITHMS

    return ALGORITHMS[algo]


def run_bytes(spec, config, ds, steps: int) -> int:
    """About what one run writes: its checkpoint (a fresh model's state), as much again for the
    resume checkpoint's optimizer state, twice for the staging copy, and its metrics rows."""
    import torch

    obs_dim = int(ds.observations.shape[1]) if ds is not None else 64
    act_dim = int(ds.actions.shape[1]) if ds is not None else 8
    state = spec.cls(obs_dim, act_dim, config, seed=0).state_dict()

    def size(x) -> int:
        if isinstance(x, torch.Tensor):
            return x.numel() * x.element_size()
        if isinstance(x, (bytes, bytearray)):
            return len(x)
        if isinstance(x, dict):
            return sum(size(v) for v in x.values())
        if isinstance(x, (list, tuple)):
            return sum(size(v) for v in x)
        return 64

    return 4 * size(state) + (steps // 100 + 1) * 2048 + 2**20


def plan_train(r: TrainRequest, rerun: Rerun, say: Say) -> TrainGrid:
    """The runs of ``r`` and their jobs. Checks, before any work: the configs, the dataset, (unless a
    dry run) the output directory's space; each complete run is skipped, or refused where its
    settings differ (without ``force``). ``say`` gets the notes and skips as they are found."""
    from robustbench_rl.datasets import load_dataset
    from robustbench_rl.training import build_config

    spec = _spec(r.algo)
    minari_ds = minari_dataset(r.dataset, r.env) if is_minari(r.dataset) else None
    env = minari_ds.manifest["env"] if minari_ds is not None else env_key(r.env or "pendulum")
    p = preset_of(r.preset, env)
    deltas = (tuple(r.deltas) if r.deltas is not None else (p.delta,)) if spec.robust else (None,)
    try:
        configs = [build_config(spec, p, d, r.overrides) for d in deltas]
    except (ValueError, TypeError) as e:
        fail(str(e))
    ds, ds_ref = minari_ds, r.dataset
    if minari_ds is None:
        ds_path = resolve_dataset(r.data_dir, env, p, r.dataset, r.dataset_seed, r.preset, rerun,
                                  missing_ok=r.dry_run)
        ds_ref = None if ds_path is None else str(ds_path)
        if ds_path is not None:
            ds = load_dataset(ds_path)
            if ds.manifest["env"] != env:
                fail(f"{ds_path}: dataset of env '{ds.manifest['env']}', not '{env}'")
    n_steps = r.steps or p.steps_for(r.algo)
    warmup = getattr(configs[0], "warmup_steps", None)  # d3rlpy's PLAS, BEAR
    if warmup is not None and warmup >= n_steps:
        say(f"note: {r.algo} spends its first {warmup:,} gradient steps in its warm-up phase (warmup_steps), "
            f"so all {n_steps:,} of this run; --option warmup_steps=N shortens it", err=True)
    name_options, timeouts = run_options(r.overrides, r.timeouts_as_terminals, p)
    if not r.dry_run:  # before any work: the output directory and its space
        need = len(r.seeds) * len(deltas) * run_bytes(spec, configs[0], ds, n_steps)
        store.check_output_dir(store.runs_dir(r.results_dir, env), need, "--results-dir")
    n_eval = p.episodes if r.eval_episodes is None else r.eval_episodes
    jobs = []
    for d, config in zip(deltas, configs):
        todo = []
        for s in r.seeds:
            run = RunSpec(store.run_dir(r.results_dir, env, r.algo, d, s, name_options), env, r.algo, d, s, r.preset,
                          name_options, n_steps, n_steps + spec.cls.pretrain_steps(config), config,
                          p.reward_transform, n_eval, r.eval_every, timeouts, r.keep_checkpoints)
            if store.is_complete(run.path) and not r.force:
                # a foreign, old-format or corrupt run is refused, not overwritten
                store.read_run_config(run.path)
                store.verify_checkpoint(run.path)
                if ds is not None:
                    differs = run_differences(run.path, n_steps, ds.manifest, ds.path.name, config, r.eval_every,
                                              timeouts, r.keep_checkpoints)
                    if not differs:
                        say(f"skip (complete): {run.path}")
                        continue
                    # a complete run is never replaced by other settings without --force
                    if r.dry_run:
                        say(f"run {run.path}: complete with other settings ({'; '.join(differs)}); "
                            f"refused without --force")
                        continue
                    fail(f"{run.path} is a complete run with other settings ({'; '.join(differs)}); "
                         f"--force replaces it once the new run is complete, or choose another "
                         f"--results-dir: {rerun(force=True)}")
            todo.append(run)
        jobs += [tuple(group) for group in group_jobs(spec.seed_vectorized, todo)]
    if ds is not None and jobs:
        check_memory(spec, configs[0], ds, max(len(job) for job in jobs), rerun)
    dataset_text = ds_ref if ds_ref is not None else (
        f"{preset_dataset(r.data_dir, env, p, r.dataset_seed or 0)} (not there yet: "
        f"{gen_data_command(env, r.preset, r.data_dir, r.dataset_seed or 0)} makes it)")
    return TrainGrid(r, env, p, deltas, ds, ds_ref, dataset_text, n_steps, spec.cls.pretrain_steps(configs[0]),
                     timeouts, tuple(jobs))


def _available_memory() -> int | None:
    """Bytes of memory available to a new allocation now (Linux's MemAvailable), None where unknown."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def training_memory(spec, config, obs_dim: int, act_dim: int, seeds: int) -> int:
    """An estimate of a training job's peak memory: per seed, its whole state (parameters, optimizer
    moments, targets: a one-seed model's ``state_dict``, measured) and its gradients, plus the largest
    activations of a step (batch x next-state samples x width, a few layers' worth, forward and back)."""
    import torch

    def tensor_bytes(x) -> int:
        if isinstance(x, torch.Tensor):
            return x.numel() * x.element_size()
        if isinstance(x, dict):
            return sum(tensor_bytes(v) for v in x.values())
        if isinstance(x, (list, tuple)):
            return sum(tensor_bytes(v) for v in x)
        return len(x) if isinstance(x, bytes) else 0

    one = tensor_bytes(spec.cls(obs_dim, act_dim, config, seed=0).state_dict())
    values = dataclasses.asdict(config)
    width = values.get("hidden", 256)
    width = max(width) if isinstance(width, (list, tuple)) else int(width)
    rows = int(values.get("batch_size", 256)) * int(values.get("n_next_samples", 1) or 1)
    return seeds * (2 * one + 12 * rows * width * 4)


def check_memory(spec, config, ds, seeds: int, rerun: Rerun) -> None:
    """Bad input where a job of ``seeds`` seeds in one model would not fit the memory available."""
    need = training_memory(spec, config, ds.observations.shape[1], ds.actions.shape[1], seeds)
    need += sum(getattr(ds, k).nbytes for k in ("observations", "actions", "rewards", "next_observations"))
    have = _available_memory()
    if have is not None and need > 0.9 * have:
        fits = max(1, int(seeds * 0.9 * have / need))
        fail(f"{seeds:,} seeds in one model need about {need / 2**30:.1f} GiB, this machine has "
             f"{have / 2**30:.1f} GiB available; train at most about {fits:,} seeds at a time (--seeds)")


def claim(grid: TrainGrid, hold: Callable, say: Say) -> TrainGrid:
    """The grid less the runs another process completed while it was planned, each run to train
    locked (``hold(lock)`` keeps a lock until the command ends)."""
    runs = [run for job in grid.jobs for run in job]
    planned_complete = {run.path for run in runs if store.is_complete(run.path)}  # --force
    for run in runs:
        hold(store.locked(run.path, grid.request.results_dir, "run"))
    done = [run.path for run in runs if run.path not in planned_complete and store.is_complete(run.path)]
    for path in done:
        say(f"skip (completed meanwhile by another process): {path}")
    jobs = tuple(kept for kept in (tuple(run for run in job if run.path not in done) for job in grid.jobs) if kept)
    return dataclasses.replace(grid, jobs=jobs)


def train_jobs(grid: TrainGrid) -> list:
    """The grid's jobs as the executors ship them (``training.TrainJob``)."""
    from robustbench_rl import training

    r = grid.request
    parallel = r.executor == "ray" or (r.workers or 1) > 1
    return [training.TrainJob(tuple((str(run.path), run.run_config()) for run in job), str(grid.dataset_ref),
                              r.preset, grid.steps, dict(r.overrides), r.eval_episodes, r.eval_every,
                              r.progress and not parallel, grid.timeouts_as_terminals, r.checkpoint_every,
                              loggers=r.loggers)
            for job in grid.jobs]


def run_train(grid: TrainGrid) -> Iterator[list[str]]:
    """Train every job of the grid with the request's executor; yields each job's run directories
    as it completes, and records its rate (for the estimates) where it ran the preset's config."""
    from robustbench_rl import costs, training
    from robustbench_rl.executors import execute

    r = grid.request
    if grid.dataset is not None:
        training._LOADED[grid.dataset_ref] = grid.dataset  # verified: in-process jobs do not load it again
    jobs = train_jobs(grid)
    # locally one job at a time by default (a job uses every core); Ray sizes itself to the cluster
    workers = (r.workers or 1) if r.executor == "local" else r.workers
    for _, paths in execute(training.run_train_job, jobs, r.executor, workers, r.address):
        # a run with options (another precision, a device, diagnostics) is timed under a key of its own
        timing = store.read_json(Path(paths[0]) / store.TRAINING_TIME_FILE)
        if costs.oversubscribed(workers or 1):
            yield paths
            continue
        costs.record(f"{costs.train_key(grid.env, r.algo, r.preset)}/s{timing['seeds_in_model']}"
                     f"{costs.options_key(r.overrides)}", timing["steps_per_s"], unit="gradient steps/s")
        yield paths


# -- gen-data --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class GenDataRequest:
    """The values of a ``gen-data`` command, each checked on its own; :func:`plan_gen_data` resolves the rest."""

    env: str
    behavior: str  # td3 | sac
    behavior_steps: int | None  # None: the preset's
    samples: int | None
    epsilon: float | None
    protocol: str
    seed: int
    force: bool
    dry_run: bool
    checkpoint_every: int | None
    engine: str
    preset: str
    data_dir: Path
    progress: bool


@dataclass(frozen=True)
class GenDataPlan:
    """A ``gen-data`` command, planned: the dataset, what is on disk of it, and what is left to do."""

    request: GenDataRequest
    spec: store.DatasetSpec
    path: Path
    state: str  # "exists" (verified, skipped) | "recipe" (its arrays rebuilt) | "generate"
    done: tuple[int, int]  # behavior steps and transitions an interrupted generation resumes from
    episodes: int  # the preset's evaluation episodes: the card's reference scores

    def describe(self) -> list[str]:
        state = {"exists": "exists, skipped", "recipe": "its recipe only, the arrays would be rebuilt",
                 "generate": "would be generated"}[self.state]
        d = self.spec
        return [f"dataset {self.path}: {state}",
                f"  env={d.env} behavior={d.behavior} behavior_steps={d.behavior_steps} samples={d.samples} "
                f"epsilon={d.epsilon:g} protocol={d.protocol} seed={d.seed}"]

    def headline(self) -> str:
        from robustbench_rl import costs

        d, q = self.spec, self.request
        what = (f"{d.behavior}, {d.behavior_steps:,} behavior steps, {d.protocol} protocol, {d.samples:,} "
                f"transitions at epsilon {d.epsilon:g}")
        if self.state == "recipe":
            what += "; rebuilt from its behavior policy"
        if self.done[1]:
            what += f"; resumes at {self.done[1]:,} transitions"
        elif self.done[0]:
            what += f"; resumes at {self.done[0]:,} behavior steps"
        return costs.plan_line(f"gen-data {d.env}", q.preset, 1, what, costs.gen_data_estimate(
            d.env, d.behavior, d.behavior_steps, d.samples, d.protocol, self.done, q.engine))


def plan_gen_data(q: GenDataRequest, hold: Callable) -> GenDataPlan:
    """The dataset of ``q`` and its state on disk. Unless a dry run, first the output directory and its
    space are checked and the dataset's lock is taken (``hold(lock)`` keeps it until the command ends)."""
    from robustbench_rl import envs
    from robustbench_rl.datasets import is_recipe, saved_progress

    p = preset_of(q.preset, q.env)
    eps = p.epsilon if q.epsilon is None else q.epsilon
    if not (0.0 <= eps <= 1.0):
        fail(f"--epsilon must be in [0, 1], got {eps}")
    spec = store.DatasetSpec(env=q.env, behavior=q.behavior, behavior_steps=q.behavior_steps or p.behavior_steps,
                             epsilon=eps, samples=q.samples or p.samples, seed=q.seed, protocol=q.protocol)
    path = spec.path(q.data_dir)
    if not q.dry_run:  # before any work: the output directory and its space, then the dataset's lock
        e = envs.get_spec(q.env)  # the arrays (float32 states, actions, rewards; bool flags), twice while staged
        need = 2 * spec.samples * (4 * (2 * e.obs_dim + e.act_dim + 1) + 2) + 64 * 2**20
        store.check_output_dir(path.parent, need, "--data-dir")
        hold(store.locked(path, q.data_dir, "dataset"))
    recipe = path.is_dir() and not q.force and is_recipe(path)
    state = "recipe" if recipe else "exists" if path.is_dir() and not q.force else "generate"
    done = (0, 0) if state == "exists" else saved_progress(q.data_dir, spec)
    if state == "recipe":  # no behavior training: the manifest's policy collects
        done = (spec.behavior_steps, done[1])
    return GenDataPlan(q, spec, path, state, done, p.episodes)


def run_gen_data(plan: GenDataPlan, rerun: Rerun, say: Say) -> Path:
    """Make the planned dataset (or verify the one there) and its card; record the rates where the
    generation ran without oversubscribing the cores. Returns the dataset's directory."""
    from robustbench_rl import costs, dataset_card
    from robustbench_rl.datasets import generate_dataset, load_dataset, rebuild_dataset, seal_manifest
    from robustbench_rl.runtime import register_process

    q, path = plan.request, plan.path
    if plan.state == "exists":
        load_dataset(path)  # verified, or a one-line error naming the bad file
        say(f"skip (exists, verified): {path}  ({rerun(force=True)} regenerates it)")
        try:
            if seal_manifest(path):
                say(f"sealed: {path / store.MANIFEST_FILE} (written before manifests were sealed)")
        except OSError as e:  # a dataset in a folder this user cannot write: used as it is
            say(f"warning: {path / store.MANIFEST_FILE} left unsealed ({e.strerror or e})", err=True)
        if not (path / dataset_card.FILE).is_file():  # a dataset made before cards, or its card deleted
            try:
                say(f"card: {dataset_card.write(path, plan.episodes)}")
            except OSError as e:  # a dataset in a folder this user cannot write: used as it is
                say(f"warning: no card written in {path} ({e.strerror or e})", err=True)
        return path
    # counted among the cores' users, so that a training beside it takes fewer threads; its own
    # thread count stays torch's, which its arrays depend on (the manifest records it)
    register_process()
    if plan.state == "recipe":
        path, differ = rebuild_dataset(path, progress=q.progress, checkpoint_every=q.checkpoint_every)
        if differ:
            say(f"warning: {path}: the arrays rebuilt on this machine differ from its recipe's "
                f"({', '.join(differ)}); the manifest now names this machine's, and keeps the recipe's "
                f"under 'rebuilt'", err=True)
        else:
            say("rebuilt: every array's SHA-256 is the recipe's")
        say(f"dataset: {path}")
        say(f"card: {dataset_card.write(path, plan.episodes)}")
        return path
    d = plan.spec
    path = generate_dataset(q.data_dir, d, progress=q.progress, checkpoint_every=q.checkpoint_every, engine=q.engine)
    timing = store.read_json(path / store.MANIFEST_FILE)["behavior"]
    behavior_seconds, collect_seconds = float(timing["train_seconds"]), float(timing["collect_seconds"])
    if not costs.oversubscribed():  # beside more robustbench processes than cores: the load's rate, not kept
        costs.record(costs.behavior_key(d.env, d.behavior, d.protocol, q.engine),
                     costs.behavior_updates(d.protocol, d.behavior_steps) / max(behavior_seconds, 1e-3),
                     unit="updates/s")
        costs.record(costs.collect_key(d.env, d.protocol), d.samples / max(collect_seconds, 1e-3),
                     unit="transitions/s")
    say(f"dataset: {path}")
    say(f"card: {dataset_card.write(path, plan.episodes)}")
    return path


# -- sweeps ----------------------------------------------------------------------------------------
def infer_env(param: str, rerun: Rerun) -> str:
    """The one env that has parameter ``param``; else bad input naming the parameters or the envs."""
    from robustbench_rl import envs

    candidates = envs.envs_with_param(param)
    if len(candidates) == 1:
        return candidates[0]
    if not candidates:
        names = sorted({p.name for s in envs.ENVS.values() for p in s.params} | set(envs.PERTURBATION_KINDS))
        check_choice(param, names, "parameter")
    fail(f"parameter '{param}' exists in several envs; choose one with --env: {', '.join(candidates)}; "
         f"e.g. {rerun(env=candidates[0])}")
    return ""


@dataclass(frozen=True)
class SweepRequest:
    """The values of a ``sweep`` command, each checked on its own; :func:`plan_sweep` resolves the rest."""

    param: str
    env: str | None
    levels: str | None  # as given, e.g. "1.0,1.2"; None: the preset's grid
    episodes: int | None
    algos: str | None  # as given, e.g. "sac,drsac"; None: every algorithm
    executor: str
    workers: int | None
    address: str | None
    preset: str
    data_dir: Path
    results_dir: Path
    progress: bool
    select: str = "final"  # which model of each run: final | best-nominal:K | fqe[:N] (selection.parse_selection)


@dataclass(frozen=True)
class SweepGrid:
    """A ``sweep`` command, planned: its evaluation jobs (every run to sweep at every level) and
    every complete run of the env as the summary labels it; or ``evaluate``'s, of one external policy."""

    request: SweepRequest
    env: str
    param: str
    levels: tuple[float, ...]
    episodes: int
    runs: tuple[Path, ...]  # the runs swept
    known: dict  # run name -> KnownRun, of every complete run of the env and external policy (known_runs)
    jobs: tuple  # EvalJob, run by run and level by level
    todo: int  # the jobs not done before
    workers: int
    selection: object = None  # selection.Selection; None: the final models
    to_choose: tuple = ()  # (run, number of kept models) whose selection is still to be made
    policy: object = None  # external_policy.ExternalPolicy evaluated in place of runs (robustbench evaluate)

    def headline(self) -> str:
        from robustbench_rl import costs

        n = len(self.runs)
        swept = f"policy {self.policy.name}" if self.policy is not None else f"{n} run{'s' if n != 1 else ''}"
        what = (f"{swept} x {len(self.levels)} levels of {self.param}, "
                f"{self.episodes} episodes each, {len(self.jobs) - self.todo} done before, {self.workers} worker"
                f"{'s' if self.workers != 1 else ''}")
        n_kept = sum(n for _, n in self.to_choose)
        choosing = self.selection.episodes(n_kept) if self.selection else 0
        fitting = n_kept * self.selection.k if self.selection is not None and self.selection.kind == "fqe" else 0
        runs = f"the {len(self.to_choose)} run{'s' if len(self.to_choose) != 1 else ''} not chosen before"
        if choosing:
            what += f"; models chosen by {self.selection}: {choosing:,} online episodes on the nominal env for {runs}"
        elif fitting:
            what += (f"; models chosen by {self.selection}, offline: at most {n_kept:,} FQE fits of "
                     f"{self.selection.k:,} steps for {runs}")
        jobs = self.todo + (choosing / self.episodes)  # a selection episode costs what a sweep episode does
        stage = "evaluate" if self.policy is not None else "sweep"
        return costs.plan_line(f"{stage} {self.env} {self.param}", self.request.preset,
                               max(self.todo, bool(choosing or fitting)), what,
                               costs.sweep_estimate(self.env, jobs, self.episodes, self.workers, fitting))

    def describe(self) -> list[str]:
        levels = ", ".join(store.fmt_number(lv) for lv in self.levels)
        if self.policy is not None:
            return [f"  policy {self.policy.name} ({self.policy.form} {self.policy.source}, hash "
                    f"{self.policy.sha256}): levels {levels}"]
        return [f"  run {run}: levels {levels}" for run in self.runs]


def plan_sweep(q: SweepRequest, rerun: Rerun) -> SweepGrid:
    """The evaluation jobs of ``q``. Checks, before any work: the env, the parameter and its levels, the
    algorithms, every run's checkpoint and algorithm; bad input where there is no run to sweep."""
    from robustbench_rl.algorithms import ALGORITHMS

    env = env_key(q.env) if q.env is not None else infer_env(q.param, rerun)
    param = sweep_param(env, q.param)
    p = preset_of(q.preset, env)
    levels = sweep_levels(env, param, q.levels, p, rerun)
    wanted = algorithm_names(q.algos) if q.algos is not None else None
    every, labels, known = known_runs(q.results_dir, env)
    configs = every if wanted is None else [(r, c) for r, c in every if c["algo"] in wanted]
    for r, c in configs:  # before any job starts: a corrupt checkpoint, a missing plugin: one line
        store.verify_checkpoint(r)
        try:
            ALGORITHMS[c["algo"]]
        except KeyError as e:  # a plugin's run, the plugin no longer installed (or broken)
            fail(f"{r}: its algorithm is not available: {e}; --algos sweeps the others")
        package = ALGORITHMS.package(c["algo"])
        if package is not None:  # a plugin's policy, its first act checked before any job
            from robustbench_rl.evaluation import check_first_act
            from robustbench_rl.policy import Policy

            check_first_act(Policy(r), env, f"{r.name}, plugin algorithm {c['algo']} ({package[0]} {package[1]})")
    if not configs:
        fail(f"no trained runs for {env} under {store.runs_dir(q.results_dir, env)}"
             f"{' for ' + q.algos if q.algos else ''}; run: "
             f"{first_training(env, (wanted or ['sac'])[0], q.preset, q.data_dir, q.results_dir)} && {rerun()}")
    try:
        selection = parse_selection(q.select)
    except ValueError as e:
        fail(str(e))
    to_choose = []
    if not selection.is_final:
        bare = [r for r, _ in configs if not store.kept_checkpoints(r)]
        if bare:
            fail(f"--select {selection} chooses among the models a run kept (train --eval-every N "
                 f"--keep-checkpoints); {len(bare)} of the runs kept none, e.g. {bare[0]}; --algos sweeps the others")
        for r, c in configs:
            chosen = cached_choice(q.results_dir, env, r, selection)
            if chosen is None:
                to_choose.append((r, len(store.kept_checkpoints(r))))
            else:
                known[r.name + selection.tag] = _known_choice(labels[r], int(c["seed"]), selection, chosen)
    episodes = q.episodes or p.episodes
    jobs = _sweep_jobs(configs, known, selection, env, param, levels, episodes)
    todo = _todo(q.results_dir, jobs)
    return SweepGrid(q, env, param, tuple(levels), episodes, tuple(r for r, _ in configs), known, tuple(jobs), todo,
                     _workers(q, todo), selection, tuple(to_choose))


def sweep_param(env: str, param: str) -> str:
    """An env parameter or perturbation kind of ``env``; else bad input naming them."""
    from robustbench_rl import envs

    names = [p.name for p in envs.get_spec(env).params] + list(envs.PERTURBATION_KINDS)
    return check_choice(param, names, f"parameter of {env}")


def sweep_levels(env: str, param: str, levels: str | None, p: EnvPreset, rerun: Rerun) -> list[float]:
    """The levels of a sweep: ``levels`` as given ("1.0,1.2") or the preset's grid of ``param``, each
    within the parameter's range; else bad input saying why."""
    from robustbench_rl import envs

    if levels is not None:
        values = parse_floats(levels, "--levels")
    elif param in p.sweep_levels:
        values = list(p.sweep_levels[param])
    else:
        fail(f"no default levels for {env} {param}; give --levels, e.g. {rerun(levels='1.0,1.2,1.4')}")
    spec = envs.get_spec(env)
    for lv in values:
        try:
            spec.validate(envs.Perturbation.single(param, lv))
        except ValueError as e:
            fail(f"bad level {lv:g} for {param}: {e}")
    return values


EXTERNAL_SEED = 0  # the seed of an external policy's rows: one policy, as one run of one seed


def known_runs(results_dir: Path, env: str) -> tuple[list[tuple[Path, dict]], dict[Path, str], dict]:
    """Every complete run of the env with its config, its label (over every run of the env, so that a
    sweep of some algorithms keeps the others' rows), and what a sweep summary keeps the rows of:
    name -> KnownRun of every complete run, of every model a selection chose before and is still
    valid, and of every external policy evaluated (``robustbench evaluate``)."""
    from robustbench_rl import external_policy
    from robustbench_rl.evaluation import KnownRun

    run_paths = [r for r in sorted(store.runs_dir(results_dir, env).glob("*")) if store.is_complete(r)]
    every = [(r, store.read_run_config(r)) for r in run_paths]
    labels = dict(zip((r for r, _ in every), store.run_labels([c for _, c in every])))
    known = {r.name: KnownRun(labels[r], int(c["seed"]),
                              store.read_json(r / store.COMPLETE).get("checkpoint_sha256", "")) for r, c in every}
    for r, c in every:
        for earlier in saved_selections(results_dir, env, r):
            chosen = cached_choice(results_dir, env, r, earlier)
            if chosen is not None:
                known[r.name + earlier.tag] = _known_choice(labels[r], int(c["seed"]), earlier, chosen)
    for policy in external_policy.saved(results_dir, env):
        known.setdefault(policy.name, KnownRun(policy.name, EXTERNAL_SEED, policy.sha256))
    return every, labels, known


def _todo(results_dir: Path, jobs: Sequence) -> int:
    """How many of the jobs have no finished result on disk."""
    from robustbench_rl.evaluation import job_path, load_job_result

    return sum(load_job_result(job_path(results_dir, j), j) is None for j in jobs)


def _known_choice(label: str, seed: int, selection, chosen):
    from robustbench_rl.evaluation import KnownRun

    return KnownRun(label + selection.label_suffix, seed, chosen.checkpoint_sha256, str(selection), chosen.step,
                    chosen.episodes)


def _sweep_jobs(configs, known: dict, selection, env: str, param: str, levels, episodes: int) -> list:
    """Every run at every level, each run's model as ``selection`` chose it (a run still to be chosen
    gets a job that no result on disk matches)."""
    from robustbench_rl.evaluation import EvalJob

    jobs = []
    for r, _ in configs:
        k = known.get(r.name + selection.tag)
        if k is None:  # still to be chosen: see run_sweep
            k = dataclasses.replace(known[r.name], label=known[r.name].label + selection.label_suffix,
                                    checkpoint_sha256="", selection=str(selection))
        jobs += [EvalJob(str(r), k.label, k.seed, env, param, float(lv), episodes, k.checkpoint_sha256,
                         k.selected_step, k.selection, selection.tag, k.selection_episodes) for lv in levels]
    return jobs


def plan_evaluate(q: SweepRequest, policy: str, name: str | None, d3rlpy_config: Path | None, rerun: Rerun,
                  say: Say) -> SweepGrid:
    """A sweep of one policy the suite did not train (robustbench_rl.external_policy) at every level of
    ``q``: the jobs, start states and level defaults of ``sweep``, its rows labelled by the policy's
    name and carrying its content hash. Checks, before any work: the env, the parameter and its levels,
    the policy (loaded, and its first act on the env's first observations), and its name against the
    suite's algorithms and the env's run labels. ``say`` gets a note where the name held another policy."""
    from robustbench_rl import external_policy
    from robustbench_rl.algorithms import ALGORITHMS
    from robustbench_rl.evaluation import EvalJob, KnownRun, check_first_act
    from robustbench_rl.publish import display_name

    env = env_key(q.env)
    param = sweep_param(env, q.param)
    p = preset_of(q.preset, env)
    levels = sweep_levels(env, param, q.levels, p, rerun)
    ext = external_policy.resolve(policy, d3rlpy_config)
    if name is not None:
        ext = dataclasses.replace(ext, name=name)
    why = external_policy.name_problem(ext.name)
    if why is not None:
        given = f"--name {name!r}" if name is not None else f"the name taken from POLICY, {ext.name!r}"
        fail(f"{given}: {why}; give another --name, e.g. {rerun(name='my-policy')}")
    _, labels, known = known_runs(q.results_dir, env)
    taken = set(ALGORITHMS) | set(labels.values())
    if ext.name in taken | {display_name(label) for label in taken}:
        fail(f"--name {ext.name}: a name of the suite's algorithms or of {env}'s runs; give another --name, "
             f"e.g. {rerun(name=ext.name + '-ext')}")
    check_first_act(ext.load(), env, f"policy {policy}")
    earlier = known.get(ext.name)
    if earlier is not None and earlier.checkpoint_sha256 != ext.sha256:
        say(f"note: {ext.name} named another policy before (hash {earlier.checkpoint_sha256[:12]}, now "
            f"{ext.sha256[:12]}): it is evaluated again, and its rows replace the earlier ones", err=True)
    known[ext.name] = KnownRun(ext.name, EXTERNAL_SEED, ext.sha256)
    episodes = q.episodes or p.episodes
    jobs = [EvalJob(ext.source, ext.name, EXTERNAL_SEED, env, param, float(lv), episodes, ext.sha256, external=ext)
            for lv in levels]
    todo = _todo(q.results_dir, jobs)
    return SweepGrid(q, env, param, tuple(levels), episodes, (), known, tuple(jobs), todo,
                     _workers(q, todo), policy=ext)


def _workers(q: SweepRequest, todo: int) -> int:
    """A sweep's workers: locally no more than its jobs left."""
    from robustbench_rl.executors import default_workers

    return min(q.workers or default_workers(), max(1, todo)) if q.executor == "local" else (
        q.workers or default_workers())


def run_sweep(grid: SweepGrid, hold: Callable) -> tuple[Path, Path]:
    """Evaluate the grid's jobs not done before, the sweep's output locked (``hold``), and write its
    summary and episode files; records the evaluation rate where jobs ran. Their paths."""
    from robustbench_rl import envs

    from robustbench_rl import costs
    from robustbench_rl.evaluation import sweep_runs

    q = grid.request
    summary_path = store.sweep_paths(q.results_dir, grid.env, grid.param)[0]
    store.check_output_dir(summary_path.parent, 2 * len(grid.jobs) * (grid.episodes * 64 + 512) + 2**20,
                           "--results-dir")
    hold(store.locked(summary_path, q.results_dir, "sweep"))
    if grid.policy is not None:  # its record: the env's later sweeps keep its rows
        from robustbench_rl import external_policy

        external_policy.save(q.results_dir, grid.env, grid.policy)
    jobs, known = list(grid.jobs), dict(grid.known)
    if grid.to_choose:  # the selections not made before, then the jobs of the models they chose
        configs = [(Path(r), None) for r in grid.runs]
        labels = {name: k.label for name, k in grid.known.items()}
        for run, _ in grid.to_choose:
            try:
                chosen = choose(q.results_dir, grid.env, run, grid.selection, log=print, data_dir=q.data_dir)
            except store.StoreError as e:
                fail(str(e))
            known[run.name + grid.selection.tag] = _known_choice(labels[run.name], known[run.name].seed,
                                                                 grid.selection, chosen)
        jobs = _sweep_jobs(configs, known, grid.selection, grid.env, grid.param, grid.levels, grid.episodes)
    t0 = time.perf_counter()
    summary, ep_path = sweep_runs(jobs, q.results_dir, q.executor, q.workers, q.address, q.progress, known)
    # an external policy's pace is its own, not the suite's; more workers than cores measure the load
    if grid.todo and grid.policy is None and not costs.oversubscribed(grid.workers):
        seconds = time.perf_counter() - t0
        steps = grid.todo * grid.episodes * envs.get_spec(grid.env).max_episode_steps
        costs.record(costs.eval_key(grid.env), steps / (seconds * grid.workers), unit="env steps/s per worker")
    return summary, ep_path


# -- reproduce -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Stage:
    """One stage of ``reproduce`` with work left: its title, its job count and its estimate."""

    title: str
    jobs: int
    estimate: object  # costs.Estimate


@dataclass(frozen=True)
class ReproducePlan:
    """``reproduce`` of one env, planned: the preset's dataset, the stages with work left, the
    figures' sweeps to run or skip."""

    env: str
    preset_name: str
    preset: EnvPreset
    seeds: tuple[int, ...]
    dataset: Path  # the preset's dataset (seed 0)
    stages: tuple[Stage, ...]

    def headline(self) -> str:
        from robustbench_rl import costs

        total = costs.Estimate()
        for stage in self.stages:
            total += stage.estimate
        what = ", ".join(f"{st.title}: {st.jobs}" for st in self.stages) or "nothing left to do"
        return costs.plan_line(f"reproduce {self.env}", self.preset_name, sum(st.jobs for st in self.stages), what,
                               total)


def plan_reproduce(env: str, preset: str, seeds: Sequence[int], data_dir: Path, results_dir: Path,
                   algorithms: Sequence[str] | None = None) -> ReproducePlan:
    """The stages reproduce would run, each with its job count and estimate: the dataset (unless it
    exists), every algorithm's runs not complete yet, every figure's sweep jobs not done yet.
    ``algorithms`` (registered names, plugins included) replace the preset's list; the plan's preset
    carries the list it runs."""
    from robustbench_rl.algorithms import ALGORITHMS
    from robustbench_rl import costs
    from robustbench_rl.datasets import saved_progress
    from robustbench_rl.evaluation import EvalJob, job_path
    from robustbench_rl.executors import default_workers
    from robustbench_rl.training import build_config

    p = preset_of(preset, env)
    if algorithms:
        p = dataclasses.replace(p, algorithms=tuple(algorithms))
    missing = [a for a in p.algorithms if a not in ALGORITHMS]
    if missing:
        fail(f"preset lists unknown algorithms {missing}; valid: {', '.join(sorted(ALGORITHMS))}")
    stages = []
    ds = preset_dataset(data_dir, env, p)
    if not (ds / store.MANIFEST_FILE).is_file():  # less what an interrupted generation of it has done
        done = saved_progress(data_dir, store.DatasetSpec.of_preset(env, p))
        stages.append(Stage(f"gen-data {env}", 1, costs.gen_data_estimate(env, p.behavior, p.behavior_steps,
                                                                            p.samples, p.data_protocol, done)))
    runs = set()
    for algo in p.algorithms:
        spec = ALGORITHMS[algo]
        d = p.delta if spec.robust else None
        paths = [store.run_dir(results_dir, env, algo, d, s) for s in seeds]
        runs.update(paths)
        jobs = group_jobs(spec.seed_vectorized, [path for path in paths if not store.is_complete(path)])
        if any(store.resume_path(job).is_file() for job in jobs):  # timed as its train command times it
            grid = plan_train(TrainRequest(algo, env, None, None, tuple(seeds), str(ds), 0, {}, False, None, None,
                                           None, "local", None, None, True, 1000, preset, data_dir, results_dir,
                                           False), lambda **_: "", lambda *_, **__: None)
            stages.append(Stage(f"train {algo} on {env}", len(grid.jobs), grid.estimate()))
        elif jobs:
            steps = p.steps_for(algo) + spec.cls.pretrain_steps(build_config(spec, p, d))
            est = costs.Estimate()
            for job in jobs:
                est += costs.train_estimate(env, algo, preset, steps, len(job), p.episodes)
            stages.append(Stage(f"train {algo} on {env}", len(jobs), est))
    runs.update(r for r in store.runs_dir(results_dir, env).glob("*") if store.is_complete(r))
    for param in p.figure_params:
        todo = sum(not job_path(results_dir, EvalJob(str(run), "", 0, env, param, float(lv), p.episodes, "")).is_file()
                   for run in runs for lv in p.sweep_levels[param])
        if todo:
            stages.append(Stage(f"sweep {env} {param}", todo,
                                costs.sweep_estimate(env, todo, p.episodes, min(default_workers(), todo))))
    return ReproducePlan(env, preset, p, tuple(seeds), ds, tuple(stages))


def sweep_is_complete(results_dir: Path, env: str, param: str, levels: Sequence[float]) -> bool:
    """Whether the summary of (env, param) has a row of every complete run of the env at every level."""
    import pandas as pd

    from robustbench_rl import external_policy

    runs = [r for r in store.runs_dir(results_dir, env).glob("*") if store.is_complete(r)]
    summary, _ = store.sweep_paths(results_dir, env, param)
    if not summary.is_file():
        return False
    done = pd.read_csv(summary)
    done = done[~done["algo"].isin([p.name for p in external_policy.saved(results_dir, env)])]  # not runs
    return len(done.groupby(["algo", "seed"])) >= len(runs) and set(done["level"]) >= set(levels)
