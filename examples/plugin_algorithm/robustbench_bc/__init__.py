r"""Behavior cloning as a robustbench-rl plugin: an MLP regression of the dataset's actions on its
states, squashed by tanh into the suite's action range [-1, 1]:

.. math:: \min_\theta \frac{1}{B} \sum_i \| \tanh f_\theta(s_i) - a_i \|^2

The package registers it as ``bc-example`` through the entry point of its ``pyproject.toml``.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from robustbench_rl.algorithms import AlgoSpec
from robustbench_rl.algorithms.protocol import AlgorithmDefaults


@dataclass(frozen=True)
class BCConfig:
    hidden: int = 256
    hidden_layers: int = 2
    lr: float = 1e-3
    batch_size: int = 256


def mlp(widths: list[int], generator: torch.Generator) -> nn.Sequential:
    """Linear layers with ReLUs between, initialised from ``generator`` in PyTorch's default range."""
    layers: list[nn.Module] = []
    for n_in, n_out in zip(widths[:-1], widths[1:]):
        layer = nn.Linear(n_in, n_out, device="meta").to_empty(device="cpu")  # the global RNG untouched
        for p in layer.parameters():
            nn.init.uniform_(p, -(n_in**-0.5), n_in**-0.5, generator=generator)
        layers += [layer, nn.ReLU()]
    return nn.Sequential(*layers[:-1])


class BC(AlgorithmDefaults):
    """A deterministic policy: the same seed and minibatches give the same parameters."""

    def __init__(self, obs_dim: int, act_dim: int, config: BCConfig, seed: int = 0) -> None:
        self.config, self.step = config, 0
        generator = torch.Generator().manual_seed(int(seed))
        self.policy = mlp([obs_dim] + [config.hidden] * config.hidden_layers + [act_dim], generator)
        self.optimizer = torch.optim.Adam(self.policy.parameters(), lr=config.lr)

    def update(self, batch) -> dict[str, float]:
        loss = (torch.tanh(self.policy(batch.observations)) - batch.actions).pow(2).sum(-1).mean()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.step += 1
        return {"train/bc_loss": loss.item()}

    @torch.inference_mode()
    def act(self, observations: np.ndarray, deterministic: bool = True) -> np.ndarray:
        return torch.tanh(self.policy(torch.as_tensor(observations, dtype=torch.float32))).numpy()

    def state_dict(self) -> dict:
        return {"policy": self.policy.state_dict(), "optimizer": self.optimizer.state_dict(), "step": self.step}

    def load_state_dict(self, state: dict) -> None:
        state = copy.deepcopy(state)  # the optimizer keeps the tensors it loads: never the caller's
        self.policy.load_state_dict(state["policy"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.step = int(state["step"])


ALGORITHM = AlgoSpec("bc-example", BC, BCConfig, robust=False,
                     description="behavior cloning (example plugin): an MLP regression of actions on states",
                     preset_fields=("hidden_layers", "batch_size"))
