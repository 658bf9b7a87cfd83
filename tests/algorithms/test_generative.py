"""Transition models for the generative-model ablation: contract, sampler math, exact likelihood, learning."""

import math

import pytest
import torch

from robustbench_rl.algorithms.common import Batch
from robustbench_rl.algorithms.dr_sac import DRSAC, DRSACConfig
from robustbench_rl.algorithms.generative import (
    GENERATIVE_MODELS,
    TransitionDiffusion,
    TransitionFlow,
    beta_schedule,
    make_generative_model,
)


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny nets run fastest on one thread, and the suite shares two cores."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def gaussian_transitions(n: int, generator: torch.Generator, noise: float = 0.1) -> Batch:
    """s ~ N(0, I_2), a ~ U[-1, 1]^2, s' = s + a / 2 + noise * N(0, I_2)."""
    s = torch.randn(n, 2, generator=generator)
    a = torch.rand(n, 2, generator=generator) * 2 - 1
    s_next = s + 0.5 * a + noise * torch.randn(n, 2, generator=generator)
    return Batch(s, a, torch.zeros(n, 1), s_next, torch.zeros(n, 1))


def random_batch(obs_dim: int, act_dim: int, n: int = 8, seed: int = 0) -> Batch:
    g = torch.Generator().manual_seed(seed)
    s, a = torch.randn(n, obs_dim, generator=g), torch.rand(n, act_dim, generator=g) * 2 - 1
    return Batch(s, a, torch.zeros(n, 1), s + 0.3 * torch.randn(n, obs_dim, generator=g), torch.zeros(n, 1))


def randomize_output_layers(flow: TransitionFlow, std: float = 0.3, seed: int = 0) -> None:
    """Move a flow off its identity initialization, so the likelihood tests see real couplings."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for net in [flow.base, *flow.couplings]:
            for p in net[-1].parameters():
                p.copy_(std * torch.randn(p.shape, generator=g))


# -- contract: every registered model -------------------------------------------------------------


@pytest.mark.parametrize("kind", sorted(GENERATIVE_MODELS))
def test_shapes_loss_and_seeded_determinism(kind):
    torch.manual_seed(0)
    model = make_generative_model(kind, obs_dim=3, act_dim=1, latent_dim=4, hidden=16, hidden_layers=1)
    batch = random_batch(3, 1)
    rng = torch.get_rng_state()

    loss = model.loss(batch, torch.Generator().manual_seed(0))
    assert loss.shape == () and torch.isfinite(loss)
    assert torch.equal(loss, model.loss(batch, torch.Generator().manual_seed(0)))
    loss.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.parameters())

    with torch.no_grad():
        x1 = model.sample_next(batch.observations, batch.actions, 5, torch.Generator().manual_seed(1))
        x2 = model.sample_next(batch.observations, batch.actions, 5, torch.Generator().manual_seed(1))
        x3 = model.sample_next(batch.observations, batch.actions, 5, torch.Generator().manual_seed(2))
    assert x1.shape == (8, 5, 3) and torch.isfinite(x1).all()
    assert torch.equal(x1, x2) and not torch.equal(x1, x3)
    assert torch.equal(rng, torch.get_rng_state()), "every draw must come from the generator"


@pytest.mark.parametrize("cls", [TransitionDiffusion, TransitionFlow])
def test_one_dimensional_state(cls):
    model = cls(1, 2, 3, 16, 1)
    batch = random_batch(1, 2)
    assert torch.isfinite(model.loss(batch, torch.Generator().manual_seed(0)))
    with torch.no_grad():
        assert model.sample_next(batch.observations, batch.actions, 4, torch.Generator()).shape == (8, 4, 1)


@pytest.mark.parametrize("cls", [TransitionDiffusion, TransitionFlow])
def test_normalizer_is_fitted_once_and_saved(cls):
    model = cls(2, 2, 3, 16, 1)
    first = gaussian_transitions(256, torch.Generator().manual_seed(0))
    model.loss(first, torch.Generator().manual_seed(0))
    residual = first.next_observations - first.observations
    torch.testing.assert_close(model.normalizer.shift, residual.mean(0))
    torch.testing.assert_close(model.normalizer.scale, residual.std(0))
    model.loss(random_batch(2, 2, seed=1), torch.Generator().manual_seed(0))  # a different batch: no refit
    torch.testing.assert_close(model.normalizer.shift, residual.mean(0))

    clone = cls(2, 2, 3, 16, 1)
    clone.load_state_dict(model.state_dict())
    with torch.no_grad():
        args = (first.observations[:4], first.actions[:4], 3)
        assert torch.equal(model.sample_next(*args, torch.Generator().manual_seed(0)),
                           clone.sample_next(*args, torch.Generator().manual_seed(0)))


def test_registry_names_the_valid_kinds():
    assert set(GENERATIVE_MODELS) == {"vae", "vae_means", "diffusion", "flow"}
    with pytest.raises(ValueError, match="unknown generative model 'gan'.*vae, vae_means, diffusion, flow"):
        make_generative_model("gan", 3, 1, 5, 16, 1)


@pytest.mark.parametrize("kind", ["vae_means", "diffusion", "flow"])
def test_swaps_into_drsac(kind):
    config = DRSACConfig(hidden=16, hidden_layers=1, batch_size=32, n_next_samples=7, vae_hidden=16,
                         vae_hidden_layers=1, vae_lr=1e-3, generative_model=kind)
    agent = DRSAC(3, 1, config, seed=0)
    assert type(agent.vae[0]) is GENERATIVE_MODELS[kind]
    batch = random_batch(3, 1, n=32)
    before = [p.detach().clone() for p in agent.vae.parameters()]
    for _ in range(3):
        metrics = agent.update(batch)
    assert all(math.isfinite(v) for v in metrics.values())
    assert any(not torch.equal(b, p) for b, p in zip(before, agent.vae.parameters()))


# -- diffusion: the sampler's math ------------------------------------------------------------------


@pytest.mark.parametrize("schedule", ["linear", "cosine"])
def test_beta_schedules_are_valid_and_unknown_one_is_refused(schedule):
    betas = beta_schedule(10, schedule)
    alpha_bars = torch.cumprod(1 - betas, 0)
    assert ((betas > 0) & (betas <= 0.999)).all()
    assert (alpha_bars.diff() < 0).all() and alpha_bars[0] > 0.9 and alpha_bars[-1] < 0.01
    with pytest.raises(ValueError, match="valid: 'cosine', 'linear'"):
        TransitionDiffusion(2, 1, 4, 16, 1, schedule="quadratic")


def reverse_chain_std(model: TransitionDiffusion, sd: float) -> float:
    """Std of the DDPM chain's output with the exact denoiser of x0 ~ N(0, sd^2), by the posterior-mean form.

    x_{k-1} = c1 E[x0 | x_k] + c2 x_k + sigma_k z, with c1, c2 the coefficients of q(x_{k-1} | x_k, x0)
    (Ho et al. eq. 7) and E[x0 | x_k] = sqrt(abar) sd^2 / (abar sd^2 + 1 - abar) x_k; linear-Gaussian,
    so the variance follows in closed form, step by step.
    """
    alpha_bars = model.alpha_bars.double()
    var = 1.0
    for k in reversed(range(model.n_timesteps)):
        ab, ab_prev = alpha_bars[k].item(), (alpha_bars[k - 1].item() if k > 0 else 1.0)
        beta = 1 - ab / ab_prev
        c1, c2 = math.sqrt(ab_prev) * beta / (1 - ab), math.sqrt(1 - beta) * (1 - ab_prev) / (1 - ab)
        gain = c1 * math.sqrt(ab) * sd**2 / (ab * sd**2 + 1 - ab) + c2
        var = gain**2 * var + (beta if k > 0 else 0.0)
    return math.sqrt(var)


@pytest.mark.parametrize(("schedule", "sd"), [("linear", 0.32), ("cosine", 0.32), ("linear", 0.0), ("linear", 1.0)])
def test_sampler_with_exact_denoiser_reproduces_a_gaussian(schedule, sd):
    """The eps-form sampler against an independent closed form, with the exact denoiser plugged in."""
    model = TransitionDiffusion(2, 1, 4, 16, 1, schedule=schedule)
    mu = torch.tensor([0.5, -1.0])

    def exact_noise(x_t, h_sa, k):
        ab = model.alpha_bars[k]
        x0_mean = mu + ab.sqrt() * sd**2 * (x_t - ab.sqrt() * mu) / (ab * sd**2 + 1 - ab)
        return (x_t - ab.sqrt() * x0_mean) / (1 - ab).sqrt()

    model.predict_noise = exact_noise
    obs = torch.tensor([[1.0, 2.0], [-3.0, 0.0]])
    with torch.no_grad():
        x = model.sample_next(obs, torch.zeros(2, 1), 20000, torch.Generator().manual_seed(0)) - obs.unsqueeze(1)
    expected_std = reverse_chain_std(model, sd)
    torch.testing.assert_close(x.mean(1), mu.expand(2, 2), atol=0.03, rtol=0)
    torch.testing.assert_close(x.std(1), torch.full((2, 2), expected_std), atol=0.01 + 0.02 * expected_std, rtol=0)
    # with sigma_k^2 = beta_k the few-step sampler keeps the spread within 10% (the posterior variance loses 30%)
    assert abs(expected_std - sd) <= 0.1 * sd + 1e-6


# -- flow: exact likelihood --------------------------------------------------------------------------


def test_flow_inverse_undoes_forward():
    torch.manual_seed(0)
    flow = TransitionFlow(3, 1, 1, 16, 1).double()
    randomize_output_layers(flow, std=1.0)
    obs, act = (t.double() for t in random_batch(3, 1)[:2])
    u = torch.randn(8, 1, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    x = flow.forward_flow(u, obs, act)
    assert not torch.allclose(x, u, atol=0.1)
    u_back, _ = flow.inverse_flow(x.squeeze(1), obs, act)
    torch.testing.assert_close(u_back, u.squeeze(1))


def test_flow_log_prob_is_the_change_of_variables():
    """log p(s') = log N(u(s')) + log|det du/ds'|, the Jacobian from autograd, per row."""
    torch.manual_seed(0)
    flow = TransitionFlow(3, 2, 1, 16, 1).double()
    randomize_output_layers(flow, std=1.0)
    with torch.no_grad():
        flow.normalizer.shift.copy_(torch.tensor([0.1, -0.2, 0.3]))
        flow.normalizer.scale.copy_(torch.tensor([0.5, 2.0, 1.5]))
    batch = random_batch(3, 2, n=5)
    obs, act, s_next = (t.double() for t in (batch.observations, batch.actions, batch.next_observations))
    log_p = flow.log_prob(obs, act, s_next)
    for i in range(5):
        def to_latent(y, i=i):
            return flow.inverse_flow(flow.normalizer.normalize(obs[i : i + 1], y.unsqueeze(0)), obs[i : i + 1],
                                     act[i : i + 1])[0].squeeze(0)

        jac = torch.autograd.functional.jacobian(to_latent, s_next[i])
        u = to_latent(s_next[i])
        expected = -0.5 * (u.pow(2).sum() + 3 * math.log(2 * math.pi)) + torch.linalg.slogdet(jac)[1]
        torch.testing.assert_close(log_p[i], expected)


@pytest.mark.parametrize("obs_dim", [1, 2])
def test_flow_density_integrates_to_one(obs_dim):
    torch.manual_seed(0)
    flow = TransitionFlow(obs_dim, 1, 1, 16, 1).double()
    randomize_output_layers(flow, std=0.5)
    n = 4001 if obs_dim == 1 else 401
    axis = torch.linspace(-8, 8, n, dtype=torch.float64)
    grid = torch.stack(torch.meshgrid(*[axis] * obs_dim, indexing="ij"), -1).reshape(-1, obs_dim)
    for a in (-0.7, 0.9):
        obs = torch.full((len(grid), obs_dim), 0.3, dtype=torch.float64)
        act = torch.full((len(grid), 1), a, dtype=torch.float64)
        with torch.no_grad():
            density = flow.log_prob(obs, act, grid).exp()
        integral = density.sum() * (axis[1] - axis[0]) ** obs_dim
        assert abs(integral.item() - 1.0) < 1e-3


def test_flow_starts_as_the_normalizer_gaussian():
    flow = TransitionFlow(2, 2, 1, 16, 1)
    batch = gaussian_transitions(256, torch.Generator().manual_seed(0))
    nll = flow.loss(batch)
    normal = torch.distributions.Normal(batch.observations + flow.normalizer.shift, flow.normalizer.scale)
    torch.testing.assert_close(nll, -normal.log_prob(batch.next_observations).sum(-1).mean())


# -- learning --------------------------------------------------------------------------------------------


def sampled_moments(model, seed: int = 1) -> tuple[float, torch.Tensor]:
    """(mean distance of the sample mean from s + a / 2, sample std per point and dimension) at 16 (s, a)."""
    g = torch.Generator().manual_seed(seed)
    s, a = torch.randn(16, 2, generator=g), torch.rand(16, 2, generator=g) * 2 - 1
    with torch.no_grad():
        x = model.sample_next(s, a, 1000, g)
    return (x.mean(1) - (s + 0.5 * a)).norm(dim=-1).mean().item(), x.std(1)


def train(model, steps: int, lr: float = 1e-3) -> float:
    g = torch.Generator().manual_seed(0)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    for _ in range(steps):
        loss = model.loss(gaussian_transitions(256, g), g)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return loss.item()


@pytest.mark.slow
@pytest.mark.parametrize(("cls", "steps"), [(TransitionDiffusion, 800), (TransitionFlow, 300)])
def test_learns_a_conditional_gaussian(cls, steps):
    """s' = s + a / 2 + 0.1 eps: after a few hundred Adam steps the samples have the right mean and spread."""
    torch.manual_seed(0)
    model = cls(2, 2, 8, 64, 2)
    init_error, _ = sampled_moments(model)
    train(model, steps)
    error, std = sampled_moments(model)
    assert error < 0.05 and error < 0.2 * init_error, (error, init_error)
    assert ((std > 0.05) & (std < 0.2)).all(), std
    assert abs(std.mean().item() - 0.1) < 0.03, std.mean()


@pytest.mark.slow
def test_flow_likelihood_reaches_the_true_entropy():
    """The exact NLL of held-out transitions approaches the true conditional entropy, log(2 pi e 0.01)."""
    torch.manual_seed(0)
    flow = TransitionFlow(2, 2, 1, 32, 1)
    train(flow, 300)
    with torch.no_grad():
        nll = flow.loss(gaussian_transitions(4096, torch.Generator().manual_seed(99))).item()
    assert abs(nll - math.log(2 * math.pi * math.e * 0.01)) < 0.1, nll


# -- the VAE with the authors' loss: means over dimensions ---------------------------------------


def test_vae_means_loss_against_its_formula_and_the_sums():
    """mean((s'-s'_hat)^2) + mean(KL) written out from the layers, and its relation to eq. 28's sums."""
    torch.manual_seed(3)
    obs_dim, act_dim, latent = 3, 1, 5
    model = make_generative_model("vae_means", obs_dim, act_dim, latent, hidden=16, hidden_layers=2)
    linears = [m for m in model.encoder if isinstance(m, torch.nn.Linear)]
    relus = [m for m in model.encoder if isinstance(m, torch.nn.ReLU)]
    assert len(linears) == 3 and len(relus) == 1 and isinstance(model.encoder[1], torch.nn.ReLU)
    batch = random_batch(obs_dim, act_dim, n=64)
    s, a, s_next = batch.observations, batch.actions, batch.next_observations

    h = torch.relu(torch.cat([s, a, s_next], -1) @ linears[0].weight.T + linears[0].bias)
    h = h @ linears[1].weight.T + linears[1].bias  # no activation before the heads
    out = h @ linears[2].weight.T + linears[2].bias
    mu, logvar = out[:, :latent], out[:, latent:]
    eps = torch.randn(mu.shape, generator=torch.Generator().manual_seed(7))
    recon = model.decoder(torch.cat([s, a, mu + torch.exp(0.5 * logvar) * eps], -1))
    recon_mean = ((recon - s_next) ** 2).sum() / (64 * obs_dim)
    kl_mean = (-0.5 * (1 + logvar - mu**2 - logvar.exp())).sum() / (64 * latent)
    loss = model.loss(batch, torch.Generator().manual_seed(7))
    assert torch.allclose(loss, recon_mean + kl_mean, rtol=1e-5)
    # the sums of eq. 28 weigh the same two terms by obs_dim and latent_dim
    assert not torch.allclose(loss * obs_dim, recon_mean * obs_dim + kl_mean * latent, rtol=1e-3)


def test_vae_means_samples_like_the_vae_from_the_same_decoder():
    torch.manual_seed(0)
    sums = make_generative_model("vae", 3, 1, 5, hidden=16, hidden_layers=2)
    means = make_generative_model("vae_means", 3, 1, 5, hidden=16, hidden_layers=2)
    means.decoder.load_state_dict(sums.decoder.state_dict())
    batch = random_batch(3, 1, n=8)
    with torch.no_grad():
        x = sums.sample_next(batch.observations, batch.actions, 6, torch.Generator().manual_seed(4))
        y = means.sample_next(batch.observations, batch.actions, 6, torch.Generator().manual_seed(4))
    assert torch.equal(x, y)
