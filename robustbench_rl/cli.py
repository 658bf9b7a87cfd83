"""The ``robustbench`` command line: it parses, validates, and calls; the work lives elsewhere.

Bad input is one line on stderr naming the valid choices (or the command to run), exit code 2, and
nothing written.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import math
import shlex
from pathlib import Path
from typing import Optional

import typer

from robustbench_rl import pipeline, store
from robustbench_rl.loggers import need_loggers, parse_loggers
from robustbench_rl.options import (MAX_EPISODES, MAX_STEPS, OptionError, check_choice, check_count, parse_deltas,
                                    parse_ints, parse_options)
from robustbench_rl.pipeline import BadInput, fail
from robustbench_rl.presets import PRESET_NAMES, get_preset

# torch, gymnasium and d3rlpy load inside the commands that use them, so that --help answers at once


def _envs():
    from robustbench_rl import envs

    return envs


def _algorithms():
    from robustbench_rl.algorithms import ALGORITHMS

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


_algorithm, _env, _preset = pipeline.algorithm_name, pipeline.env_key, pipeline.preset_of


# comma-separated lists and counts, checked (robustbench_rl.options); an OptionError is bad input
_ints, _deltas = parse_ints, parse_deltas


def _positive(value: Optional[int], what: str, high: int = MAX_STEPS) -> None:
    """A count in [1, high] (default: the steps' bound)."""
    check_count(value, what, high)


_cmd = pipeline.command_line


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


_need_minari = pipeline.need_minari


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
    behavior_engine: str = typer.Option(
        "suite", help="suite (d3rlpy's TD3/SAC networks, optimizers and updates on the suite's lean step, "
        "several times faster) | d3rlpy (d3rlpy's own fit_online step). Both give the same dataset bit for "
        "bit, and either resumes the other's checkpoints."),
    preset: str = PRESET,
    data_dir: Path = DATA_DIR,
    progress: bool = PROGRESS,
):
    """Train a behavior policy (d3rlpy's TD3 or SAC) online and collect an epsilon-greedy offline dataset,
    with its card (DATASET.md, its references measured on the preset's evaluation episodes)."""
    from robustbench_rl.datasets import BEHAVIORS, ENGINES, PROTOCOLS

    env = _env(env)
    p = _preset(preset, env)
    _positive(behavior_steps, "--behavior-steps")
    _positive(samples, "--samples")
    _ints(str(seed), "--seed")
    _positive(checkpoint_every, "--checkpoint-every")
    request = pipeline.GenDataRequest(
        env, _choice(behavior or p.behavior, BEHAVIORS, "behavior algorithm"), behavior_steps, samples, epsilon,
        _choice(protocol or p.data_protocol, PROTOCOLS, "data protocol"), seed, force, dry_run, checkpoint_every,
        _choice(behavior_engine, ENGINES, "behavior engine"), preset, data_dir, progress)
    plan = pipeline.plan_gen_data(request, _hold)
    if dry_run:
        for line in plan.describe():
            typer.echo(line)
    if plan.state != "exists":
        _announce(plan.headline())
    if not dry_run:
        pipeline.run_gen_data(plan, _this_command, typer.echo)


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
    dataset_seed: Optional[int] = typer.Option(
        None, help="Seed of the preset's dataset to use when --dataset is not given (that dataset or an error; "
        "default: seed 0, or else the env's one dataset)."),
    option: list[str] = typer.Option([], "--option", help="Algorithm config override key=value (repeatable)."),
    force: bool = typer.Option(False, help="Retrain runs that are already complete."),
    eval_episodes: Optional[int] = typer.Option(None, help="Nominal-env episodes after training (default: the preset's; 0: none)."),
    eval_every: Optional[int] = typer.Option(None, help="Evaluate on the nominal env every N gradient steps: the learning curve in metrics.csv."),
    keep_checkpoints: bool = typer.Option(
        False, "--keep-checkpoints",
        help="Keep the model at each --eval-every point (checkpoints/ in the run), for sweep --select to choose from."),
    timeouts_as_terminals: Optional[bool] = typer.Option(
        None, "--timeouts-as-terminals/--timeouts-apart",
        help="Mark a time-out as done in the Q target, as the DR-SAC authors' data does (default: the preset's)."),
    executor: str = typer.Option("local", help="local (in this process, or a process pool with --workers) | ray."),
    workers: Optional[int] = typer.Option(None, help="Training jobs at once (default 1 locally: one job uses every core)."),
    address: Optional[str] = typer.Option(None, help="Address of an existing Ray cluster."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Print every run's resolved config, the jobs and the estimate; train nothing, write nothing."),
    checkpoint_every: int = typer.Option(1000, help="Write a resume checkpoint every N gradient steps (and every 5 minutes): a rerun continues from it."),
    device: Optional[str] = typer.Option(
        None, help="Where the algorithms with a device setting (FQI, RFQI) train: cpu (default), cuda or cuda:N. "
        "It does not name the run: a run trained on a GPU is evaluated and reported as the same run on the CPU."),
    logger: str = typer.Option(
        "csv", help="Where the metrics go, a comma list of csv (metrics.csv, always written), tensorboard, wandb "
        "(offline unless WANDB_MODE says otherwise), mlflow (a file store unless MLFLOW_TRACKING_URI is set): "
        "every row of metrics.csv, under <results-dir>/logs/<backend>/. They name no run."),
    preset: str = PRESET,
    data_dir: Path = DATA_DIR,
    results_dir: Path = RESULTS_DIR,
    progress: bool = PROGRESS,
):
    """Train an algorithm offline on the env's dataset; one run directory per (env, algo, delta, seed)."""
    from robustbench_rl.executors import EXECUTORS

    algo = _algorithm(algo)
    spec = _algorithms()[algo]
    if not pipeline.is_minari(dataset):
        env = _env(env or "pendulum")
    _choice(preset, PRESET_NAMES, "preset")
    _positive(steps, "--steps")
    _positive(eval_every, "--eval-every")
    if keep_checkpoints and eval_every is None:
        fail("--keep-checkpoints keeps the model at each evaluation point: give --eval-every N with it")
    _positive(workers, "--workers")
    _positive(checkpoint_every, "--checkpoint-every")
    executor = _choice(executor, EXECUTORS, "executor")
    _need_ray(executor)
    loggers = parse_loggers(logger)
    need_loggers(loggers)
    if eval_episodes is not None and not 0 <= eval_episodes <= MAX_EPISODES:
        fail(f"--eval-episodes must be in [0, {MAX_EPISODES:,}], got {eval_episodes}")
    if seeds is not None and seed is not None:
        fail("give either --seeds or --seed, not both")
    if seed is not None:
        _ints(str(seed), "--seed")
    seed_list = _ints(seeds, "--seeds") if seeds is not None else [seed if seed is not None else 0]
    deltas = None
    if delta is not None:
        deltas = tuple(_deltas(delta))
        if not spec.robust:
            typer.echo(f"note: {algo} is not robust; --delta is ignored", err=True)
    overrides = _parse_options(option, spec)
    if device is not None:
        overrides = _with_device(overrides, device, algo, spec, executor)
    request = pipeline.TrainRequest(
        algo, env, deltas, steps, tuple(seed_list), dataset, dataset_seed, overrides, force,
        eval_episodes, eval_every, timeouts_as_terminals, executor, workers, address, dry_run, checkpoint_every,
        preset, data_dir, results_dir, progress, keep_checkpoints, loggers)
    grid = pipeline.plan_train(request, _this_command, typer.echo)
    if not dry_run:
        grid = pipeline.claim(grid, _hold, typer.echo)
    if dry_run:
        for line in grid.describe():
            typer.echo(line)
    if grid.jobs or dry_run:
        _announce(grid.headline())
    if dry_run:
        return
    for paths in pipeline.run_train(grid):
        for run_path in paths:
            typer.echo(f"run: {run_path}")


def _with_device(overrides: dict, device: str, algo: str, spec, executor: str) -> dict:
    """The config overrides with ``--device``, checked: an algorithm with a ``device`` field, a
    device there is, the local executor for a GPU (Ray gives a task no GPU it did not ask for)."""
    import dataclasses

    from robustbench_rl.algorithms.common import check_device

    def has_device(s) -> bool:
        return any(f.name == "device" for f in dataclasses.fields(s.config_cls))

    if not has_device(spec):
        able = [name for name, s in _algorithms().items() if has_device(s)]
        fail(f"--device: {algo} trains on the CPU only; the algorithms with a device setting: {', '.join(able)}")
    try:
        check_device(device)
    except ValueError as e:
        fail(f"--device: {e}")
    if overrides.get("device", device) != device:
        fail(f"--device {device} and --option device={overrides['device']} disagree; give one")
    if device != "cpu" and executor != "local":
        fail(f"--device {device} trains with --executor local only: Ray's tasks see no GPU they did not ask for")
    return {**overrides, "device": device}


def _need_ray(executor: str) -> None:
    if executor == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            fail('--executor ray needs Ray; install it with: pip install -e ".[ray]"')


@command()
def sweep(
    param: str = typer.Option(..., help="Env parameter or perturbation kind (obs_noise, obs_cauchy, random_action)."),
    env: Optional[str] = typer.Option(None, help="Env key (inferred when only one env has the parameter)."),
    levels: Optional[str] = typer.Option(None, help="Levels, e.g. 1.0,1.2,1.4 (default: the preset's grid)."),
    episodes: Optional[int] = typer.Option(None, help="Episodes per level (default: the preset's)."),
    algos: Optional[str] = typer.Option(None, help="Only these algorithms, e.g. sac,drsac."),
    select: str = typer.Option(
        "final", help="Which model of each run: final (default) | best-nominal:K, the model kept (train "
        "--keep-checkpoints) with the best mean over K online episodes on the nominal env; its rows are "
        "labelled ALGO@best-nominal:K and carry the episodes spent | fqe[:N], the kept model with the highest "
        "initial-state value by d3rlpy's FQE, N steps (default 10,000) on the run's own dataset: offline."),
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
    from robustbench_rl.executors import EXECUTORS

    _positive(episodes, "--episodes", MAX_EPISODES)
    _positive(workers, "--workers")
    executor = _choice(executor, EXECUTORS, "executor")
    _need_ray(executor)
    request = pipeline.SweepRequest(param, env, levels, episodes, algos, executor, workers, address, preset, data_dir,
                                    results_dir, progress, select)
    _sweep_grid(pipeline.plan_sweep(request, _this_command), dry_run)


def _sweep_grid(grid: pipeline.SweepGrid, dry_run: bool) -> None:
    """A planned sweep (``sweep``'s or ``evaluate``'s): its plan line, then its jobs listed (a dry run)
    or run and the files written."""
    _announce(grid.headline())
    if dry_run:
        for line in grid.describe():
            typer.echo(line)
        return
    summary, ep_path = pipeline.run_sweep(grid, _hold)
    typer.echo(f"sweep: {summary}")
    typer.echo(f"episodes: {ep_path}")


@command()
def evaluate(
    policy: str = typer.Argument(
        ..., help="The policy: a TorchScript file (a module from a float32 observation tensor [N, obs_dim] to "
        "actions [N, act_dim] in the env's action space); d3rlpy's save_learnable .d3 file; d3rlpy's save_model "
        ".pt file with --d3rlpy-config; or module:callable, a Python function from observations (numpy float32 "
        "[N, obs_dim]) to actions (numpy [N, act_dim]). Files are never unpickled; module:callable IMPORTS that "
        "module, which runs its code: name only your own code or code you trust."),
    env: str = typer.Option(..., help="Env key, see `robustbench envs`."),
    param: str = typer.Option(..., help="Env parameter or perturbation kind (obs_noise, obs_cauchy, random_action)."),
    levels: Optional[str] = typer.Option(None, help="Levels, e.g. 1.0,1.2,1.4 (default: the preset's grid, as sweep's)."),
    episodes: Optional[int] = typer.Option(None, help="Episodes per level (default: the preset's, as sweep's)."),
    name: Optional[str] = typer.Option(None, help="The label of its rows in the sweeps, the report and compare "
                                       "(default: the file's stem or the callable's name)."),
    d3rlpy_config: Optional[Path] = typer.Option(
        None, "--d3rlpy-config", help="With d3rlpy's save_model .pt file: the params.json that d3rlpy's fit writes "
        "in its log directory (the algorithm's config and shapes)."),
    workers: Optional[int] = typer.Option(None, help="Local worker processes (default: the machine's cores)."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Check the policy, print the levels, jobs and estimate; "
                                 "evaluate nothing, write nothing."),
    preset: str = PRESET,
    results_dir: Path = RESULTS_DIR,
    progress: bool = PROGRESS,
):
    """Evaluate a policy the suite did not train at each level of one perturbation, as sweep does the
    suite's runs: the same episodes and start states, its rows in the same sweep files (finished jobs
    are kept and skipped on a rerun; a changed policy is evaluated again)."""
    _positive(episodes, "--episodes", MAX_EPISODES)
    _positive(workers, "--workers")
    request = pipeline.SweepRequest(param, env, levels, episodes, None, "local", workers, None, preset,
                                    Path("datasets"), results_dir, progress)
    _sweep_grid(pipeline.plan_evaluate(request, policy, name, d3rlpy_config, _this_command, typer.echo), dry_run)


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
    has_sweeps = any(store.sweeps_root(results_dir).glob("*/*.csv"))
    if not (has_runs or has_sweeps):
        env = "pendulum"
        param = get_preset(preset, env).figure_params[0]
        fail(f"nothing to report under {results_dir}: no runs or sweeps; run: "
             f"{pipeline.first_training(env, 'sac', preset, data_dir, results_dir)} && "
             f"{_cmd('sweep', '--env', env, '--param', param, preset=preset, results_dir=results_dir)} && "
             f"{_this_command()}")
    store.check_output_dir(results_dir, 32 * 2**20, "--results-dir")  # figures, tables, index.html
    for path in write_report(results_dir, data_dir, preset, _this_command(), log=lambda line: typer.echo(line, err=True)):
        typer.echo(str(path))
    for name in ("leaderboard.md", "training_time.md", "best_delta.md"):
        table = Path(results_dir) / "tables" / name
        if table.is_file():
            typer.echo(table.read_text(encoding="utf-8"))


@command()
def reproduce(
    env: str = typer.Argument(..., help="Env key, see `robustbench envs`."),
    seeds: str = typer.Option("0", help="Training seeds, e.g. 0,1,2."),
    algos: Optional[str] = typer.Option(None, help="These algorithms instead of the preset's (plugins included), "
                                        "e.g. sac,drsac,d3rlpy-iql."),
    dry_run: bool = typer.Option(False, "--dry-run", help="Print every stage's plan, every run's resolved config and the estimate; run nothing, write nothing."),
    preset: str = PRESET,
    data_dir: Path = DATA_DIR,
    results_dir: Path = RESULTS_DIR,
    progress: bool = PROGRESS,
):
    """The env's whole pipeline: gen-data, every algorithm of the paper, every sweep of its figures,
    report. Stages whose outputs exist and are complete are skipped."""
    env = _env(env)
    seed_list = _ints(seeds, "--seeds")
    names = pipeline.algorithm_names(algos) if algos is not None else None
    plan = pipeline.plan_reproduce(env, preset, seed_list, data_dir, results_dir, names)
    p = plan.preset
    _announce(plan.headline())
    if (plan.dataset / store.MANIFEST_FILE).is_file():
        typer.echo(f"skip (exists): dataset {plan.dataset.name}")
    else:
        gen_data(env=env, behavior=None, behavior_steps=None, samples=None, epsilon=None, protocol=None, seed=0,
                 force=False, dry_run=dry_run, checkpoint_every=None, behavior_engine="suite", preset=preset,
                 data_dir=data_dir, progress=progress)
    for algo in p.algorithms:
        train(algo=algo, env=env, delta=None, steps=None, seeds=",".join(map(str, seed_list)), seed=None,
              dataset=str(plan.dataset) if not dry_run else None, dataset_seed=None, option=[], force=False,
              eval_episodes=None, eval_every=None, keep_checkpoints=False, timeouts_as_terminals=None,
              executor="local", workers=None,
              address=None, dry_run=dry_run, preset=preset, data_dir=data_dir, results_dir=results_dir,
              progress=progress, checkpoint_every=1000, device=None, logger="csv")
    if dry_run:
        for param in p.figure_params:
            typer.echo(f"sweep {env} {param}: levels {', '.join(store.fmt_number(v) for v in p.sweep_levels[param])}, "
                       f"{p.episodes} episodes per level, every complete run")
        typer.echo(f"report: {_cmd('report', preset=preset, results_dir=results_dir)}")
        return
    for param in p.figure_params:
        if pipeline.sweep_is_complete(results_dir, env, param, p.sweep_levels[param]):
            typer.echo(f"skip (exists): sweep {env} {param}")
            continue
        sweep(param=param, env=env, levels=None, episodes=None, algos=None, select="final", executor="local", workers=None,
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
    for line in _plan_lines(f"run {exp.name}", exp.preset, stages):
        typer.echo(line)
    if dry_run:
        return
    refused = next((st for st in stages if st.refused), None)
    if refused is not None:
        fail(f"{refused.refused[0]} is a complete run with other settings; change the experiment, choose another "
             f"--results-dir, or replace it: {_cmd(*refused.words, '--force')}")
    _need_ray(exp.executor.name)
    need_loggers(exp.train.logger)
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


def _plan_lines(what: str, preset: str, stages) -> list[str]:
    """An experiment's plan as ``run`` prints it: the plan line, then each command with what it has left."""
    from robustbench_rl import costs

    total = costs.Estimate()
    for stage in stages:
        total += stage.estimate
    counts = {kind: sum(st.todo for st in stages if st.kind == kind) for kind in ("gen-data", "train", "sweep")}
    done = ", ".join(f"{kind}: {n}" for kind, n in counts.items()) + f"; {sum(st.done for st in stages)} done before"
    lines = [costs.plan_line(what, preset, sum(counts.values()), done, total, quick="preset=quick")]
    for stage in stages:
        lines.append(f"  {stage.title}: {stage.detail}" + (f"; {stage.estimate.text()}" if stage.todo else ""))
        lines.append(f"    {_cmd(*stage.words)}")
        if stage.runs:
            lines.append(f"    runs {stage.runs}")
        for run in stage.refused:
            lines.append(f"    refused: {run}, a complete run with other settings")
    return lines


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
    algos: Optional[str] = typer.Option(None, help="Instead of the fixed entries: these registered algorithms "
                                        "(plugins included) as the paper preset configures them, e.g. sac,d3rlpy-iql."),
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
    names = pipeline.algorithm_names(algos) if algos is not None else None
    size = dataclasses.replace(TINY if tiny else BenchSize(), repeats=repeats)
    report = run_bench(env, size, log=(lambda line: typer.echo(line, err=True)) if progress else None, algos=names)
    typer.echo(format_table(report))
    if json_path is not None:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        store.atomic_write_json(Path(json_path), report)
        typer.echo(str(json_path))


EXPORT_FORMATS = ("minari",)


def _dataset_source(data_dir: Path, env: Optional[str], dataset: str) -> Path:
    """The dataset directory that ``export DATASET`` or ``card DATASET`` names: a path, or a dataset's
    name under ``data_dir`` (of ``env``, else of the one env that has it)."""
    from robustbench_rl.datasets import find_datasets

    if (Path(dataset) / store.MANIFEST_FILE).is_file():
        return Path(dataset)
    keys = [_env(env)] if env is not None else sorted(_envs().ENVS)
    found = [store.dataset_dir(data_dir, key, dataset) for key in keys
             if (store.dataset_dir(data_dir, key, dataset) / store.MANIFEST_FILE).is_file()]
    if len(found) > 1:
        fail(f"datasets named {dataset} under {data_dir} in several envs ({', '.join(p.parent.name for p in found)}); "
             f"choose one with --env: {_this_command(env=found[0].parent.name)}")
    if not found:
        available = ", ".join(f"{p.parent.name}/{p.name}" for key in keys for p in find_datasets(data_dir, key))
        fail(f"no dataset at '{dataset}': expected a dataset directory (its manifest.json and arrays, as gen-data "
             f"writes them) or a dataset's name under --data-dir (datasets under {data_dir}: {available or 'none'})")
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

    source = _dataset_source(data_dir, env, dataset)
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


@command("card")
def card(
    dataset: str = typer.Argument(..., help="Dataset directory, or the name of a dataset under --data-dir."),
    env: Optional[str] = typer.Option(None, help="Env of a dataset given by name (default: the one env that has it)."),
    episodes: Optional[int] = typer.Option(None, help="Episodes of each reference return (default: the preset's)."),
    preset: str = PRESET,
    data_dir: Path = DATA_DIR,
):
    """Write a dataset's card, DATASET.md beside its manifest: the env, the behavior policy and its
    return, the collection, the dataset's episode returns, the reference scores, what the data does
    not cover, the files' SHA-256s and the commands that make it again. gen-data writes it too."""
    from robustbench_rl import dataset_card
    from robustbench_rl.behavior_policy import rebuild_command
    from robustbench_rl.datasets import is_recipe

    source = _dataset_source(data_dir, env, dataset)
    _positive(episodes, "--episodes", MAX_EPISODES)
    manifest = store.read_json(source / store.MANIFEST_FILE)
    if is_recipe(source):
        fail(f"{source} holds only its recipe (manifest.json and the behavior policy, no arrays): "
             f"{rebuild_command(manifest, source)} writes its arrays and its card")
    p = _preset(preset, _env(str(manifest.get("env"))))
    _hold(store.locked(source, source.parent.parent, "dataset"))
    typer.echo(f"card: {dataset_card.write(source, episodes or p.episodes)}")


@command("envs")
def list_envs():
    """Environments, their parameters (nominal values, level units) and noise dimensions."""
    envs = _envs()
    for key, spec in envs.ENVS.items():
        dims = "all" if spec.noise_dims is None else ",".join(map(str, spec.noise_dims))
        typer.echo(f"{key}  ({spec.gym_id}, {spec.max_episode_steps} steps, obs {spec.obs_dim}, act {spec.act_dim}, noise dims {dims})")
        for p in spec.params:
            lo, hi = p.bounds
            unit = (f"level = factor on nominal, {lo:g} to {hi:g}" if p.unit == "factor"
                    else f"level = absolute value, {lo:g} to {hi:g}")
            typer.echo(f"    {p.name:<18} nominal {p.nominal:g}  ({unit})")
        typer.echo("    " + ", ".join(envs.PERTURBATION_KINDS)
                   + f"  (level = std / scale, 0 to {envs.NOISE_MAX:g} / probability, 0 to 1)")


@command("doctor")
def doctor(
    json_path: Optional[Path] = typer.Option(None, "--json", help="Also write the facts as JSON to this file."),
):
    """What a bug report needs: versions, CPU flags and the precision "auto" resolves to, threads, CUDA,
    extras, and one step of every env (exit code 1 if an env cannot be made)."""
    import json

    from robustbench_rl import doctor as doc

    if json_path is not None:
        if json_path.is_dir():
            fail(f"--json {json_path} is a directory; give a file path")
        store.check_output_dir(json_path.parent, 2**20, "--json")
    env, checks = doc.environment(), doc.check_envs()
    for line in doc.format_report(env, checks):
        typer.echo(line)
    if json_path is not None:
        json_path.write_text(json.dumps({"environment": env, "envs": checks}, indent=1, allow_nan=False) + "\n")
        typer.echo(f"wrote {json_path}")
    if not all(c["made"] for c in checks):
        raise typer.Exit(1)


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
    experiment: Optional[list[Path]] = typer.Option(
        None, "--experiment", "-e", help="An experiment file (repeatable): its plan as run would carry it out "
        "now, what each command has done and has left, with the estimate; its data_dir and results_dir are "
        "the defaults of the two below."),
    data_dir: Optional[Path] = typer.Option(None, "--data-dir", help="Where datasets live. [default: datasets]"),
    results_dir: Optional[Path] = typer.Option(
        None, "--results-dir", help="Where runs, sweeps, figures and tables live. [default: results]"),
):
    """What is on disk: datasets, runs (complete, partial, diverged), sweeps and their coverage, and
    the commands that make what is missing; with --experiment, that study's plan and what it has left."""
    from robustbench_rl import experiment as ex
    from robustbench_rl.status import collect_status, format_status

    plans = []
    for path in experiment or []:
        exp = ex.load(path)
        resolved = ex.resolve(exp, data_dir or Path(exp.data_dir or "datasets"),
                              results_dir or Path(exp.results_dir or "results"))
        plans.append((exp, resolved))
    first = plans[0][1] if plans else None
    data_dir = data_dir or (first.data_dir if first else Path("datasets"))
    results_dir = results_dir or (first.results_dir if first else Path("results"))
    st = collect_status(data_dir, results_dir)
    for line in format_status(st, lambda *w, **kw: _cmd(*w, **kw), data_dir, results_dir):
        typer.echo(line)
    for exp, resolved in plans:
        typer.echo(f"experiment {exp.name}:")
        for line in _plan_lines(f"run {exp.name}", exp.preset, ex.plan(resolved)):
            typer.echo("  " + line)


@command()
def compare(
    a: str = typer.Argument(..., help="A run label as the report shows it (e.g. drsac, sac[use_v_network=False]) or its display name."),
    b: str = typer.Argument(..., help="The other run label."),
    results_dir: Path = RESULTS_DIR,
    data_dir: Path = DATA_DIR,
    preset: str = PRESET,
    margin: float = typer.Option(5.0, help="Equivalence margin, in normalized-return points of area."),
):
    """Per task: A's area minus B's paired by seed with its 95% t interval, the equivalence verdict
    within the margin (two one-sided tests), the smallest detectable difference, and P(A > B)."""
    from robustbench_rl.leaderboard import compare_text

    _choice(preset, PRESET_NAMES, "preset")
    if not (math.isfinite(margin) and margin > 0):
        fail(f"--margin must be a finite number > 0, got {margin}")
    try:
        typer.echo(compare_text(results_dir, data_dir, preset, a, b, margin), nl=False)
    except ValueError as e:
        fail(str(e))


def main() -> None:
    import os
    import sys

    # the command as typed, which each run records in its provenance.json (worker processes inherit it)
    os.environ.setdefault("ROBUSTBENCH_COMMAND", shlex.join(["robustbench", *sys.argv[1:]]))
    app()


if __name__ == "__main__":
    main()
