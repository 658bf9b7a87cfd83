"""``robustbench bench``: gradient steps/s and evaluation env steps/s, measured side by side in one run.

Every entry is timed in each repeat, one after another (round robin), so that the machine's load
at a given moment weighs on all of them alike; the figure reported is the median over repeats,
after warm-up steps that are not timed (the first of them compiles a compiled step: its seconds
are reported apart, as ``first_call_s``). Gradient steps use the env's shapes with the paper preset's
network sizes, batch 256, on synthetic data (the cost of a step does not depend on the data).

Entries (``name``):

- ``sac``, ``sac-5seeds`` (one step that advances 5 seeds) and ``drsac`` (m = 200), all of this
  project as the paper preset trains them: the step compiled (backend ``fast-compiled``), its hidden-layer
  matmuls, and DR-SAC's sample path, in bf16 where the CPU has native bf16; ``sac-eager`` and
  ``sac-5seeds-eager``: the same step not compiled; ``sac-fp32``, ``sac-5seeds-fp32`` and
  ``drsac-fp32``: compiled, everything in fp32;
- ``d3rlpy-sac``: d3rlpy's SACConfig with the same sizes, on the same batches;
- ``rfqi``: updates/s of RFQI at batch 1000 with 1000 dual steps, the setting of the public code's
  0.17 updates/s on these machines (docs/performance.md);
- ``eval-env-steps``: env steps/s of a sweep's evaluation (one vector of envs, one batched policy call
  per step, policy inference included); ``raw-env-steps``: the same envs stepped with random actions.
"""

from __future__ import annotations

import itertools
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from robustbench_rl import envs
from robustbench_rl.algorithms.common import Batch
from robustbench_rl.presets import get_preset

# the speed targets, as ratios to a reference measured in the same run: (entry, reference, at least)
TARGETS = (("sac", "d3rlpy-sac", 2.5), ("drsac", "d3rlpy-sac", 0.2), ("sac-5seeds", "sac", 0.4),
           ("eval-env-steps", "raw-env-steps", 0.5))


@dataclass(frozen=True)
class BenchSize:
    hidden: int = 256
    batch_size: int = 256
    n_next_samples: int = 200
    steps: int = 30  # gradient steps per repeat (DR-SAC: a fifth of it)
    warmup: int = 5
    repeats: int = 5
    episodes: int | None = None  # episodes of the evaluation vector env (default: the paper preset's)
    rfqi_batch: int = 1000  # RFQI as the public code runs it (docs/performance.md: 0.17 updates/s)
    rfqi_dual_steps: int = 1000


TINY = BenchSize(hidden=16, batch_size=16, n_next_samples=4, steps=2, warmup=1, repeats=1, episodes=2,
                 rfqi_batch=16, rfqi_dual_steps=3)


def _synthetic_batches(obs_dim: int, act_dim: int, batch_size: int, n: int = 4) -> list[Batch]:
    g = torch.Generator().manual_seed(0)
    return [
        Batch(torch.randn(batch_size, obs_dim, generator=g), torch.rand(batch_size, act_dim, generator=g) * 2 - 1,
              torch.randn(batch_size, 1, generator=g), torch.randn(batch_size, obs_dim, generator=g),
              torch.zeros(batch_size, 1))
        for _ in range(n)
    ]


def _gradient_entries(env_key: str, size: BenchSize) -> dict[str, tuple[Callable[[int], None], int]]:
    """name -> (run k steps, steps per repeat)."""
    from robustbench_rl.algorithms.d3rlpy_algos import import_d3rlpy
    from robustbench_rl.algorithms.dr_sac import DRSAC, DRSACConfig
    from robustbench_rl.algorithms.rfqi import RFQI, RFQIConfig
    from robustbench_rl.algorithms.sac import SAC, SACConfig

    p = get_preset("paper", env_key)
    spec = envs.get_spec(env_key)
    obs_dim, act_dim = spec.obs_dim, spec.act_dim
    sizes = dict(hidden=size.hidden, hidden_layers=p.hidden_layers, n_critics=p.n_critics, lr=p.lr,
                 batch_size=size.batch_size, backend=p.backend)
    batches = _synthetic_batches(obs_dim, act_dim, size.batch_size)
    five = [Batch(*(x.unsqueeze(0).expand(5, *x.shape).contiguous() for x in b)) for b in batches]

    def stepper(update, data):
        state = {"i": 0}

        def run(k: int) -> None:
            for _ in range(k):
                update(data[state["i"] % len(data)])
                state["i"] += 1

        return run

    dr = dict(sizes, latent_dim=p.latent_dim, vae_hidden=size.hidden, n_next_samples=size.n_next_samples,
              delta=p.delta, dual_lr=p.dual_lr, vae_lr=p.vae_lr)
    fp32, eager = dict(train_precision="float32"), dict(backend="fast")
    sac = SAC(obs_dim, act_dim, SACConfig(**sizes), seed=0)
    sac_eager = SAC(obs_dim, act_dim, SACConfig(**{**sizes, **eager}), seed=0)
    sac_fp32 = SAC(obs_dim, act_dim, SACConfig(**sizes, **fp32), seed=0)
    drsac = DRSAC(obs_dim, act_dim, DRSACConfig(**dr), seed=0)
    drsac_fp32 = DRSAC(obs_dim, act_dim, DRSACConfig(**dr, **fp32, sample_precision="float32"), seed=0)
    sac5 = SAC(obs_dim, act_dim, SACConfig(**sizes), seed=range(5))
    sac5_eager = SAC(obs_dim, act_dim, SACConfig(**{**sizes, **eager}), seed=range(5))
    sac5_fp32 = SAC(obs_dim, act_dim, SACConfig(**sizes, **fp32), seed=range(5))

    d3rlpy = import_d3rlpy()
    d3rlpy.seed(0)
    enc = d3rlpy.models.VectorEncoderFactory(hidden_units=[size.hidden] * p.hidden_layers)
    d3_sac = d3rlpy.algos.SACConfig(
        batch_size=size.batch_size, actor_learning_rate=p.lr, critic_learning_rate=p.lr, temp_learning_rate=p.lr,
        n_critics=p.n_critics, actor_encoder_factory=enc, critic_encoder_factory=enc,
    ).create(device="cpu:0")
    d3_sac.create_impl((obs_dim,), act_dim)
    f = lambda x: np.ascontiguousarray(x.numpy(), dtype=np.float32)  # noqa: E731
    minis = [
        d3rlpy.dataset.TransitionMiniBatch(
            observations=f(b.observations), actions=f(b.actions), rewards=f(b.rewards),
            next_observations=f(b.next_observations), next_actions=f(b.actions), terminals=f(b.terminals),
            intervals=np.ones((size.batch_size, 1), np.float32), transitions=[])
        for b in batches
    ]
    rfqi = RFQI(obs_dim, act_dim, RFQIConfig(batch_size=size.rfqi_batch, dual_steps=size.rfqi_dual_steps,
                                             rho=p.delta), seed=0)
    rfqi_batches = _synthetic_batches(obs_dim, act_dim, size.rfqi_batch, n=2)
    dr_steps = max(1, size.steps // 5)
    return {
        "sac": (stepper(sac.update, batches), size.steps),
        "sac-eager": (stepper(sac_eager.update, batches), size.steps),
        "sac-fp32": (stepper(sac_fp32.update, batches), size.steps),
        "sac-5seeds": (stepper(sac5.update, five), size.steps),
        "sac-5seeds-eager": (stepper(sac5_eager.update, five), size.steps),
        "sac-5seeds-fp32": (stepper(sac5_fp32.update, five), size.steps),
        "drsac": (stepper(drsac.update, batches), dr_steps),
        "drsac-fp32": (stepper(drsac_fp32.update, batches), dr_steps),
        "d3rlpy-sac": (stepper(d3_sac.update, minis), size.steps),
        "rfqi": (stepper(rfqi.update, rfqi_batches), 1),
    }


def _synthetic_mdp_dataset(obs_dim: int, act_dim: int, n: int = 2_000):
    """A d3rlpy MDPDataset of ``n`` random transitions in episodes of 200, for algorithms that draw
    their minibatches with d3rlpy's transition picker."""
    from robustbench_rl.algorithms.d3rlpy_algos import import_d3rlpy

    rng = np.random.default_rng(0)
    timeouts = np.zeros(n, np.float32)
    timeouts[199::200] = 1.0
    return import_d3rlpy().dataset.MDPDataset(
        observations=rng.standard_normal((n, obs_dim)).astype(np.float32),
        actions=rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
        rewards=rng.standard_normal(n).astype(np.float32), terminals=np.zeros(n, np.float32), timeouts=timeouts)


def algorithm_entries(env_key: str, names: list[str], seconds: float = 2.0
                      ) -> tuple[dict[str, tuple[Callable[[int], None], int]], dict[str, float]]:
    """Registered algorithms by name (plugins included), each as the paper preset configures it for
    ``env_key``: its ``update`` on synthetic batches of its batch size, or, where it draws its own
    minibatches (``uses_mdp_dataset``), on those of a synthetic d3rlpy dataset. Steps per repeat: as
    many as its first update says take about ``seconds``. Timed from the algorithm's first update, so
    an algorithm's pre-training steps, where it has them, are what is timed. Also each one's first
    update in seconds (which compiles a compiled step)."""
    from robustbench_rl.algorithms import ALGORITHMS
    from robustbench_rl.training import build_config

    p = get_preset("paper", env_key)
    spec = envs.get_spec(env_key)
    entries, first_calls = {}, {}
    for name in names:
        algo_spec = ALGORITHMS[name]
        algo = algo_spec.cls(spec.obs_dim, spec.act_dim, build_config(algo_spec, p, p.delta if algo_spec.robust else None),
                             seed=0)
        if algo.uses_mdp_dataset:
            draw = algo.minibatches(_synthetic_mdp_dataset(spec.obs_dim, spec.act_dim))
        else:
            draw = itertools.cycle(_synthetic_batches(spec.obs_dim, spec.act_dim, algo.batch_size)).__next__
        t0 = time.perf_counter()
        algo.update(draw())
        first = time.perf_counter() - t0

        def run(k: int, algo=algo, draw=draw) -> None:
            for _ in range(k):
                algo.update(draw())

        entries[name] = (run, max(1, int(seconds / max(first, 1e-4))))
        first_calls[name] = first
    return entries, first_calls


def _env_entries(env_key: str, size: BenchSize) -> dict[str, Callable[[], tuple[int, float]]]:
    """name -> run once, returning (env steps, seconds)."""
    from robustbench_rl.algorithms.sac import SAC, SACConfig
    from robustbench_rl.evaluation import evaluate
    from robustbench_rl.policy import to_env_action

    p = get_preset("paper", env_key)
    episodes = size.episodes or p.episodes
    probe = envs.make(env_key)
    space = probe.action_space
    obs_dim, act_dim = probe.observation_space.shape[0], space.shape[0]
    probe.close()
    policy = SAC(obs_dim, act_dim, SACConfig(hidden=size.hidden, hidden_layers=p.hidden_layers), seed=0)
    low, high = space.low.astype(np.float32), space.high.astype(np.float32)
    counter = {"steps": 0}

    def act(obs: np.ndarray) -> np.ndarray:
        counter["steps"] += obs.shape[0]
        return to_env_action(policy.act(obs), low, high)

    def eval_run() -> tuple[int, float]:
        counter["steps"] = 0
        t0 = time.perf_counter()
        evaluate(act, env_key, None, episodes)
        return counter["steps"], time.perf_counter() - t0

    def raw_run() -> tuple[int, float]:
        vec = [envs.make(env_key, None, seed=i) for i in range(episodes)]
        rng = np.random.default_rng(0)
        t0 = time.perf_counter()
        n = 0
        for i, e in enumerate(vec):
            e.reset(seed=i)
        active = list(range(episodes))
        while active:
            actions = rng.uniform(low, high, (len(active), act_dim)).astype(np.float32)
            still = []
            for j, i in enumerate(active):
                _, _, term, trunc, _ = vec[i].step(actions[j])
                n += 1
                if not (term or trunc):
                    still.append(i)
            active = still
        seconds = time.perf_counter() - t0
        for e in vec:
            e.close()
        return n, seconds

    return {"eval-env-steps": eval_run, "raw-env-steps": raw_run}


def run_bench(env_key: str, size: BenchSize = BenchSize(), log: Callable[[str], None] | None = None,
              algos: list[str] | None = None) -> dict:
    """Time every entry ``size.repeats`` times, round robin; the medians and each repeat's figure.
    With ``algos``, the entries are those registered algorithms (:func:`algorithm_entries`) instead."""
    grads, first_call = algorithm_entries(env_key, algos) if algos else (_gradient_entries(env_key, size), {})
    env_runs = _env_entries(env_key, size)
    for name, (run, k) in grads.items():  # warm-up, untimed (its first step compiles a compiled step)
        t0 = time.perf_counter()
        run(1)
        first_call.setdefault(name, time.perf_counter() - t0)
        run(max(0, min(k, size.warmup) - 1))
    for run in env_runs.values():
        run()
    figures: dict[str, list[float]] = {name: [] for name in (*grads, *env_runs)}
    for r in range(size.repeats):
        for name, (run, k) in grads.items():
            t0 = time.perf_counter()
            run(k)
            figures[name].append(k / (time.perf_counter() - t0))
        for name, run in env_runs.items():
            n, seconds = run()
            figures[name].append(n / seconds)
        if log:
            log(f"repeat {r + 1}/{size.repeats}: " + ", ".join(f"{n} {v[-1]:.1f}" for n, v in figures.items()))
    results = [{"name": name, "steps_per_s": statistics.median(v), "repeats": v} for name, v in figures.items()]
    for e in results:
        if e["name"] in first_call:
            e["first_call_s"] = first_call[e["name"]]
    by_name = {e["name"]: e["steps_per_s"] for e in results}
    targets = [{"name": n, "reference": ref, "ratio": by_name[n] / by_name[ref], "target": t,
                "met": by_name[n] / by_name[ref] >= t} for n, ref, t in TARGETS if n in by_name and ref in by_name]
    return {"env": env_key, "torch_threads": torch.get_num_threads(), "torch": torch.__version__,
            "batch_size": size.batch_size, "n_next_samples": size.n_next_samples, "repeats": size.repeats,
            "results": results, "targets": targets}


def format_table(report: dict) -> str:
    lines = [f"bench {report['env']}: median of {report['repeats']} repeats, torch {report['torch']}, "
             f"{report['torch_threads']} threads, batch {report['batch_size']}, m = {report['n_next_samples']}",
             "", "| name | steps/s | first step (s) |", "|---|---|---|"]
    lines += [f"| {e['name']} | {e['steps_per_s']:.1f} | "
              + (f"{e['first_call_s']:.1f}" if "first_call_s" in e else "") + " |" for e in report["results"]]
    if not report["targets"]:
        return "\n".join(lines)
    lines += ["", "| ratio | measured | target |", "|---|---|---|"]
    lines += [f"| {t['name']} / {t['reference']} | {t['ratio']:.2f} | >= {t['target']} "
              f"({'met' if t['met'] else 'not met'}) |" for t in report["targets"]]
    return "\n".join(lines)
