"""RFQI: the TV dual against closed forms and an LP, the hand-written eta fit against autograd, the robust
target's shapes and terminal mask."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.optimize import linprog

from robustbench_rl.algorithms.rfqi import RFQI, EtaNetwork, tv_dual_objective, tv_robust_value_exact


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


def test_robust_target_shapes_and_terminal_mask(fqi_config, random_batch) -> None:
    cfg = fqi_config(RFQI, rho=0.4, dual_steps=30, gamma=0.9)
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


def test_reset_dual_rebuilds_or_keeps_eta(fqi_config, random_batch) -> None:
    batch = random_batch(torch.Generator().manual_seed(5))
    for reset in (True, False):
        algo = RFQI(3, 1, fqi_config(RFQI, reset_dual=reset, dual_steps=7), seed=0)
        algo.update(batch)
        algo.update(batch)
        assert int(algo.eta_net.adam_step) == (7 if reset else 14)
