"""CQL and DDPG from d3rlpy (section C.1), behind the project's algorithm interface.

The suite trains them on the same dataset, run directory, sweep and report as its own algorithms.
Training draws its minibatches the d3rlpy way: the project's dataset converted to a d3rlpy
``MDPDataset`` (:func:`robustbench_rl.datasets.to_mdp_dataset`: actions in [-1, 1], terminals and
time-outs kept apart), sampled by d3rlpy's own transition picker (``minibatches``). ``update`` also
takes the project's :class:`~algorithms.common.Batch`, converted to a ``TransitionMiniBatch``.
``state_dict`` holds d3rlpy's own checkpoint bytes. d3rlpy draws its noise from the global torch
RNG and its minibatches from numpy's, so the constructor seeds both (``d3rlpy.seed``) and the
state carries both: a d3rlpy-based run is deterministic per seed when trained alone in a process.
"""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass

import numpy as np

from algorithms.common import Batch
from algorithms.protocol import AlgorithmDefaults


def import_d3rlpy():
    """d3rlpy, imported with its old-gym banner silenced and its info logs off."""
    import logging

    import structlog

    with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
        import d3rlpy
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    return d3rlpy


def _shared_kwargs(cfg) -> dict:
    """The arguments every d3rlpy actor-critic config takes, from the project's config fields."""
    d3rlpy = import_d3rlpy()
    enc = d3rlpy.models.VectorEncoderFactory(hidden_units=[cfg.hidden] * cfg.hidden_layers)
    return dict(actor_learning_rate=cfg.actor_lr, critic_learning_rate=cfg.critic_lr, n_critics=cfg.n_critics,
                gamma=cfg.gamma, tau=cfg.tau, batch_size=cfg.batch_size,
                actor_encoder_factory=enc, critic_encoder_factory=enc)


@dataclass(frozen=True)
class CQLConfig:
    """d3rlpy's CQL (Kumar et al. 2020) with SAC's sizes: conservative weight on logsumexp Q - Q(data)."""

    hidden: int = 256
    hidden_layers: int = 2
    actor_lr: float = 1e-4
    critic_lr: float = 3e-4
    temp_lr: float = 1e-4
    alpha_lr: float = 1e-4
    n_critics: int = 2
    conservative_weight: float = 5.0
    n_action_samples: int = 10
    initial_temperature: float = 1.0
    gamma: float = 0.99
    tau: float = 0.005
    batch_size: int = 256

    def d3rlpy_config(self):
        return import_d3rlpy().algos.CQLConfig(
            temp_learning_rate=self.temp_lr, alpha_learning_rate=self.alpha_lr,
            conservative_weight=self.conservative_weight, n_action_samples=self.n_action_samples,
            initial_temperature=self.initial_temperature, **_shared_kwargs(self),
        )


@dataclass(frozen=True)
class DDPGConfig:
    """d3rlpy's DDPG (Lillicrap et al. 2015) trained offline."""

    hidden: int = 256
    hidden_layers: int = 2
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    n_critics: int = 1
    gamma: float = 0.99
    tau: float = 0.005
    batch_size: int = 256

    def d3rlpy_config(self):
        return import_d3rlpy().algos.DDPGConfig(**_shared_kwargs(self))


class D3RLPyAlgorithm(AlgorithmDefaults):
    """A d3rlpy Q-learning algorithm with the project's update/act/state_dict interface."""

    name = "d3rlpy"
    uses_mdp_dataset = True  # minibatches from d3rlpy's MDPDataset and transition picker

    def __init__(self, obs_dim: int, act_dim: int, config, seed: int = 0) -> None:
        d3rlpy = import_d3rlpy()
        self.config, self.obs_dim, self.act_dim, self.seed = config, obs_dim, act_dim, seed
        d3rlpy.seed(seed)
        self.algo = config.d3rlpy_config().create(device="cpu:0")
        self.algo.create_impl((obs_dim,), act_dim)
        self.step = 0

    def minibatches(self, mdp_dataset):
        """A function drawing one minibatch from a d3rlpy MDPDataset with d3rlpy's transition picker."""
        return lambda: mdp_dataset.sample_transition_batch(self.config.batch_size)

    def update(self, batch) -> dict[str, float]:
        """One gradient step on a d3rlpy ``TransitionMiniBatch`` or the project's ``Batch``."""
        d3rlpy = import_d3rlpy()
        if isinstance(batch, Batch):
            f = lambda x: np.ascontiguousarray(x.numpy(), dtype=np.float32)  # noqa: E731
            n = batch.rewards.shape[0]
            batch = d3rlpy.dataset.TransitionMiniBatch(
                observations=f(batch.observations), actions=f(batch.actions), rewards=f(batch.rewards),
                next_observations=f(batch.next_observations), next_actions=np.zeros_like(f(batch.actions)),
                terminals=f(batch.terminals), intervals=np.ones((n, 1), np.float32), transitions=[],
            )
        metrics = self.algo.update(batch)
        self.step += 1
        return {f"train/{k}": float(v) for k, v in metrics.items()}

    def act(self, observations: np.ndarray, deterministic: bool = True) -> np.ndarray:
        obs = np.asarray(observations, dtype=np.float32)
        return self.algo.predict(obs) if deterministic else self.algo.sample_action(obs)

    def state_dict(self) -> dict:
        buf = io.BytesIO()
        self.algo.impl.save_model(buf)
        import torch

        # d3rlpy samples from the global torch RNG: its state is part of the algorithm's state
        return {"d3rlpy_model": buf.getvalue(), "step": self.step, "d3rlpy_grad_step": self.algo.grad_step,
                "torch_rng": torch.get_rng_state(), "numpy_rng": np.random.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.algo.impl.load_model(io.BytesIO(state["d3rlpy_model"]))
        self.step = int(state["step"])
        self.algo._grad_step = int(state.get("d3rlpy_grad_step", self.step))
        if "torch_rng" in state:
            import torch

            torch.set_rng_state(state["torch_rng"])
        if "numpy_rng" in state:
            np.random.set_state(state["numpy_rng"])


class CQL(D3RLPyAlgorithm):
    name = "cql"


class DDPG(D3RLPyAlgorithm):
    name = "ddpg"
