"""FQI, and RFQI as the FQI it extends: learning on tiny problems, the nominal and robust values of a chain,
determinism, save/load, config validation."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
import torch

from robustbench_rl.algorithms.common import Batch
from robustbench_rl.algorithms.fqi import FQI, FQIConfig
from robustbench_rl.algorithms.rfqi import RFQI, RFQIConfig


# -- learning ----------------------------------------------------------------------------------------


def bandit_batch(gen: torch.Generator, b: int) -> Batch:
    """One-step problem: s ~ U[-1, 1]^2, a ~ U[-1, 1], r = 1 - (a - s_0 / 2)^2, every episode terminates."""
    s = torch.rand(b, 2, generator=gen) * 2 - 1
    a = torch.rand(b, 1, generator=gen) * 2 - 1
    r = 1.0 - (a - 0.5 * s[:, :1]).pow(2)
    return Batch(s, a, r, torch.rand(b, 2, generator=gen) * 2 - 1, torch.ones(b, 1))


@pytest.mark.slow
@pytest.mark.parametrize("cls", [FQI, RFQI], ids=["fqi", "rfqi"])
def test_learns_a_one_step_problem(cls, fqi_config) -> None:
    cfg = fqi_config(cls, critic_lr=3e-3)
    torch.manual_seed(123)  # the algorithm must not depend on it
    algo = cls(2, 1, cfg, seed=0)
    gen = torch.Generator().manual_seed(6)
    test = bandit_batch(torch.Generator().manual_seed(7), 512)

    def critic_error() -> float:
        with torch.no_grad():
            return (algo.critic(test.observations, test.actions) - test.rewards).pow(2).mean().item()

    before = critic_error()
    for _ in range(300):
        metrics = algo.update(bandit_batch(gen, cfg.batch_size))
    assert all(math.isfinite(x) for x in metrics.values())
    assert algo.step == 300
    assert critic_error() < 0.01 < before
    # acting: the argmax of Q_1 over VAE candidates beats the behavior policy's mean reward (2/3 here)
    s = test.observations.numpy()
    a = algo.act(s)
    assert a.shape == (512, 1) and np.all(np.abs(a) <= 1.0)
    reward = 1.0 - (a - 0.5 * s[:, :1]) ** 2
    assert reward.mean() > 0.9


def chain_batch(gen: torch.Generator, b: int) -> Batch:
    """Two steps: from s_0 = (1, 0) reward 0 to s_1 = (0, 1); from s_1 reward 1, terminal. One next state per (s, a)."""
    first = (torch.rand(b, 1, generator=gen) < 0.5).float()
    s = torch.cat([first, 1 - first], -1)
    a = torch.rand(b, 1, generator=gen) * 2 - 1
    s_next = torch.cat([torch.zeros(b, 1), torch.ones(b, 1)], -1)
    return Batch(s, a, 1.0 - first, s_next, 1.0 - first)


@pytest.mark.slow
def test_robust_and_nominal_values_of_a_two_step_chain(fqi_config) -> None:
    """Q(s_0) -> gamma V(s_1) = gamma for FQI; RFQI's per-(s, a) dual optimum eta = V(s_1) gives
    gamma (1 - rho) V(s_1) (a TV ball lets the adversary move mass rho to a state of value 0)."""
    gamma, rho = 0.9, 0.5
    common = dict(gamma=gamma, tau=0.05, critic_lr=3e-3)
    s0 = torch.tensor([[1.0, 0.0]]).repeat(64, 1)
    acts = torch.linspace(-1, 1, 64)[:, None]
    for cls, cfg, expected in (
        (FQI, fqi_config(FQI, **common), gamma),
        (RFQI, fqi_config(RFQI, **common, rho=rho, dual_lr=1e-2, reset_dual=False), gamma * (1 - rho)),
    ):
        algo = cls(2, 1, cfg, seed=1)
        gen = torch.Generator().manual_seed(8)
        for _ in range(400):
            algo.update(chain_batch(gen, cfg.batch_size))
        with torch.no_grad():
            q0 = algo.critic(s0, acts).mean().item()
        assert q0 == pytest.approx(expected, abs=0.08), cls.name


# -- determinism, save/load, config ------------------------------------------------------------------


@pytest.mark.parametrize("cls", [FQI, RFQI], ids=["fqi", "rfqi"])
def test_same_seed_same_metrics(cls, fqi_config, random_batch) -> None:
    cfg = fqi_config(cls)
    runs = []
    for global_seed in (0, 1):
        torch.manual_seed(global_seed)  # the global RNG plays no part
        algo = cls(3, 1, cfg, seed=11)
        gen = torch.Generator().manual_seed(9)
        runs.append([algo.update(random_batch(gen)) for _ in range(3)])
    assert runs[0] == runs[1]
    other = cls(3, 1, cfg, seed=12).update(random_batch(torch.Generator().manual_seed(9)))
    assert other != runs[0][0]


@pytest.mark.parametrize("cls, overrides", [(FQI, {}), (RFQI, {"reset_dual": False})], ids=["fqi", "rfqi"])
def test_save_load_gives_the_same_actions(cls, overrides, fqi_config, random_batch) -> None:
    cfg = fqi_config(cls, **overrides)
    gen = torch.Generator().manual_seed(10)
    algo = cls(3, 1, cfg, seed=0)
    for _ in range(3):
        algo.update(random_batch(gen))
    buf = io.BytesIO()
    torch.save(algo.state_dict(), buf)
    buf.seek(0)
    clone = cls(3, 1, cfg, seed=99)
    clone.load_state_dict(torch.load(buf))
    obs = np.random.default_rng(0).normal(size=(8, 3)).astype(np.float32)
    np.testing.assert_array_equal(algo.act(obs), clone.act(obs))
    np.testing.assert_array_equal(algo.act(obs), algo.act(obs))  # deterministic: a function of the state
    np.testing.assert_array_equal(algo.act(obs, deterministic=False), clone.act(obs, deterministic=False))
    batch = random_batch(gen)
    assert algo.update(batch) == clone.update(batch)  # optimizers, generator and eta state restored
    assert clone.step == 4


def test_config_validation() -> None:
    with pytest.raises(ValueError):
        RFQIConfig(rho=0.0)
    with pytest.raises(ValueError):
        RFQIConfig(dual_steps=-1)
    with pytest.raises(ValueError):
        FQIConfig(critic_hidden=())
    with pytest.raises(ValueError):
        FQIConfig(lmbda=1.5)
    assert FQIConfig(actor_hidden=[8, 8]).actor_hidden == (8, 8)  # JSON lists become tuples
    assert RFQIConfig(rho=0.5, gamma=0.99).eta_max == pytest.approx(200.0)
