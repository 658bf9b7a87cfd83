"""What a stage will cost before it starts: its jobs and a time estimate from measured rates.

Every stage that does work records what it measured when it ends: gradient steps/s of a training
job (its ``training_time.json``), behavior-policy updates/s and collected transitions/s of
gen-data, env steps/s of a sweep's evaluation. The rates live in one small JSON file per machine
(``$ROBUSTBENCH_RATES``, default ``~/.cache/robustbench/rates.json``), since they describe the
machine, not a results directory. Before its work a stage prints one line: the preset, the job
count and the estimate. Where this machine has measured nothing yet for a key, the estimate uses
``REFERENCE_RATES`` (measured on a shared 2-core CPU with native bf16, one thread, Pendulum), or
``REFERENCE_RATES_FP32`` (a CPU without it) where the work runs in fp32, and says so.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

# Rates for a machine that has measured none yet: this project's shared 2-core CPU (Xeon with AMX,
# OMP_NUM_THREADS=1, under load from other jobs: an idle machine is faster), Pendulum, 2026-12-16
# (docs/2026-12-16-first-hour.md). Quick preset: its README pipeline. Paper preset: SAC's and DR-SAC's
# 3-seed runs (training_time.json, per seed), the others short runs (docs). Keys as ``train_key`` with
# the env left out; values in the key's unit: gradient steps/s of a one-seed model, behavior updates/s,
# transitions/s collected, evaluation env steps/s per worker (a sweep's, process start included).
REFERENCE_RATES = {
    "train/quick/sac": 85.0, "train/quick/drsac": 16.2,
    "train/paper/sac": 95.7 * 3, "train/paper/drsac": 8.4 * 3,
    "behavior/td3/d3rlpy": 65.5, "collect/project": 22_400.0, "eval": 2_200.0,
    # the authors' FQI (PQL-BCQ): 100 candidate actions and 100 state-VAE draws per next state, about
    # 280 GFLOP a critic step at batch 1000; measured on an AMD EPYC (avx2, no avx512), one thread,
    # beside two other jobs, 2026-12-17: 0.59 s a state-VAE step, 10.6 s a critic step (paper);
    # 3.1 steps/s (quick: batch 256, 10 candidates)
    "train/paper/fqi": 0.105, "train/quick/fqi": 3.1,
    # RFQI, Cartpole shapes, the same machine and load: 2.5-2.9 s a step at batch 1000 with 1000 dual
    # steps (paper), 0.42 s at batch 256 with 100 (quick)
    "train/paper/rfqi": 0.37, "train/quick/rfqi": 2.4,
    # d3rlpy SAC as a behavior policy (Cartpole, the authors' protocol: 50 updates every 50 env steps),
    # the same machine, one thread beside a DR-SAC training and tests, 2026-12-17: 115,750 updates in
    # 6,334 s (18.3 a second; 23 in its last stretch)
    "behavior/sac/d3rlpy": 18.3,
}
# The same for a CPU without native bf16 (no AMX, no avx512-bf16), where SAC's and DR-SAC's "auto"
# precision is fp32, and for a run that asks fp32 (``--option train_precision=float32``, the
# reference backend) anywhere: an AMD EPYC with avx2 only, one thread. Paper DR-SAC: one seed alone,
# its 5k VAE and 10k policy steps in 58 min (2026-12-17); paper SAC: five seeds in one model, per
# seed, 10k Pendulum steps in 658 s and 8k Cartpole steps in 484 s, each beside one or two jobs
# (2026-12-22; 21 min on 2026-12-17 under a heavier load); the behavior policy and collection of `gen-data pendulum`'s
# paper preset (2026-12-21, beside tests for its first minutes); the README's quick pipeline, stage by
# stage, beside two paper-preset DR-SAC trainings (2026-12-21: SAC 6,000 steps in 167 s, DR-SAC 6,300
# in 917 s, its collection 11,400 transitions/s). A key it lacks takes REFERENCE_RATES'.
REFERENCE_RATES_FP32 = {
    "train/quick/sac": 35.9, "train/quick/drsac": 6.9,
    "train/paper/sac": 76.0, "train/paper/drsac": 4.3,
    "behavior/td3/d3rlpy": 29.9, "collect/authors": 3_690.0, "collect/project": 11_400.0,
    # the suite's behavior engine, the authors' protocol (one update an env step after step 10,000), one
    # thread beside another gen-data (2026-12-22): Cartpole SAC 500,000 steps, Pendulum TD3 50,000
    "behavior/sac/suite": 76.0, "behavior/td3/suite": 110.0,
    # d3rlpy's FQE (sweep --select fqe) of the selection study's paper-preset SAC and DR-SAC models on the
    # Pendulum paper dataset, one thread beside one or two other jobs (2026-12-22): 121 fits of 5,000
    # steps in 2,299 s, each fit's preparation included
    "fqe": 263.0,
}
# where no rate of the key was measured at all: a step of a d3rlpy or BCQ-style algorithm, a behavior
# update of another algorithm, the authors' protocol's one-env collection
FALLBACK_RATES = {"train": 30.0, "behavior": 65.5, "collect": 5_000.0}


def rates_path() -> Path:
    path = os.environ.get("ROBUSTBENCH_RATES")
    if path:
        return Path(path)
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache) / "robustbench" / "rates.json"


def load_rates() -> dict[str, dict]:
    try:
        rates = json.loads(rates_path().read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return rates if isinstance(rates, dict) else {}


def oversubscribed(workers: int = 1) -> bool:
    """Whether ``workers`` of this process and the other robustbench processes alive now need more
    than the cores at one thread each: a rate measured so is the load's, not this machine's, and is
    not recorded."""
    from robustbench_rl.executors import default_workers
    from robustbench_rl.runtime import live_processes

    return workers + live_processes() - 1 > default_workers()


def record(key: str, rate: float, **info) -> None:
    """Keep this machine's latest rate for ``key`` (a cache: a failed write is not an error)."""
    from robustbench_rl import store

    if not isinstance(rate, (int, float)) or not (rate > 0 and rate != float("inf")):
        return
    rates = load_rates()
    rates[key] = {"rate": round(float(rate), 4), **info}
    try:
        store.atomic_write_json(rates_path(), rates)
    except OSError:
        pass


def train_key(env: str, algo: str, preset: str) -> str:
    return f"train/{env}/{algo}/{preset}"


def options_key(overrides: dict | None) -> str:
    """The suffix of a training rate's key for a run with config overrides: '[dual_lr=5e-05,...]', or
    '' for none. Options such as a precision, a device or diagnostics change a step's cost."""
    from robustbench_rl import store

    timed = {k: v for k, v in (overrides or {}).items() if not (k == "device" and v == "cpu")}  # the default
    return f"[{store.options_tag(timed).replace('/', '-')}]" if timed else ""


def behavior_key(env: str, behavior: str, protocol: str, engine: str = "suite") -> str:
    """A behavior training's rate: its env, algorithm, protocol and the engine that runs its steps
    (gen-data --behavior-engine; rates measured before engines were told apart are not read)."""
    return f"behavior/{env}/{behavior}/{protocol}/{engine}"


def collect_key(env: str, protocol: str) -> str:
    return f"collect/{env}/{protocol}"


def fqe_key(env: str) -> str:
    """FQE gradient steps/s (sweep --select fqe), with the preparation of each fit."""
    return f"fqe/{env}"


def eval_key(env: str) -> str:
    return f"eval/{env}"


def runs_fp32(options: str = "") -> bool:
    """Whether a training run with ``options`` (:func:`options_key`) computes in fp32 on this CPU: one
    without native bf16 does in "auto", and so does a run that asks fp32 or the reference backend."""
    from robustbench_rl.algorithms.common import bf16_is_fast

    if "bfloat16" in options:
        return False
    return not bf16_is_fast() or "precision=float32" in options or "backend=reference" in options


def _reference(key: str) -> float:
    """The reference rate of ``key`` (a train key may end in its options, see :func:`options_key`):
    REFERENCE_RATES_FP32's where the work runs in fp32 as on its CPU, else REFERENCE_RATES'."""
    parts = key.split("/")
    if parts[0] == "train":  # train/<env>/<algo>/<preset>[/s<seeds>[options]]
        short = f"train/{parts[3]}/{parts[2]}"
        options = parts[4][parts[4].find("["):] if len(parts) > 4 and "[" in parts[4] else ""
    elif parts[0] == "behavior":  # behavior/<env>/<behavior>/<protocol>/<engine>
        short, options = f"behavior/{parts[2]}/{parts[4]}", ""
        # d3rlpy's networks train in fp32 on every CPU: the rates measured on the slowest kind
        return REFERENCE_RATES_FP32.get(short, REFERENCE_RATES.get(short, FALLBACK_RATES["behavior"]))
    elif parts[0] == "collect":  # collect/<env>/<protocol>
        short, options = f"collect/{parts[2]}", ""
    elif parts[0] == "fqe":  # d3rlpy's networks, fp32 on every CPU
        return REFERENCE_RATES_FP32["fqe"]
    else:
        return REFERENCE_RATES["eval"]
    if short in REFERENCE_RATES_FP32 and runs_fp32(options):
        return REFERENCE_RATES_FP32[short]
    return REFERENCE_RATES.get(short, FALLBACK_RATES[parts[0]])


@dataclass
class Estimate:
    """Seconds of a plan, and whether every rate in it was measured on this machine."""

    seconds: float = 0.0
    measured: bool = True
    caveat: str = ""  # what the rates do not cover (e.g. a run on a GPU, timed at CPU rates)

    def add(self, key: str, amount: float, scale: float = 1.0, rates: dict | None = None) -> "Estimate":
        """``amount`` units at ``key``'s rate (this machine's, else the reference), times ``scale``."""
        if amount == 0:  # nothing to time: an unmeasured rate does not matter
            return self
        rates = load_rates() if rates is None else rates
        entry = rates.get(key)
        if isinstance(entry, dict) and entry.get("rate", 0) > 0:
            rate = float(entry["rate"])
        else:
            rate, self.measured = _reference(key), False
        self.seconds += scale * amount / rate
        return self

    def __iadd__(self, other: "Estimate") -> "Estimate":
        self.seconds += other.seconds
        self.measured = self.measured and other.measured
        self.caveat = self.caveat or other.caveat
        return self

    def text(self) -> str:
        where = "this machine's measured rates" if self.measured else (
            "reference rates of a 2-core CPU where this machine has measured none yet")
        return f"estimate {fmt_duration(self.seconds)} ({where}{'; ' + self.caveat if self.caveat else ''})"


def fmt_duration(seconds: float) -> str:
    if seconds < 90:
        return f"{max(1, round(seconds))} s"
    if seconds < 90 * 60:
        return f"{round(seconds / 60)} min"
    return f"{seconds / 3600:.1f} h"


def behavior_updates(protocol: str, steps: int) -> int:
    """Gradient updates of the behavior policy in ``steps`` env steps (its fit_online schedule)."""
    from robustbench_rl.datasets import fit_online_settings

    s = fit_online_settings(protocol, steps)
    after = max(0, steps - s["update_start_step"])
    return max(1, after // s["update_interval"] * s["n_updates"])


def plan_line(stage: str, preset: str, jobs: int, what: str, estimate: Estimate, quick: str = "--preset quick") -> str:
    """The one line a stage prints before its work; with the paper preset, how to ask for the quick one."""
    line = f"plan: {stage}, preset {preset}: {jobs} job{'s' if jobs != 1 else ''}"
    line += f" ({what}); {estimate.text()}" if what else f"; {estimate.text()}"
    if preset == "paper":
        line += f"; add {quick} for a minutes-long run"
    return line


# -- the estimate of each stage, as its command prints it ------------------------------------------
def _episode_steps(env: str) -> int:
    from robustbench_rl import envs

    return envs.get_spec(env).max_episode_steps


def gen_data_estimate(env: str, behavior: str, steps: int, samples: int, protocol: str,
                      done: tuple[int, int] = (0, 0), engine: str = "suite") -> Estimate:
    """A dataset's time: its behavior policy's updates and its collection, less the behavior steps and
    transitions ``done`` by an earlier run that this one resumes."""
    trained, collected = done
    est = Estimate()
    updates = behavior_updates(protocol, steps) - (behavior_updates(protocol, trained) if trained else 0)
    est.add(behavior_key(env, behavior, protocol, engine), max(updates, 0))
    return est.add(collect_key(env, protocol), max(samples - collected, 0))


def curve_points(total_steps: int, every: int | None, start: int = 0) -> int:
    """The learning-curve points a training job evaluates after step ``start`` (a resume checkpoint's):
    one every ``every`` gradient steps and one at its last step; 0 with no curve or nothing left."""
    if not every or start >= total_steps:
        return 0
    return -(-total_steps // every) - start // every


def train_estimate(env: str, algo: str, preset: str, gradient_steps: int, seeds: int, eval_episodes: int,
                   curve_points: int = 0, options: str = "") -> Estimate:
    """A training job's time: its gradient steps at this machine's rate for (env, algo, preset, seeds
    in the model), and its evaluations on the nominal env. With ``options`` (:func:`options_key`), the
    rate of a run with the same options where one was measured; else the rate without options, and
    the estimate says that its options were not timed."""
    rates = load_rates()
    key = train_key(env, algo, preset)
    est = Estimate()
    exact = f"{key}/s{seeds}"
    timed = bool(options) and exact + options in rates
    if timed:
        est.add(exact + options, gradient_steps, rates=rates)
    elif exact in rates:
        est.add(exact, gradient_steps, rates=rates)
    else:
        # another seed count, without options (a key with options ends in '[...]')
        other = sorted(k for k in rates if k.startswith(key + "/s") and k[len(key) + 2:].isdigit())
        if other:  # time in proportion to the seeds
            est.add(other[0], gradient_steps, seeds / int(other[0].rsplit("/s", 1)[1]), rates=rates)
        else:  # the reference rate, of the run's precision (its options)
            est.add(exact + options, gradient_steps, seeds, rates=rates)
    if options and not timed:
        est.caveat = "timed without its options"
    est.add(eval_key(env), eval_episodes * _episode_steps(env) * seeds * (1 + curve_points), rates=rates)
    return est


def sweep_estimate(env: str, jobs: int, episodes: int, workers: int, fqe_steps: int = 0) -> Estimate:
    """A sweep's time: its jobs' episodes, shared among the workers, and its FQE fits' steps (one process)."""
    return (Estimate().add(eval_key(env), jobs * episodes * _episode_steps(env), 1.0 / max(1, workers))
            .add(fqe_key(env), fqe_steps))
