"""The KL dual of DR-SAC (eq. 18, Prop. 3.3) against the primal solved independently; the robust target
of the algorithm against its exact value and its other target modes; the fp32 linear of the sample path."""

import math

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from robustbench_rl.algorithms.common import Batch, EnsembleMLP
from robustbench_rl.algorithms.dr_sac import LOG_BETA_MAX, DRSAC, DRSACConfig, dual_objective, dual_value, fit_dual, kl_robust_value_exact
from robustbench_rl.algorithms.fast_dr_sac import dual_gradients, fit_dual_by_hand, fp32_linear
from robustbench_rl.algorithms.seeds import seed_mean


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


def test_g_unclamped_as_the_authors_passes_its_gradient_beyond_the_clamp():
    """dual_log_bound None: g = exp(u) for every u, and the hand-written gradients follow autograd
    on rows beyond +-12, where the clamped g has none."""
    torch.manual_seed(0)
    net = EnsembleMLP(4, 1, 32, 2, 1)
    with torch.no_grad():
        net.layers[-1].bias[0] -= 14.0  # log beta around -14: most rows below the clamp's -12
    sa = 2 * torch.randn(1, 64, 4)
    v = -2 + 0.5 * torch.randn(1, 64, 30)
    u = net(sa)
    assert (u < -LOG_BETA_MAX).any()
    torch.testing.assert_close(dual_value(net, sa, None), u.exp())
    loss = -seed_mean(dual_objective(v, dual_value(net, sa, None), 0.5)).sum()
    want = torch.autograd.grad(loss, list(net.parameters()))
    got = dual_gradients(net, sa, v, 0.5, None)
    clamped = dual_gradients(net, sa, v, 0.5)
    for w, g in zip(want, got):
        torch.testing.assert_close(g, w, rtol=1e-4, atol=1e-7)
    assert any((g - c).abs().max() > 1e-6 for g, c in zip(got, clamped))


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


# -- the robust target inside the algorithm ---------------------------------------------------------


def _bandit(n=600, seed=0):
    g = torch.Generator().manual_seed(seed)
    s = torch.rand(n, 2, generator=g) * 2 - 1
    a = torch.rand(n, 1, generator=g) * 2 - 1
    return Batch(s, a, 1.0 - 4.0 * (a - 0.8 * s[:, :1]).pow(2), torch.rand(n, 2, generator=g) * 2 - 1,
                 torch.zeros(n, 1))


TINY_DR = dict(hidden=32, hidden_layers=2, lr=3e-3, batch_size=64, gamma=0.5, latent_dim=2, vae_hidden=32,
               n_next_samples=8, train_precision="float32", sample_precision="float32")


def _batch(data, seed, n=64):
    idx = torch.randint(data.rewards.shape[0], (n,), generator=torch.Generator().manual_seed(seed))
    return Batch(*(x[idx] for x in data))


def test_target_modes_oracle_is_sacs_target_and_nominal_is_the_sample_mean():
    data = _bandit()
    batch = DRSAC(2, 1, DRSACConfig(**TINY_DR)).seed_batch(_batch(data, 0))
    for target in ("robust", "nominal_vae", "oracle"):
        algo = DRSAC(2, 1, DRSACConfig(**TINY_DR, target=target), seed=0)
        for t in range(3):
            algo.update(_batch(data, 10 + t))
        state = algo.generators[0].get_state()
        y, _ = algo.q_target(batch)
        algo.generators[0].set_state(state)
        v_next = algo.robust_next_values(batch)
        with torch.no_grad():
            if target == "oracle":
                want = batch.rewards + 0.5 * algo.value_target(batch.next_observations)
            elif target == "nominal_vae":
                want = batch.rewards + 0.5 * v_next.mean(-1, keepdim=True)
            else:
                want = batch.rewards + 0.5 * kl_robust_value_exact(v_next[0], algo.config.delta).reshape(1, -1, 1)
        if target == "robust":  # the dual at the fitted g* lower-bounds the exact robust value
            assert torch.all(y <= want + 1e-5)
            assert torch.all(y < batch.rewards + 0.5 * v_next.mean(-1, keepdim=True))
        else:
            torch.testing.assert_close(y, want, rtol=1e-6, atol=1e-6)


def test_diagnostics_leave_training_unchanged_and_report_what_they_say():
    data = _bandit()
    plain = DRSAC(2, 1, DRSACConfig(**TINY_DR), seed=(0, 1))
    diag = DRSAC(2, 1, DRSACConfig(**TINY_DR, diagnose_every=2), seed=(0, 1))
    diag.support = lambda x: x[..., 0] > 0.5  # a stand-in support: a fraction of the samples
    batches = [Batch(*(torch.stack([x, x]) for x in _batch(data, t))) for t in range(6)]
    m_plain = [plain.update(b) for b in batches]
    m_diag = [diag.update(b) for b in batches]
    for a, b in zip(m_plain, m_diag):
        for sa, sb in zip(a, b):
            assert {k: v for k, v in sb.items() if not k.startswith("diag/")} == sa
    reported = [m for m in m_diag if "diag/dual_gap" in m[0]]
    assert len(reported) == 3  # steps 2, 4, 6
    for seed_metrics in reported[-1]:
        assert 0.0 <= seed_metrics["diag/off_support"] <= 1.0
        assert seed_metrics["diag/dual_gap"] <= 1e-4  # f(g*) is a lower bound of the exact dual
        assert seed_metrics["diag/beta_q10"] <= seed_metrics["diag/beta_q50"] <= seed_metrics["diag/beta_q90"]
        assert seed_metrics["diag/sample_abs_bias"] >= abs(seed_metrics["diag/sample_bias"])


# -- the precision of the sample path ---------------------------------------------------------------


def test_fp32_linear_in_blocks_equals_one_fp32_matmul():
    """bf16 rows converted block by block (ragged last block) give the fp32 matmul of the whole."""
    g = torch.Generator().manual_seed(0)
    x = torch.randn(1234, 64, generator=g).bfloat16()
    weight, bias = torch.randn(64, 1, generator=g), torch.randn(1, generator=g)
    want = torch.addmm(bias, x.float(), weight)
    got = fp32_linear(x, bias, weight, block=100)
    assert got.dtype == torch.float32 and got.shape == (1234, 1)
    torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-5)
    assert torch.equal(fp32_linear(x.float(), bias, weight), want)
