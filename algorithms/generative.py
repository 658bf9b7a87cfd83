r"""Generative models of the nominal transition p(s'|s,a) for DR-SAC's ablation (section C.3.2, Figures 9, 10).

Each model has :class:`~algorithms.common.TransitionVAE`'s interface, so DR-SAC can swap it in:
``Model(obs_dim, act_dim, latent_dim, hidden, hidden_layers)``, ``loss(batch, generator)`` (a scalar) and
``sample_next(obs, act, m, generator) -> [B, m, S]``, every random draw taken from ``generator``.

- :class:`TransitionDiffusion`: a conditional DDPM (Ho et al. 2020) with epsilon prediction,
  :math:`\mathcal L = E_{k, \epsilon} \|\epsilon - \epsilon_\theta(x_k, s, a, k)\|^2`,
  :math:`x_k = \sqrt{\bar\alpha_k} x_0 + \sqrt{1-\bar\alpha_k}\,\epsilon`.
- :class:`TransitionFlow`: a conditional RealNVP (Dinh et al. 2017) trained by exact maximum likelihood,
  :math:`\mathcal L = -E \log p(s'|s,a)`.

Both model the residual :math:`x = (s' - s - \mu) / \sigma` rather than s' itself, with a per-dimension shift
:math:`\mu` and scale :math:`\sigma` set from the first training batch (the data-dependent initialization of
Glow's ActNorm) and fixed afterwards: a standardized target suits the unit-variance noise of both models
whatever the scale of an env's state changes. They are buffers, so they travel with ``state_dict``.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from torch import nn

from robustbench_rl.algorithms.common import Batch, TransitionVAE, TransitionVAEMeans, mlp


class ResidualNormalizer(nn.Module):
    """x = (s' - s - shift) / scale, per dimension; shift and scale set once, from the first batch fitted."""

    def __init__(self, obs_dim: int) -> None:
        super().__init__()
        self.register_buffer("shift", torch.zeros(obs_dim))
        self.register_buffer("scale", torch.ones(obs_dim))
        self.register_buffer("fitted", torch.tensor(False))

    @torch.no_grad()
    def fit_once(self, residual: torch.Tensor) -> None:
        """Batch mean and std of the residual ``[B, S]``; a dimension that does not vary keeps scale 1."""
        if bool(self.fitted) or residual.shape[0] < 2:
            return
        std = residual.std(0)
        self.shift.copy_(residual.mean(0))
        self.scale.copy_(torch.where(std > 1e-6, std, torch.ones_like(std)))
        self.fitted.fill_(True)

    def normalize(self, obs: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        return (next_obs - obs - self.shift) / self.scale

    def denormalize(self, obs: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """obs ``[B, S]``, x ``[B, m, S]`` -> s' ``[B, m, S]``."""
        return obs.unsqueeze(1) + self.shift + self.scale * x


def split_first_layer(net: nn.Sequential, x_dim: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(W_x, W_c, b) of the first linear layer of a net whose input is ``[x, c]``.

    ``x @ W_x.T + (c @ W_c.T + b)`` equals the layer on ``[x, c]``; the conditioning part is computed
    once per (s, a) and broadcast over the m samples, as in ``TransitionVAE.sample_next``.
    """
    first = net[0]
    assert isinstance(first, nn.Linear)
    return first.weight[:, :x_dim], first.weight[:, x_dim:], first.bias


BetaSchedule = Literal["cosine", "linear"]


def beta_schedule(n_timesteps: int, schedule: BetaSchedule) -> torch.Tensor:
    r"""Noise variances :math:`\beta_1..\beta_T` (float64).

    ``cosine``: :math:`\bar\alpha(t) = \cos^2(\frac{t/T + s}{1 + s}\frac\pi2)`, s = 0.008, betas clipped at
    0.999 (Nichol & Dhariwal 2021). ``linear``: the variance-preserving SDE with a linear
    :math:`\beta(t)` from 0.1 to 10, discretized in T steps (Song et al. 2021), the schedule that
    Diffusion-QL (Wang et al. 2023) uses with few steps.
    """
    t = torch.arange(n_timesteps + 1, dtype=torch.float64)
    if schedule == "cosine":
        s = 0.008
        f = torch.cos((t / n_timesteps + s) / (1 + s) * math.pi / 2).pow(2)
        return (1.0 - f[1:] / f[:-1]).clamp(max=0.999)
    if schedule == "linear":
        b_min, b_max, k = 0.1, 10.0, t[1:]
        return 1.0 - torch.exp(-b_min / n_timesteps - 0.5 * (b_max - b_min) * (2 * k - 1) / n_timesteps**2)
    raise ValueError(f"unknown beta schedule {schedule!r}; valid: 'cosine', 'linear'")


class TransitionDiffusion(nn.Module):
    r"""Conditional DDPM of the standardized residual x0 = (s' - s - shift) / scale given (s, a).

    Forward process :math:`x_k = \sqrt{\bar\alpha_k} x_0 + \sqrt{1 - \bar\alpha_k}\,\epsilon`; the denoiser
    :math:`\epsilon_\theta` is ``mlp`` on ``[x_k, s, a, e_k]`` with a learned embedding :math:`e_k` of the
    step, of size ``latent_dim`` (the only use of ``latent_dim`` here). Ancestral sampling (Ho et al. 2020,
    Algorithm 2) from :math:`x_T \sim N(0, I)`:

    .. math::
        x_{k-1} = \frac{1}{\sqrt{\alpha_k}}
        \Big(x_k - \frac{\beta_k}{\sqrt{1-\bar\alpha_k}}\epsilon_\theta(x_k, s, a, k)\Big) + \sigma_k z,
        \qquad \sigma_k^2 = \beta_k,

    with no noise at the last step. Of Ho et al.'s two variances, :math:`\beta_k` is the one that keeps the
    spread with few steps: with 10 steps and the exact denoiser, a Gaussian of std 0.32 (in standardized
    units) comes out with std 0.32, against 0.21 for the posterior variance :math:`\tilde\beta_k`; both give a
    point mass exactly. The default ``linear`` schedule also keeps :math:`\alpha_T` away from 0, where
    the cosine one (clipped at :math:`\beta = 0.999`) multiplies the first step's error by
    :math:`1/\sqrt{\alpha_T} \approx 32`. All B x m chains run as one batch per step, so a call costs
    ``n_timesteps`` denoiser evaluations on B x m rows (a VAE costs one).
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        latent_dim: int,
        hidden: int,
        hidden_layers: int,
        n_timesteps: int = 10,
        schedule: BetaSchedule = "linear",
    ) -> None:
        super().__init__()
        if n_timesteps < 1 or latent_dim < 1:
            raise ValueError(f"n_timesteps and latent_dim must be >= 1, got {n_timesteps}, {latent_dim}")
        betas = beta_schedule(n_timesteps, schedule)
        alphas = 1.0 - betas
        alpha_bars = torch.cumprod(alphas, 0)
        self.register_buffer("alpha_bars", alpha_bars.float())
        # the sampler's constants, per step k = 0..T-1 (paper index k + 1)
        self._mean_coef = (betas / (1.0 - alpha_bars).sqrt()).tolist()
        self._inv_sqrt_alpha = (1.0 / alphas.sqrt()).tolist()
        self._sigma = betas.sqrt().tolist()
        self.normalizer = ResidualNormalizer(obs_dim)
        self.time_embedding = nn.Embedding(n_timesteps, latent_dim)
        self.denoiser = mlp(2 * obs_dim + act_dim + latent_dim, obs_dim, hidden, hidden_layers)
        self.obs_dim, self.latent_dim, self.n_timesteps, self.schedule = obs_dim, latent_dim, n_timesteps, schedule

    def _conditioning(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """The first layer's pre-activation from (s, a), bias included: ``[B, H]``."""
        _, w_c, bias = split_first_layer(self.denoiser, self.obs_dim)
        return torch.cat([obs, act], -1) @ w_c[:, : -self.latent_dim].T + bias

    def predict_noise(self, x_t: torch.Tensor, h_sa: torch.Tensor, k: int | torch.Tensor) -> torch.Tensor:
        """epsilon_theta(x_k, s, a, k): x_t ``[..., S]``, h_sa from ``_conditioning`` broadcastable to ``[..., H]``,
        k a step index (0-based) or one per row ``[B]``."""
        w_x, w_c, _ = split_first_layer(self.denoiser, self.obs_dim)
        h_time = self.time_embedding.weight[k] @ w_c[:, -self.latent_dim :].T
        return self.denoiser[1:](x_t @ w_x.T + (h_sa + h_time))  # the small sum first: one pass over [B, m, H]

    def loss(self, batch: Batch, generator: torch.Generator | None = None) -> torch.Tensor:
        """``||eps - eps_theta(x_k, s, a, k)||^2`` with k uniform over the steps, batch mean (Ho et al. eq. 14)."""
        s, a = batch.observations, batch.actions
        self.normalizer.fit_once(batch.next_observations - s)
        x0 = self.normalizer.normalize(s, batch.next_observations)  # [B, S]
        k = torch.randint(0, self.n_timesteps, (x0.shape[0],), generator=generator, device=x0.device)
        eps = torch.randn(x0.shape, generator=generator, dtype=x0.dtype, device=x0.device)
        alpha_bar = self.alpha_bars[k].unsqueeze(-1)  # [B, 1]
        x_t = alpha_bar.sqrt() * x0 + (1.0 - alpha_bar).sqrt() * eps
        eps_hat = self.predict_noise(x_t, self._conditioning(s, a), k)
        return (eps_hat - eps).pow(2).sum(-1).mean()

    def sample_next(
        self, obs: torch.Tensor, act: torch.Tensor, m: int, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """m next states per (s, a) by ancestral sampling, all B x m chains at once: ``[B, m, S]``."""
        b = obs.shape[0]
        h_sa = self._conditioning(obs, act).unsqueeze(1)  # [B, 1, H]
        x = torch.randn((b, m, self.obs_dim), generator=generator, dtype=obs.dtype, device=obs.device)
        for k in reversed(range(self.n_timesteps)):
            eps_hat = self.predict_noise(x, h_sa, k)  # [B, m, S]
            x = self._inv_sqrt_alpha[k] * (x - self._mean_coef[k] * eps_hat)
            if k > 0:
                x = x + self._sigma[k] * torch.randn(x.shape, generator=generator, dtype=x.dtype, device=x.device)
        return self.normalizer.denormalize(obs, x)


def soft_clamp(x: torch.Tensor, bound: float) -> torch.Tensor:
    """bound * tanh(x / bound): the identity near 0, smooth, within (-bound, bound)."""
    return bound * torch.tanh(x / bound)


def coupling_masks(obs_dim: int, n_couplings: int) -> torch.Tensor:
    """``[K, S]``, 1 on the dimensions a coupling passes through (and conditions on), 0 on those it transforms.

    The masks cycle through even/odd indices and first/second half, so that every pair of dimensions
    conditions on each other directly. With one dimension nothing is passed through: each coupling is
    then an affine map conditioned on (s, a) alone, and the flow is a conditional Gaussian.
    """
    idx = torch.arange(obs_dim)
    if obs_dim == 1:
        return torch.zeros(n_couplings, 1)
    half = obs_dim // 2
    cycle = [idx % 2 == 0, idx % 2 == 1, idx < half, idx >= half]
    return torch.stack([cycle[k % 4] for k in range(n_couplings)]).float()


class TransitionFlow(nn.Module):
    r"""Conditional RealNVP of the standardized residual x = (s' - s - shift) / scale given (s, a).

    The generative map :math:`u \sim N(0, I) \mapsto x` is a conditional affine base layer
    :math:`x = \mu(s,a) + e^{\ell(s,a)} \odot u` followed by K affine couplings
    :math:`x \leftarrow x \odot e^{\ell_k} + t_k` on the dimensions that mask k transforms, with
    :math:`(\ell_k, t_k)` an ``mlp`` of ``[mask_k * x, s, a]``. Log-scales are soft-clamped to
    ``(-max_log_scale, max_log_scale)`` and every last layer starts at zero, so the flow starts as the
    identity: :math:`s' \sim N(s + shift, scale^2)`. The clamp also bounds how far a deterministic
    transition (Pendulum's) can shrink the density, so the NLL stays bounded below. Exact log-likelihood by
    change of variables,

    .. math::
        \log p(s'|s,a) = \log N(u; 0, I) - \sum_{\text{layers}} \textstyle\sum_i \ell_i - \sum_i \log scale_i .

    ``latent_dim`` is not used (the latent of a flow has the dimension of s'); it is kept for the
    common constructor.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        latent_dim: int,
        hidden: int,
        hidden_layers: int,
        n_couplings: int = 4,
        max_log_scale: float = 3.0,
    ) -> None:
        super().__init__()
        if n_couplings < 0 or max_log_scale <= 0:
            raise ValueError(f"need n_couplings >= 0 and max_log_scale > 0, got {n_couplings}, {max_log_scale}")
        self.normalizer = ResidualNormalizer(obs_dim)
        self.base = mlp(obs_dim + act_dim, 2 * obs_dim, hidden, hidden_layers)
        self.couplings = nn.ModuleList(
            mlp(2 * obs_dim + act_dim, 2 * obs_dim, hidden, hidden_layers) for _ in range(n_couplings)
        )
        for net in [self.base, *self.couplings]:
            nn.init.zeros_(net[-1].weight)
            nn.init.zeros_(net[-1].bias)
        self.register_buffer("masks", coupling_masks(obs_dim, n_couplings))
        self.obs_dim, self.latent_dim, self.max_log_scale = obs_dim, latent_dim, max_log_scale

    def _conditioning(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, list]:
        """Base (mu, log-scale) ``[B, S]`` each and every coupling's (s, a) pre-activation ``[B, H]``."""
        sa = torch.cat([obs, act], -1)
        mu, log_scale = self.base(sa).chunk(2, dim=-1)
        h_sa = []
        for net in self.couplings:
            _, w_c, bias = split_first_layer(net, self.obs_dim)
            h_sa.append(sa @ w_c.T + bias)
        return mu, soft_clamp(log_scale, self.max_log_scale), h_sa

    def _coupling(self, k: int, x: torch.Tensor, h_sa: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(log-scale, shift) of coupling k, zero on the dimensions it passes through."""
        net, mask = self.couplings[k], self.masks[k]
        w_x, _, _ = split_first_layer(net, self.obs_dim)
        log_scale, shift = net[1:]((x * mask) @ w_x.T + h_sa).chunk(2, dim=-1)
        return soft_clamp(log_scale, self.max_log_scale) * (1 - mask), shift * (1 - mask)

    def forward_flow(self, u: torch.Tensor, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """u ``[B, m, S]`` -> x ``[B, m, S]`` (standardized residual)."""
        mu, base_log_scale, h_sa = self._conditioning(obs, act)
        x = mu.unsqueeze(1) + base_log_scale.exp().unsqueeze(1) * u
        for k in range(len(self.couplings)):
            log_scale, shift = self._coupling(k, x, h_sa[k].unsqueeze(1))
            x = x * log_scale.exp() + shift
        return x

    def inverse_flow(self, x: torch.Tensor, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x ``[B, S]`` -> (u ``[B, S]``, log|det du/dx| ``[B]``)."""
        mu, base_log_scale, h_sa = self._conditioning(obs, act)
        log_det = -base_log_scale.sum(-1)
        for k in reversed(range(len(self.couplings))):
            log_scale, shift = self._coupling(k, x, h_sa[k])  # the passed-through part of x is unchanged
            x = (x - shift) * (-log_scale).exp()
            log_det = log_det - log_scale.sum(-1)
        return (x - mu) * (-base_log_scale).exp(), log_det

    def log_prob(self, obs: torch.Tensor, act: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        """log p(s'|s, a) ``[B]``, exact."""
        u, log_det = self.inverse_flow(self.normalizer.normalize(obs, next_obs), obs, act)
        log_normal = -0.5 * (u.pow(2) + math.log(2 * math.pi)).sum(-1)
        return log_normal + log_det - self.normalizer.scale.log().sum()

    def loss(self, batch: Batch, generator: torch.Generator | None = None) -> torch.Tensor:
        """Negative log-likelihood -log p(s'|s,a), batch mean; deterministic (``generator`` is unused)."""
        self.normalizer.fit_once(batch.next_observations - batch.observations)
        return -self.log_prob(batch.observations, batch.actions, batch.next_observations).mean()

    def sample_next(
        self, obs: torch.Tensor, act: torch.Tensor, m: int, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """m next states per (s, a): u ~ N(0, I) through the generative map, ``[B, m, S]``."""
        u = torch.randn((obs.shape[0], m, self.obs_dim), generator=generator, dtype=obs.dtype, device=obs.device)
        return self.normalizer.denormalize(obs, self.forward_flow(u, obs, act))


GENERATIVE_MODELS: dict[str, type[nn.Module]] = {
    "vae": TransitionVAE,
    "vae_means": TransitionVAEMeans,  # the authors' loss (means over dimensions) and encoder
    "diffusion": TransitionDiffusion,
    "flow": TransitionFlow,
}


def make_generative_model(
    kind: str, obs_dim: int, act_dim: int, latent_dim: int, hidden: int, hidden_layers: int
) -> nn.Module:
    """The transition model registered as ``kind``, with its default options."""
    if kind not in GENERATIVE_MODELS:
        raise ValueError(f"unknown generative model {kind!r}; valid kinds: {', '.join(GENERATIVE_MODELS)}")
    return GENERATIVE_MODELS[kind](obs_dim, act_dim, latent_dim, hidden, hidden_layers)
