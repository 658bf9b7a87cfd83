"""Fitted Q evaluation of a suite policy with d3rlpy's ``FQE``: an offline estimate of its return.

``initial_state_value(policy, dataset, steps, gamma, seed)`` fits d3rlpy's FQE (its own network,
optimizer and defaults) on the dataset to the policy's deterministic actions, then returns
E_{s0 ~ D}[Q(s0, pi(s0))] over the first observation of every episode of the dataset (the
initial-state value of Paine et al., 2020, as d3rlpy's ``InitialStateValueEstimationEvaluator``
defines it). The dataset's rewards are the env's own and a time-out is not an end, so the estimate
is of the discounted return that the sweeps' returns are the undiscounted sum of.

No online episode is spent: only the dataset and the policy are read. A fit is deterministic per
seed; the process's global RNGs are left as they were.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from robustbench_rl.algorithms.d3rlpy_algos import import_d3rlpy

DEFAULT_STEPS = 10_000  # d3rlpy's FQE tutorial fits 10,000 steps
MIN_STEPS, MAX_STEPS = 100, 1_000_000


@dataclass(frozen=True)
class Estimate:
    value: float  # mean Q(s0, pi(s0)) over the dataset's initial states
    seconds: float
    steps: int
    initial_states: int


class _Acting:
    """What d3rlpy's FQE asks of the algorithm it evaluates: its best action (here the policy's
    deterministic one, in [-1, 1]) for a batch of observations, as tensors (``impl``) and arrays."""

    def __init__(self, act) -> None:
        self._act = act
        self.impl = self

    def predict_best_action(self, x):
        import torch

        with torch.no_grad():
            return torch.as_tensor(self.predict(x.detach().cpu().numpy()), dtype=torch.float32, device=x.device)

    def predict(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(self._act(np.asarray(x, dtype=np.float32)), dtype=np.float32)


def initial_states(dataset) -> np.ndarray:
    """The first observation of every episode of a suite ``Dataset`` (rows after a terminal or a time-out)."""
    ends = np.asarray(dataset.terminated | dataset.truncated, dtype=bool)
    starts = np.concatenate([[0], np.flatnonzero(ends[:-1]) + 1])
    return np.asarray(dataset.observations[starts], dtype=np.float32)


def initial_state_value(act, dataset, steps: int = DEFAULT_STEPS, gamma: float = 0.99, seed: int = 0) -> Estimate:
    """d3rlpy's FQE of ``act`` (observations [N, S] -> actions [N, A] in [-1, 1]) fitted for ``steps``
    gradient steps on ``dataset`` (a suite ``Dataset``), and its initial-state value. Each minibatch
    is FQEConfig's batch size of transitions drawn uniformly, as d3rlpy's transition picker draws
    them, by indexing the arrays at once (a third of a step's time with the picker)."""
    import torch

    from robustbench_rl.datasets import unit_actions

    d3rlpy = import_d3rlpy()
    t0 = time.perf_counter()
    actions = np.asarray(unit_actions(dataset), dtype=np.float32)
    rewards = np.asarray(dataset.rewards, dtype=np.float32).reshape(-1, 1)
    terminals = np.asarray(dataset.terminated, dtype=np.float32).reshape(-1, 1)  # a time-out bootstraps
    acting = _Acting(act)
    s0 = initial_states(dataset)
    config = d3rlpy.ope.FQEConfig(gamma=gamma)
    draw = np.random.default_rng(seed)
    ones = np.ones((config.batch_size, 1), np.float32)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        fqe = d3rlpy.ope.FQE(algo=acting, config=config, device=False)
        fqe.create_impl(tuple(dataset.observations.shape[1:]), actions.shape[1])
        for _ in range(steps):
            i = draw.integers(0, len(rewards), config.batch_size)
            fqe.update(d3rlpy.dataset.TransitionMiniBatch(
                observations=dataset.observations[i], actions=actions[i], rewards=rewards[i],
                next_observations=dataset.next_observations[i], next_actions=actions[i], terminals=terminals[i],
                intervals=ones, transitions=[]))
        values = fqe.predict_value(s0, acting.predict(s0))
    value = float(np.mean(values))
    if not np.isfinite(value):
        raise ValueError(f"FQE diverged: its initial-state value is {value}")
    return Estimate(value, time.perf_counter() - t0, steps, len(s0))
