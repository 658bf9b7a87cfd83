"""Shared by the FQI and RFQI tests: their configs with tiny networks, and random transitions."""

import pytest
import torch

from robustbench_rl.algorithms.common import Batch
from robustbench_rl.algorithms.fqi import FQIConfig
from robustbench_rl.algorithms.rfqi import RFQI, RFQIConfig

TINY = dict(actor_hidden=(32, 32), critic_hidden=(32, 32), vae_hidden=(32, 32), batch_size=64, n_act_samples=20)


def tiny_config(cls: type, **kw) -> FQIConfig:
    """The config of ``cls`` (FQI or RFQI) with tiny networks; RFQI's eta network small and fitted in few steps."""
    if issubclass(cls, RFQI):
        return RFQIConfig(**{**TINY, "dual_hidden": 16, "dual_steps": 10, **kw})
    return FQIConfig(**TINY, **kw)


def draw_random_batch(gen: torch.Generator, b: int = 64, obs_dim: int = 3, p_terminal: float = 0.3) -> Batch:
    return Batch(
        torch.randn(b, obs_dim, generator=gen),
        torch.rand(b, 1, generator=gen) * 2 - 1,
        torch.randn(b, 1, generator=gen),
        torch.randn(b, obs_dim, generator=gen),
        (torch.rand(b, 1, generator=gen) < p_terminal).float(),
    )


@pytest.fixture
def fqi_config():
    """``fqi_config(cls, **overrides)``: the tiny config of FQI or RFQI."""
    return tiny_config


@pytest.fixture
def random_batch():
    """``random_batch(generator, b=64, obs_dim=3, p_terminal=0.3)``: Gaussian transitions, 1-d actions in [-1, 1]."""
    return draw_random_batch
