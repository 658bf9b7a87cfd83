"""FQI and RFQI: the TV dual against closed forms and an LP, the hand-written eta fit against autograd,
the robust target's shapes and terminal mask, learning on tiny problems, determinism, save/load."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
import torch
from scipy.optimize import linprog

from algorithms.common import Batch
from algorithms.fqi import FQI, FQIConfig
from algorithms.rfqi import RFQI, EtaNetwork, RFQIConfig, tv_dual_objective, tv_robust_value_exact

TINY = dict(actor_hidden=(32, 32), critic_hidden=(32, 32), vae_hidden=(32, 32), batch_size=64, n_act_samples=20)


def tiny_rfqi(**kw) -> RFQIConfig:
    return RFQIConfig(**{**TINY, "dual_hidden": 16, "dual_steps": 10, **kw})


def random_batch(gen: torch.Generator, b: int = 64, obs_dim: int = 3, p_terminal: float = 0.3) -> Batch:
    return Batch(
        torch.randn(b, obs_dim, generator=gen),
        torch.rand(b, 1, generator=gen) * 2 - 1,
        torch.randn(b, 1, generator=gen),
        torch.randn(b, obs_dim, generator=gen),
        (torch.rand(b, 1, generator=gen) < p_terminal).float(),
    )


# -- the TV dual ------------------------------------------------------------------------------------


def test_tv_dual_objective_is_elementwise() -> None:
    v = torch.tensor([[1.0], [2.0], [-1.0]])
    eta = torch.tensor([[1.5], [1.5], [0.0]])
    out = tv_dual_objective(v, eta, 0.2)
    assert out.shape == (3, 1)  # never the [B, B] broadcast of [B] against [B, 1]
    # -(1.5 - 1)_+ + 0.8 * 1.5 ; -(1.5 - 2)_+ + 0.8 * 1.5 ; -(0 + 1)_+ + 0
    torch.testing.assert_close(out, torch.tensor([[0.7], [1.2], [-1.0]]))
    big = torch.randn(4, 5)
    assert tv_dual_objective(big, big + 1.0, 0.5).shape == (4, 5)


def dense_grid_max(v: np.ndarray, rho: float, lo: float, hi: float, n: int = 20001) -> np.ndarray:
    grid = np.linspace(lo, hi, n)  # [n]
    f = (-np.maximum(grid[None, None, :] - v[:, :, None], 0.0) + (1 - rho) * grid[None, None, :]).mean(1)
    return f.max(-1)


@pytest.mark.parametrize("rho", [0.1, 0.3, 0.5, 0.7, 1.0])
@pytest.mark.parametrize("m", [1, 7, 10])
def test_exact_value_is_the_max_over_eta(rho: float, m: int) -> None:
    rng = np.random.default_rng(m)
    v = rng.normal(size=(6, m)) * 2.0
    exact = tv_robust_value_exact(torch.as_tensor(v), rho).numpy()
    grid = dense_grid_max(v, rho, v.min() - 1.0, v.max() + 1.0)
    step = (v.max() - v.min() + 2.0) / 20000  # F is 1-Lipschitz in eta
    assert np.all(exact >= grid - 1e-12) and np.all(exact <= grid + step)
    # RFQI's interval [0, eta_max]: the max of the concave F is at the clipped quantile
    for eta_max in (0.5, 3.0):
        clipped = tv_robust_value_exact(torch.as_tensor(v), rho, eta_max=eta_max, eta_min=0.0).numpy()
        grid = dense_grid_max(v, rho, 0.0, eta_max)
        assert np.all(clipped >= grid - 1e-12) and np.all(clipped <= grid + eta_max / 20000)
        assert np.all(clipped <= exact + 1e-12)
    # all values negative: on eta >= 0 the optimum is eta = 0 and the value is the nominal mean
    negative = torch.as_tensor(-np.abs(v) - 0.1)
    torch.testing.assert_close(tv_robust_value_exact(negative, rho, eta_min=0.0), negative.mean(-1))


def tv_primal_lp(v: np.ndarray, rho: float) -> float:
    """inf E_p[V] over p with TV(p, p0) = 1/2 ||p - p0||_1 <= rho, p0 uniform on v, the support
    extended by one state of value 0 (the paper's inf_s V(s) = 0); variables (p, t), t >= |p - p0|."""
    m = len(v)
    values = np.append(v, 0.0)
    p0 = np.append(np.full(m, 1.0 / m), 0.0)
    k = m + 1
    c = np.concatenate([values, np.zeros(k)])
    eye = np.eye(k)
    a_ub = np.block([[eye, -eye], [-eye, -eye], [np.zeros((1, k)), 0.5 * np.ones((1, k))]])
    b_ub = np.concatenate([p0, -p0, [rho]])
    a_eq = np.concatenate([np.ones(k), np.zeros(k)])[None]
    res = linprog(c, A_ub=a_ub, b_ub=b_ub, A_eq=a_eq, b_eq=[1.0], bounds=[(0, None)] * (2 * k), method="highs")
    assert res.status == 0
    return float(res.fun)


@pytest.mark.parametrize("rho", [0.05, 0.25, 0.5, 0.8])
def test_exact_value_equals_the_tv_primal(rho: float) -> None:
    rng = np.random.default_rng(int(rho * 100))
    for m in (1, 4, 9, 20):
        v = rng.uniform(0.0, 5.0, size=(3, m))
        exact = tv_robust_value_exact(torch.as_tensor(v), rho)
        clipped = tv_robust_value_exact(torch.as_tensor(v), rho, eta_max=1 / (rho * (1 - 0.99)), eta_min=0.0)
        for i in range(3):
            primal = tv_primal_lp(v[i], rho)
            assert exact[i].item() == pytest.approx(primal, abs=1e-7)
            assert clipped[i].item() == pytest.approx(primal, abs=1e-7)  # v in [0, eta_max]: the clip is inactive


def test_gradient_ascent_on_eta_reaches_the_exact_value() -> None:
    gen = torch.Generator().manual_seed(0)
    v = torch.randn(16, 25, generator=gen, dtype=torch.float64)
    rho = 0.3
    eta = torch.zeros(16, 1, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.Adam([eta], lr=0.05)
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=0.995)
    for _ in range(1500):
        loss = -tv_dual_objective(v, eta, rho).mean(-1).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    fitted = tv_dual_objective(v, eta.detach(), rho).mean(-1)
    exact = tv_robust_value_exact(v, rho)
    assert torch.all(fitted <= exact + 1e-12)  # every eta lower-bounds the max
    torch.testing.assert_close(fitted, exact, atol=2e-3, rtol=0)


# -- the eta network ---------------------------------------------------------------------------------


def test_hand_written_eta_fit_equals_autograd_adam() -> None:
    gen = torch.Generator().manual_seed(1)
    sa, v = torch.randn(200, 4, generator=gen), torch.randn(200, 1, generator=gen)
    rho, lr, eps, steps = 0.3, 1e-3, 1e-6, 150
    fast = EtaNetwork(4, 32)
    fast.reset(torch.Generator().manual_seed(2))
    ref = fast.as_module()
    torch.testing.assert_close(ref(sa), fast(sa), rtol=0, atol=0)
    opt = torch.optim.Adam(ref.parameters(), lr=lr, eps=eps, maximize=True)
    for _ in range(steps):
        objective = tv_dual_objective(v, ref(sa), rho).mean()
        opt.zero_grad()
        objective.backward()
        opt.step()
    fast.fit(sa, v, rho, steps, lr, eps)
    assert int(fast.adam_step) == steps
    torch.testing.assert_close(fast(sa), ref(sa).detach(), rtol=0, atol=1e-6)  # bitwise equal on this CPU
    for layer, new in zip(ref[::2], fast.as_module()[::2]):
        torch.testing.assert_close(new.weight, layer.weight.detach(), rtol=0, atol=1e-6)
    # warm: two fits of n steps are one fit of 2n steps (moments and bias correction carry over)
    a, b = EtaNetwork(4, 8), EtaNetwork(4, 8)
    b.load_state_dict(a.state_dict())
    a.fit(sa, v, rho, 20, lr, eps)
    a.fit(sa, v, rho, 20, lr, eps)
    b.fit(sa, v, rho, 40, lr, eps)
    torch.testing.assert_close(a.state_dict(), b.state_dict(), rtol=0, atol=0)


def test_eta_is_fitted_per_state_action() -> None:
    """One next state per (s, a): the per-row maximizer is eta = V(s') (value (1 - rho) V). The public
    code's [B, B] broadcast would fit one quantile of all V for every row instead."""
    gen = torch.Generator().manual_seed(3)
    sa = torch.rand(256, 3, generator=gen) * 2 - 1
    v = (2.0 + sa[:, :1] + 0.5 * sa[:, 1:2]).contiguous()  # [B, 1]
    net = EtaNetwork(3, 64)
    net.reset(torch.Generator().manual_seed(0))
    net.fit(sa, v, 0.5, 1500, 1e-2, 1e-6)
    eta = net(sa)
    assert eta.shape == (256, 1)
    assert (eta - v).abs().mean() < 0.1 * v.std()
    value = tv_dual_objective(v, eta, 0.5).mean()
    assert value > 0.5 * v.mean() - 0.05


# -- RFQI's target -----------------------------------------------------------------------------------


def test_robust_target_shapes_and_terminal_mask() -> None:
    cfg = tiny_rfqi(rho=0.4, dual_steps=30, gamma=0.9)
    algo = RFQI(3, 1, cfg, seed=0)
    batch = random_batch(torch.Generator().manual_seed(4))
    gen_state = algo.generator.get_state()
    target, metrics = algo.q_target(batch)
    assert target.shape == (64, 1)
    done = batch.terminals.squeeze(-1).bool()
    assert done.any() and (~done).any()
    torch.testing.assert_close(target[done], batch.rewards[done], rtol=0, atol=0)  # terminal rows: y = r
    # non-terminal rows: r + gamma (-(eta - V)_+ + (1 - rho) eta), eta the fitted network clipped, per row
    algo.generator.set_state(gen_state)
    v_next = algo.next_state_value(batch.next_observations)  # the same draws as inside q_target
    eta = algo.eta_net(torch.cat([batch.observations, batch.actions], -1)).detach()
    assert eta.shape == v_next.shape == (64, 1)
    eta = eta.clamp(0.0, 1 / (0.4 * (1 - 0.9)))
    expected = batch.rewards + 0.9 * (-torch.relu(eta - v_next) + 0.6 * eta)
    torch.testing.assert_close(target[~done], expected[~done])
    assert metrics["train/eta_mean"] == pytest.approx(eta.mean().item(), rel=1e-6)


def test_reset_dual_rebuilds_or_keeps_eta() -> None:
    batch = random_batch(torch.Generator().manual_seed(5))
    for reset in (True, False):
        algo = RFQI(3, 1, tiny_rfqi(reset_dual=reset, dual_steps=7), seed=0)
        algo.update(batch)
        algo.update(batch)
        assert int(algo.eta_net.adam_step) == (7 if reset else 14)


# -- learning ----------------------------------------------------------------------------------------


def bandit_batch(gen: torch.Generator, b: int) -> Batch:
    """One-step problem: s ~ U[-1, 1]^2, a ~ U[-1, 1], r = 1 - (a - s_0 / 2)^2, every episode terminates."""
    s = torch.rand(b, 2, generator=gen) * 2 - 1
    a = torch.rand(b, 1, generator=gen) * 2 - 1
    r = 1.0 - (a - 0.5 * s[:, :1]).pow(2)
    return Batch(s, a, r, torch.rand(b, 2, generator=gen) * 2 - 1, torch.ones(b, 1))


@pytest.mark.parametrize("cls, cfg", [(FQI, FQIConfig(**TINY, critic_lr=3e-3)), (RFQI, tiny_rfqi(critic_lr=3e-3))])
def test_learns_a_one_step_problem(cls, cfg) -> None:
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


def test_robust_and_nominal_values_of_a_two_step_chain() -> None:
    """Q(s_0) -> gamma V(s_1) = gamma for FQI; RFQI's per-(s, a) dual optimum eta = V(s_1) gives
    gamma (1 - rho) V(s_1) (a TV ball lets the adversary move mass rho to a state of value 0)."""
    gamma, rho = 0.9, 0.5
    common = dict(**TINY, gamma=gamma, tau=0.05, critic_lr=3e-3)
    s0 = torch.tensor([[1.0, 0.0]]).repeat(64, 1)
    acts = torch.linspace(-1, 1, 64)[:, None]
    for cls, cfg, expected in (
        (FQI, FQIConfig(**common), gamma),
        (RFQI, RFQIConfig(**common, rho=rho, dual_hidden=16, dual_steps=10, dual_lr=1e-2, reset_dual=False),
         gamma * (1 - rho)),
    ):
        algo = cls(2, 1, cfg, seed=1)
        gen = torch.Generator().manual_seed(8)
        for _ in range(400):
            algo.update(chain_batch(gen, cfg.batch_size))
        with torch.no_grad():
            q0 = algo.critic(s0, acts).mean().item()
        assert q0 == pytest.approx(expected, abs=0.08), cls.name


# -- determinism, save/load, config ------------------------------------------------------------------


@pytest.mark.parametrize("cls, cfg", [(FQI, FQIConfig(**TINY)), (RFQI, tiny_rfqi())])
def test_same_seed_same_metrics(cls, cfg) -> None:
    runs = []
    for global_seed in (0, 1):
        torch.manual_seed(global_seed)  # the global RNG plays no part
        algo = cls(3, 1, cfg, seed=11)
        gen = torch.Generator().manual_seed(9)
        runs.append([algo.update(random_batch(gen)) for _ in range(3)])
    assert runs[0] == runs[1]
    other = cls(3, 1, cfg, seed=12).update(random_batch(torch.Generator().manual_seed(9)))
    assert other != runs[0][0]


@pytest.mark.parametrize("cls, cfg", [(FQI, FQIConfig(**TINY)), (RFQI, tiny_rfqi(reset_dual=False))])
def test_save_load_gives_the_same_actions(cls, cfg) -> None:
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
