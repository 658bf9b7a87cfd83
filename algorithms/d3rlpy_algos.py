"""d3rlpy's continuous-action offline algorithms (CQL and DDPG of section C.1, and the other baselines)
behind the project's algorithm interface, through one adapter.

Each algorithm is an entry of ``BASELINES``: its registry name, the d3rlpy config class, and that
class's scalar fields with d3rlpy's own defaults (learning rates named ``*_lr``, as everywhere in the
project). :func:`config_class` makes a frozen dataclass of them, plus the network width ``hidden`` x
``hidden_layers``, which becomes every encoder of the d3rlpy config; the fields it leaves out
(optimizers, Q-function type, scalers) stay at d3rlpy's defaults. The defaults are written out, so
that the registry loads without d3rlpy, and a test holds them equal to d3rlpy's.
:class:`D3RLPyAlgorithm` trains any of them.

The suite trains them on the same dataset, run directory, sweep and report as its own algorithms.
Training draws its minibatches the d3rlpy way: the project's dataset converted to a d3rlpy
``MDPDataset`` (:func:`robustbench_rl.datasets.to_mdp_dataset`: actions in [-1, 1], terminals and
time-outs kept apart), sampled by d3rlpy's own transition picker (``minibatches``). Each transition it
picks carries the rewards to the end of its episode, from which d3rlpy computes the Monte-Carlo
return-to-go that Cal-QL's calibration needs (a time-out ends the sum). ``update`` also takes the
project's :class:`~algorithms.common.Batch`, converted to a ``TransitionMiniBatch``, for the
algorithms that need no returns-to-go. ``state_dict`` holds d3rlpy's own checkpoint. d3rlpy
draws its noise from the global torch RNG and its minibatches from numpy's, so the constructor seeds
both (``d3rlpy.seed``) and the state carries both: a d3rlpy-based run is deterministic per seed when
trained alone in a process. Acting draws from a generator of its own, also in the state.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from robustbench_rl.algorithms.common import Batch, save_state
from robustbench_rl.algorithms.protocol import AlgorithmDefaults


def import_d3rlpy():
    """d3rlpy, imported with its old-gym banner silenced and its info logs off."""
    import logging

    import structlog

    with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
        import d3rlpy
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    return d3rlpy


# the valid values of the d3rlpy configs' text fields
TEXT_CHOICES = {
    "advantage_type": ("mean", "max"),  # CRR: A = Q(s, a) - mean or max over sampled actions
    "weight_type": ("exp", "binary"),  # CRR: exp(A / beta) or 1[A > 0]
    "target_update_type": ("hard", "soft"),  # CRR
    "mmd_kernel": ("laplacian", "gaussian"),  # BEAR
    "policy_type": ("deterministic", "stochastic"),  # BC
}
WIDTH = ("hidden", "hidden_layers")  # every encoder: hidden_layers layers of hidden units


def d3rlpy_field(name: str) -> str:
    """The d3rlpy config's name of a project config field: ``actor_lr`` -> ``actor_learning_rate``."""
    return name[:-2] + "learning_rate" if name == "lr" or name.endswith("_lr") else name


class D3RLPyConfig:
    """What every d3rlpy-backed config shares: its d3rlpy config and the checks of its values."""

    d3rlpy_name: ClassVar[str]  # the d3rlpy config class, in d3rlpy.algos

    def __post_init__(self) -> None:
        for name, choices in TEXT_CHOICES.items():
            value = getattr(self, name, None)
            if value is not None and value not in choices:
                raise ValueError(f"{name} must be one of {', '.join(choices)}, got '{value}'")
        if getattr(self, "soft_q_backup", False) and getattr(self, "max_q_backup", False):
            raise ValueError("soft_q_backup and max_q_backup exclude each other: set at most one")

    def d3rlpy_config(self):
        d3rlpy = import_d3rlpy()
        cls = getattr(d3rlpy.algos, self.d3rlpy_name)
        encoder = d3rlpy.models.VectorEncoderFactory(hidden_units=[self.hidden] * self.hidden_layers)
        values = {d3rlpy_field(f.name): getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in WIDTH}
        encoders = {f.name: encoder for f in dataclasses.fields(cls) if f.name.endswith("encoder_factory")}
        return cls(**values, **encoders)


@dataclass(frozen=True)
class D3RLPyBaseline:
    """A d3rlpy algorithm of the suite: ``defaults`` are d3rlpy's own for the fields the config has."""

    name: str
    d3rlpy_name: str
    description: str
    defaults: dict


def config_class(baseline: D3RLPyBaseline) -> type:
    """The frozen config dataclass of a baseline: the width fields, then d3rlpy's fields and defaults."""
    fields = [("hidden", int, 256), ("hidden_layers", int, 2)]
    fields += [(k, type(v), v) for k, v in baseline.defaults.items()]
    cls = dataclasses.make_dataclass(baseline.d3rlpy_name, fields, bases=(D3RLPyConfig,), frozen=True,
                                     namespace={"d3rlpy_name": baseline.d3rlpy_name})
    cls.__module__ = __name__
    cls.__doc__ = f"d3rlpy's {baseline.d3rlpy_name}: {baseline.description}."
    return cls


# d3rlpy 2.8.1's continuous-action offline algorithms. CQL and DDPG keep the fields they had before
# the others joined (CQL leaves initial_alpha, alpha_threshold and its backup flags at d3rlpy's defaults).
BASELINES = (
    D3RLPyBaseline("cql", "CQLConfig", "CQL (Kumar et al. 2020) with SAC's sizes: conservative weight on logsumexp Q - Q(data)",
                   dict(actor_lr=1e-4, critic_lr=3e-4, temp_lr=1e-4, alpha_lr=1e-4, n_critics=2,
                        conservative_weight=5.0, n_action_samples=10, initial_temperature=1.0, gamma=0.99,
                        tau=0.005, batch_size=256)),
    D3RLPyBaseline("ddpg", "DDPGConfig", "DDPG (Lillicrap et al. 2015) trained offline",
                   dict(actor_lr=3e-4, critic_lr=3e-4, n_critics=1, gamma=0.99, tau=0.005, batch_size=256)),
    D3RLPyBaseline("d3rlpy-iql", "IQLConfig", "IQL (Kostrikov et al. 2021): expectile value, advantage-weighted actor",
                   dict(batch_size=256, gamma=0.99, actor_lr=3e-4, critic_lr=3e-4, tau=0.005, n_critics=2,
                        expectile=0.7, weight_temp=3.0, max_weight=100.0)),
    D3RLPyBaseline("d3rlpy-td3plusbc", "TD3PlusBCConfig", "TD3+BC (Fujimoto and Gu 2021): TD3 with a BC term in the actor loss",
                   dict(batch_size=256, gamma=0.99, actor_lr=3e-4, critic_lr=3e-4, tau=0.005, n_critics=2,
                        target_smoothing_sigma=0.2, target_smoothing_clip=0.5, alpha=2.5, update_actor_interval=2)),
    D3RLPyBaseline("d3rlpy-bcq", "BCQConfig", "BCQ (Fujimoto et al. 2019): behavior VAE, perturbation actor, soft-clipped twin Q",
                   dict(batch_size=100, gamma=0.99, actor_lr=1e-3, critic_lr=1e-3, imitator_lr=1e-3, tau=0.005,
                        n_critics=2, update_actor_interval=1, lam=0.75, n_action_samples=100, action_flexibility=0.05,
                        rl_start_step=0, beta=0.5)),
    D3RLPyBaseline("d3rlpy-bear", "BEARConfig", "BEAR (Kumar et al. 2019): SAC actor held to the data by an MMD constraint",
                   dict(batch_size=256, gamma=0.99, actor_lr=1e-4, critic_lr=3e-4, imitator_lr=3e-4, temp_lr=1e-4,
                        alpha_lr=1e-3, tau=0.005, n_critics=2, initial_temperature=1.0, initial_alpha=1.0,
                        alpha_threshold=0.05, lam=0.75, n_action_samples=100, n_target_samples=10,
                        n_mmd_action_samples=4, mmd_kernel="laplacian", mmd_sigma=20.0, vae_kl_weight=0.5,
                        warmup_steps=40_000)),
    D3RLPyBaseline("d3rlpy-awac", "AWACConfig", "AWAC (Nair et al. 2020): advantage-weighted actor regression",
                   dict(batch_size=1024, gamma=0.99, actor_lr=3e-4, critic_lr=3e-4, tau=0.005, lam=1.0,
                        n_action_samples=1, n_critics=2)),
    D3RLPyBaseline("d3rlpy-crr", "CRRConfig", "CRR (Wang et al. 2020): critic-regularized regression, advantage-weighted BC",
                   dict(batch_size=100, gamma=0.99, actor_lr=3e-4, critic_lr=3e-4, beta=1.0, n_action_samples=4,
                        advantage_type="mean", weight_type="exp", max_weight=20.0, n_critics=1,
                        target_update_type="hard", tau=0.005, target_update_interval=100, update_actor_interval=1)),
    D3RLPyBaseline("d3rlpy-plas", "PLASConfig", "PLAS (Zhou et al. 2020): a policy in a behavior VAE's latent space, after warmup_steps VAE-only steps",
                   dict(batch_size=100, gamma=0.99, actor_lr=1e-4, critic_lr=1e-3, imitator_lr=1e-4, tau=0.005,
                        n_critics=2, lam=0.75, warmup_steps=500_000, beta=0.5)),
    D3RLPyBaseline("d3rlpy-rebrac", "ReBRACConfig", "ReBRAC (Tarasov et al. 2023): TD3+BC with BC penalties in actor and critic",
                   dict(batch_size=1024, gamma=0.99, actor_lr=1e-3, critic_lr=1e-3, tau=0.005, n_critics=2,
                        target_smoothing_sigma=0.2, target_smoothing_clip=0.5, actor_beta=0.001, critic_beta=0.01,
                        update_actor_interval=2)),
    D3RLPyBaseline("d3rlpy-calql", "CalQLConfig", "Cal-QL (Nakamoto et al. 2023): CQL's penalty on max(Q, Monte-Carlo return-to-go)",
                   dict(batch_size=256, gamma=0.99, actor_lr=1e-4, critic_lr=3e-4, temp_lr=1e-4, alpha_lr=1e-4,
                        tau=0.005, n_critics=2, initial_temperature=1.0, initial_alpha=1.0, alpha_threshold=10.0,
                        conservative_weight=5.0, n_action_samples=10, soft_q_backup=False, max_q_backup=False)),
    D3RLPyBaseline("d3rlpy-bc", "BCConfig", "BC: behavior cloning, regression of the dataset's actions",
                   dict(batch_size=100, gamma=0.99, lr=1e-3, policy_type="deterministic")),
)
CONFIGS = {b.name: config_class(b) for b in BASELINES}
CQLConfig, DDPGConfig = CONFIGS["cql"], CONFIGS["ddpg"]


class D3RLPyAlgorithm(AlgorithmDefaults):
    """A d3rlpy Q-learning algorithm with the project's update/act/state_dict interface."""

    name = "d3rlpy"
    uses_mdp_dataset = True  # minibatches from d3rlpy's MDPDataset and transition picker

    def __init__(self, obs_dim: int, act_dim: int, config, seed: int = 0) -> None:
        import torch

        d3rlpy = import_d3rlpy()
        self.config, self.obs_dim, self.act_dim, self.seed = config, obs_dim, act_dim, seed
        d3rlpy.seed(seed)
        self.algo = config.d3rlpy_config().create(device="cpu:0")
        self.algo.create_impl((obs_dim,), act_dim)
        self.step = 0
        # the noise of acting (BCQ's and BEAR's candidate actions, a stochastic policy's sample) comes
        # from a generator of its own: evaluating a policy never moves the global RNG training draws from
        self.act_rng = torch.Generator().manual_seed(10_007 * seed + 2).get_state()

    def minibatches(self, mdp_dataset):
        """A function drawing one minibatch from a d3rlpy MDPDataset with d3rlpy's transition picker."""
        return lambda: mdp_dataset.sample_transition_batch(self.config.batch_size)

    def update(self, batch) -> dict[str, float]:
        """One gradient step on a d3rlpy ``TransitionMiniBatch`` or the project's ``Batch``."""
        d3rlpy = import_d3rlpy()
        if isinstance(batch, Batch):
            if self.algo.need_returns_to_go:
                raise ValueError(f"{type(self.config).__name__} needs each transition's return-to-go, which a Batch "
                                 "lacks: train it on the minibatches of an MDPDataset (minibatches)")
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
        import torch

        obs = np.asarray(observations, dtype=np.float32)
        with torch.random.fork_rng(devices=[]):
            torch.set_rng_state(self.act_rng)
            actions = self.algo.predict(obs) if deterministic else self.algo.sample_action(obs)
            self.act_rng = torch.get_rng_state()
        return actions

    def state_dict(self) -> dict:
        import torch

        # d3rlpy's checkpoint (the state_dict of each network and optimizer, as its Checkpointer saves
        # them) written by save_state: equal states give equal bytes however they were reached (a
        # resumed optimizer's state keys are other string objects than a fresh one's)
        modules = self.algo.impl.modules.create_checkpointer("cpu:0").modules
        buf = io.BytesIO()
        save_state({k: v.state_dict() for k, v in modules.items()}, buf)
        # d3rlpy samples from the global torch RNG: its state is part of the algorithm's state
        return {"d3rlpy_model": buf.getvalue(), "step": self.step, "d3rlpy_grad_step": self.algo.grad_step,
                "torch_rng": torch.get_rng_state(), "numpy_rng": np.random.get_state(), "act_rng": self.act_rng}

    def _acting(self) -> dict:
        """d3rlpy's modules but the optimizers and the target networks, which ``predict`` never uses."""
        modules = self.algo.impl.modules.create_checkpointer("cpu:0").modules
        return {k: v for k, v in modules.items() if "optim" not in k and not k.startswith("targ_")}

    def policy_state_dict(self) -> dict:
        buf = io.BytesIO()
        save_state({k: v.state_dict() for k, v in self._acting().items()}, buf)
        return {"d3rlpy_model": buf.getvalue(), "step": self.step, "act_rng": self.act_rng}

    def load_policy_state_dict(self, state: dict) -> None:
        import torch

        saved = torch.load(io.BytesIO(state["d3rlpy_model"]), map_location="cpu", weights_only=True)
        for k, module in self._acting().items():
            module.load_state_dict(saved[k])
        self.step, self.act_rng = int(state["step"]), state["act_rng"]

    def load_state_dict(self, state: dict) -> None:
        import torch

        # d3rlpy's Checkpointer.load, with the weights-only unpickler named: these bytes never run code
        saved = torch.load(io.BytesIO(state["d3rlpy_model"]), map_location="cpu", weights_only=True)
        for k, module in self.algo.impl.modules.create_checkpointer("cpu:0").modules.items():
            module.load_state_dict(saved[k])
        self.step = int(state["step"])
        self.algo._grad_step = int(state.get("d3rlpy_grad_step", self.step))
        if "torch_rng" in state:
            torch.set_rng_state(state["torch_rng"])
        if "numpy_rng" in state:
            np.random.set_state(state["numpy_rng"])
        if "act_rng" in state:
            self.act_rng = state["act_rng"]


class CQL(D3RLPyAlgorithm):
    name = "cql"


class DDPG(D3RLPyAlgorithm):
    name = "ddpg"
