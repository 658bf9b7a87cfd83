"""The one contract between the suite and an algorithm: everything training, evaluation and the run
store call on an algorithm object, documented here and nowhere else.

An algorithm is a class built as ``cls(obs_dim, act_dim, config, seed)``. Its ``config`` is a
frozen dataclass (the run's ``config.json`` records it with ``dataclasses.asdict``; ``--option
key=value`` is typed by its field annotations; a robust algorithm's radius is its field ``delta``,
or ``rho``). The training loop, for ``steps`` plus ``pretrain_steps(config)`` gradient steps::

    algo = cls(obs_dim, act_dim, config, seed)        # seed: an int, or a list (seed_vectorized)
    algo.offer_support(build_support)                  # once, for algorithms whose diagnostics use it
    draw = algo.minibatches(mdp_dataset) if algo.uses_mdp_dataset else suite_sampler(algo.batch_size)
    for step in ...:
        metrics = algo.update(draw())                  # the only place optimizers step
    checkpoint = algo.state_dict()                     # torch.save-able; resume and checkpoint.pt
    models = [algo.member(i) for i in range(n_seeds)]  # a vectorized model's seeds, one run each

and a trained run, evaluated, is ``cls(obs_dim, act_dim, config, seed)`` then
``load_state_dict(torch.load(checkpoint.pt))`` then ``act(observations)``.

:class:`AlgorithmDefaults` gives the optional capabilities their defaults: a class that inherits it
writes the constructor, ``update``, ``act``, ``state_dict``, ``load_state_dict`` and sets ``step``
(``policy_state_dict`` is then the whole state).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np

Metrics = dict[str, float]


@runtime_checkable
class Algorithm(Protocol):
    """What the suite calls on an algorithm object (see the module docstring for the order)."""

    step: int
    """Gradient steps taken so far (``update`` advances it; ``state_dict`` carries it)."""

    device: Any
    """Where the model's tensors live (a torch device or its name): training puts the dataset's
    tensors there before the first minibatch. AlgorithmDefaults: the CPU."""

    uses_mdp_dataset: ClassVar[bool]
    """False: each ``update`` gets a :class:`~algorithms.common.Batch` from the suite's seeded uniform
    sampler (``batch_size`` rows, with replacement). True: training builds the dataset as a d3rlpy
    ``MDPDataset`` and draws each minibatch with the function ``minibatches`` returns."""

    def __init__(self, obs_dim: int, act_dim: int, config: Any, seed: int | Sequence[int] = 0) -> None:
        """A fresh model, initialised from ``seed`` alone (no global RNG state may change its numbers).
        ``seed`` is a list of distinct seeds only where the registry entry says ``seed_vectorized``:
        one model holding every seed, each as if trained alone."""

    def update(self, batch: Any) -> Metrics | list[Metrics]:
        """One gradient step on a minibatch: ``[B, .]`` tensors, or ``[S, B, .]`` (one minibatch per
        seed) for a vectorized model, which returns one metrics dict per seed. Keys are namespaced
        (``train/q_loss``, ``diag/...``), values floats; a non-finite ``train/*`` value stops the
        training as diverged."""

    def act(self, observations: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """Actions in [-1, 1] (the suite rescales them to the env's box) for observations ``[N, obs_dim]``:
        ``[N, act_dim]``, or ``[S, N, act_dim]`` for a vectorized model. Evaluation acts
        deterministically (a stochastic policy's mean action)."""

    def state_dict(self) -> dict:
        """The whole state, ``torch.save``-able: parameters, optimizer states, random generators and
        ``step``, so that ``load_state_dict`` continues training bit for bit. Floating-point tensors
        in it are checked for NaN and infinity."""

    def load_state_dict(self, state: dict) -> None:
        """Restore a ``state_dict`` into a model built with the same ``(obs_dim, act_dim, config)``."""

    def policy_state_dict(self) -> dict:
        """What ``act`` needs of the state, ``torch.save``-able: a run's ``policy.pt``, the small file kept
        where the whole state is not (a repository of results). Without optimizer states and target
        networks, it cannot continue training."""

    def load_policy_state_dict(self, state: dict) -> None:
        """Restore a ``policy_state_dict`` into a fresh model built with the same ``(obs_dim, act_dim,
        config, seed)``: ``act`` then gives the actions of the model it was taken from."""

    @property
    def batch_size(self) -> int:
        """Rows per minibatch the suite's sampler draws."""

    @classmethod
    def pretrain_steps(cls, config: Any) -> int:
        """Gradient steps before the ``steps`` of a run, which come on top of them (DR-SAC's VAE
        pre-training): training calls ``update`` ``steps + pretrain_steps(config)`` times."""

    def minibatches(self, mdp_dataset: Any) -> Callable[[], Any]:
        """With ``uses_mdp_dataset``: a function drawing one minibatch for ``update`` from the d3rlpy
        ``MDPDataset`` of the run's data (actions in [-1, 1], the preset's reward transform)."""

    def member(self, i: int) -> Algorithm:
        """Seed ``i`` of a vectorized model as a single-seed model (its run's checkpoint)."""

    def offer_support(self, build: Callable[[], Callable]) -> None:
        """Called once before training: ``build()`` makes ``outside(states [..., obs_dim]) -> bool [...]``,
        whether states lie outside the dataset's support. It costs a pass over the data, so an
        algorithm calls it only where its diagnostics use it."""


class AlgorithmDefaults:
    """The contract's optional capabilities at their defaults: the suite's sampler with the config's
    ``batch_size``, no pre-training, one seed per model, the support left unused."""

    uses_mdp_dataset: ClassVar[bool] = False
    device: Any = "cpu"
    config: Any

    @property
    def batch_size(self) -> int:
        return int(self.config.batch_size)

    @classmethod
    def pretrain_steps(cls, config: Any) -> int:
        return 0

    def minibatches(self, mdp_dataset: Any) -> Callable[[], Any]:
        """d3rlpy's uniform transition picker, ``batch_size`` transitions a draw."""
        return lambda: mdp_dataset.sample_transition_batch(self.batch_size)

    def policy_state_dict(self) -> dict:
        """The whole state (an algorithm that knows which part ``act`` uses keeps that part only)."""
        return self.state_dict()

    def load_policy_state_dict(self, state: dict) -> None:
        self.load_state_dict(state)

    def member(self, i: int) -> Algorithm:
        if i != 0:
            raise IndexError(f"a single-seed model has member 0 only, not {i}")
        return self

    def offer_support(self, build: Callable[[], Callable]) -> None:
        return None


def missing_members(cls: type) -> list[str]:
    """The contract's methods and properties that the class ``cls`` lacks (its data members, which the
    constructor sets, are checked on an instance: ``isinstance(algo, Algorithm)``)."""
    return [name for name in vars(Algorithm) if not name.startswith("_") and not hasattr(cls, name)]
