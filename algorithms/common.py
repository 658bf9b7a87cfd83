"""Building blocks shared by the project's own algorithms.

Everything here sees shapes and tensors only: no env, no file layout. Shapes are noted as
``# [E, B, D]`` where E is an ensemble axis (critics), B the batch and D a feature size.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import nn
from torch.nn import functional as F


class Batch(NamedTuple):
    """A minibatch of transitions; actions are normalized to [-1, 1]."""

    observations: torch.Tensor  # [B, S]
    actions: torch.Tensor  # [B, A]
    rewards: torch.Tensor  # [B, 1]
    next_observations: torch.Tensor  # [B, S]
    terminals: torch.Tensor  # [B, 1], 1.0 where the episode terminated (not truncated)


def mlp(in_dim: int, out_dim: int, hidden: int, hidden_layers: int) -> nn.Sequential:
    """``[in] + [hidden] * hidden_layers + [out]`` with ReLU between layers."""
    dims = [in_dim] + [hidden] * hidden_layers
    layers: list[nn.Module] = []
    for d_in, d_out in zip(dims[:-1], dims[1:]):
        layers += [nn.Linear(d_in, d_out), nn.ReLU()]
    layers.append(nn.Linear(dims[-1], out_dim))
    return nn.Sequential(*layers)


class EnsembleLinear(nn.Module):
    """E independent linear layers as one weight tensor ``[E, in, out]`` (SAC-N style)."""

    def __init__(self, in_dim: int, out_dim: int, ensemble: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(ensemble, in_dim, out_dim))
        self.bias = nn.Parameter(torch.empty(ensemble, 1, out_dim))
        # the same init as nn.Linear, per member
        bound = 1.0 / math.sqrt(in_dim)
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # x: [E, B, in] -> [E, B, out]
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleMLP(nn.Module):
    """E MLPs evaluated in one batched matmul per layer."""

    def __init__(self, in_dim: int, out_dim: int, hidden: int, hidden_layers: int, ensemble: int) -> None:
        super().__init__()
        dims = [in_dim] + [hidden] * hidden_layers + [out_dim]
        self.layers = nn.ModuleList(EnsembleLinear(a, b, ensemble) for a, b in zip(dims[:-1], dims[1:]))
        self.ensemble = ensemble

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 2:  # [B, in] shared by every member
            x = x.unsqueeze(0).expand(self.ensemble, -1, -1)
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = F.relu(x)
        return x  # [E, B, out]


class EnsembleCritic(nn.Module):
    """n Q functions Q_i(s, a) as one vectorized ensemble."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, hidden_layers: int, n_critics: int) -> None:
        super().__init__()
        self.net = EnsembleMLP(obs_dim + act_dim, 1, hidden, hidden_layers, n_critics)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, act], dim=-1))  # [n, B, 1]


LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class TanhGaussianActor(nn.Module):
    """pi(a|s): a = tanh(mu + sigma * eps), the reparameterized squashed Gaussian of SAC."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, hidden_layers: int) -> None:
        super().__init__()
        self.trunk = mlp(obs_dim, 2 * act_dim, hidden, hidden_layers)
        self.act_dim = act_dim

    def forward(
        self, obs: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Sample a ~ pi(.|s) with its log-probability ``[..., 1]``."""
        mu, log_std = self.trunk(obs).chunk(2, dim=-1)
        log_std = log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)
        pre_tanh = mu + log_std.exp() * eps
        action = torch.tanh(pre_tanh)
        # log N(pre_tanh; mu, sigma) - sum log(1 - tanh^2), the latter in its stable form
        log_prob = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1, keepdim=True)
        log_prob = log_prob - (2 * (math.log(2) - pre_tanh - F.softplus(-2 * pre_tanh))).sum(-1, keepdim=True)
        return action, log_prob

    def mean_action(self, obs: torch.Tensor) -> torch.Tensor:
        mu, _ = self.trunk(obs).chunk(2, dim=-1)
        return torch.tanh(mu)


class TransitionVAE(nn.Module):
    """Conditional VAE of the nominal transition: q(z|s,a,s') and a decoder (s,a,z) -> s' (eq. 28)."""

    def __init__(self, obs_dim: int, act_dim: int, latent_dim: int, hidden: int, hidden_layers: int) -> None:
        super().__init__()
        self.encoder = mlp(2 * obs_dim + act_dim, 2 * latent_dim, hidden, hidden_layers)
        self.decoder = mlp(obs_dim + act_dim + latent_dim, obs_dim, hidden, hidden_layers)
        self.latent_dim = latent_dim

    def loss(self, batch: Batch, generator: torch.Generator | None = None) -> torch.Tensor:
        """``||s' - s'_hat||^2 + KL(q(z|s,a,s') || N(0, I))``, batch mean (eq. 28)."""
        s, a, s_next = batch.observations, batch.actions, batch.next_observations
        mu, logvar = self.encoder(torch.cat([s, a, s_next], -1)).chunk(2, dim=-1)
        logvar = logvar.clamp(-10.0, 10.0)
        eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)
        z = mu + (0.5 * logvar).exp() * eps
        recon = self.decoder(torch.cat([s, a, z], -1))
        recon_loss = (recon - s_next).pow(2).sum(-1)
        kl = 0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar).sum(-1)
        return (recon_loss + kl).mean()

    def sample_next(
        self, obs: torch.Tensor, act: torch.Tensor, m: int, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """m next states per (s, a) from the decoder with z ~ N(0, I): ``[B, m, S]``.

        The first decoder layer is linear in [s, a, z], so its (s, a) part is computed once per
        row and broadcast over the m latent draws.
        """
        first = self.decoder[0]
        assert isinstance(first, nn.Linear)
        b = obs.shape[0]
        sa_dim = obs.shape[-1] + act.shape[-1]
        w_sa, w_z = first.weight[:, :sa_dim], first.weight[:, sa_dim:]
        h_sa = torch.cat([obs, act], -1) @ w_sa.T + first.bias  # [B, H]
        z = torch.randn((b, m, self.latent_dim), generator=generator, dtype=obs.dtype, device=obs.device)
        h = h_sa.unsqueeze(1) + z @ w_z.T  # [B, m, H]
        return self.decoder[1:](h)  # [B, m, S]


@torch.no_grad()
def polyak_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """target <- tau * source + (1 - tau) * target."""
    for t, s in zip(target.parameters(), source.parameters()):
        t.lerp_(s, tau)


def frozen_copy(module: nn.Module) -> nn.Module:
    """A target network: a deep copy whose parameters take no gradient."""
    import copy

    target = copy.deepcopy(module)
    for p in target.parameters():
        p.requires_grad_(False)
    return target
