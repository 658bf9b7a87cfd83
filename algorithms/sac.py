r"""SAC-N with a V network (SAC-v1), the non-robust baseline of DR-SAC (section 3.3, appendix A.2).

Losses, with n critics :math:`Q_i`, their targets :math:`\bar Q_i`, V network :math:`V_\psi` and its
target :math:`\bar V`:

- V (24):      :math:`\tfrac12 (V(s) - [\min_i \bar Q_i(s, a) - \alpha \log\pi(a|s)])^2,\ a \sim \pi`
- Q:           :math:`\tfrac12 \sum_i (Q_i(s,a) - [r + \gamma (1 - d) \bar V(s')])^2`
- actor (26):  :math:`\alpha \log\pi(f(\epsilon;s)|s) - \min_i \bar Q_i(s, f(\epsilon;s))`
- alpha (27):  :math:`-\alpha (\log\pi(a|s) + \bar{\mathcal H})`

``use_v_network=False`` is the ablation of section C.3.3: the Q target becomes
:math:`r + \gamma (1-d) (\min_i \bar Q_i(s', a') - \alpha \log\pi(a'|s'))`, :math:`a' \sim \pi(s')`.
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from algorithms.common import Batch, EnsembleCritic, TanhGaussianActor, frozen_copy, mlp, polyak_update


@dataclass(frozen=True)
class SACConfig:
    hidden: int = 256
    hidden_layers: int = 2  # the authors' `[256, 256] * layers` with layers=1
    n_critics: int = 2
    lr: float = 5e-4  # lambda_psi: V, Q, actor and alpha (Table 2)
    gamma: float = 0.99
    tau: float = 0.005
    init_alpha: float = 0.12
    target_entropy: float | None = None  # None: -dim(A)
    use_v_network: bool = True
    batch_size: int = 256

    def __post_init__(self) -> None:
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        for name in ("hidden", "hidden_layers", "n_critics", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.lr <= 0 or self.init_alpha <= 0:
            raise ValueError("lr and init_alpha must be > 0")


def v_loss(v: torch.Tensor, q_pi_min: torch.Tensor, alpha: torch.Tensor, log_prob: torch.Tensor) -> torch.Tensor:
    """Eq. 24: 1/2 (V(s) - [min_i Qbar_i(s, a) - alpha log pi(a|s)])^2."""
    target = (q_pi_min - alpha * log_prob).detach()
    return 0.5 * (v - target).pow(2).mean()


def q_loss(q: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """1/2 sum_i (Q_i(s, a) - y)^2, batch mean; q [n, B, 1], target [B, 1]."""
    return 0.5 * (q - target.detach().unsqueeze(0)).pow(2).sum(0).mean()


def actor_loss(alpha: torch.Tensor, log_prob: torch.Tensor, q_pi_min: torch.Tensor) -> torch.Tensor:
    """Eq. 26: alpha log pi(f(eps; s)|s) - min_i Qbar_i(s, f(eps; s))."""
    return (alpha.detach() * log_prob - q_pi_min).mean()


def alpha_loss(log_alpha: torch.Tensor, log_prob: torch.Tensor, target_entropy: float) -> torch.Tensor:
    """Eq. 27 in log-space: -log_alpha (log pi(a|s) + H_bar)."""
    return -(log_alpha * (log_prob.detach() + target_entropy)).mean()


class SAC:
    """SAC-N with a V network; the learner composes the losses above."""

    name = "sac"

    def __init__(self, obs_dim: int, act_dim: int, config: SACConfig, seed: int = 0) -> None:
        self.config, self.obs_dim, self.act_dim, self.seed = config, obs_dim, act_dim, seed
        self.generator = torch.Generator().manual_seed(seed)
        c = config
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.actor = TanhGaussianActor(obs_dim, act_dim, c.hidden, c.hidden_layers)
            self.critic = EnsembleCritic(obs_dim, act_dim, c.hidden, c.hidden_layers, c.n_critics)
            self.value = mlp(obs_dim, 1, c.hidden, c.hidden_layers) if c.use_v_network else None
            self._build_extra()
        self.critic_target = frozen_copy(self.critic)
        self.value_target = frozen_copy(self.value) if self.value is not None else None
        self.log_alpha = nn.Parameter(torch.tensor(math.log(c.init_alpha)))
        self.target_entropy = float(-act_dim if c.target_entropy is None else c.target_entropy)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=c.lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=c.lr)
        self.value_opt = torch.optim.Adam(self.value.parameters(), lr=c.lr) if self.value is not None else None
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=c.lr)
        self.step = 0

    def _build_extra(self) -> None:
        """Hook for subclasses to build more networks under the same seeded init."""

    # -- the value of a next state, non-robust ---------------------------------------------------
    def next_state_value(self, next_obs: torch.Tensor) -> torch.Tensor:
        """V(s') for the target: Vbar(s'), or min_i Qbar_i(s', a') - alpha log pi(a'|s') without V.

        Accepts any leading shape ``[..., S]`` and returns ``[..., 1]``.
        """
        if self.value_target is not None:
            return self.value_target(next_obs)
        a_next, logp_next = self.actor(next_obs, self.generator)
        flat_obs, flat_act = next_obs.reshape(-1, self.obs_dim), a_next.reshape(-1, self.act_dim)
        q_next = self.critic_target(flat_obs, flat_act).min(0).values
        v = q_next - self.log_alpha.exp() * logp_next.reshape(-1, 1)
        return v.reshape(*next_obs.shape[:-1], 1)

    def q_target(self, batch: Batch) -> tuple[torch.Tensor, dict[str, float]]:
        """y = r + gamma (1 - terminated) V(s')."""
        with torch.no_grad():
            v_next = self.next_state_value(batch.next_observations)
            return batch.rewards + self.config.gamma * (1.0 - batch.terminals) * v_next, {}

    def update(self, batch: Batch) -> dict[str, float]:
        """One gradient step of every network (Algorithm 1, steps 6-10)."""
        c = self.config
        metrics: dict[str, float] = {}
        target, extra = self.q_target(batch)
        metrics.update(extra)
        alpha = self.log_alpha.exp()

        action, log_prob = self.actor(batch.observations, self.generator)
        q_pi_min = self.critic_target(batch.observations, action).min(0).values  # [B, 1]

        if self.value is not None:
            loss_v = v_loss(self.value(batch.observations), q_pi_min, alpha, log_prob)
            self.value_opt.zero_grad(set_to_none=True)
            loss_v.backward()
            self.value_opt.step()
            metrics["train/v_loss"] = loss_v.item()

        loss_q = q_loss(self.critic(batch.observations, batch.actions), target)
        self.critic_opt.zero_grad(set_to_none=True)
        loss_q.backward()
        self.critic_opt.step()

        loss_pi = actor_loss(alpha, log_prob, q_pi_min)
        self.actor_opt.zero_grad(set_to_none=True)
        loss_pi.backward()
        self.actor_opt.step()

        loss_alpha = alpha_loss(self.log_alpha, log_prob, self.target_entropy)
        self.alpha_opt.zero_grad(set_to_none=True)
        loss_alpha.backward()
        self.alpha_opt.step()

        polyak_update(self.critic_target, self.critic, c.tau)
        if self.value is not None:
            polyak_update(self.value_target, self.value, c.tau)
        self.step += 1
        metrics.update(
            {
                "train/q_loss": loss_q.item(),
                "train/actor_loss": loss_pi.item(),
                "train/alpha_loss": loss_alpha.item(),
                "train/alpha": alpha.item(),
                "train/q_target_mean": target.mean().item(),
            }
        )
        return metrics

    @torch.inference_mode()
    def act(self, observations: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """Normalized actions in [-1, 1] for a batch of observations ``[N, S]``."""
        obs = torch.as_tensor(observations, dtype=torch.float32)
        if deterministic:
            return self.actor.mean_action(obs).numpy()
        return self.actor(obs, self.generator)[0].numpy()

    def _modules(self) -> dict[str, nn.Module | torch.optim.Optimizer | None]:
        return {
            "actor": self.actor,
            "critic": self.critic,
            "critic_target": self.critic_target,
            "value": self.value,
            "value_target": self.value_target,
            "actor_opt": self.actor_opt,
            "critic_opt": self.critic_opt,
            "value_opt": self.value_opt,
            "alpha_opt": self.alpha_opt,
        }

    def state_dict(self) -> dict:
        state = {k: m.state_dict() for k, m in self._modules().items() if m is not None}
        state["log_alpha"] = self.log_alpha.detach().clone()
        state["step"] = self.step
        state["generator"] = self.generator.get_state()
        state["config"] = asdict(self.config)
        return state

    def load_state_dict(self, state: dict) -> None:
        state = copy.deepcopy(state)  # optimizers keep the loaded tensors: never alias the caller's
        for k, m in self._modules().items():
            if m is not None:
                m.load_state_dict(state[k])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.step = int(state["step"])
        self.generator.set_state(state["generator"])
