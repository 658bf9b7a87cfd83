r"""SAC-N with a V network (SAC-v1), the non-robust baseline of DR-SAC (section 3.3, appendix A.2).

Losses, with n critics :math:`Q_i`, their targets :math:`\bar Q_i`, V network :math:`V_\psi` and its
target :math:`\bar V`:

- V (24):      :math:`\tfrac12 (V(s) - [\min_i \bar Q_i(s, a) - \alpha \log\pi(a|s)])^2,\ a \sim \pi`
- Q:           :math:`\tfrac12 \sum_i (Q_i(s,a) - [r + \gamma (1 - d) \bar V(s')])^2`
- actor (26):  :math:`\alpha \log\pi(f(\epsilon;s)|s) - \min_i \bar Q_i(s, f(\epsilon;s))`
- alpha (27):  :math:`-\alpha (\log\pi(a|s) + \bar{\mathcal H})`

This file is the reference: the losses as pure functions and one update that walks Algorithm 1's
steps with autograd and the authors' optimizers. :mod:`algorithms.fast_sac` computes the same step
faster (``SACConfig.backend``); a test holds the two equal. Several seeds train as one model
(:mod:`algorithms.seeds`).

``use_v_network=False`` is the ablation of section C.3.3: the Q target becomes
:math:`r + \gamma (1-d) (\min_i \bar Q_i(s', a') - \alpha \log\pi(a'|s'))`, :math:`a' \sim \pi(s')`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from robustbench_rl.algorithms.common import (
    FAST_LAYERS,
    INITS,
    LOG_STD_MAX,
    LOG_STD_MIN,
    Batch,
    EnsembleCritic,
    EnsembleMLP,
    TanhGaussianActor,
    frozen_copy,
    init_edac,
    polyak_update,
    resolve_backend_precision,
)
from robustbench_rl.algorithms.seeds import SeedStack, seed_mean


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
    # which implementation runs the step (algorithms.common.BACKENDS): "reference", this file's
    # update (autograd, one AdamW per network, fp32), the oracle of the tests; "fast"
    # (algorithms.fast_sac), the same step with the gradients by hand and one fused Adam over every
    # network, held equal to the reference by a test; "fast-compiled", "fast" as one torch.compile
    # graph: inductor's C++ kernels fuse the elementwise passes and drop the per-op overhead that
    # bounds this step on a CPU. Compiling costs 10-30 s, once per network shape and process
    # (inductor caches it on disk), so it pays on long runs: the paper preset compiles, the library
    # default and the quick preset do not. Where torch.compile cannot compile (no C++ compiler) the
    # step runs as "fast"
    backend: str = "fast"
    # the fast step's matmuls between hidden layers: "bfloat16" runs them in bf16 (AMX; inputs,
    # weights and activations rounded to bf16, products accumulated in fp32, master weights and Adam
    # in fp32), within a tested tolerance of "float32"; "auto" (the default) is bfloat16 where the
    # CPU has native bf16, else float32 (always float32 on the reference backend), and is recorded
    # resolved in the run's config
    train_precision: str = "auto"
    # AdamW's decoupled weight decay on every network and on log alpha (the authors' code: one
    # torch.optim.AdamW per network at PyTorch's default 0.01); 0 is plain Adam
    weight_decay: float = 0.0
    # "edac": the authors' initialisation of the actor and critics (algorithms.common.init_edac);
    # "pytorch": nn.Linear's default everywhere
    init: str = "pytorch"
    log_std_min: float = LOG_STD_MIN  # the actor's log-std clamp [log_std_min, 2]; the authors' -20
    # the factor on the V (eq. 24) and Q (eq. 19) squared errors: 1/2 as the paper writes them; the
    # authors' code takes mean squared errors (1). Adam divides the scale out of its steps but not out
    # of its eps, so the two differ from the first step where a gradient is near eps
    critic_loss_scale: float = 0.5
    # M: the critics (and DR-SAC's VAE and dual network) see actions in the env's units [-M, M], as
    # the authors' code does (M = the action space's bound, 2 on Pendulum); the actor's tanh output and
    # its log-probability stay in [-1, 1], and so do the dataset's actions and ``act``
    max_action: float = 1.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "train_precision",
                           resolve_backend_precision("train_precision", self.train_precision, self.backend))
        if self.init not in INITS:
            raise ValueError(f"unknown init '{self.init}'; valid: {', '.join(INITS)}")
        if self.weight_decay < 0 or not self.log_std_min < LOG_STD_MAX:
            raise ValueError(f"weight_decay must be >= 0 and log_std_min < {LOG_STD_MAX}")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        for name in ("hidden", "hidden_layers", "n_critics", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.lr <= 0 or self.init_alpha <= 0:
            raise ValueError("lr and init_alpha must be > 0")
        for name in ("critic_loss_scale", "max_action"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {getattr(self, name)}")


# Each loss takes tensors with a leading seed axis and returns one loss per seed, ``[S]``.


def v_loss(
    v: torch.Tensor, q_pi_min: torch.Tensor, alpha: torch.Tensor, log_prob: torch.Tensor, scale: float = 0.5
) -> torch.Tensor:
    """Eq. 24: 1/2 (V(s) - [min_i Qbar_i(s, a) - alpha log pi(a|s)])^2 (``scale`` for the 1/2);
    ``[S, B, 1]`` -> ``[S]``."""
    target = (q_pi_min - alpha * log_prob).detach()
    return seed_mean(scale * (v - target).pow(2))


def q_loss(q: torch.Tensor, target: torch.Tensor, scale: float = 0.5) -> torch.Tensor:
    """Eq. 19 (SAC's with y = r + gamma (1 - d) Vbar(s')): 1/2 sum_i (Q_i(s, a) - y)^2, batch mean
    (``scale`` for the 1/2); q ``[S, n, B, 1]``, target ``[S, B, 1]`` -> ``[S]``."""
    return seed_mean(scale * (q - target.detach().unsqueeze(1)).pow(2).sum(1))


def actor_loss(alpha: torch.Tensor, log_prob: torch.Tensor, q_pi_min: torch.Tensor) -> torch.Tensor:
    """Eq. 26: alpha log pi(f(eps; s)|s) - min_i Qbar_i(s, f(eps; s)); ``[S, B, 1]`` -> ``[S]``."""
    return seed_mean(alpha.detach() * log_prob - q_pi_min)


def alpha_loss(log_alpha: torch.Tensor, log_prob: torch.Tensor, target_entropy: float) -> torch.Tensor:
    """Eq. 27 in log-space: -log_alpha (log pi(a|s) + H_bar); log_alpha ``[S]`` -> ``[S]``."""
    return seed_mean(-(log_alpha.view(-1, 1, 1) * (log_prob.detach() + target_entropy)))


def adam(params, lr: float, weight_decay: float = 0.0) -> torch.optim.Adam:
    """The authors' optimizer, AdamW (plain Adam where ``weight_decay`` is 0), with torch's fused CPU kernel."""
    if weight_decay > 0:
        return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay, fused=True)
    return torch.optim.Adam(params, lr=lr, fused=True)


def gradient_step(optimizer: torch.optim.Optimizer, loss: torch.Tensor) -> torch.Tensor:
    """One optimizer step on ``loss`` (per seed, ``[S]``, summed: no gradient crosses seeds); the loss, detached."""
    optimizer.zero_grad(set_to_none=True)
    loss.sum().backward()
    optimizer.step()
    return loss.detach()


class SAC(SeedStack):
    """SAC-N with a V network for one seed or several at once (:mod:`algorithms.seeds`).

    ``seed`` is an int (one seed) or a sequence of seeds trained together. ``update`` takes a batch
    ``[B, .]`` (one seed) or ``[S, B, .]`` (one minibatch per seed) and returns the metrics, a dict
    of floats for one seed or a list of such dicts, one per seed. ``config.backend`` picks the
    implementation of the step: this file's (``reference``) or the fast layer's.
    """

    name = "sac"
    _targets = ("critic_target", "value_target")
    _stacked_tensors = ("log_alpha",)

    def __init__(self, obs_dim: int, act_dim: int, config: SACConfig, seed: int | Sequence[int] = 0) -> None:
        super().__init__(seed)
        self.config, self.obs_dim, self.act_dim = config, obs_dim, act_dim
        self._stack_networks()
        self.critic_target = frozen_copy(self.critic)
        self.value_target = frozen_copy(self.value) if self.value is not None else None
        self.log_alpha = nn.Parameter(torch.full((self.n_seeds,), math.log(config.init_alpha)))
        self.target_entropy = float(-act_dim if config.target_entropy is None else config.target_entropy)
        self.fast = None
        if config.backend != "reference":
            if type(self) not in FAST_LAYERS:
                raise ValueError(f"{type(self).__name__} has no fast layer; valid backend: reference")
            self.fast = FAST_LAYERS[type(self)](self)
        self.optimizers = self.fast.optimizers() if self.fast is not None else self._optimizers()
        self.step = 0

    def _networks(self, n_seeds: int) -> dict[str, nn.Module | None]:
        """The vectorized networks for ``n_seeds`` seeds (subclasses add theirs), initialised as
        ``config.init`` says (V keeps PyTorch's default, as in the authors' code)."""
        c = self.config
        actor = TanhGaussianActor(self.obs_dim, self.act_dim, c.hidden, c.hidden_layers, n_seeds, c.log_std_min)
        critic = EnsembleCritic(self.obs_dim, self.act_dim, c.hidden, c.hidden_layers, c.n_critics, n_seeds)
        if c.init == "edac":
            init_edac(actor.trunk, 1e-3, hidden_fan_out=False)
            init_edac(critic.net, 3e-3, hidden_fan_out=True)
        return {
            "actor": actor,
            "critic": critic,
            "value": EnsembleMLP(self.obs_dim, 1, c.hidden, c.hidden_layers, n_seeds) if c.use_v_network else None,
        }

    def _optimizers(self) -> dict[str, torch.optim.Optimizer]:
        """The authors' optimizers: one AdamW per network and one for alpha, all at lambda_psi."""
        c = self.config
        nets = {"actor_opt": self.actor, "critic_opt": self.critic, "value_opt": self.value}
        opts = {k: adam(net.parameters(), c.lr, c.weight_decay) for k, net in nets.items() if net is not None}
        return {**opts, "alpha_opt": adam([self.log_alpha], c.lr, c.weight_decay)}

    # -- the value of a next state, non-robust ------------------------------------------------------
    def next_state_value(
        self, next_obs: torch.Tensor, seed: int | None = None, low_precision: bool = False
    ) -> torch.Tensor:
        """V(s') for the target: Vbar(s'), or min_i Qbar_i(s', a') - alpha log pi(a'|s') without V.

        next_obs ``[S, R, D]`` for every seed, or ``[1, R, D]`` for seed index ``seed`` -> ``[., R, 1]``.
        ``low_precision`` is the fast layer's bf16 sample path.
        """
        members = None if seed is None else slice(seed, seed + 1)
        if self.value_target is not None:
            return self.value_target(next_obs, members, low_precision)
        eps = self.noise((next_obs.shape[1], self.act_dim), seed)
        a_next, logp_next = self.actor(next_obs, eps, members)
        q_next = self.critic_target(next_obs, self.to_env_units(a_next), seed, low_precision).min(1).values
        alpha = self.log_alpha.exp()[members if members is not None else slice(None)].view(-1, 1, 1)
        return q_next - alpha * logp_next

    def q_target(self, batch: Batch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """y = r + gamma (1 - terminated) V(s'), ``[S, B, 1]``, and its metrics (none here)."""
        with torch.no_grad():
            v_next = self.next_state_value(batch.next_observations)
            return batch.rewards + self.config.gamma * (1.0 - batch.terminals) * v_next, {}

    def to_env_units(self, actions: torch.Tensor) -> torch.Tensor:
        """Actions in [-1, 1] as the networks see them, in [-M, M] (``config.max_action``)."""
        m = self.config.max_action
        return actions if m == 1.0 else actions * m

    def network_batch(self, batch: Batch) -> Batch:
        """``batch`` with its seed axis and its actions in the networks' units (:meth:`to_env_units`)."""
        batch = self.seed_batch(batch)
        return batch if self.config.max_action == 1.0 else batch._replace(actions=self.to_env_units(batch.actions))

    # -- the update ---------------------------------------------------------------------------------
    def update(self, batch: Batch) -> dict[str, float] | list[dict[str, float]]:
        """One gradient step of every network of every seed: the Q target, then Algorithm 1's steps 6-10."""
        batch = self.network_batch(batch)
        if self.fast is not None:
            return self.finish(self.fast.update(batch))
        target, metrics = self.q_target(batch)
        return self.finish({**metrics, **self.policy_steps(batch, target)})

    def policy_steps(self, batch: Batch, target: torch.Tensor) -> dict[str, torch.Tensor]:
        """Algorithm 1, steps 6-10, towards the Q target ``target`` ``[S, B, 1]``: V (eq. 24), the
        critics (eq. 19), the actor (eq. 26), alpha (eq. 27), each by its own AdamW, then Polyak.

        One sample a = f(eps; s) serves steps 6, 8 and 9; every loss reads only what the steps
        before it left unchanged (Qbar, and alpha detached until its own step)."""
        c, obs, opt = self.config, batch.observations, self.optimizers
        alpha = self.log_alpha.exp().view(-1, 1, 1)  # [S, 1, 1]
        action, log_prob = self.actor(obs, self.noise((obs.shape[1], self.act_dim)))  # [S, B, A], [S, B, 1]
        q_pi_min = self.critic_target(obs, self.to_env_units(action)).min(1).values  # min_i Qbar_i(s, a), [S, B, 1]
        scale = c.critic_loss_scale
        if self.value is not None:  # 6
            loss_v = gradient_step(opt["value_opt"], v_loss(self.value(obs), q_pi_min, alpha, log_prob, scale))
        loss_q = gradient_step(opt["critic_opt"], q_loss(self.critic(obs, batch.actions), target, scale))  # 7
        loss_pi = gradient_step(opt["actor_opt"], actor_loss(alpha, log_prob, q_pi_min))  # 8
        loss_alpha = gradient_step(opt["alpha_opt"], alpha_loss(self.log_alpha, log_prob, self.target_entropy))  # 9
        polyak_update(self.critic_target, self.critic, c.tau)  # 10
        if self.value is not None:
            polyak_update(self.value_target, self.value, c.tau)
        metrics = {"train/q_loss": loss_q, "train/actor_loss": loss_pi, "train/alpha_loss": loss_alpha,
                   "train/alpha": alpha.detach().reshape(-1)}
        if self.value is not None:
            metrics["train/v_loss"] = loss_v
        return {**metrics, "train/q_target_mean": seed_mean(target)}

    def finish(self, metrics: dict[str, torch.Tensor]) -> dict[str, float] | list[dict[str, float]]:
        """Count the step and report its metrics per seed."""
        self.step += 1
        return self.report(metrics)

    @torch.inference_mode()
    def act(self, observations: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """Normalized actions in [-1, 1] for observations ``[N, S]``: ``[N, A]`` (one seed) or ``[S, N, A]``."""
        obs = torch.as_tensor(observations, dtype=torch.float32)
        if deterministic:
            action = self.actor.mean_action(obs)
        else:
            action = self.actor(obs, self.noise((obs.shape[0], self.act_dim)))[0]
        return action[0].numpy() if self.n_seeds == 1 else action.numpy()
