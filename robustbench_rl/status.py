"""What a data and a results directory hold, and the commands that make what is missing.

Read only: datasets (complete; resumable: the checkpoints of an interrupted gen-data, with how far
it got; partial: a staging directory an interrupted gen-data left), trainings under way (a training
job's resume checkpoint: its step, and whether a process trains it now or it was interrupted), runs
(complete, diverged: a ``DIVERGED`` marker, or a non-finite loss or return; partial: no
``COMPLETE`` marker, with the last logged step where its metrics were written), and sweeps with
their coverage (which runs x levels have a finished evaluation job).
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from robustbench_rl import store
from robustbench_rl.datasets import is_recipe
from robustbench_rl.presets import PRESETS, get_preset


@dataclass
class DatasetStatus:
    env: str
    name: str
    state: str  # complete | recipe (its manifest and behavior policy, no arrays) | resumable | partial
    transitions: int | None = None
    preset: str | None = None  # the preset whose key this dataset is
    settings: dict = field(default_factory=dict)  # resumable, recipe: the settings of its gen-data
    progress: dict[str, int] = field(default_factory=dict)  # resumable: stage -> steps or transitions done
    pid: int | None = None  # resumable: the process that generates it now; None: interrupted
    problem: str | None = None  # corrupt (an array that is not the one its manifest names): why


@dataclass
class RunStatus:
    env: str
    name: str
    state: str  # complete | corrupt (its model is not the one COMPLETE names) | diverged | partial
    config: dict = field(default_factory=dict)
    step: int | None = None  # last logged gradient step
    return_mean: float | None = None
    path: Path | None = None  # where the complete run is (or will be)
    diverged: dict | None = None  # a DIVERGED marker's non-finite values, by name
    problem: str | None = None  # corrupt: why


@dataclass
class TrainingStatus:
    """A training job's resume checkpoint: a job under way, or interrupted."""

    env: str
    runs: list[str]  # the names of the job's runs (its seeds, for one vectorized model)
    config: dict  # its first run's run config (env, algo, delta, seed, preset, options, eval_every)
    step: int  # the gradient step of the checkpoint
    total: int | None  # the job's gradient steps, pre-training included (None: not known)
    steps: int  # its training steps as the train command gives them (--steps)
    eval_episodes: int | None
    seeds: list[int]
    dataset: Path | None  # the dataset under the data directory that it trains on (None: not there)
    pid: int | None  # the process that trains it now; None: interrupted
    last_eval: tuple[int, list[float]] | None = None  # the learning curve's last point: its step, each seed's return
    loggers: tuple[str, ...] = ()  # the backends it logs to besides metrics.csv (train --logger)


@dataclass
class SweepStatus:
    env: str
    param: str
    levels: tuple[float, ...]  # the preset's grid (or, without one, the levels present)
    present: dict[str, set[float]]  # complete run name -> levels with a finished job
    runs: list[str]  # complete runs of the env

    def missing(self) -> dict[str, list[float]]:
        return {r: [lv for lv in self.levels if lv not in self.present.get(r, set())] for r in self.runs
                if any(lv not in self.present.get(r, set()) for lv in self.levels)}


@dataclass
class Status:
    datasets: list[DatasetStatus]
    runs: list[RunStatus]
    sweeps: list[SweepStatus]
    presets: dict[str, str]  # env -> the preset its runs (or dataset) use
    trainings: list[TrainingStatus] = field(default_factory=list)


def _staged_name(path: Path) -> str | None:
    """The final name of a staging directory ``.<name>.<random>.tmp`` (store.staging_dir), else None."""
    if path.name.startswith(".") and path.name.endswith(".tmp"):
        return path.name[1:].rsplit(".", 2)[0]
    return None


def _last_step_and_finite(metrics: Path) -> tuple[int | None, bool]:
    """The last logged step of a metrics.csv and whether every loss and return in it is finite."""
    if not metrics.is_file():
        return None, True
    step, finite = None, True
    with open(metrics, newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            try:
                step = int(float(row.get("step") or 0))
            except ValueError:
                continue
            for k, v in row.items():
                if k and (k.startswith("train/") or k.startswith("eval/")) and v not in ("", None):
                    try:
                        finite = finite and math.isfinite(float(v))
                    except ValueError:
                        pass
    return step, finite


def _resumable(path: Path, recovery: Path | None = None) -> tuple[dict, dict[str, int]] | None:
    """The settings and stage -> progress of a generation's checkpoints (robustbench_rl.resume), or
    None when none is readable; a stage's checkpoint in ``path``, else in ``recovery`` (its recovery
    location), as the generation loads it; one of an older format, which it never loads, is left out."""
    from robustbench_rl.resume import CHECKPOINT_FORMAT

    settings, progress = {}, {}
    metas = {m.name: m for folder in (recovery, path) if folder is not None for m in folder.glob("*.json")}
    for meta in (metas[k] for k in sorted(metas)):
        try:
            data = store.read_json(meta)
            if data.get("format") != CHECKPOINT_FORMAT:
                continue
            progress[str(data["stage"])] = int(data["progress"])
            if data.get("seconds"):  # the stage's time up to its checkpoint: its pace on this work
                progress[f"{data['stage']}_seconds"] = float(data["seconds"])
            settings = settings or dict(data["settings"])
        except (store.StoreError, KeyError, TypeError, ValueError):
            continue
    return (settings, progress) if progress else None


def _lock_holder(lock: Path) -> int | None:
    """The PID of the process that holds the lock file ``lock`` (store.locked) now, else None."""
    import fcntl

    try:
        fd = os.open(lock, os.O_RDONLY)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode("utf-8", "replace").split()
            return int(holder[0]) if holder and holder[0].isdigit() else -1
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def _trainings(env_dir: Path, results_dir: Path, datasets: dict[str, Path]) -> list[TrainingStatus]:
    """The training jobs whose resume checkpoints (training.train_seeds) are in ``runs/<env>/``;
    ``datasets``: the data directory's datasets by their manifest's hashes."""
    # each checkpoint where the train command looks for it: in the folder, else in its recovery location
    found: dict[str, list[Path]] = {}
    for path in sorted(env_dir.glob(store.RESUME_GLOB)) + store.recovered(env_dir, store.RESUME_GLOB):
        found.setdefault(path.name, []).append(path)
    if not found:
        return []
    from robustbench_rl.algorithms import ALGORITHMS

    out = []
    for paths in found.values():
        for path in paths:
            try:
                state = store.load_tensors(store.read_checked(path), str(path))
                fp = state["fingerprint"]
                names, cfgs = [r[0] for r in fp["runs"]], [r[1] for r in fp["runs"]]
                step, steps, cfg = int(state["step"]), int(fp["steps"]), dict(cfgs[0])
                break
            except Exception:  # a half-written or foreign file: the train command replaces it
                continue
        else:
            continue
        total = None
        spec = ALGORITHMS.get(cfg.get("algo"))
        if spec is not None:
            try:
                total = steps + spec.cls.pretrain_steps(spec.config_cls(**fp["algo_config"]))
            except Exception:
                total = None
        dataset = datasets.get(json.dumps(fp.get("dataset_sha256"), sort_keys=True))
        out.append(TrainingStatus(env_dir.name, names, cfg, step, total, steps, fp.get("eval_episodes"),
                                  [int(c["seed"]) for c in cfgs], dataset,
                                  _lock_holder(store.lock_path(env_dir / names[0], results_dir)),
                                  _last_eval(state.get("rows") or []), tuple(state.get("loggers") or ())))
    return out


def _training_left(t: TrainingStatus):
    """The estimate (costs.Estimate) of what ``t`` has left: its steps after the checkpoint, at the
    rate its train command's plan would use, and its evaluations."""
    from robustbench_rl import costs
    from robustbench_rl.algorithms import ALGORITHMS

    cfg = t.config
    preset = cfg.get("preset") or "paper"
    spec = ALGORITHMS.get(cfg.get("algo"))
    p = PRESETS.get(preset, {}).get(t.env)
    if t.total is None or spec is None or p is None:
        return None
    n_eval = p.episodes if t.eval_episodes is None else t.eval_episodes
    options = {k: v for k, v in (cfg.get("options") or {}).items() if k != "timeouts_as_terminals"}
    return costs.train_estimate(t.env, cfg["algo"], preset, t.total - t.step,
                                len(t.seeds) if spec.seed_vectorized else 1, n_eval,
                                costs.curve_points(t.total, cfg.get("eval_every"), t.step),
                                costs.options_key(options))


def _job_text(t: TrainingStatus) -> str:
    """A training job as status names it: its first run, and its seeds where it has several."""
    return t.runs[0] + (f" (seeds {','.join(map(str, t.seeds))} in one model)" if len(t.runs) > 1 else "")


def _last_eval(rows: list[list[dict]]) -> tuple[int, list[float]] | None:
    """The last learning-curve point of a checkpoint's metrics rows (one list per seed): its step and
    each seed's ``eval/return_mean``."""
    points = [[r for r in seed_rows if r.get("eval/return_mean") is not None] for seed_rows in rows]
    if not points or not all(points):
        return None
    try:
        return int(points[0][-1]["step"]), [float(p[-1]["eval/return_mean"]) for p in points]
    except (KeyError, TypeError, ValueError):
        return None


def _resume_training_command(t: TrainingStatus, cmd, data_dir: Path, results_dir: Path) -> str:
    """The train command whose job is ``t``'s: it resumes from the checkpoint."""
    cfg = t.config
    words = ["train", cfg.get("algo"), "--env", t.env, "--seeds", ",".join(map(str, t.seeds))]
    if cfg.get("delta") is not None:
        words += ["--delta", store.fmt_number(cfg["delta"])]
    words += store.option_words(cfg.get("options") or {})
    preset = cfg.get("preset") or "paper"
    p = PRESETS.get(preset, {}).get(t.env)
    if p is None or p.steps_for(cfg["algo"]) != t.steps:
        words += ["--steps", t.steps]
    if cfg.get("eval_every"):
        words += ["--eval-every", cfg["eval_every"]]
    if cfg.get("keep_checkpoints"):
        words += ["--keep-checkpoints"]
    if t.loggers:
        words += ["--logger", ",".join(t.loggers)]
    if t.eval_episodes is not None:
        words += ["--eval-episodes", t.eval_episodes]
    if t.dataset is not None and (p is None or t.dataset.name != store.DatasetSpec.of_preset(t.env, p).name):
        words += ["--dataset", t.dataset.name]
    return cmd(*words, preset=preset, data_dir=data_dir, results_dir=results_dir)


def _dataset_preset(env: str, name: str) -> str | None:
    for preset, table in PRESETS.items():
        p = table.get(env)
        if p is not None and name == store.DatasetSpec.of_preset(env, p).name:
            return preset
    return None


def collect_status(data_dir: Path, results_dir: Path) -> Status:
    datasets = []
    for env_dir in sorted(p for p in Path(data_dir).glob("*") if p.is_dir()):
        recovered = {p.name: p for p in store.recovered(env_dir, ".*.resume") if p.is_dir()}
        for d in sorted({*(p for p in env_dir.iterdir() if p.is_dir()), *(env_dir / n for n in recovered)}):
            staged = _staged_name(d)
            if d.name.startswith(".") and d.name.endswith(".resume"):
                name = d.name[1:-len(".resume")]
                found = _resumable(d, recovered.get(d.name))
                if found is not None and not (env_dir / name / store.MANIFEST_FILE).is_file():
                    datasets.append(DatasetStatus(env_dir.name, name, "resumable", settings=found[0],
                                                  progress=found[1],
                                                  pid=_lock_holder(store.lock_path(env_dir / name, data_dir))))
            elif staged is not None:
                datasets.append(DatasetStatus(env_dir.name, staged, "partial"))
            elif not d.name.startswith(".") and (d / store.MANIFEST_FILE).is_file():
                try:
                    manifest = store.read_json(d / store.MANIFEST_FILE)
                    n = int(manifest["counts"]["transitions"])
                except (store.StoreError, KeyError, TypeError, ValueError):
                    manifest, n = {}, None
                if is_recipe(d) and _recipe_settings(manifest):
                    datasets.append(DatasetStatus(env_dir.name, d.name, "recipe", n, _dataset_preset(env_dir.name, d.name),
                                                  settings=_recipe_settings(manifest),
                                                  pid=_lock_holder(store.lock_path(d, data_dir))))
                    continue
                problem = _dataset_problem(d, manifest)
                datasets.append(DatasetStatus(env_dir.name, d.name, "corrupt" if problem else "complete", n,
                                              _dataset_preset(env_dir.name, d.name), problem=problem))
    by_hashes = {}  # the complete datasets by their manifest's hashes: what a resume checkpoint names
    for d in datasets:
        if d.state in ("complete", "recipe"):
            try:
                manifest = store.read_json(Path(data_dir) / d.env / d.name / store.MANIFEST_FILE)
                by_hashes[json.dumps(manifest["sha256"], sort_keys=True)] = Path(data_dir) / d.env / d.name
            except (store.StoreError, KeyError):
                pass
    runs, trainings = [], []
    from robustbench_rl import envs

    runs_dir = Path(results_dir) / "runs"
    env_dirs = {p for p in runs_dir.glob("*") if p.is_dir()}
    for env_dir in sorted(env_dirs | {runs_dir / e for e in envs.ENVS}):  # a run folder the disk could not make
        trainings += _trainings(env_dir, results_dir, by_hashes)
    for env_dir in sorted(env_dirs):
        for d in sorted(p for p in env_dir.iterdir() if p.is_dir()):
            staged = _staged_name(d)
            if d.name.startswith(".") and staged is None:
                continue  # a replaced run's leftover (.<name>.old)
            try:
                cfg = json.loads((d / store.CONFIG_FILE).read_text(encoding="utf-8"))
            except (OSError, ValueError):
                cfg = {}
            step, finite = _last_step_and_finite(d / store.METRICS_FILE)
            if staged is None and store.is_complete(d):
                try:
                    ret = float(store.read_json(d / store.EVALUATION_FILE)["return_mean"])
                except (store.StoreError, KeyError, TypeError, ValueError):
                    ret = None
                diverged = not finite or (ret is not None and not math.isfinite(ret))
                try:  # verified: a complete run is one whose model its COMPLETE marker names
                    store.verify_checkpoint(d)
                    problem = None
                except store.StoreError as e:
                    problem = str(e).split("; retrain it", 1)[0]
                state = "corrupt" if problem else "diverged" if diverged else "complete"
                runs.append(RunStatus(env_dir.name, d.name, state, cfg, step, ret, d, problem=problem))
            elif staged is None and (d / store.DIVERGED).is_file():
                try:
                    marker = store.read_json(d / store.DIVERGED)
                except store.StoreError:
                    marker = {}
                runs.append(RunStatus(env_dir.name, d.name, "diverged", cfg, marker.get("step", step), None, d,
                                      marker.get("values") or {}))
            else:
                runs.append(RunStatus(env_dir.name, staged or d.name, "partial", cfg, step, None,
                                      env_dir / (staged or d.name)))
    presets = {}
    for env in sorted({r.env for r in runs} | {d.env for d in datasets} | {t.env for t in trainings}):
        used = Counter(r.config.get("preset") for r in [*runs, *trainings]
                       if r.env == env and r.config.get("preset") in PRESETS)
        used = used or Counter(d.preset for d in datasets if d.env == env and d.preset)
        presets[env] = used.most_common(1)[0][0] if used else "paper"
    sweeps = []
    for env in sorted({r.env for r in runs}):
        complete = [r.name for r in runs if r.env == env and r.state == "complete"]
        base = store.sweeps_dir(results_dir, env)
        p = get_preset(presets[env], env) if env in PRESETS[presets[env]] else None
        params = list(p.figure_params) if p is not None else []
        params += sorted(f.stem for f in base.glob("*.csv") if not f.stem.endswith("_episodes")
                         and f.stem not in params)
        params += sorted(d.name for d in (base / store.JOBS_DIR).glob("*") if d.is_dir() and d.name not in params)
        for param in params:
            present: dict[str, set[float]] = {}
            for job in store.jobs_dir(results_dir, env, param).glob("*.json"):
                parsed = store.parse_job_key(job.stem)
                if parsed is not None:
                    present.setdefault(parsed[0], set()).add(parsed[2])
            if p is not None and param in p.sweep_levels:
                levels = tuple(p.sweep_levels[param])
            else:
                levels = tuple(sorted(set().union(*present.values()))) if present else ()
            sweeps.append(SweepStatus(env, param, levels, present, complete))
    return Status(datasets, runs, sweeps, presets, trainings)


def _levels_text(levels) -> str:
    return ", ".join(store.fmt_number(lv) for lv in levels)


def next_commands(st: Status, cmd, data_dir: Path, results_dir: Path) -> list[tuple[str, str]]:
    """(command, why) for what is missing, in pipeline order."""
    todo = []
    for d in st.datasets:
        if d.state == "resumable" and d.pid is None:
            todo.append((_gen_data_command(d, cmd, data_dir), f"resume the interrupted gen-data of {d.name}"))
        if d.state == "corrupt":
            from robustbench_rl.behavior_policy import regenerate_command

            try:
                manifest = store.read_json(Path(data_dir) / d.env / d.name / store.MANIFEST_FILE)
                todo.append((regenerate_command(manifest, Path(data_dir) / d.env / d.name),
                             f"corrupt dataset {d.name}"))
            except store.StoreError:
                pass
        if d.state == "recipe" and d.pid is None:
            todo.append((_gen_data_command(d, cmd, data_dir), f"write the arrays of {d.name} again from its recipe"))
    for t in st.trainings:
        if t.pid is None and t.dataset is not None:
            todo.append((_resume_training_command(t, cmd, data_dir, results_dir),
                         f"resume the interrupted training of {_job_text(t)} at step {t.step:,}"))
    envs_with_data = {d.env for d in st.datasets if d.state == "complete"}
    envs_with_runs = {r.env for r in st.runs} | {t.env for t in st.trainings}
    busy = any(d.state in ("resumable", "recipe") and d.pid is not None for d in st.datasets) or any(
        t.pid is not None for t in st.trainings)
    if not envs_with_data and not envs_with_runs:
        return todo if todo or busy else [(cmd("gen-data", "pendulum", preset="quick", data_dir=data_dir),
                         "no datasets: the quick Pendulum pipeline starts here")]
    for env in sorted(envs_with_data - envs_with_runs):
        preset = st.presets[env]
        todo.append((cmd("train", "sac", "--env", env, preset=preset, data_dir=data_dir, results_dir=results_dir),
                     f"a dataset of {env}, no runs"))
    for env in sorted(envs_with_runs):
        preset = st.presets[env]
        runs = [r for r in st.runs if r.env == env]
        for r in runs:
            if r.state in ("partial", "diverged", "corrupt"):
                todo.append((store.retrain_command(r.path, r.config), f"{r.state} run {r.name}"))
        p = get_preset(preset, env)
        # an algorithm with a training under way (or one to resume, above) is not suggested again
        done_algos = {r.config.get("algo") for r in runs if r.state == "complete"} | {
            t.config.get("algo") for t in st.trainings if t.env == env}
        seeds = sorted({int(r.config["seed"]) for r in runs if "seed" in r.config})
        for algo in p.algorithms:
            if algo not in done_algos:
                seed_words = ["--seeds", ",".join(map(str, seeds))] if seeds and seeds != [0] else []
                todo.append((cmd("train", algo, "--env", env, *seed_words, preset=preset, data_dir=data_dir,
                                 results_dir=results_dir), f"no {algo} run of the {preset} preset's comparison"))
        for sw in st.sweeps:
            if sw.env == env and sw.runs and sw.missing():
                words = ["sweep", "--env", env, "--param", sw.param]
                if sw.param not in p.sweep_levels:
                    words += ["--levels", ",".join(store.fmt_number(lv) for lv in sw.levels)]
                todo.append((cmd(*words, preset=preset, results_dir=results_dir),
                             f"sweep {env} {sw.param} incomplete"))
    if not todo and not busy:
        todo.append((cmd("report", results_dir=results_dir), "everything present: figures and tables"))
    return todo


def _gen_data_command(d: DatasetStatus, cmd, data_dir: Path) -> str:
    """The gen-data command of a resumable dataset: its settings as options (the preset's left out)."""
    s = d.settings
    words = ["gen-data", d.env, "--behavior", s.get("behavior"), "--behavior-steps", s.get("behavior_steps"),
             "--samples", s.get("samples"), "--epsilon", store.fmt_number(float(s.get("epsilon", 0))),
             "--protocol", s.get("protocol")]
    if s.get("seed"):
        words += ["--seed", s["seed"]]
    return cmd(*words, data_dir=data_dir)


def _dataset_problem(path: Path, manifest: dict) -> str | None:
    """Why a dataset is not the one its manifest names (an array missing or of other bytes), or None."""
    from robustbench_rl.datasets import ARRAYS

    hashes = manifest.get("sha256") or {}
    for k in ARRAYS:
        f = path / f"{k}.npy"
        if not f.is_file():
            return f"{f.name} missing"
        if store.sha256_file(f) != hashes.get(f.name):
            return f"{f.name}: checksum mismatch with its manifest"
    return None


def _recipe_settings(manifest: dict) -> dict:
    """A recipe's gen-data settings, from its manifest ({}: not readable)."""
    try:
        b = manifest["behavior"]
        return {"behavior": b["algorithm"], "behavior_steps": int(b["steps"]),
                "samples": int(manifest["counts"]["transitions"]), "epsilon": float(manifest["epsilon"]),
                "protocol": b.get("protocol", "project"), "seed": int(manifest["seed"])}
    except (KeyError, TypeError, ValueError):
        return {}


def _generation_left(d: DatasetStatus):
    """The estimate (costs.Estimate) of what a resumable generation has left, as its gen-data plans it
    (a recipe's: its collection)."""
    from robustbench_rl import costs

    s, p = d.settings, d.progress
    if d.state == "recipe":
        p = {"behavior": s.get("behavior_steps", 0), **p}
    try:
        steps, samples = int(s["behavior_steps"]), int(s["samples"])
        trained = min(int(p.get("behavior", 0)), steps)
        pace = float(p.get("behavior_seconds", 0.0))
        if "collect" not in p and 0 < trained < steps and pace > 60:  # the training's own pace so far
            est = costs.gen_data_estimate(d.env, s["behavior"], steps, samples, s["protocol"], (steps, 0))
            est.seconds += pace / trained * (steps - trained)
            est.caveat = "the behavior training at the pace its checkpoints measured"
            return est
        return costs.gen_data_estimate(d.env, s["behavior"], steps, samples, s["protocol"],
                                       (trained, int(p.get("collect", 0))))
    except (KeyError, TypeError, ValueError):
        return None


def _resume_progress(d: DatasetStatus) -> str:
    s, p = d.settings, d.progress
    if "collect" in p:
        return f"collection at {p['collect']:,} of {s.get('samples', 0):,} transitions"
    steps = s.get("behavior_steps", 0)
    if p.get("behavior", 0) >= steps:
        return "behavior policy trained, collection not started"
    return f"behavior training at step {p.get('behavior', 0):,} of {steps:,}"


def format_status(st: Status, cmd, data_dir: Path, results_dir: Path) -> list[str]:
    lines = [f"datasets under {data_dir}:"]
    for d in st.datasets:
        if d.state == "complete":
            extra = f", the {d.preset} preset's" if d.preset else ""
            lines.append(f"  {d.env}  {d.name}  complete: {d.transitions:,} transitions{extra}"
                         if d.transitions is not None else f"  {d.env}  {d.name}  complete{extra}")
        elif d.state == "corrupt":
            lines.append(f"  {d.env}  {d.name}  corrupt: {d.problem}")
        elif d.state == "recipe":
            left = _generation_left(d)
            left = f"; estimate {left.text()}" if left else ""
            now = f"being written now (process {d.pid})" if d.pid is not None else "its gen-data writes them again"
            lines.append(f"  {d.env}  {d.name}  recipe only (manifest and behavior policy, no arrays): {now}{left}")
        elif d.state == "resumable":
            left = _generation_left(d)
            left = f"; left: {left.text()}" if left else ""
            if d.pid is not None:
                lines.append(f"  {d.env}  {d.name}  generating now (process {d.pid}), its last checkpoint at "
                             f"{_resume_progress(d)}{left}")
            else:
                lines.append(f"  {d.env}  {d.name}  resumable: {_resume_progress(d)} (its gen-data resumes it){left}")
        else:
            lines.append(f"  {d.env}  {d.name}  partial: left by an interrupted gen-data")
    if not st.datasets:
        lines.append("  none")
    if st.trainings:
        lines.append(f"trainings under way under {Path(results_dir) / 'runs'} (their resume checkpoints):")
    for t in st.trainings:
        at = f"step {t.step:,}" + (f" of {t.total:,}" if t.total else "")
        if t.pid is not None:
            state = f"training now (process {t.pid}), its last checkpoint at {at}"
        elif t.dataset is None:
            state = f"interrupted at {at}; its dataset is not under {data_dir}"
        else:
            state = f"interrupted at {at}; its train command (next:) resumes it"
        left = _training_left(t)
        if t.last_eval is not None:
            at_step, returns = t.last_eval
            state += f"; nominal return {', '.join(f'{x:.0f}' for x in returns)} at step {at_step:,}"
        lines.append(f"  {t.env}  {_job_text(t)}  {state}" + (f"; left: {left.text()}" if left else ""))
    lines.append(f"runs under {Path(results_dir) / 'runs'}:")
    for r in st.runs:
        cfg = r.config
        total = cfg.get("gradient_steps")
        if r.state == "partial":
            at = f" at step {r.step:,}" + (f" of {total:,}" if total else "") if r.step is not None else ""
            lines.append(f"  {r.env}  {r.name}  partial{at}: no COMPLETE marker")
            continue
        if r.diverged is not None:
            values = ", ".join(f"{k}={v}" for k, v in list(r.diverged.items())[:3])
            lines.append(f"  {r.env}  {r.name}  diverged at step {r.step} ({values}): stopped, no COMPLETE marker")
            continue
        parts = [f"{total:,} steps" if total else None, f"preset {cfg['preset']}" if cfg.get("preset") else None,
                 f"return {r.return_mean:.0f} at nominal" if r.return_mean is not None else None]
        why = ": a non-finite loss or return" if r.state == "diverged" else f": {r.problem}" if r.problem else ""
        lines.append(f"  {r.env}  {r.name}  {r.state}{why}" + (f" ({', '.join(x for x in parts if x)})"
                                                            if any(parts) else ""))
    if not st.runs:
        lines.append("  none")
    lines.append(f"sweeps under {store.sweeps_root(results_dir)}:")
    for sw in st.sweeps:
        covered = [r for r in sw.runs if sw.present.get(r)]
        missing = sw.missing()
        head = (f"  {sw.env}  {sw.param}: {len(covered)} of {len(sw.runs)} runs x levels {_levels_text(sw.levels)}")
        if not missing:
            lines.append(head + ": complete")
        elif not covered:
            lines.append(f"  {sw.env}  {sw.param}: not run (levels {_levels_text(sw.levels)})")
        else:
            gaps = "; ".join(f"{r} at {'every level' if len(m) == len(sw.levels) else _levels_text(m)}"
                             for r, m in missing.items())
            lines.append(head + f"; missing: {gaps}")
    if not st.sweeps:
        lines.append("  none")
    lines.append("next:")
    commands = next_commands(st, cmd, data_dir, results_dir)
    for command, why in commands:
        lines.append(f"  {command}    # {why}")
    if not commands:
        lines.append("  nothing until the work under way above ends")
    return lines
