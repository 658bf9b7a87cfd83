"""The KL dual of DR-SAC (eq. 18, Prop. 3.3) against the primal solved independently."""

import math

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from algorithms.common import EnsembleMLP
from algorithms.dr_sac import LOG_BETA_MAX, dual_objective, dual_value, fit_dual, kl_robust_value_exact
from algorithms.fast_dr_sac import dual_gradients, fit_dual_by_hand
from algorithms.sac import seed_mean


def primal_kl_worst_case(v: np.ndarray, p0: np.ndarray, delta: float) -> float:
    """inf { E_p[v] : KL(p || p0) <= delta, p in the simplex }, by SLSQP over p."""
    n = len(v)

    def kl(p):
        p = np.maximum(p, 0.0)
        mask = p > 1e-300
        return float(np.sum(p[mask] * np.log(p[mask] / p0[mask])))

    cons = [{"type": "eq", "fun": lambda p: p.sum() - 1.0}, {"type": "ineq", "fun": lambda p: delta - kl(p)}]
    best = math.inf
    starts = [p0, np.full(n, 1.0 / n)]
    # a start near the point mass on the minimum helps when the ball is large
    tilt = p0 * np.exp(-(v - v.min()) * 5.0)
    starts.append(tilt / tilt.sum())
    for x0 in starts:
        r = minimize(lambda p: p @ v, x0, method="SLSQP", bounds=[(0.0, 1.0)] * n, constraints=cons,
                     options={"ftol": 1e-13, "maxiter": 2000})
        if r.success and kl(r.x) <= delta + 1e-7 and abs(r.x.sum() - 1) < 1e-7:
            best = min(best, float(r.fun))
    return best


def _closed_form_point_mass(v, p0, delta):
    """When delta >= -log p0(argmin) the ball holds the point mass on the minimum: the value is min v."""
    kappa = p0[v == v.min()].sum()
    return v.min() if delta >= -math.log(kappa) else None


@pytest.mark.parametrize("seed", range(12))
def test_exact_dual_matches_primal_on_random_discrete_distributions(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 9))
    v = rng.normal(size=n) * rng.choice([0.1, 1.0, 10.0])
    p0 = rng.dirichlet(np.ones(n))
    delta = float(rng.choice([1e-3, 0.05, 0.5, 2.0, 8.0]))
    got = kl_robust_value_exact(torch.tensor(v)[None], delta, weights=torch.tensor(p0)[None]).item()
    want = primal_kl_worst_case(v, p0, delta)
    assert got == pytest.approx(want, abs=1e-5 * max(1.0, abs(want)))
    assert v.min() - 1e-9 <= got <= float(p0 @ v) + 1e-9


@pytest.mark.parametrize("delta", [0.01, 0.3, 1.0, 3.0])
def test_ties_at_the_minimum(delta):
    v = np.array([-2.0, -2.0, 0.5, 1.0, 3.0])
    p0 = np.array([0.1, 0.15, 0.25, 0.3, 0.2])
    got = kl_robust_value_exact(torch.tensor(v)[None], delta, weights=torch.tensor(p0)[None]).item()
    want = primal_kl_worst_case(v, p0, delta)
    assert got == pytest.approx(want, abs=1e-5)
    point_mass = _closed_form_point_mass(v, p0, delta)  # -log(0.25) = 1.386
    if point_mass is not None:
        assert got == pytest.approx(point_mass, abs=1e-9)


def test_uniform_samples_large_and_small_delta():
    rng = np.random.default_rng(7)
    v = torch.tensor(rng.normal(size=(6, 50)))
    # small delta: close to the mean, minus the first-order correction sqrt(2 delta Var)
    small = kl_robust_value_exact(v, 1e-6)
    approx = v.mean(-1) - torch.sqrt(2 * 1e-6 * v.var(-1, unbiased=False))
    assert torch.allclose(small, approx, atol=1e-5)
    # delta >= log m: the ball holds every point mass, the value is the minimum
    large = kl_robust_value_exact(v, math.log(50) + 0.1)
    assert torch.allclose(large, v.min(-1).values, atol=1e-9)
    for row in range(3):
        few = v[row : row + 1, :12]
        want = primal_kl_worst_case(few[0].numpy(), np.full(12, 1 / 12), 0.4)
        assert kl_robust_value_exact(few, 0.4).item() == pytest.approx(want, abs=1e-5)


def test_dual_objective_shape_and_weak_duality():
    torch.manual_seed(0)
    v = torch.randn(8, 30)
    exact = kl_robust_value_exact(v, 0.5)
    for beta in (1e-3, 0.1, 1.0, 10.0):
        f = dual_objective(v, torch.full((8, 1), beta), 0.5)
        assert f.shape == (8,)
        assert torch.all(f <= exact + 1e-6)
    # by hand for one row: -beta log mean exp(-v / beta) - beta delta
    beta = 0.7
    by_hand = -beta * torch.log(torch.exp(-v[0] / beta).mean()) - beta * 0.5
    assert dual_objective(v[:1], torch.tensor([[beta]]), 0.5).item() == pytest.approx(by_hand.item(), rel=1e-6)


def test_fit_dual_approaches_the_exact_value():
    """Gradient steps on g_eta (eq. 20) raise the dual objective towards the per-row optimum."""
    torch.manual_seed(0)
    sa = torch.randn(64, 4)
    v = sa[:, :1] + 0.5 * torch.randn(64, 40)
    net = torch.nn.Sequential(torch.nn.Linear(4, 32), torch.nn.ReLU(), torch.nn.Linear(32, 1))
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    exact = kl_robust_value_exact(v, 0.5).mean().item()
    with torch.no_grad():
        before = dual_objective(v, net(sa).exp(), 0.5).mean().item()
    beta = fit_dual(net, opt, sa, v, 0.5, steps=400)
    after = dual_objective(v, beta, 0.5).mean().item()
    assert beta.shape == (64, 1) and torch.all(beta > 0)
    assert after > before
    assert exact - after < 0.02 * abs(exact) + 0.01


@pytest.mark.parametrize("seeds", [1, 3])
def test_dual_gradients_by_hand_equal_autograd(seeds):
    """The hand-written chain rule of g's fit against autograd, with rows on both sides of the clamp."""
    torch.manual_seed(seeds)
    net = EnsembleMLP(4, 1, 32, 2, seeds)
    with torch.no_grad():
        net.layers[-1].bias[0] += 12.0  # seed 0's log beta around the upper clamp: rows on both sides
    sa = 2 * torch.randn(seeds, 64, 4)
    v = -20 + 5 * torch.randn(seeds, 64, 30)
    u = net(sa)
    assert (u > LOG_BETA_MAX).any() and (u < LOG_BETA_MAX).any()
    loss = -seed_mean(dual_objective(v, dual_value(net, sa), 0.5)).sum()
    want = torch.autograd.grad(loss, list(net.parameters()))
    got = dual_gradients(net, sa, v, 0.5)
    for w, g in zip(want, got):
        assert g.shape == w.shape
        torch.testing.assert_close(g, w, rtol=1e-4, atol=1e-6)


def test_fit_dual_by_hand_follows_the_autograd_fit():
    """Ten Adam steps from the hand gradients land where autograd's land (the same Adam, same loss)."""
    torch.manual_seed(0)
    sa, v = torch.randn(2, 128, 4), -5 + torch.randn(2, 128, 50)
    nets = [EnsembleMLP(4, 1, 32, 2, 2) for _ in range(2)]
    nets[1].load_state_dict(nets[0].state_dict())
    opts = [torch.optim.Adam(n.parameters(), lr=1e-2, fused=True) for n in nets]
    by_hand = fit_dual_by_hand(nets[0], opts[0], sa, v, 0.5, steps=10)
    by_autograd = fit_dual(nets[1], opts[1], sa, v, 0.5, steps=10)
    # Adam's step is about lr * sign(grad) where the second moment is tiny: rounding shows as 1e-5
    torch.testing.assert_close(by_hand, by_autograd, rtol=1e-3, atol=1e-5)
    for p, q in zip(nets[0].parameters(), nets[1].parameters()):
        torch.testing.assert_close(p, q, rtol=1e-3, atol=1e-4)
