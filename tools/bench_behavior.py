"""Behavior training's env steps per second, the suite's engine beside d3rlpy's, in one process.

    OMP_NUM_THREADS=1 python tools/bench_behavior.py [--steps 3000] [--repeats 3] [--threads 1]

Each case (the quick preset's TD3 on Pendulum with the project protocol, TD3 on Pendulum with the
authors' protocol, the paper's SAC on Cartpole with the authors' protocol) runs ``train_behavior_policy``
for about ``--steps`` after its warm-up (the steps before the first update: 10,000 for the authors'
protocol, min(1,000, steps / 5) for the project's), and times the steps after the warm-up, where every step updates (on average, for the authors' 50 every 50). The engines
alternate, ``--repeats`` times each; the medians are printed with their ratio, and whether the two
engines' weights came out the same bit for bit.
"""

from __future__ import annotations

import argparse
import statistics
import time

CASES = (("td3", "project", "pendulum"), ("td3", "authors", "pendulum"), ("sac", "authors", "cartpole"))


def timed_run(env: str, behavior: str, protocol: str, steps: int, engine: str) -> tuple[float, bytes]:
    """Env steps per second after the warm-up, and the trained model's bytes."""
    from robustbench_rl import datasets
    from robustbench_rl.progress import Progress

    total = steps + (10_000 if protocol == "authors" else 1_000)
    warmup = datasets.fit_online_settings(protocol, total)["update_start_step"]
    marks: dict[int, float] = {}
    update = Progress.update

    def mark(self, n, *args, **kwargs):
        if n in (warmup, total):
            marks[n] = time.perf_counter()
        return update(self, n, *args, **kwargs)

    Progress.update = mark
    try:
        algo = datasets.train_behavior_policy(env, behavior, total, 0, progress=False, protocol=protocol,
                                              engine=engine)
    finally:
        Progress.update = update
    return (total - warmup) / (marks[total] - marks[warmup]), datasets._model_bytes(algo)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3_000, help="timed env steps after the warm-up")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--cases", default=",".join(f"{b}:{p}:{e}" for b, p, e in CASES),
                        help="behavior:protocol:env,...")
    args = parser.parse_args()

    import torch

    from robustbench_rl.runtime import tune_process

    tune_process()  # as every robustbench command does
    torch.set_num_threads(args.threads)
    print(f"torch threads {torch.get_num_threads()}, {args.steps} timed steps, median of {args.repeats}")
    for case in args.cases.split(","):
        behavior, protocol, env = case.split(":")
        rates: dict[str, list[float]] = {"d3rlpy": [], "suite": []}
        models: dict[str, set[bytes]] = {"d3rlpy": set(), "suite": set()}
        for _ in range(args.repeats):
            for engine in rates:
                rate, model = timed_run(env, behavior, protocol, args.steps, engine)
                rates[engine].append(rate)
                models[engine].add(model)
        theirs, ours = (statistics.median(rates[k]) for k in ("d3rlpy", "suite"))
        same = "identical" if models["d3rlpy"] == models["suite"] and len(models["suite"]) == 1 else "DIFFERENT"
        print(f"{behavior} {protocol:8s} {env:9s} d3rlpy {theirs:7.1f} steps/s  suite {ours:7.1f} steps/s  "
              f"ratio {ours / theirs:.2f}x  weights {same}", flush=True)


if __name__ == "__main__":
    main()
