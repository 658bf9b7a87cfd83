"""``robustbench bench --contention``: the throughput each of two trainings keeps when they share
the machine, against one alone, under each thread policy.

Each measurement starts worker processes that build SAC as the paper preset trains it (the env's
shapes, synthetic batches: a step's cost does not depend on the data), take warm-up steps (the
first compiles the compiled step), wait for each other, then count gradient steps over the same
``seconds``-long window. A policy's ratio is the median per-process rate of two at once over the
rate of one alone, measured one after the other in the same run (ideal: 0.5 on a machine whose
cores the two share).

Policies (environment of the workers):

- ``torch-default``: torch's thread count (every core), i.e. a process with none of the suite's
  settings (``ROBUSTBENCH_THREADS=default``);
- ``suite``: what every ``robustbench`` process does (robustbench_rl.runtime): its share of the cores
  among the live robustbench processes, looked at again every second, as a training does.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

POLICIES = {  # the workers' environment: a value None removes the variable
    "torch-default": {"ROBUSTBENCH_THREADS": "default"},
    "suite": {"ROBUSTBENCH_THREADS": None},
}
TARGET = 0.4  # each of two at once keeps at least this share of one alone


def _worker_env(policy: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OMP_WAIT_POLICY")}
    for k, v in POLICIES[policy].items():
        if v is None:
            env.pop(k, None)
        else:
            env[k] = v
    return env


def _measure(policy: str, n: int, env_key: str, seconds: float, warmup: int, tiny: bool) -> list[dict]:
    """Start ``n`` workers, let them warm up, release them together; their reports."""
    with tempfile.TemporaryDirectory(prefix="robustbench-contention-") as tmp:
        go = Path(tmp) / "go"
        procs = []
        for i in range(n):
            cmd = [sys.executable, "-m", "robustbench_rl.contention", env_key, str(seconds), str(warmup),
                   str(go), str(Path(tmp) / f"ready{i}"), str(Path(tmp) / f"out{i}.json"), "1" if tiny else "0"]
            procs.append(subprocess.Popen(cmd, env=_worker_env(policy)))
        deadline = time.time() + 600
        while not all((Path(tmp) / f"ready{i}").exists() for i in range(n)):
            if time.time() > deadline or any(p.poll() not in (None, 0) for p in procs):
                for p in procs:
                    p.kill()
                raise RuntimeError(f"a contention worker ({policy}) failed before it was ready")
            time.sleep(0.05)
        go.touch()
        for p in procs:
            if p.wait() != 0:
                raise RuntimeError(f"a contention worker ({policy}) failed")
        return [json.loads((Path(tmp) / f"out{i}.json").read_text()) for i in range(n)]


def run_contention(env_key: str = "pendulum", seconds: float = 10.0, warmup: int = 20, repeats: int = 3,
                   tiny: bool = False, log=None) -> dict:
    """Per policy and repeat: one worker alone, then two at once; the medians and their ratio."""
    rows = {p: {"solo": [], "pair": [], "threads_solo": None, "threads_pair": None} for p in POLICIES}
    for r in range(repeats):
        for policy in POLICIES:  # round robin: the machine's load weighs on every policy alike
            solo = _measure(policy, 1, env_key, seconds, warmup, tiny)
            pair = _measure(policy, 2, env_key, seconds, warmup, tiny)
            rows[policy]["solo"].append(solo[0]["steps_per_s"])
            rows[policy]["pair"] += [w["steps_per_s"] for w in pair]
            rows[policy]["threads_solo"] = solo[0]["threads"]
            rows[policy]["threads_pair"] = [w["threads"] for w in pair]
            if log:
                log(f"repeat {r + 1}/{repeats} {policy}: alone {solo[0]['steps_per_s']:.1f} steps/s, two at once "
                    + ", ".join(f"{w['steps_per_s']:.1f}" for w in pair))
    results = []
    for policy, v in rows.items():
        solo, pair = statistics.median(v["solo"]), statistics.median(v["pair"])
        results.append({"policy": policy, "alone_steps_per_s": solo, "each_of_two_steps_per_s": pair,
                        "ratio": pair / solo, "target": TARGET, "met": pair / solo >= TARGET,
                        "threads_alone": v["threads_solo"], "threads_each_of_two": v["threads_pair"],
                        "alone": v["solo"], "each_of_two": v["pair"]})
    return {"env": env_key, "cpus": os.cpu_count(), "seconds": seconds, "repeats": repeats, "results": results}


def format_contention(report: dict) -> str:
    lines = [f"contention {report['env']}: SAC (paper preset) gradient steps/s per process, {report['cpus']} CPUs, "
             f"median of {report['repeats']} repeats of {report['seconds']:g} s", "",
             "| policy | threads (alone; two at once) | alone | each of two | ratio | target |", "|---|---|---|---|---|---|"]
    for e in report["results"]:
        lines.append(f"| {e['policy']} | {e['threads_alone']}; {', '.join(map(str, e['threads_each_of_two']))} | "
                     f"{e['alone_steps_per_s']:.1f} | {e['each_of_two_steps_per_s']:.1f} | {e['ratio']:.2f} | "
                     f">= {e['target']} ({'met' if e['met'] else 'not met'}) |")
    return "\n".join(lines)


def _worker(env_key: str, seconds: float, warmup: int, go: Path, ready: Path, out: Path, tiny: bool) -> None:
    from robustbench_rl.runtime import share_cores, tune_process

    tune_process()
    share_cores()
    import torch

    from robustbench_rl import envs
    from robustbench_rl.algorithms.sac import SAC, SACConfig
    from robustbench_rl.bench import _synthetic_batches
    from robustbench_rl.presets import get_preset

    p = get_preset("paper", env_key)
    spec = envs.get_spec(env_key)
    hidden, batch = (16, 16) if tiny else (256, p.batch_size)
    sac = SAC(spec.obs_dim, spec.act_dim, SACConfig(hidden=hidden, hidden_layers=p.hidden_layers,
                                                    n_critics=p.n_critics, lr=p.lr, batch_size=batch,
                                                    backend="fast" if tiny else p.backend), seed=0)
    batches = _synthetic_batches(spec.obs_dim, spec.act_dim, batch)
    for i in range(warmup):
        sac.update(batches[i % len(batches)])
    ready.touch()
    while not go.exists():
        time.sleep(0.005)
    n, t0, threads = 0, time.perf_counter(), set()
    while time.perf_counter() - t0 < seconds:
        sac.update(batches[n % len(batches)])
        n += 1
        share_cores(min_interval=1.0)  # as a training does at every step
        threads.add(torch.get_num_threads())
    rate = n / (time.perf_counter() - t0)
    threads.add(torch.get_num_threads())
    out.write_text(json.dumps({"steps_per_s": rate, "threads": "/".join(map(str, sorted(threads)))}))


if __name__ == "__main__":
    a = sys.argv[1:]
    _worker(a[0], float(a[1]), int(a[2]), Path(a[3]), Path(a[4]), Path(a[5]), a[6] == "1")
