"""The suite's behavior engine: d3rlpy's TD3 and SAC on a lean step.

The fast path of behavior training (``gen-data --behavior-engine suite``); the reference is d3rlpy's
own ``fit_online`` step (robustbench_rl.datasets). It runs d3rlpy's algorithm on d3rlpy's own networks
and optimizers (built by d3rlpy, so the same initial weights, Adam settings and saved files) and does
each update's tensor operations in d3rlpy's order, so the weights come out bit for bit the same; what it
drops is the work around them:

- the replay buffer: flat preallocated arrays holding the transitions d3rlpy's FIFO buffer holds, at
  the same indices, sampled with one ``np.random.randint(n, size=batch)`` (the same draws from numpy's
  generator as d3rlpy's ``batch`` calls of ``np.random.randint(n)``) instead of a Python transition
  per row and a deque walk per index;
- the minibatch: five gathers into tensors, no ``Transition``/``TransitionMiniBatch``/``TorchMiniBatch``;
- acting: the policy called under ``no_grad``, without ``predict``'s checks and mode switches;
- work whose result d3rlpy throws away: in TD3's actor loss d3rlpy evaluates both critics and takes
  the first (the second's backward pass is all zeros), and in both actors' backward pass it computes
  the critics' weight gradients, which the next critic update zeroes. Here the critics' parameters are
  left out of the actor's backward pass, which gives the actor the same gradients.

``tests/robustbench_rl/test_behavior_engine.py`` holds the updates equal to d3rlpy's.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F


class Batch(NamedTuple):
    observations: torch.Tensor  # [B, S]
    actions: torch.Tensor  # [B, A], in [-1, 1]
    rewards: torch.Tensor  # [B, 1]
    next_observations: torch.Tensor  # [B, S], zeros after a terminal step (d3rlpy's picker)
    terminals: torch.Tensor  # [B, 1], 1.0 or 0.0


class TransitionBuffer:
    """d3rlpy's FIFO replay buffer, filled as ``fit_online`` fills it, as flat arrays.

    d3rlpy appends transition t once the observation after it is written (at step t + 1), or at once
    with a zero next observation when step t terminates; the last transition of an episode cut short
    by a time-out is never stored. ``store`` keeps that order, so index k is d3rlpy's k-th transition.
    """

    FIELDS = ("observations", "actions", "rewards", "next_observations", "terminals", "episodes")

    def __init__(self, capacity: int, obs_dim: int, act_dim: int) -> None:
        self.observations = np.zeros((capacity, obs_dim), np.float32)
        self.actions = np.zeros((capacity, act_dim), np.float32)
        self.rewards = np.zeros((capacity, 1), np.float32)
        self.next_observations = np.zeros((capacity, obs_dim), np.float32)
        self.terminals = np.zeros((capacity, 1), np.float32)
        self.episodes = np.zeros(capacity, np.int64)  # which episode a transition belongs to
        self.count = 0
        self.episode = 0
        self.pending: tuple | None = None  # the last step, stored once the next one is written

    def _put(self, observation, action, reward, next_observation, terminal: bool) -> None:
        k = self.count
        self.observations[k], self.actions[k], self.rewards[k] = observation, action, reward
        self.next_observations[k], self.terminals[k], self.episodes[k] = next_observation, terminal, self.episode
        self.count = k + 1

    def store(self, observation, action, reward: float, next_observation, terminated: bool, truncated: bool) -> None:
        if self.pending is not None:
            self._put(*self.pending, next_observation=observation, terminal=False)
            self.pending = None
        if terminated:
            self._put(observation, action, reward, np.zeros_like(observation), terminal=True)
        elif not truncated:
            self.pending = (observation, action, reward)
        if terminated or truncated:
            self.episode += 1

    def sample(self, batch_size: int) -> Batch:
        """``batch_size`` transitions drawn as d3rlpy's ``sample_transition_batch`` draws them."""
        idx = np.random.randint(self.count, size=batch_size)
        return Batch(*(torch.from_numpy(getattr(self, k)[idx]) for k in self.FIELDS[:5]))

    def state(self) -> dict:
        """Its contents as plain arrays (for a checkpoint)."""
        return {"arrays": {k: getattr(self, k)[: self.count].copy() for k in self.FIELDS},
                "episode": self.episode, "pending": self.pending}

    @classmethod
    def from_state(cls, state: dict, capacity: int) -> "TransitionBuffer":
        arrays = state["arrays"]
        buffer = cls(capacity, arrays["observations"].shape[1], arrays["actions"].shape[1])
        n = len(arrays["episodes"])
        for k in cls.FIELDS:
            getattr(buffer, k)[:n] = arrays[k]
        buffer.count, buffer.episode, buffer.pending = n, state["episode"], state["pending"]
        return buffer

    @classmethod
    def from_d3rlpy(cls, replay_buffer, capacity: int, obs_dim: int, act_dim: int) -> "TransitionBuffer":
        """The transitions of d3rlpy's FIFO replay buffer (a checkpoint of the d3rlpy engine)."""
        picker = replay_buffer.transition_picker
        stored = list(replay_buffer.buffer._transitions)  # (episode, index), in d3rlpy's order
        episodes: dict[int, int] = {}
        buffer = cls(capacity, obs_dim, act_dim)
        for episode, index in stored:
            t = picker(episode, index)
            buffer.episode = episodes.setdefault(id(episode), len(episodes))
            buffer._put(t.observation, t.action, t.reward, t.next_observation, bool(t.terminal))
        active = replay_buffer._writer._active_episode
        buffer.episode = len(episodes) if id(active) not in episodes else episodes[id(active)]
        size = active.size()
        if size:  # the step whose next observation is not written yet
            buffer.pending = (active.observations[size - 1].copy(), active.actions[size - 1].copy(),
                              float(active.rewards[size - 1, 0]))
        return buffer

    def to_d3rlpy(self, env, limit: int):
        """A d3rlpy FIFO replay buffer that samples as this one does (for the d3rlpy engine to resume a
        checkpoint of this one). The step after an episode's
        last stored transition is written with a zero action and reward: d3rlpy's picker reads neither
        for TD3 or SAC (only as ``next_action`` and in ``rewards_to_go``)."""
        import d3rlpy

        replay_buffer = d3rlpy.dataset.create_fifo_replay_buffer(limit=limit, env=env)
        zero_action = np.zeros(self.actions.shape[1], np.float32)
        for k in range(self.count):
            replay_buffer.append(self.observations[k], self.actions[k], float(self.rewards[k, 0]))
            if self.terminals[k, 0]:
                replay_buffer.clip_episode(True)
            elif k + 1 == self.count or self.episodes[k + 1] != self.episodes[k]:
                if not (k + 1 == self.count and self.episodes[k] == self.episode):
                    replay_buffer.append(self.next_observations[k], zero_action, 0.0)  # the time-out's step
                    replay_buffer.clip_episode(False)
        if self.pending is not None:
            replay_buffer.append(*self.pending[:2], float(self.pending[2]))
        return replay_buffer


def _min_q(q_funcs, x: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """min_i Q_i(x, a) over the ensemble, as d3rlpy reduces it: [N, B, 1] -> [B, 1]."""
    values = torch.cat([q(x, action).q_value.reshape(1, x.shape[0], -1) for q in q_funcs], dim=0)
    return values.min(dim=0).values


def td_loss(q_funcs, batch: Batch, target: torch.Tensor, gamma: torch.Tensor) -> torch.Tensor:
    r"""\sum_i mean_B (Q_i(s, a) - y)^2, y = r + \gamma (1 - d) target (d3rlpy's ``compute_error``)."""
    td_sum = torch.tensor(0.0, dtype=torch.float32)
    y = batch.rewards + gamma * target * (1 - batch.terminals)
    for q in q_funcs:
        td_sum += F.mse_loss(q(batch.observations, batch.actions).q_value, y, reduction="none").view(-1, 1).mean()
    return td_sum


def squashed_sample(mu: torch.Tensor, logstd: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    r"""a = tanh(u), u = \mu + \sigma \epsilon; log \pi(a|s) = \sum [log N(u; \mu, \sigma) - 2 (log 2 - u -
    softplus(-2u))]: d3rlpy's ``SquashedGaussianDistribution.sample_with_log_prob`` (one draw of torch's
    generator), its operations in its order, ``Normal``'s broadcast views included: the order in which
    the backward pass sums the gradients of mu and sigma, and so their last bits, follows from it."""
    loc, scale = torch.broadcast_tensors(mu, logstd.exp())
    raw = loc + torch.empty(loc.shape, dtype=loc.dtype).normal_() * scale
    jacob = 2 * (math.log(2) - raw - F.softplus(-2 * raw))
    var, log_scale = scale**2, scale.log()
    normal = -((raw - loc) ** 2) / (2 * var) - log_scale - math.log(math.sqrt(2 * math.pi))
    log_prob = (normal - jacob).sum(dim=-1, keepdims=True)
    return torch.tanh(raw), log_prob


def td3_target(m, batch: Batch, sigma: float, clip: float) -> torch.Tensor:
    r"""min_i Q'_i(s', clip(\pi'(s') + clip(\sigma \epsilon, -c, c), -1, 1)) (target policy smoothing)."""
    with torch.no_grad():
        out = m.targ_policy(batch.next_observations)
        noise = (sigma * torch.randn(out.mu.shape)).clamp(-clip, clip)
        return _min_q(m.targ_q_funcs, batch.next_observations, (out.squashed_mu + noise).clamp(-1.0, 1.0))


def sac_target(m, batch: Batch) -> torch.Tensor:
    r"""min_i Q'_i(s', a') - \alpha log \pi(a'|s'), a' ~ \pi(s')."""
    with torch.no_grad():
        out = m.policy(batch.next_observations)
        action, log_prob = squashed_sample(out.mu, out.logstd)
        entropy = _log_temp(m).exp() * log_prob
        return _min_q(m.targ_q_funcs, batch.next_observations, action) - entropy


def _log_temp(m) -> torch.nn.Parameter:
    return next(m.log_temp.parameters())


class _Frozen:
    """The critics' parameters left out of a backward pass (their gradients would be thrown away)."""

    def __init__(self, module: torch.nn.Module) -> None:
        self.params = list(module.parameters())

    def __enter__(self):
        for p in self.params:
            p.requires_grad_(False)

    def __exit__(self, *exc):
        for p in self.params:
            p.requires_grad_(True)


def polyak(target: torch.nn.Module, online: torch.nn.Module, tau: float) -> None:
    r"""\theta' <- (1 - \tau) \theta' + \tau \theta, as d3rlpy's ``soft_sync``."""
    with torch.no_grad():
        for p, p_targ in zip(online.parameters(), target.parameters()):
            p_targ.mul_(1 - tau)
            p_targ.add_(tau * p)


class Learner:
    """TD3 or SAC's update on a d3rlpy algorithm's own modules and optimizers, in d3rlpy's order."""

    def __init__(self, algo, batch_size: int) -> None:
        self.algo, self.config, self.m = algo, algo.config, algo.impl.modules
        from d3rlpy.algos import SACConfig, TD3Config

        if not isinstance(algo.config, (SACConfig, TD3Config)):
            raise TypeError(f"the suite's behavior engine runs d3rlpy's TD3 and SAC, not {type(algo).__name__}")
        self.sac = isinstance(algo.config, SACConfig)
        self.action_size = algo.impl.action_size
        self.gamma = self.config.gamma ** torch.ones(batch_size, 1)  # d3rlpy: gamma ** intervals, all 1
        self.frozen = _Frozen(self.m.q_funcs)
        self.grad_step = algo.grad_step

    def update(self, batch: Batch) -> dict[str, float]:
        """One update of d3rlpy's ``update``: the critics, then (TD3: every ``update_actor_interval``-th)
        the actor (SAC: the temperature first), then the targets; its losses as d3rlpy reports them."""
        m, cfg = self.m, self.config
        m.critic_optim.zero_grad()
        target = sac_target(m, batch) if self.sac else td3_target(m, batch, cfg.target_smoothing_sigma,
                                                                   cfg.target_smoothing_clip)
        critic_loss = td_loss(m.q_funcs, batch, target, self.gamma)
        critic_loss.backward()
        m.critic_optim.step()
        metrics = {"critic_loss": critic_loss.item()}
        if self.sac:
            metrics.update(self._sac_actor(batch))
            polyak(m.targ_q_funcs, m.q_funcs, cfg.tau)
        elif self.grad_step % cfg.update_actor_interval == 0:  # TD3's delayed actor and targets
            with self.frozen:
                out = m.policy(batch.observations)
                m.actor_optim.zero_grad()
                actor_loss = -m.q_funcs[0](batch.observations, out.squashed_mu).q_value.mean()
                actor_loss.backward()
            m.actor_optim.step()
            polyak(m.targ_q_funcs, m.q_funcs, cfg.tau)
            polyak(m.targ_policy, m.policy, cfg.tau)
            metrics["actor_loss"] = actor_loss.item()
        self.grad_step += 1
        return metrics

    def _sac_actor(self, batch: Batch) -> dict[str, float]:
        m = self.m
        log_temp = _log_temp(m)
        with self.frozen:
            out = m.policy(batch.observations)
            m.actor_optim.zero_grad()
            action, log_prob = squashed_sample(out.mu, out.logstd)
            if m.temp_optim:  # temperature: -mean(alpha (log pi + target entropy)), target entropy -|A|
                m.temp_optim.zero_grad()
                with torch.no_grad():
                    targ_temp = log_prob - self.action_size
                temp_loss = -(log_temp.exp() * targ_temp).mean()
                temp_loss.backward()
                m.temp_optim.step()
            else:
                temp_loss = torch.tensor(0.0)
            entropy = log_temp.exp() * log_prob
            actor_loss = (entropy - _min_q(m.q_funcs, batch.observations, action)).mean()
            actor_loss.backward()
        m.actor_optim.step()
        return {"actor_loss": actor_loss.item(), "temp_loss": temp_loss.item(), "temp": log_temp.exp()[0][0].item()}

    def act(self, observation: np.ndarray, sample: bool) -> np.ndarray:
        """The policy's action for one observation: sampled (SAC's ``sample_action``) or greedy."""
        with torch.no_grad():
            out = self.m.policy(torch.from_numpy(np.asarray(observation, np.float32)[np.newaxis]))
            if sample and self.sac:
                std = out.logstd.exp()
                return torch.tanh(out.mu + torch.empty(out.mu.shape).normal_() * std).numpy()[0]
            return out.squashed_mu.numpy()[0]
