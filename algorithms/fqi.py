r"""FQI: the non-robust baseline of RFQI (Panaganti et al. 2022), built on BCQ.

Three learned pieces, as in the public RFQI code (github zaiyan-x/RFQI):

- a behavior VAE :math:`G_\omega(s, z) \to a` with encoder :math:`q(z|s,a) = N(\mu, \sigma^2)`
  (750-750, latent :math:`2\dim A`), loss

  .. math:: \tfrac{1}{A}\|a - \hat a\|^2 + \tfrac12 \cdot \tfrac{-1}{2L}\textstyle\sum_l
            (1 + \log\sigma_l^2 - \mu_l^2 - \sigma_l^2)

  (batch means, so recon + 0.5 KL); sampled with :math:`z \sim N(0, I)` clipped to [-0.5, 0.5];
- a perturbation actor :math:`\xi_\phi(s, a) = \mathrm{clip}(a + \Phi \tanh(f_\phi(s, a)), -1, 1)`,
  :math:`\Phi = 0.05` (400-300), trained by DPG: :math:`-Q_1(s, \xi_\phi(s, G_\omega(s, z)))`;
- twin critics :math:`Q_1, Q_2` (400-300) with targets :math:`\bar Q_i`, :math:`\bar\xi`, loss
  :math:`\sum_i (Q_i(s,a) - y)^2` (batch means) with

  .. math:: y = r + \gamma (1 - d) V(s'), \qquad
            V(s') = \max_{j \le 10}\ \lambda \min_i \bar Q_i(s', a_j) + (1 - \lambda) \max_i \bar Q_i(s', a_j),

  :math:`a_j = \bar\xi(s', G_\omega(s', z_j))`, :math:`\lambda = 0.75` (soft clipped double Q).

Acting: n actions per state from the VAE, perturbed, the argmax of :math:`Q_1`. RFQI
(:mod:`algorithms.rfqi`) replaces :math:`V(s')` in the target by its total-variation robust dual.

The FQI of the public code's ``train_fqi.py``, which the DR-SAC authors ran as their FQI baseline, is
PQL-BCQ (its ``fqi.py``, Liu et al. 2020): two options of this class give it.

- ``backup="ql"``: the candidates of :math:`V(s')` are the VAE's actions with Gaussian noise,
  :math:`a_j = \mathrm{clip}(G_\omega(s', z_j) + \sigma \epsilon_j, -1, 1)`, :math:`\sigma` = ``ql_noise``,
  in place of the target actor's perturbation (``backup="bcq"``, the default).
- ``state_filter=True``: a VAE of the states (750-750, latent :math:`2\dim S`), trained alone for the
  first ``state_vae_steps`` updates (one step on the batch's s, one on its s', as the public code)
  and frozen after, scores each next state by the mean over n latent draws of
  :math:`-\tfrac1S\|s' - \hat s'_j\|^2 - \tfrac12 \mathrm{KL}` (the KL a mean over latent dimensions) and
  weights the bootstrap by :math:`w = \sigma(100\,(\mathrm{score} - \beta))`:

  .. math:: y = r + \gamma (1 - d) \big( w\, V(s') + (1 - w)\, v_{min} \big).

  A next state the VAE reconstructs worse than :math:`\beta` is treated as off the data, valued :math:`v_{min}`.

Units: the formulas above are for actions in [-1, 1], the suite's normalized actions. With
``max_action`` M (default 1) the networks work in [-M, M] instead, as the public code works in the
env's units (Pendulum's [-2, 2]): the data's actions are multiplied by M, the VAE decodes
:math:`M \tanh`, :math:`\Phi` and :math:`\sigma` are fractions of M, the clips are at :math:`\pm M`,
and ``act`` divides by M. It is not a change of variables: the VAE's reconstruction error grows by
:math:`M^2` against the same KL, and the critic and the actor see actions M times as large.

Device: ``device="cuda"`` trains on a GPU (the paper's PQL-BCQ, 100 candidate actions and 100 state-VAE
draws for each of 1000 rows, is about 0.3 TFLOP a step: hours a thousand steps on one CPU core). The
networks are initialised on the CPU from the seed and then moved, so they start from the same weights
on every device; the random draws come from a generator on the device, so a GPU run is its own
sequence, deterministic for its seed on that device but not equal to the CPU's. ``state_dict`` holds
CPU tensors, so a run trained on a GPU loads and acts on a machine without one.
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from robustbench_rl.algorithms.common import Batch, EnsembleLinear, check_device, frozen_copy, polyak_update
from robustbench_rl.algorithms.protocol import AlgorithmDefaults

LOG_STD_MIN, LOG_STD_MAX = -4.0, 15.0  # the public code's clamp of the encoder's log std
LATENT_CLIP = 0.5  # z ~ N(0, I) clipped to [-0.5, 0.5] when sampling from the prior
TARGET_CHUNK = 1000  # rows per pass in the target's B x n candidate actions, on the CPU (a GPU takes them all)
BACKUPS = ("bcq", "ql")
FILTER_SHARPNESS = 100.0  # w = sigmoid(100 (score - beta)), the public code's constant


@dataclass(frozen=True)
class FQIConfig:
    actor_hidden: tuple[int, ...] = (400, 300)
    critic_hidden: tuple[int, ...] = (400, 300)
    vae_hidden: tuple[int, ...] = (750, 750)
    latent_dim: int | None = None  # None: 2 * dim(A)
    phi: float = 0.05  # perturbation scale Phi, a fraction of max_action
    # the bound of the actions the networks see: the suite's actions lie in [-1, 1], and with M the
    # learner works in [-M, M] (M a, as the public code does in the env's units, Pendulum's 2), acts a / M
    max_action: float = 1.0
    lmbda: float = 0.75  # lambda of the soft clipped double Q
    n_target_actions: int = 10  # VAE actions per next state in V(s')
    n_act_samples: int = 100  # VAE actions per state when acting (the public code's select_action)
    actor_lr: float = 6e-4
    critic_lr: float = 1e-3
    vae_lr: float = 1e-3  # the public code's Adam default
    adam_eps: float = 1e-6  # actor and critic optimizers (the VAE keeps Adam's 1e-8)
    gamma: float = 0.99
    tau: float = 0.005
    batch_size: int = 1000
    # PQL-BCQ, the public code's train_fqi.py (module docstring); the defaults are BCQ's target, no filter
    backup: str = "bcq"  # "bcq": V(s')'s candidates perturbed by the target actor; "ql": VAE actions + noise
    ql_noise: float = 0.0  # std of the "ql" candidates' Gaussian noise, a fraction of max_action
    state_filter: bool = False  # weight the bootstrap by the state VAE's score of s'
    filter_beta: float = -0.4  # the filter's threshold on the score (the public code's beta)
    vmin: float = 0.0  # the value given to a filtered-out next state
    state_vae_steps: int = 0  # state-VAE-only updates before the first critic update (with state_filter)
    state_vae_hidden: tuple[int, ...] = (750, 750)
    device: str = "cpu"  # where it trains: "cpu", "cuda" or "cuda:N" (module docstring)

    def __post_init__(self) -> None:
        check_device(self.device)
        if self.backup not in BACKUPS:
            raise ValueError(f"backup must be one of {', '.join(BACKUPS)}, got {self.backup!r}")
        if self.ql_noise < 0.0:
            raise ValueError(f"ql_noise must be >= 0, got {self.ql_noise}")
        if self.state_vae_steps < 0 or (self.state_vae_steps and not self.state_filter):
            raise ValueError(f"state_vae_steps must be >= 0 and needs state_filter, got {self.state_vae_steps}")
        for name in ("actor_hidden", "critic_hidden", "vae_hidden", "state_vae_hidden"):
            widths = tuple(int(w) for w in getattr(self, name))  # lists from JSON become tuples
            object.__setattr__(self, name, widths)
            if not widths or min(widths) < 1:
                raise ValueError(f"{name} must be a non-empty sequence of widths >= 1, got {widths}")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        if not 0.0 <= self.lmbda <= 1.0:
            raise ValueError(f"lmbda must be in [0, 1], got {self.lmbda}")
        if not 0.0 <= self.phi <= 2.0:
            raise ValueError(f"phi must be in [0, 2], got {self.phi}")
        if not (math.isfinite(self.max_action) and self.max_action > 0.0):
            raise ValueError(f"max_action must be a finite number > 0, got {self.max_action}")
        for name in ("n_target_actions", "n_act_samples", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.latent_dim is not None and self.latent_dim < 1:
            raise ValueError(f"latent_dim must be >= 1 or None, got {self.latent_dim}")
        for name in ("actor_lr", "critic_lr", "vae_lr", "adam_eps"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")


def chunks(rows: int, device: torch.device) -> range:
    """Start rows of the passes over ``rows`` candidate rows: TARGET_CHUNK at a time on the CPU, so
    that the 750-wide activations stay in cache; all at once on a GPU, where each pass is a launch."""
    step = TARGET_CHUNK if device.type == "cpu" else max(rows, 1)
    return range(0, rows, step)


def mlp_widths(in_dim: int, out_dim: int, widths: tuple[int, ...]) -> nn.Sequential:
    """``[in] + widths + [out]`` with ReLU between layers (the public code's 400-300 and 750-750).

    The ReLUs act in place (a Linear's backward does not need its output): fewer large allocations.
    """
    dims = [in_dim, *widths]
    layers: list[nn.Module] = []
    for d_in, d_out in zip(dims[:-1], dims[1:]):
        layers += [nn.Linear(d_in, d_out), nn.ReLU(inplace=True)]
    layers.append(nn.Linear(dims[-1], out_dim))
    return nn.Sequential(*layers)


class BehaviorVAE(nn.Module):
    """BCQ's conditional VAE of the behavior policy: q(z|s,a) and a decoder (s, z) -> a in [-M, M]."""

    def __init__(self, obs_dim: int, act_dim: int, latent_dim: int, widths: tuple[int, ...],
                 max_action: float = 1.0) -> None:
        super().__init__()
        self.encoder = mlp_widths(obs_dim + act_dim, 2 * latent_dim, widths)  # -> (mu, log sigma)
        self.decoder = mlp_widths(obs_dim + latent_dim, act_dim, widths)
        self.latent_dim, self.max_action = latent_dim, max_action

    def decode(self, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self.max_action * torch.tanh(self.decoder(torch.cat([obs, z], -1)))  # x 1.0 is exact

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """a = G(s, z), z ~ N(0, I) clipped to [-0.5, 0.5]; one action per row of ``obs [..., S]``."""
        z = torch.randn((*obs.shape[:-1], self.latent_dim), generator=generator, dtype=obs.dtype, device=obs.device)
        return self.decode(obs, z.clamp(-LATENT_CLIP, LATENT_CLIP))

    def loss(self, obs: torch.Tensor, act: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """recon + 0.5 KL, each a mean over batch and dimensions (the public code's scaling)."""
        mu, log_std = self.encoder(torch.cat([obs, act], -1)).chunk(2, dim=-1)
        log_std = log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        std = log_std.exp()
        eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)
        recon = self.decode(obs, mu + std * eps)
        recon_loss = F.mse_loss(recon, act)
        kl = -0.5 * (1.0 + 2.0 * log_std - mu.pow(2) - std.pow(2)).mean()
        return recon_loss + 0.5 * kl


class StateVAE(nn.Module):
    """PQL's VAE of the states: q(z|s) and a decoder z -> s (linear output), for the next-state filter."""

    def __init__(self, obs_dim: int, latent_dim: int, widths: tuple[int, ...]) -> None:
        super().__init__()
        self.encoder = mlp_widths(obs_dim, 2 * latent_dim, widths)  # -> (mu, log sigma)
        self.decoder = mlp_widths(latent_dim, obs_dim, widths)
        self.latent_dim = latent_dim

    def posterior(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, log_std = self.encoder(obs).chunk(2, dim=-1)
        return mu, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def loss(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """recon + 0.5 KL, each a mean over batch and dimensions (the public code's scaling)."""
        mu, log_std = self.posterior(obs)
        std = log_std.exp()
        eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)
        recon = self.decoder(mu + std * eps)
        kl = -0.5 * (1.0 + 2.0 * log_std - mu.pow(2) - std.pow(2)).mean()
        return F.mse_loss(recon, obs) + 0.5 * kl

    @torch.no_grad()
    def score(self, obs: torch.Tensor, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """Mean over n posterior draws of -(recon error, a mean over dims) - 0.5 KL (a mean over latent
        dims), per row: ``[B, S] -> [B, 1]``. The public code draws them on n copies of each row; the
        encoder is deterministic, so it runs once per row here, the decoder on the B * n draws."""
        mu, log_std = self.posterior(obs)
        std = log_std.exp()
        kl = -0.5 * (1.0 + 2.0 * log_std - mu.pow(2) - std.pow(2)).mean(-1, keepdim=True)  # [B, 1]
        eps = torch.randn((obs.shape[0], n, self.latent_dim), generator=generator, dtype=obs.dtype, device=obs.device)
        z = (mu.unsqueeze(1) + std.unsqueeze(1) * eps).reshape(-1, self.latent_dim)  # [B * n, L], a row's n adjacent
        target = torch.repeat_interleave(obs, n, dim=0)
        err = obs.new_empty(z.shape[0])
        for i in (starts := chunks(z.shape[0], obs.device)):
            j = i + starts.step
            err[i:j] = (self.decoder(z[i:j]) - target[i:j]).pow(2).mean(-1)
        return -err.reshape(obs.shape[0], n).mean(-1, keepdim=True) - 0.5 * kl


class PerturbationActor(nn.Module):
    """xi(s, a) = clip(a + phi M tanh(f(s, a)), -M, M): a small correction of a VAE action."""

    def __init__(self, obs_dim: int, act_dim: int, widths: tuple[int, ...], phi: float,
                 max_action: float = 1.0) -> None:
        super().__init__()
        self.net = mlp_widths(obs_dim + act_dim, act_dim, widths)
        self.phi, self.max_action = phi, max_action

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        m = self.max_action
        return (act + self.phi * m * torch.tanh(self.net(torch.cat([obs, act], -1)))).clamp(-m, m)


class TwinCritic(nn.Module):
    """Q_1, Q_2 as one vectorized ensemble of two MLPs (weights ``[2, in, out]``), any widths."""

    def __init__(self, obs_dim: int, act_dim: int, widths: tuple[int, ...]) -> None:
        super().__init__()
        dims = [obs_dim + act_dim, *widths, 1]
        self.layers = nn.ModuleList(EnsembleLinear(a, b, 2) for a, b in zip(dims[:-1], dims[1:]))

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        x = torch.cat([obs, act], -1).unsqueeze(0).expand(2, -1, -1)  # [2, B, S+A]
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = F.relu(x, inplace=True)
        return x  # [2, B, 1]

    def q1(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Q_1 alone ``[B, 1]`` (the actor's loss and action selection use only Q_1)."""
        x = torch.cat([obs, act], -1)
        for i, layer in enumerate(self.layers):
            x = torch.addmm(layer.bias[0], x, layer.weight[0])
            if i < len(self.layers) - 1:
                x = F.relu(x, inplace=True)
        return x


def to_cpu(x):
    """``x`` with every tensor in it (nested dicts, lists and tuples) on the CPU."""
    if isinstance(x, torch.Tensor):
        return x.cpu()
    if isinstance(x, dict):
        return {k: to_cpu(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(to_cpu(v) for v in x)
    return x


def soft_clipped_q(q: torch.Tensor, lmbda: float) -> torch.Tensor:
    """lambda min_i Q_i + (1 - lambda) max_i Q_i over the critic axis: ``[2, N, 1] -> [N, 1]``."""
    return lmbda * q.min(0).values + (1.0 - lmbda) * q.max(0).values


def critic_loss(q: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """sum_i mean (Q_i(s, a) - y)^2; q ``[2, B, 1]``, target ``[B, 1]``."""
    return (q - target.detach().unsqueeze(0)).pow(2).mean(dim=(1, 2)).sum()


def actor_loss(q1_perturbed: torch.Tensor) -> torch.Tensor:
    """DPG through the perturbation: -mean Q_1(s, xi(s, G(s, z)))."""
    return -q1_perturbed.mean()


class FQI(AlgorithmDefaults):
    """BCQ-style fitted Q iteration; the learner composes the losses above (one step of each per update)."""

    name = "fqi"

    def __init__(self, obs_dim: int, act_dim: int, config: FQIConfig, seed: int = 0) -> None:
        self.config, self.obs_dim, self.act_dim, self.seed = config, obs_dim, act_dim, seed
        self.device = torch.device(config.device)
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        c = config
        latent = 2 * act_dim if c.latent_dim is None else c.latent_dim
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.vae = BehaviorVAE(obs_dim, act_dim, latent, c.vae_hidden, c.max_action)
            self.actor = PerturbationActor(obs_dim, act_dim, c.actor_hidden, c.phi, c.max_action)
            self.critic = TwinCritic(obs_dim, act_dim, c.critic_hidden)
            self.state_vae = StateVAE(obs_dim, 2 * obs_dim, c.state_vae_hidden) if c.state_filter else None
            self._build_extra()
        for module in self._networks():
            module.to(self.device)
        self.actor_target = frozen_copy(self.actor)
        self.critic_target = frozen_copy(self.critic)
        self.vae_opt = torch.optim.Adam(self.vae.parameters(), lr=c.vae_lr)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=c.actor_lr, eps=c.adam_eps)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=c.critic_lr, eps=c.adam_eps)
        if self.state_vae is not None:
            self.state_vae_opt = torch.optim.Adam(self.state_vae.parameters(), lr=c.vae_lr)
        self.step = 0

    @classmethod
    def pretrain_steps(cls, config: FQIConfig) -> int:
        """The state VAE's updates, before the critic's (PQL-BCQ's ``max_vae_trn_step``)."""
        return config.state_vae_steps

    def _build_extra(self) -> None:
        """Hook for subclasses to build more networks under the same seeded init."""

    def _networks(self) -> list[nn.Module]:
        """The networks built from the seed (targets are copies of them); subclasses add theirs."""
        return [m for m in (self.vae, self.actor, self.critic, self.state_vae) if m is not None]

    @torch.no_grad()
    def next_state_value(self, next_obs: torch.Tensor) -> torch.Tensor:
        """V(s') = max over n VAE actions (perturbed by the target actor, or noised: ``backup``) of the
        soft-clipped twin Qbar: ``[B, 1]``.

        The B * n candidate rows go through the networks in chunks of TARGET_CHUNK rows, so that the
        750-wide activations stay in cache (row by row the same computation; the latents are drawn first).
        """
        n = self.config.n_target_actions
        obs = torch.repeat_interleave(next_obs, n, dim=0)  # [B * n, S], the n copies of a row adjacent
        z = torch.randn((obs.shape[0], self.vae.latent_dim), generator=self.generator, dtype=obs.dtype,
                        device=obs.device)
        z.clamp_(-LATENT_CLIP, LATENT_CLIP)
        q = obs.new_empty(obs.shape[0], 1)
        for i in (starts := chunks(obs.shape[0], obs.device)):
            j = i + starts.step
            o = obs[i:j]
            act = self.vae.decode(o, z[i:j])
            if self.config.backup == "bcq":
                act = self.actor_target(o, act)
            elif self.config.ql_noise > 0.0:
                noise = torch.randn(act.shape, generator=self.generator, dtype=act.dtype, device=act.device)
                m = self.config.max_action
                act = (act + self.config.ql_noise * m * noise).clamp_(-m, m)
            q[i:j] = soft_clipped_q(self.critic_target(o, act), self.config.lmbda)
        return q.reshape(next_obs.shape[0], n).max(-1, keepdim=True).values

    def q_target(self, batch: Batch) -> tuple[torch.Tensor, dict[str, float]]:
        """y = r + gamma (1 - terminated) V(s'); with the state filter, V(s') weighted against vmin."""
        c = self.config
        v_next = self.next_state_value(batch.next_observations)
        metrics = {"train/nominal_value": v_next.mean().item()}
        if c.state_filter:
            score = self.state_vae.score(batch.next_observations, c.n_target_actions, self.generator)
            w = torch.sigmoid(FILTER_SHARPNESS * (score - c.filter_beta))
            v_next = w * v_next + (1.0 - w) * c.vmin
            metrics.update({"train/state_score": score.mean().item(), "train/filter_weight": w.mean().item()})
        target = batch.rewards + c.gamma * (1.0 - batch.terminals) * v_next
        return target, metrics

    def _state_vae_update(self, batch: Batch) -> dict[str, float]:
        """One step on the batch's states, one on its next states (PQL-BCQ's ``train_vae``)."""
        losses = []
        for obs in (batch.observations, batch.next_observations):
            loss = self.state_vae.loss(obs, self.generator)
            self.state_vae_opt.zero_grad(set_to_none=True)
            loss.backward()
            self.state_vae_opt.step()
            losses.append(loss.item())
        self.step += 1
        return {"train/state_vae_loss": sum(losses) / 2}

    def update(self, batch: Batch) -> dict[str, float]:
        """One step of the VAE, the critics and the actor, then the target networks (the public code's order)."""
        c = self.config
        if self.step < c.state_vae_steps:
            return self._state_vae_update(batch)
        batch = batch._replace(actions=batch.actions * c.max_action)  # the networks' units (FQIConfig)
        loss_vae = self.vae.loss(batch.observations, batch.actions, self.generator)
        self.vae_opt.zero_grad(set_to_none=True)
        loss_vae.backward()
        self.vae_opt.step()

        target, metrics = self.q_target(batch)
        q = self.critic(batch.observations, batch.actions)
        loss_q = critic_loss(q, target)
        self.critic_opt.zero_grad(set_to_none=True)
        loss_q.backward()
        self.critic_opt.step()

        with torch.no_grad():
            sampled = self.vae.sample(batch.observations, self.generator)
        loss_pi = actor_loss(self.critic.q1(batch.observations, self.actor(batch.observations, sampled)))
        self.actor_opt.zero_grad(set_to_none=True)
        loss_pi.backward()  # also fills the critic's grads; its next zero_grad clears them
        self.actor_opt.step()

        polyak_update(self.critic_target, self.critic, c.tau)
        polyak_update(self.actor_target, self.actor, c.tau)
        self.step += 1
        metrics.update(
            {
                "train/vae_loss": loss_vae.item(),
                "train/critic_loss": loss_q.item(),
                "train/actor_loss": loss_pi.item(),
                "train/q_target_mean": target.mean().item(),
                "train/q_mean": q.mean().item(),
            }
        )
        return metrics

    @torch.inference_mode()
    def act(self, observations: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """Normalized actions in [-1, 1] for observations ``[N, S]``: the argmax of Q_1 over n perturbed VAE actions.

        BCQ's policy samples its candidates. ``deterministic=True`` draws them from latents fixed by the
        seed (the same n latents for every state), so the action is a function of the state alone;
        ``deterministic=False`` draws fresh latents from ``self.generator``.
        """
        observations = np.asarray(observations, dtype=np.float32)
        if observations.ndim == 1:
            return self.act(observations[None], deterministic)[0]
        obs = torch.as_tensor(observations, device=self.device)
        n_obs, n = obs.shape[0], self.config.n_act_samples
        latent = self.vae.latent_dim
        if deterministic:  # drawn on the CPU: the same latents on every device
            fixed = torch.Generator(device="cpu").manual_seed(self.seed)
            z = torch.randn((1, n, latent), generator=fixed, device="cpu").to(self.device).expand(n_obs, -1, -1)
        else:
            z = torch.randn((n_obs, n, latent), generator=self.generator, device=self.device)
        obs_rep = obs.unsqueeze(1).expand(-1, n, -1).reshape(n_obs * n, -1)  # [N * n, S]
        z = z.reshape(n_obs * n, latent).clamp(-LATENT_CLIP, LATENT_CLIP)
        act = self.actor(obs_rep, self.vae.decode(obs_rep, z))
        best = self.critic.q1(obs_rep, act).reshape(n_obs, n).argmax(-1)  # [N]
        chosen = act.reshape(n_obs, n, -1)[torch.arange(n_obs, device=self.device), best]
        return (chosen / self.config.max_action).cpu().numpy()

    def _modules(self) -> dict[str, nn.Module | torch.optim.Optimizer]:
        modules = {
            "vae": self.vae,
            "actor": self.actor,
            "critic": self.critic,
            "actor_target": self.actor_target,
            "critic_target": self.critic_target,
            "vae_opt": self.vae_opt,
            "actor_opt": self.actor_opt,
            "critic_opt": self.critic_opt,
        }
        if self.state_vae is not None:
            modules.update({"state_vae": self.state_vae, "state_vae_opt": self.state_vae_opt})
        return modules

    def state_dict(self) -> dict:
        """The whole state, its tensors on the CPU whatever the device (module docstring)."""
        state = {k: to_cpu(m.state_dict()) for k, m in self._modules().items()}
        state["step"] = self.step
        state["seed"] = self.seed  # fixes the latents of deterministic actions
        state["generator"] = self.generator.get_state()
        state["generator_device"] = self.device.type
        state["config"] = asdict(self.config)
        return state

    def _acting(self) -> dict[str, nn.Module]:
        """The modules ``act`` may use: every one but the optimizers and the target networks."""
        return {k: m for k, m in self._modules().items()
                if not isinstance(m, torch.optim.Optimizer) and not k.endswith("_target")}

    def policy_state_dict(self) -> dict:
        state = {k: to_cpu(m.state_dict()) for k, m in self._acting().items()}
        return {**state, "step": self.step, "seed": self.seed, "config": asdict(self.config)}

    def load_policy_state_dict(self, state: dict) -> None:
        state = copy.deepcopy(state)
        for k, m in self._acting().items():
            m.load_state_dict(state[k])
        self.step, self.seed = int(state["step"]), int(state["seed"])

    def load_state_dict(self, state: dict) -> None:
        state = copy.deepcopy(state)  # optimizers keep the loaded tensors: never alias the caller's
        for k, m in self._modules().items():
            m.load_state_dict(state[k])
        self.step = int(state["step"])
        self.seed = int(state["seed"])
        # a CUDA generator's state is not a CPU one's: a run trained on a GPU and loaded on the CPU (to
        # evaluate it: deterministic actions use no generator) keeps this model's own generator
        if state.get("generator_device", "cpu") == self.device.type:
            self.generator.set_state(state["generator"])
