"""The ``robustbench`` command line: it parses, validates, and calls; the work lives elsewhere.

Bad input is one line on stderr naming the valid choices (or the command to run), exit code 2, and
nothing written.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import shlex
from pathlib import Path
from typing import Optional

import typer

from robustbench_rl import store
from robustbench_rl.options import (MAX_EPISODES, MAX_STEPS, OptionError, check_choice, check_count, parse_deltas,
                                    parse_floats, parse_ints, parse_options)
from robustbench_rl.presets import PRESET_NAMES, get_preset

# torch, gymnasium and d3rlpy load inside the commands that use them, so that --help answers at once


def _envs():
    import envs

    return envs


def _algorithms():
    from algorithms import ALGORITHMS

    return ALGORITHMS


class OneLineErrors(typer.core.TyperGroup):
    """Usage errors (unknown option, missing argument) as one line on stderr, exit code 2."""

    def main(self, *args, standalone_mode: bool = True, **kwargs):
        import sys

        click = getattr(typer.core, "_click", None) or __import__("click")  # typer >= 0.22 vendors click
        if not standalone_mode:
            return super().main(*args, standalone_mode=False, **kwargs)
        abort = getattr(click.exceptions, "Abort", KeyboardInterrupt)
        try:
            rv = super().main(*args, standalone_mode=False, **kwargs)
        except click.exceptions.ClickException as e:
            if type(e).__name__ == "NoArgsIsHelpError" and e.ctx is not None:
                typer.echo(e.ctx.get_help())
            else:
                typer.echo(f"Error: {e.format_message()}", err=True)
            sys.exit(e.exit_code)
        except abort:
            typer.echo("Aborted.", err=True)
            sys.exit(1)
        sys.exit(rv if isinstance(rv, int) else 0)


app = typer.Typer(
    cls=OneLineErrors,
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="Offline distributionally robust RL benchmark: gen-data -> train -> sweep -> report.",
)

DATA_DIR = typer.Option(Path("datasets"), "--data-dir", help="Where datasets live.")
RESULTS_DIR = typer.Option(Path("results"), "--results-dir", help="Where runs, sweeps, figures and tables live.")
PRESET = typer.Option("paper", "--preset", help="quick | paper")
PROGRESS = typer.Option(True, "--progress/--no-progress", help="Show progress lines on stderr.")


class BadInput(Exception):
    pass


def fail(message: str) -> None:
    raise BadInput(message)


_HOLDING: contextvars.ContextVar[contextlib.ExitStack] = contextvars.ContextVar("holding")


def _hold(resource):
    """Enter ``resource`` (a context manager, e.g. a lock) until the running command ends."""
    return _HOLDING.get().enter_context(resource)


def command(name: str | None = None):
    """``app.command`` whose bad input and bad files end in one line on stderr and exit code 2."""

    def wrap(fn):
        @functools.wraps(fn)
        def run(*args, **kwargs):
            from robustbench_rl.runtime import tune_process

            tune_process()
            try:
                with contextlib.ExitStack() as stack:  # what the command holds (locks) until it ends
                    token = _HOLDING.set(stack)
                    try:
                        return fn(*args, **kwargs)
                    finally:
                        _HOLDING.reset(token)
            except (BadInput, OptionError, store.StoreError) as e:
                typer.echo(f"Error: {e}", err=True)
                raise typer.Exit(2) from None
            except OSError as e:  # a write that failed past the checks (a disk filled meanwhile): one line
                where = f" ({e.filename})" if e.filename else ""
                typer.echo(f"Error: {e.strerror or e}{where}; what was complete before is kept; rerun the same "
                           f"command once it is fixed", err=True)
                raise typer.Exit(2) from None
            except KeyboardInterrupt:
                typer.echo("interrupted; rerun the same command: it continues from what was saved (checkpoints, finished jobs)", err=True)
                raise typer.Exit(130) from None

        return app.command(name)(run)

    return wrap


_choice = check_choice  # one of the valid values, or bad input naming them


def _algorithm(name: str) -> str:
    """A registered algorithm's name; else bad input saying why a plugin of that name is left out,
    or naming the valid algorithms."""
    algorithms = _algorithms()
    if name in algorithms.unavailable:
        fail(algorithms.unavailable[name])
    return _choice(name, algorithms, "algorithm")


def _env(key: str) -> str:
    return _choice(key, _envs().ENVS, "env")


def _preset(preset: str, env: str):
    _choice(preset, PRESET_NAMES, "preset")
    try:
        return get_preset(preset, env)
    except ValueError as e:
        fail(str(e))


# comma-separated lists and counts, checked (robustbench_rl.options); an OptionError is bad input
_floats, _ints, _deltas = parse_floats, parse_ints, parse_deltas


def _positive(value: Optional[int], what: str, high: int = MAX_STEPS) -> None:
    """A count in [1, high] (default: the steps' bound)."""
    check_count(value, what, high)


def _cmd(*words, preset: str | None = None, data_dir: Path | None = None, results_dir: Path | None = None) -> str:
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


def _this_command(**changes) -> str:
    """The command being run as a full command line: its arguments and every option not at its
    default, with ``changes`` (parameter name -> value) applied."""
    try:  # typer >= 0.22 vendors click
        from typer._click.globals import get_current_context
    except ImportError:
        from click import get_current_context

    ctx = get_current_context(silent=True)
    if ctx is None:
        return "robustbench"
    words = ["robustbench", ctx.info_name]
    params = {**ctx.params, **changes}
    for param in ctx.command.params:
        value = params.get(param.name)
        if param.param_type_name == "argument":
            words.append(str(value))
            continue
        if value is None or value == param.default or value == () or value == []:
            continue
        if getattr(param, "is_flag", False) or isinstance(value, bool):
            opts = param.opts if value else (param.secondary_opts or [])
            words += opts[:1]
        elif isinstance(value, (list, tuple)):
            for v in value:
                words += [param.opts[0], str(v)]
        else:
            words += [param.opts[0], str(value)]
    return " ".join(shlex.quote(w) for w in words)


def _gen_data_cmd(env: str, preset: str, data_dir: Path, seed: int = 0) -> str:
    return _cmd("gen-data", env, *(["--seed", seed] if seed else []), preset=preset, data_dir=data_dir)


def _preset_dataset(data_dir: Path, env: str, preset, seed: int = 0) -> Path:
    """Where the preset's dataset of ``env`` lives (it may not exist yet)."""
    name = store.dataset_name(preset.behavior, preset.behavior_steps, preset.epsilon, preset.samples, seed,
                              preset.data_protocol)
    return store.dataset_dir(data_dir, env, name)


def _resolve_dataset(data_dir: Path, env: str, preset, dataset: Optional[str], seed: int,
                     preset_name: str = "paper", missing_ok: bool = False) -> Path | None:
    """The dataset a training uses; with ``missing_ok``, None where the preset's is still to be made."""
    from robustbench_rl.datasets import find_datasets

    if dataset is not None:
        path = Path(dataset)
        if not path.is_dir():
            path = store.dataset_dir(data_dir, env, dataset)
        if not (path / "manifest.json").is_file():
            available = ", ".join(p.name for p in find_datasets(data_dir, env)) or "none"
            fail(f"no dataset at '{dataset}' (datasets of {env} under {data_dir}: {available})")
        return path
    path = _preset_dataset(data_dir, env, preset, seed)
    if (path / "manifest.json").is_file():
        return path
    found = find_datasets(data_dir, env)
    if len(found) == 1:
        return found[0]
    if not found:
        if missing_ok:
            return None
        fail(f"no dataset for {env} under {data_dir}; run: {_gen_data_cmd(env, preset_name, data_dir, seed)} "
             f"&& {_this_command()}")
    fail(f"several datasets for {env} under {data_dir}, none named {path.name}; choose one with --dataset: "
         + ", ".join(p.name for p in found) + f"; e.g. {_this_command(dataset=found[0].name)}")
    return path


def _is_minari(dataset: Optional[str]) -> bool:
    from robustbench_rl.minari_datasets import PREFIX

    return dataset is not None and dataset.startswith(PREFIX)


def _need_minari(what: str) -> None:
    from robustbench_rl.minari_datasets import INSTALL

    try:
        import minari  # noqa: F401
    except ImportError:
        fail(f"{what} needs Minari; install it with: {INSTALL}")


def _minari_dataset(dataset: str, env: Optional[str]):
    """The dataset of ``--dataset minari:ID``, read as env ``env`` or the one its env spec names."""
    from robustbench_rl.minari_datasets import PREFIX, load

    _need_minari(f"--dataset {dataset}")
    return load(dataset[len(PREFIX):], None if env is None else _env(env))


def _announce(line: str) -> None:
    typer.echo(line)


@command("gen-data")
def gen_data(
    env: str = typer.Argument(..., help="Env key, see `robustbench envs`."),
    behavior: Optional[str] = typer.Option(None, help="Behavior algorithm: td3 | sac (default: the preset's)."),
    behavior_steps: Optional[int] = typer.Option(None, help="Online training steps of the behavior policy."),
    samples: Optional[int] = typer.Option(None, help="Transitions to collect."),
    epsilon: Optional[float] = typer.Option(None, help="Probability of a uniformly random action."),
    protocol: Optional[str] = typer.Option(
        None, help="authors (the DR-SAC authors' data script: raw env, no exploration noise, 50 updates "
        "every 50 steps from step 10k, deterministic actions) | project (actions rescaled to the full "
        "range, Gaussian exploration) (default: the preset's)."),
    seed: int = typer.Option(0, help="Seed."),
    force: bool = typer.Option(False, help="Regenerate a dataset that already exists."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Print the dataset's settings and the estimate; write nothing."),
    checkpoint_every: Optional[int] = typer.Option(
        None, help="Checkpoint the behavior training and the collection every this many env steps (default "
        "50,000; and every 5 minutes): a rerun of an interrupted command resumes there."),
    preset: str = PRESET,
    data_dir: Path = DATA_DIR,
    progress: bool = PROGRESS,
):
    """Train a behavior policy with d3rlpy and collect an epsilon-greedy offline dataset."""
    from robustbench_rl import costs
    from robustbench_rl.datasets import BEHAVIORS, PROTOCOLS, generate_dataset, load_dataset

    env = _env(env)
    p = _preset(preset, env)
    behavior = _choice(behavior or p.behavior, BEHAVIORS, "behavior algorithm")
    protocol = _choice(protocol or p.data_protocol, PROTOCOLS, "data protocol")
    _positive(behavior_steps, "--behavior-steps")
    _positive(samples, "--samples")
    _ints(str(seed), "--seed")
    _positive(checkpoint_every, "--checkpoint-every")
    eps = p.epsilon if epsilon is None else epsilon
    if not (0.0 <= eps <= 1.0):
        fail(f"--epsilon must be in [0, 1], got {eps}")
    steps, n = behavior_steps or p.behavior_steps, samples or p.samples
    existing = store.dataset_dir(data_dir, env, store.dataset_name(behavior, steps, eps, n, seed, protocol))
    if not dry_run:  # before any work: the output directory and its space, then the dataset's lock
        spec = _envs().get_spec(env)  # the arrays (float32 states, actions, rewards; bool flags), twice while staged
        need = 2 * n * (4 * (2 * spec.obs_dim + spec.act_dim + 1) + 2) + 64 * 2**20
        store.check_output_dir(existing.parent, need, "--data-dir")
        _hold(store.locked(existing, data_dir, "dataset"))
    exists = existing.is_dir() and not force
    what = f"{behavior}, {steps:,} behavior steps, {protocol} protocol, {n:,} transitions at epsilon {eps:g}"
    if dry_run:
        typer.echo(f"dataset {existing}: {'exists, skipped' if exists else 'would be generated'}")
        typer.echo(f"  env={env} behavior={behavior} behavior_steps={steps} samples={n} epsilon={eps:g} "
                   f"protocol={protocol} seed={seed}")
    if exists:
        if dry_run:
            return
        load_dataset(existing)  # verified, or a one-line error naming the bad file
        typer.echo(f"skip (exists, verified): {existing}  ({_this_command(force=True)} regenerates it)")
        return
    _announce(costs.plan_line(f"gen-data {env}", preset, 1, what, costs.gen_data_estimate(env, behavior, steps, n, protocol)))
    if dry_run:
        return
    from robustbench_rl.runtime import register_process

    # counted among the cores' users, so that a training beside it takes fewer threads; its own
    # thread count stays torch's, which its arrays depend on (the manifest records it)
    register_process()
    path = generate_dataset(data_dir, env, behavior, steps, n, eps, seed, progress=progress, protocol=protocol,
                            checkpoint_every=checkpoint_every)
    timing = store.read_json(path / "manifest.json")["behavior"]
    behavior_seconds, collect_seconds = float(timing["train_seconds"]), float(timing["collect_seconds"])
    costs.record(costs.behavior_key(env, behavior, protocol), costs.behavior_updates(protocol, steps)
                 / max(behavior_seconds, 1e-3), unit="updates/s")
    costs.record(costs.collect_key(env, protocol), n / max(collect_seconds, 1e-3), unit="transitions/s")
    typer.echo(f"dataset: {path}")


def _parse_options(options: list[str], spec) -> dict:
    """``--option key=value`` items typed by the field of ``spec``'s config."""
    return parse_options(options, spec.config_cls, spec.name)


@command()
def train(
    algo: str = typer.Argument(..., help="Algorithm, see `robustbench algos`."),
    env: Optional[str] = typer.Option(None, help="Env key (default: pendulum, or the env of a minari: dataset)."),
    delta: Optional[str] = typer.Option(None, help="KL radius for robust algorithms, or a list 0.1,0.5 (default: the preset's)."),
    steps: Optional[int] = typer.Option(None, help="Gradient steps (default: the preset's)."),
    seeds: Optional[str] = typer.Option(None, help="Seeds, e.g. 0,1,2 (SAC and DR-SAC train them as one vectorized model)."),
    seed: Optional[int] = typer.Option(None, help="One seed (same as --seeds N)."),
    dataset: Optional[str] = typer.Option(
        None, help="Dataset directory or name (default: the preset's key), or minari:ID, a Minari dataset in "
        "Minari's local datasets path ($MINARI_DATASETS_PATH, else ~/.minari/datasets)."),
    dataset_seed: int = typer.Option(0, help="Seed of the dataset to use when --dataset is not given."),
    option: list[str] = typer.Option([], "--option", help="Algorithm config override key=value (repeatable)."),
    force: bool = typer.Option(False, help="Retrain runs that are already complete."),
    eval_episodes: Optional[int] = typer.Option(None, help="Nominal-env episodes after training (default: the preset's; 0: none)."),
    eval_every: Optional[int] = typer.Option(None, help="Evaluate on the nominal env every N gradient steps: the learning curve in metrics.csv."),
    timeouts_as_terminals: Optional[bool] = typer.Option(
        None, "--timeouts-as-terminals/--timeouts-apart",
        help="Mark a time-out as done in the Q target, as the DR-SAC authors' data does (default: the preset's)."),
    executor: str = typer.Option("local", help="local (in this process, or a process pool with --workers) | ray."),
    workers: Optional[int] = typer.Option(None, help="Training jobs at once (default 1 locally: one job uses every core)."),
    address: Optional[str] = typer.Option(None, help="Address of an existing Ray cluster."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Print every run's resolved config, the jobs and the estimate; train nothing, write nothing."),
    checkpoint_every: int = typer.Option(1000, help="Write a resume checkpoint every N gradient steps (and every 5 minutes): a rerun continues from it."),
    preset: str = PRESET,
    data_dir: Path = DATA_DIR,
    results_dir: Path = RESULTS_DIR,
    progress: bool = PROGRESS,
):
    """Train an algorithm offline on the env's dataset; one run directory per (env, algo, delta, seed)."""
    from robustbench_rl import costs
    from robustbench_rl.datasets import load_dataset
    from robustbench_rl.executors import EXECUTORS, execute
    from robustbench_rl import training
    from robustbench_rl.training import (TrainJob, build_config, planned_run_config, run_differences, run_options,
                                         run_train_job)

    algo = _algorithm(algo)
    minari_ds = _minari_dataset(dataset, env) if _is_minari(dataset) else None
    env = minari_ds.manifest["env"] if minari_ds is not None else _env(env or "pendulum")
    p = _preset(preset, env)
    spec = _algorithms()[algo]
    _positive(steps, "--steps")
    _positive(eval_every, "--eval-every")
    _positive(workers, "--workers")
    _positive(checkpoint_every, "--checkpoint-every")
    executor = _choice(executor, EXECUTORS, "executor")
    _need_ray(executor)
    if eval_episodes is not None and not 0 <= eval_episodes <= MAX_EPISODES:
        fail(f"--eval-episodes must be in [0, {MAX_EPISODES:,}], got {eval_episodes}")
    if seeds is not None and seed is not None:
        fail("give either --seeds or --seed, not both")
    if seed is not None:
        _ints(str(seed), "--seed")
    seed_list = _ints(seeds, "--seeds") if seeds is not None else [seed if seed is not None else 0]
    if spec.robust:
        deltas = _deltas(delta) if delta is not None else [p.delta]
    else:
        if delta is not None:
            _deltas(delta)
            typer.echo(f"note: {algo} is not robust; --delta is ignored", err=True)
        deltas = [None]
    overrides = _parse_options(option, spec)
    try:
        for d in deltas:
            build_config(spec, p, d, overrides)
    except (ValueError, TypeError) as e:
        fail(str(e))
    ds, ds_ref = minari_ds, dataset
    if minari_ds is None:
        ds_path = _resolve_dataset(data_dir, env, p, dataset, dataset_seed, preset, missing_ok=dry_run)
        ds_ref = None if ds_path is None else str(ds_path)
        if ds_path is not None:
            ds = load_dataset(ds_path)
            if ds.manifest["env"] != env:
                fail(f"{ds_path}: dataset of env '{ds.manifest['env']}', not '{env}'")
    if ds is not None:
        training._LOADED[ds_ref] = ds  # verified: in-process jobs do not load it again
    n_steps = steps or p.steps_for(algo)
    warmup = getattr(build_config(spec, p, deltas[0], overrides), "warmup_steps", None)  # d3rlpy's PLAS, BEAR
    if warmup is not None and warmup >= n_steps:
        typer.echo(f"note: {algo} spends its first {warmup:,} gradient steps in its warm-up phase (warmup_steps), "
                   f"so all {n_steps:,} of this run; --option warmup_steps=N shortens it", err=True)
    name_options, timeouts = run_options(overrides, timeouts_as_terminals, p)
    if not dry_run:  # before any work: the output directory and its space
        need = len(seed_list) * len(deltas) * _run_bytes(spec, build_config(spec, p, deltas[0], overrides), ds, n_steps)
        store.check_output_dir(store.runs_dir(results_dir, env), need, "--results-dir")
    jobs = []
    for d in deltas:
        todo = []
        for s in seed_list:
            run_path = store.run_dir(results_dir, env, algo, d, s, name_options)
            if store.is_complete(run_path) and not force:
                # a foreign, old-format or corrupt run is refused, not overwritten
                store.read_run_config(run_path)
                store.verify_checkpoint(run_path)
                if ds is not None:
                    differs = run_differences(run_path, n_steps, ds.manifest, ds.path.name,
                                              build_config(spec, p, d, overrides), eval_every, timeouts)
                    if not differs:
                        typer.echo(f"skip (complete): {run_path}")
                        continue
                    # a complete run is never replaced by other settings without --force
                    if dry_run:
                        typer.echo(f"run {run_path}: complete with other settings ({'; '.join(differs)}); "
                                   f"refused without --force")
                        continue
                    fail(f"{run_path} is a complete run with other settings ({'; '.join(differs)}); "
                         f"--force replaces it once the new run is complete, or choose another "
                         f"--results-dir: {_this_command(force=True)}")
            todo.append((run_path, {"env": env, "algo": algo, "delta": d, "seed": s, "preset": preset,
                                    "options": name_options, "eval_every": eval_every}))
        # the seeds of one (algo, delta) are one job (one vectorized model) where the algorithm has a
        # seed axis; otherwise each seed is a job of its own
        groups = [todo] if spec.seed_vectorized else [[run] for run in todo]
        jobs += [[(str(path), cfg) for path, cfg in group] for group in groups if group]
    if not dry_run:  # a lock per run to train, held until this command ends
        planned_complete = {path for group in jobs for path, _ in group if store.is_complete(Path(path))}  # --force
        for group in jobs:
            for path, _ in group:
                _hold(store.locked(Path(path), results_dir, "run"))
        # a run that another process completed while this one planned is done
        done = [path for group in jobs for path, _ in group
                if path not in planned_complete and store.is_complete(Path(path))]
        for path in done:
            typer.echo(f"skip (completed meanwhile by another process): {path}")
        jobs = [kept for kept in ([(path, cfg) for path, cfg in group if path not in done] for group in jobs) if kept]
    parallel = executor == "ray" or (workers or 1) > 1
    dataset_text = ds_ref if ds_ref is not None else (
        f"{_preset_dataset(data_dir, env, p, dataset_seed)} (not there yet: "
        f"{_gen_data_cmd(env, preset, data_dir, dataset_seed)} makes it)")
    jobs = [TrainJob(tuple(runs), str(ds_ref), preset, n_steps, overrides, eval_episodes, eval_every,
                     progress and not parallel, timeouts, checkpoint_every) for runs in jobs]
    n_eval = p.episodes if eval_episodes is None else eval_episodes
    pretrain = spec.cls.pretrain_steps(build_config(spec, p, deltas[0], overrides))
    curve_points = -(-(n_steps + pretrain) // eval_every) if eval_every else 0
    estimate = costs.Estimate()
    for job in jobs:
        estimate += costs.train_estimate(env, algo, preset, n_steps + pretrain,
                                         len(job.runs) if spec.seed_vectorized else 1, n_eval, curve_points)
    if dry_run:
        for job in jobs:
            for path, cfg in job.runs:
                config = planned_run_config(cfg, spec, p, overrides, n_steps, eval_episodes, timeouts)
                typer.echo(f"run {path}: would train")
                typer.echo(f"  dataset: {dataset_text}")
                for key, value in config.items():
                    if key == "algo_config":
                        value = ", ".join(f"{k}={v}" for k, v in value.items())
                    typer.echo(f"  {key}: {value}")
        for i, job in enumerate(jobs, 1):
            seeds_text = ",".join(str(cfg["seed"]) for _, cfg in job.runs)
            d = job.runs[0][1]["delta"]
            typer.echo(f"job {i}/{len(jobs)}: {algo} {env}{'' if d is None else f' delta {d:g}'} seeds {seeds_text}"
                       f"{' (one vectorized model)' if len(job.runs) > 1 else ''}: {n_steps + pretrain:,} gradient steps")
    what = f"{algo}, {len(seed_list)} seed{'s' if len(seed_list) > 1 else ''} x {len(deltas)} delta" \
        f"{'s' if len(deltas) > 1 else ''}, {n_steps + pretrain:,} gradient steps each"
    if jobs or dry_run:
        _announce(costs.plan_line(f"train {algo} on {env}", preset, len(jobs), what, estimate))
    if dry_run:
        return
    # locally one job at a time by default (a job uses every core); Ray sizes itself to the cluster
    for job, paths in execute(run_train_job, jobs, executor, (workers or 1) if executor == "local" else workers, address):
        if not overrides:
            timing = store.read_json(Path(paths[0]) / "training_time.json")
            costs.record(f"{costs.train_key(env, algo, preset)}/s{timing['seeds_in_model']}", timing["steps_per_s"],
                         unit="gradient steps/s")
        for run_path in paths:
            typer.echo(f"run: {run_path}")


def _run_bytes(spec, config, ds, steps: int) -> int:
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


def _need_ray(executor: str) -> None:
    if executor == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            fail('--executor ray needs Ray; install it with: pip install -e ".[ray]"')


def _infer_env(param: str) -> str:
    envs = _envs()
    candidates = envs.envs_with_param(param)
    if len(candidates) == 1:
        return candidates[0]
    if not candidates:
        names = sorted({p.name for s in envs.ENVS.values() for p in s.params} | set(envs.PERTURBATION_KINDS))
        _choice(param, names, "parameter")
    fail(f"parameter '{param}' exists in several envs; choose one with --env: {', '.join(candidates)}; "
         f"e.g. {_this_command(env=candidates[0])}")
    return ""


def _train_first(env: str, algo: str, preset: str, data_dir: Path, results_dir: Path, seeds: str | None = None) -> str:
    """The commands that make a first trained run of ``algo`` on ``env``: gen-data where the preset's
    dataset (or any dataset of the env) is not there yet, then train."""
    from robustbench_rl.datasets import find_datasets

    p = get_preset(preset, env)
    train_cmd = _cmd("train", algo, "--env", env, *(["--seeds", seeds] if seeds else []), preset=preset,
                     data_dir=data_dir, results_dir=results_dir)
    if (_preset_dataset(data_dir, env, p) / "manifest.json").is_file() or len(find_datasets(data_dir, env)) == 1:
        return train_cmd
    return f"{_gen_data_cmd(env, preset, data_dir)} && {train_cmd}"


@command()
def sweep(
    param: str = typer.Option(..., help="Env parameter or perturbation kind (obs_noise, obs_cauchy, random_action)."),
    env: Optional[str] = typer.Option(None, help="Env key (inferred when only one env has the parameter)."),
    levels: Optional[str] = typer.Option(None, help="Levels, e.g. 1.0,1.2,1.4 (default: the preset's grid)."),
    episodes: Optional[int] = typer.Option(None, help="Episodes per level (default: the preset's)."),
    algos: Optional[str] = typer.Option(None, help="Only these algorithms, e.g. sac,drsac."),
    executor: str = typer.Option("local", help="local (a process pool) | ray (--address, or a local Ray instance)."),
    workers: Optional[int] = typer.Option(None, help="Local worker processes (default: the machine's cores)."),
    address: Optional[str] = typer.Option(None, help="Address of an existing Ray cluster."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Print the runs, levels, jobs and estimate; evaluate nothing."),
    preset: str = PRESET,
    data_dir: Path = DATA_DIR,
    results_dir: Path = RESULTS_DIR,
    progress: bool = PROGRESS,
):
    """Evaluate every trained run of the env at each level of one perturbation (finished jobs are kept
    and skipped on a rerun)."""
    import time

    from robustbench_rl import costs
    from robustbench_rl.evaluation import EvalJob, KnownRun, job_path, load_job_result, sweep_runs
    from robustbench_rl.executors import EXECUTORS, default_workers

    envs = _envs()
    env = _env(env) if env is not None else _infer_env(param)
    spec = envs.get_spec(env)
    valid = [p.name for p in spec.params] + list(envs.PERTURBATION_KINDS)
    param = _choice(param, valid, f"parameter of {env}")
    p = _preset(preset, env)
    if levels is not None:
        level_list = _floats(levels, "--levels")
    elif param in p.sweep_levels:
        level_list = list(p.sweep_levels[param])
    else:
        fail(f"no default levels for {env} {param}; give --levels, e.g. {_this_command(levels='1.0,1.2,1.4')}")
    for lv in level_list:
        try:
            spec.validate(envs.Perturbation.single(param, lv))
        except ValueError as e:
            fail(f"bad level {lv:g} for {param}: {e}")
    _positive(episodes, "--episodes", MAX_EPISODES)
    _positive(workers, "--workers")
    executor = _choice(executor, EXECUTORS, "executor")
    _need_ray(executor)
    wanted = None
    if algos is not None:
        wanted = [a.strip() for a in algos.split(",") if a.strip()]
        for a in wanted:
            _algorithm(a)
    run_paths = [r for r in sorted(store.runs_dir(results_dir, env).glob("*")) if store.is_complete(r)]
    every = [(r, store.read_run_config(r)) for r in run_paths]
    # labels over every run of the env, so that a sweep of some algorithms keeps the others' rows
    labels = dict(zip((r for r, _ in every), store.run_labels([c for _, c in every])))
    known = {r.name: KnownRun(labels[r], int(c["seed"]),
                              store.read_json(r / store.COMPLETE).get("checkpoint_sha256", "")) for r, c in every}
    configs = every if wanted is None else [(r, c) for r, c in every if c["algo"] in wanted]
    for r, c in configs:  # before any job starts: a corrupt checkpoint, a missing plugin: one line
        store.verify_checkpoint(r)
        try:
            _algorithms()[c["algo"]]
        except KeyError as e:  # a plugin's run, the plugin no longer installed (or broken)
            fail(f"{r}: its algorithm is not available: {e}; --algos sweeps the others")
    if not configs:
        fail(f"no trained runs for {env} under {store.runs_dir(results_dir, env)}"
             f"{' for ' + algos if algos else ''}; run: "
             f"{_train_first(env, (wanted or ['sac'])[0], preset, data_dir, results_dir)} && {_this_command()}")
    n_episodes = episodes or p.episodes
    jobs = []
    for r, c in configs:
        k = known[r.name]
        jobs += [EvalJob(str(r), k.label, k.seed, env, param, float(lv), n_episodes, k.checkpoint_sha256)
                 for lv in level_list]
    todo = [j for j in jobs if load_job_result(job_path(results_dir, j), j) is None]
    n_workers = min(workers or default_workers(), max(1, len(todo))) if executor == "local" else (workers or default_workers())
    what = (f"{len(configs)} run{'s' if len(configs) != 1 else ''} x {len(level_list)} levels of {param}, "
            f"{n_episodes} episodes each, {len(jobs) - len(todo)} done before, {n_workers} worker"
            f"{'s' if n_workers != 1 else ''}")
    _announce(costs.plan_line(f"sweep {env} {param}", preset, len(todo), what,
                              costs.sweep_estimate(env, len(todo), n_episodes, n_workers)))
    if dry_run:
        for r, c in configs:
            typer.echo(f"  run {r}: levels {', '.join(store.fmt_number(lv) for lv in level_list)}")
        return
    summary_path = store.sweep_paths(results_dir, env, param)[0]
    store.check_output_dir(summary_path.parent, 2 * len(jobs) * (n_episodes * 64 + 512) + 2**20, "--results-dir")
    _hold(store.locked(summary_path, results_dir, "sweep"))
    t0 = time.perf_counter()
    summary, ep_path = sweep_runs(jobs, results_dir, executor, workers, address, progress, known)
    if todo:
        seconds = time.perf_counter() - t0
        costs.record(costs.eval_key(env), len(todo) * n_episodes * spec.max_episode_steps / (seconds * n_workers),
                     unit="env steps/s per worker")
    typer.echo(f"sweep: {summary}")
    typer.echo(f"episodes: {ep_path}")


@command()
def report(
    results_dir: Path = RESULTS_DIR,
    data_dir: Path = DATA_DIR,
    preset: str = PRESET,
):
    """Figure-1-style plots per (env, param), the robustness leaderboard, the training-time table and
    results/index.html from what is on disk."""
    from robustbench_rl.report import write_report

    _choice(preset, PRESET_NAMES, "preset")
    has_runs = any(store.is_complete(r) for r in (Path(results_dir) / "runs").glob("*/*"))
    has_sweeps = any((Path(results_dir) / "sweeps").glob("*/*.csv"))
    if not (has_runs or has_sweeps):
        env = "pendulum"
        param = get_preset(preset, env).figure_params[0]
        fail(f"nothing to report under {results_dir}: no runs or sweeps; run: "
             f"{_train_first(env, 'sac', preset, data_dir, results_dir)} && "
             f"{_cmd('sweep', '--env', env, '--param', param, preset=preset, results_dir=results_dir)} && "
             f"{_this_command()}")
    store.check_output_dir(results_dir, 32 * 2**20, "--results-dir")  # figures, tables, index.html
    for path in write_report(results_dir, data_dir, preset, _this_command(), log=lambda line: typer.echo(line, err=True)):
        typer.echo(str(path))
    for name in ("leaderboard.md", "training_time.md", "best_delta.md"):
        table = Path(results_dir) / "tables" / name
        if table.is_file():
            typer.echo(table.read_text(encoding="utf-8"))


def _reproduce_plan(env: str, p, preset: str, seed_list: list[int], data_dir: Path, results_dir: Path):
    """The stages reproduce would run, each with its job count and estimate: the dataset (unless it
    exists), every algorithm's runs not complete yet, every figure's sweep jobs not done yet."""
    from robustbench_rl import costs
    from robustbench_rl.evaluation import EvalJob, job_path
    from robustbench_rl.training import build_config

    algorithms = _algorithms()
    stages = []
    ds = _preset_dataset(data_dir, env, p)
    if not (ds / "manifest.json").is_file():
        stages.append((f"gen-data {env}", 1, costs.gen_data_estimate(env, p.behavior, p.behavior_steps,
                                                                             p.samples, p.data_protocol)))
    runs = set()
    for algo in p.algorithms:
        spec = algorithms[algo]
        d = p.delta if spec.robust else None
        paths = [store.run_dir(results_dir, env, algo, d, s) for s in seed_list]
        runs.update(paths)
        todo = [path for path in paths if not store.is_complete(path)]
        if todo:
            pretrain = spec.cls.pretrain_steps(build_config(spec, p, d))
            n_jobs = 1 if spec.seed_vectorized else len(todo)
            est = costs.Estimate()
            for _ in range(n_jobs):
                est += costs.train_estimate(env, algo, preset, p.steps_for(algo) + pretrain,
                                            len(todo) if spec.seed_vectorized else 1, p.episodes)
            stages.append((f"train {algo} on {env}", n_jobs, est))
    runs.update(r for r in store.runs_dir(results_dir, env).glob("*") if store.is_complete(r))
    for param in p.figure_params:
        levels = p.sweep_levels[param]
        todo = 0
        for run in runs:
            for lv in levels:
                job = EvalJob(str(run), "", 0, env, param, float(lv), p.episodes, "")
                if not job_path(results_dir, job).is_file():
                    todo += 1
        if todo:
            from robustbench_rl.executors import default_workers

            stages.append((f"sweep {env} {param}", todo, costs.sweep_estimate(env, todo, p.episodes,
                                                                               min(default_workers(), todo))))
    return stages


@command()
def reproduce(
    env: str = typer.Argument(..., help="Env key, see `robustbench envs`."),
    seeds: str = typer.Option("0", help="Training seeds, e.g. 0,1,2."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Print every stage's plan, every run's resolved config and the estimate; run nothing, write nothing."),
    preset: str = PRESET,
    data_dir: Path = DATA_DIR,
    results_dir: Path = RESULTS_DIR,
    progress: bool = PROGRESS,
):
    """The env's whole pipeline: gen-data, every algorithm of the paper, every sweep of its figures,
    report. Stages whose outputs exist and are complete are skipped."""
    import pandas as pd

    from robustbench_rl import costs

    env = _env(env)
    p = _preset(preset, env)
    seed_list = _ints(seeds, "--seeds")
    algorithms = _algorithms()
    missing = [a for a in p.algorithms if a not in algorithms]
    if missing:
        fail(f"preset lists unknown algorithms {missing}; valid: {', '.join(sorted(algorithms))}")
    stages = _reproduce_plan(env, p, preset, seed_list, data_dir, results_dir)
    total = costs.Estimate()
    for _, _, est in stages:
        total += est
    what = ", ".join(f"{name}: {n}" for name, n, _ in stages) or "nothing left to do"
    _announce(costs.plan_line(f"reproduce {env}", preset, sum(n for _, n, _ in stages), what, total))
    name = store.dataset_name(p.behavior, p.behavior_steps, p.epsilon, p.samples, 0, p.data_protocol)
    ds_path = store.dataset_dir(data_dir, env, name)
    if (ds_path / "manifest.json").is_file():
        typer.echo(f"skip (exists): dataset {name}")
    else:
        gen_data(env=env, behavior=None, behavior_steps=None, samples=None, epsilon=None, protocol=None, seed=0,
                 force=False, dry_run=dry_run, checkpoint_every=None, preset=preset, data_dir=data_dir,
                 progress=progress)
    for algo in p.algorithms:
        train(algo=algo, env=env, delta=None, steps=None, seeds=",".join(map(str, seed_list)), seed=None,
              dataset=str(ds_path) if not dry_run else None, dataset_seed=0, option=[], force=False,
              eval_episodes=None, eval_every=None, timeouts_as_terminals=None, executor="local", workers=None,
              address=None, dry_run=dry_run, preset=preset, data_dir=data_dir, results_dir=results_dir,
              progress=progress, checkpoint_every=1000)
    if dry_run:
        for param in p.figure_params:
            typer.echo(f"sweep {env} {param}: levels {', '.join(store.fmt_number(v) for v in p.sweep_levels[param])}, "
                       f"{p.episodes} episodes per level, every complete run")
        typer.echo(f"report: {_cmd('report', preset=preset, results_dir=results_dir)}")
        return
    runs = [r for r in store.runs_dir(results_dir, env).glob("*") if store.is_complete(r)]
    for param in p.figure_params:
        summary, _ = store.sweep_paths(results_dir, env, param)
        if summary.is_file():
            done = pd.read_csv(summary)
            if len(done.groupby(["algo", "seed"])) >= len(runs) and set(done["level"]) >= set(p.sweep_levels[param]):
                typer.echo(f"skip (exists): sweep {env} {param}")
                continue
        sweep(param=param, env=env, levels=None, episodes=None, algos=None, executor="local", workers=None,
              address=None, dry_run=False, preset=preset, data_dir=data_dir, results_dir=results_dir,
              progress=progress)
    report(results_dir=results_dir, data_dir=data_dir, preset=preset)


@command("run")
def run_experiment(
    experiment: Path = typer.Argument(..., help="Experiment file (YAML), e.g. configs/quick/pendulum.yaml."),
    overrides: Optional[list[str]] = typer.Argument(
        None, help="key.path=value overrides, typed by the schema, lists comma-separated: seeds=0,1 "
        "train.steps=2000 options.drsac.latent_dim=20 sweeps.length.levels=1.0,1.2."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Print the plan and the commands it would run; run nothing, write nothing."),
    data_dir: Optional[Path] = typer.Option(None, "--data-dir", help="Where datasets live (default: the file's data_dir, else ./datasets)."),
    results_dir: Optional[Path] = typer.Option(
        None, "--results-dir", help="Where runs, sweeps, figures and tables live (default: the file's results_dir, else ./results)."),
    progress: bool = PROGRESS,
):
    """A whole study from one experiment file: the gen-data, train, sweep and report commands it
    expands to, printed first with what each has left; what is complete is skipped. The experiment
    as it ran is saved to <results-dir>/experiments/<name>.yaml."""
    from robustbench_rl import costs
    from robustbench_rl import experiment as ex

    exp = ex.load(experiment, overrides or [])
    resolved = ex.resolve(exp, data_dir or Path(exp.data_dir or "datasets"),
                          results_dir or Path(exp.results_dir or "results"))
    stages = ex.plan(resolved)
    total = costs.Estimate()
    for stage in stages:
        total += stage.estimate
    counts = {kind: sum(st.todo for st in stages if st.kind == kind) for kind in ("gen-data", "train", "sweep")}
    what = ", ".join(f"{kind}: {n}" for kind, n in counts.items()) + f"; {sum(st.done for st in stages)} done before"
    _announce(costs.plan_line(f"run {exp.name}", exp.preset, sum(counts.values()), what, total, quick="preset=quick"))
    for stage in stages:
        typer.echo(f"  {stage.title}: {stage.detail}" + (f"; {stage.estimate.text()}" if stage.todo else ""))
        typer.echo(f"    {_cmd(*stage.words)}")
        if stage.runs:
            typer.echo(f"    runs {stage.runs}")
        for run in stage.refused:
            typer.echo(f"    refused: {run}, a complete run with other settings")
    if dry_run:
        return
    refused = next((st for st in stages if st.refused), None)
    if refused is not None:
        fail(f"{refused.refused[0]} is a complete run with other settings; change the experiment, choose another "
             f"--results-dir, or replace it: {_cmd(*refused.words, '--force')}")
    _need_ray(exp.executor.name)
    saved = ex.saved_path(resolved)
    store.check_output_dir(saved.parent, 2**20, "--results-dir")
    if exp.report.enabled and exp.report.output:
        store.check_output_dir(Path(exp.report.output), 64 * 2**20, "report.output")
    store.atomic_write_text(saved, ex.to_yaml(resolved))
    typer.echo(f"experiment: {saved}")
    group = typer.main.get_command(app)
    for stage in stages:  # each as its own command line: the same checks, skips and outputs
        words = list(stage.words) + ([] if progress or stage.kind == "report" else ["--no-progress"])
        code = group.main(args=words, prog_name="robustbench", standalone_mode=False)
        if code:
            raise typer.Exit(code)
    if exp.report.enabled:
        files, missing = ex.report_files(resolved)
        for name in missing:
            typer.echo(f"note: the report wrote no {name} (its notes above say why)", err=True)
        for path in ex.copy_outputs(files, Path(exp.report.output)) if exp.report.output else []:
            typer.echo(str(path))


@command()
def bench(
    env: str = typer.Option("pendulum", help="Env key: its shapes and the paper preset's network sizes."),
    json_path: Optional[Path] = typer.Option(None, "--json", help="Write the results here as JSON."),
    repeats: int = typer.Option(5, help="Timed repeats per entry (the median is reported)."),
    threads: Optional[int] = typer.Option(None, help="torch threads (default: torch's, the machine's cores)."),
    tiny: bool = typer.Option(False, help="Tiny sizes: checks that every entry runs (figures meaningless)."),
    contention: bool = typer.Option(False, "--contention", help="Instead: the SAC throughput each of two "
                                    "processes at once keeps against one alone, under torch's defaults and the suite's settings."),
    seconds: float = typer.Option(10.0, help="With --contention: the timed window of each measurement."),
    progress: bool = PROGRESS,
):
    """Gradient steps/s of each algorithm and env steps/s of evaluation, side by side in one run."""
    import dataclasses

    import torch

    from robustbench_rl.bench import TINY, BenchSize, format_table, run_bench

    env = _env(env)
    if repeats < 1:
        fail(f"--repeats must be >= 1, got {repeats}")
    if threads is not None:
        if threads < 1:
            fail(f"--threads must be >= 1, got {threads}")
        torch.set_num_threads(threads)
    if contention:
        from robustbench_rl.contention import format_contention, run_contention

        if not 0 < seconds <= 600:
            fail(f"--seconds must be in (0, 600], got {seconds:g}")
        report = run_contention(env, seconds, warmup=2 if tiny else 20, repeats=repeats, tiny=tiny,
                                log=(lambda line: typer.echo(line, err=True)) if progress else None)
        typer.echo(format_contention(report))
        if json_path is not None:
            store.atomic_write_json(Path(json_path), report)
            typer.echo(str(json_path))
        return
    size = dataclasses.replace(TINY if tiny else BenchSize(), repeats=repeats)
    report = run_bench(env, size, log=(lambda line: typer.echo(line, err=True)) if progress else None)
    typer.echo(format_table(report))
    if json_path is not None:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        store.atomic_write_json(Path(json_path), report)
        typer.echo(str(json_path))


EXPORT_FORMATS = ("minari",)


def _export_source(data_dir: Path, env: Optional[str], dataset: str) -> Path:
    """The dataset directory that ``export DATASET`` names: a path, or a dataset's name under
    ``data_dir`` (of ``env``, else of the one env that has it)."""
    from robustbench_rl.datasets import find_datasets

    if (Path(dataset) / "manifest.json").is_file():
        return Path(dataset)
    keys = [_env(env)] if env is not None else sorted(_envs().ENVS)
    found = [store.dataset_dir(data_dir, key, dataset) for key in keys
             if (store.dataset_dir(data_dir, key, dataset) / "manifest.json").is_file()]
    if len(found) > 1:
        fail(f"datasets named {dataset} under {data_dir} in several envs ({', '.join(p.parent.name for p in found)}); "
             f"choose one with --env: {_this_command(env=found[0].parent.name)}")
    if not found:
        available = ", ".join(f"{p.parent.name}/{p.name}" for key in keys for p in find_datasets(data_dir, key))
        fail(f"no dataset at '{dataset}' (datasets under {data_dir}: {available or 'none'})")
    return found[0]


@command("export")
def export(
    dataset: str = typer.Argument(..., help="Dataset directory, or the name of a dataset under --data-dir."),
    fmt: str = typer.Option("minari", "--format", help="minari: a Minari dataset in Minari's local datasets "
                            "path ($MINARI_DATASETS_PATH, else ~/.minari/datasets)."),
    name: Optional[str] = typer.Option(None, help="Minari dataset id, namespace/name-vN (default: "
                                       "robustbench/<env>-<dataset>-v0)."),
    env: Optional[str] = typer.Option(None, help="Env of a dataset given by name (default: the one env that has it)."),
    episodes: Optional[int] = typer.Option(None, help="Episodes of each reference return (default: the preset's)."),
    force: bool = typer.Option(False, help="Replace an export of the same id, once the new one is written."),
    preset: str = PRESET,
    data_dir: Path = DATA_DIR,
    results_dir: Path = RESULTS_DIR,
):
    """Write a dataset as a Minari dataset: its episodes, the env's spec and the reference scores
    (the returns of a uniform-random policy and of the behavior policy on the nominal env, measured
    and kept under --results-dir as the report's normalized score measures them, or the preset's)."""
    from robustbench_rl import references
    from robustbench_rl.datasets import load_dataset

    _choice(fmt, EXPORT_FORMATS, "export format")
    _need_minari(f"export --format {fmt}")
    from robustbench_rl import minari_datasets

    source = _export_source(data_dir, env, dataset)
    ds = load_dataset(source)
    env = ds.manifest["env"]
    p = _preset(preset, env)
    _positive(episodes, "--episodes", MAX_EPISODES)
    try:
        dataset_id = minari_datasets.check_id(name) if name is not None else minari_datasets.default_id(ds)
    except minari_datasets.MinariError as e:
        fail(f"--name: {e}")
    root = minari_datasets.datasets_root()
    target = minari_datasets.dataset_path(dataset_id)
    arrays = (ds.observations, ds.next_observations, ds.actions, ds.rewards, ds.terminated, ds.truncated)
    store.check_output_dir(root, 2 * sum(a.nbytes for a in arrays) + 2**20, "MINARI_DATASETS_PATH")
    _hold(store.locked(target, root, "Minari dataset"))
    if target.exists() and not force:
        fail(f"Minari dataset {dataset_id} exists at {target}; {_this_command(force=True)} replaces it")
    refs = (references.from_preset(env, p.references) if p.references is not None
            else references.load_or_measure(results_dir, env, source, episodes or p.episodes))
    path = minari_datasets.export(ds, dataset_id, refs, force=force)
    typer.echo(f"minari dataset: {dataset_id}")
    typer.echo(f"path: {path}")
    typer.echo(f"reference scores: min {refs['random']['return_mean']:g} (random policy), max "
               f"{refs['behavior']['return_mean']:g} (behavior policy)")
    typer.echo(f"train from it: {_cmd('train', 'sac', '--dataset', minari_datasets.PREFIX + dataset_id, preset=preset)}")


@command("envs")
def list_envs():
    """Environments, their parameters (nominal values, level units) and noise dimensions."""
    envs = _envs()
    for key, spec in envs.ENVS.items():
        dims = "all" if spec.noise_dims is None else ",".join(map(str, spec.noise_dims))
        typer.echo(f"{key}  ({spec.gym_id}, {spec.max_episode_steps} steps, obs {spec.obs_dim}, act {spec.act_dim}, noise dims {dims})")
        for p in spec.params:
            unit = "level = factor on nominal" if p.unit == "factor" else "level = absolute value"
            typer.echo(f"    {p.name:<18} nominal {p.nominal:g}  ({unit})")
        typer.echo("    " + ", ".join(envs.PERTURBATION_KINDS) + "  (level = std / scale / probability)")


@command("algos")
def list_algos(
    env: str = typer.Option("pendulum", help="Env whose preset fills the configs."),
    preset: str = PRESET,
):
    """Algorithms and the configs a run of each uses with the env's preset (the values `train` resolves)."""
    import dataclasses

    from robustbench_rl.training import build_config

    env = _env(env)
    p = _preset(preset, env)
    typer.echo(f"configs with the {preset} preset of {env} (what `{_cmd('train', 'ALGO', '--env', env, preset=preset)}` runs):")
    algorithms = _algorithms()
    for name, spec in algorithms.items():
        marks = ("robust" if spec.robust else "non-robust") + ("" if name in p.algorithms else
                                                               f", not in the {preset} preset's comparison for {env}")
        package = algorithms.package(name)
        if package:
            marks += f", from package {' '.join(package)}"
        typer.echo(f"{name:<16} {marks}  {spec.description}")
        try:
            config = build_config(spec, p, p.delta if spec.robust else None)
        except (ValueError, TypeError) as e:
            fail(str(e))
        pretrain = spec.cls.pretrain_steps(config)
        steps = f"steps={p.steps_for(name)}" + (f" (+{pretrain} VAE pre-training)" if pretrain else "")
        typer.echo(f"    {steps}, " + ", ".join(f"{k}={v}" for k, v in dataclasses.asdict(config).items()))


@command("status")
def status(
    data_dir: Path = DATA_DIR,
    results_dir: Path = RESULTS_DIR,
):
    """What is on disk: datasets, runs (complete, partial, diverged), sweeps and their coverage, and
    the commands that make what is missing."""
    from robustbench_rl.status import collect_status, format_status

    st = collect_status(data_dir, results_dir)
    for line in format_status(st, lambda *w, **kw: _cmd(*w, **kw), data_dir, results_dir):
        typer.echo(line)


@command()
def compare(
    a: str = typer.Argument(..., help="A run label as the report shows it (e.g. drsac, sac[use_v_network=False]) or its display name."),
    b: str = typer.Argument(..., help="The other run label."),
    results_dir: Path = RESULTS_DIR,
    data_dir: Path = DATA_DIR,
    preset: str = PRESET,
):
    """Per task: A's area minus B's with its 95% bootstrap CI, and P(A > B)."""
    from robustbench_rl.leaderboard import compare_text

    _choice(preset, PRESET_NAMES, "preset")
    try:
        typer.echo(compare_text(results_dir, data_dir, preset, a, b), nl=False)
    except ValueError as e:
        fail(str(e))


def main() -> None:
    app()


if __name__ == "__main__":
    main()
