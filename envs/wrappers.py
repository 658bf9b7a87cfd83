"""Perturbation wrappers shared by every env: observation noise and a random actuator.

Each wrapper owns a NumPy generator, seeded at construction and reseeded from ``reset(seed=s)``
(with a per-wrapper tag, so the streams differ from each other and from the env's), so that the
same reset seed gives the same episode.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np

_NOISE_TAG = 0x6E6F6973  # "nois"
_ACTION_TAG = 0x61637421  # "act!"


def _rng(seed: int | None, tag: int) -> np.random.Generator:
    return np.random.default_rng(None if seed is None else [seed, tag])


def _noise_dims(space: gym.spaces.Box, dims: Sequence[int] | None) -> np.ndarray:
    return np.arange(space.shape[0]) if dims is None else np.asarray(dims, dtype=np.int64)


def noisy_observation_space(space: gym.Space, dims: Sequence[int] | None = None) -> gym.spaces.Box:
    """``space`` with ``dims`` (None: every dimension) widened to (-inf, inf), since noise can carry an
    observation past the physical bounds."""
    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
        raise TypeError(f"observation noise needs a 1-D Box observation space, got {space}")
    low, high = space.low.copy(), space.high.copy()
    noisy = _noise_dims(space, dims)
    low[noisy], high[noisy] = -np.inf, np.inf
    return gym.spaces.Box(low, high, dtype=space.dtype)


class ObservationNoise(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Adds ``std * N(0, 1) + cauchy_scale * Cauchy(0, 1)`` to ``dims`` of the observation the agent sees.

    The wrapped env's true state is untouched. The noisy dims of the observation space are widened
    (``noisy_observation_space``).
    """

    def __init__(
        self,
        env: gym.Env,
        std: float = 0.0,
        cauchy_scale: float = 0.0,
        dims: Sequence[int] | None = None,
        seed: int | None = None,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, std=std, cauchy_scale=cauchy_scale, dims=dims, seed=seed
        )
        super().__init__(env)
        if std < 0 or cauchy_scale < 0:
            raise ValueError(f"noise levels must be >= 0, got std={std}, cauchy_scale={cauchy_scale}")
        self.std = float(std)
        self.cauchy_scale = float(cauchy_scale)
        self.observation_space = noisy_observation_space(env.observation_space, dims)
        self.dims = _noise_dims(self.observation_space, dims)
        self._noise_rng = _rng(seed, _NOISE_TAG)

    def _noisy(self, obs: np.ndarray) -> np.ndarray:
        noise = np.zeros(len(self.dims))
        if self.std > 0:
            noise += self.std * self._noise_rng.standard_normal(len(self.dims))
        if self.cauchy_scale > 0:
            noise += self.cauchy_scale * self._noise_rng.standard_cauchy(len(self.dims))
        noisy = np.array(obs, copy=True)
        noisy[self.dims] += noise.astype(noisy.dtype)
        return noisy

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self._noise_rng = _rng(seed, _NOISE_TAG)
        obs, info = self.env.reset(seed=seed, options=options)
        return self._noisy(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._noisy(obs), reward, terminated, truncated, info


class RandomAction(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """With probability ``prob`` the env executes a uniformly random action instead of the agent's.

    ``info["random_action"]`` says whether this step's action was replaced.
    """

    def __init__(self, env: gym.Env, prob: float, seed: int | None = None) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, prob=prob, seed=seed)
        super().__init__(env)
        if not isinstance(env.action_space, gym.spaces.Box):
            raise TypeError(f"RandomAction needs a Box action space, got {env.action_space}")
        if not 0.0 <= prob <= 1.0:
            raise ValueError(f"prob must be in [0, 1], got {prob}")
        self.prob = float(prob)
        self._action_rng = _rng(seed, _ACTION_TAG)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self._action_rng = _rng(seed, _ACTION_TAG)
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        replaced = bool(self._action_rng.random() < self.prob)
        if replaced:
            space = self.env.action_space
            action = self._action_rng.uniform(space.low, space.high).astype(space.dtype)
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, "random_action": replaced}


class DefaultSeed(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Uses ``seed`` for the first ``reset()`` called without one, so a seeded ``make`` is reproducible."""

    def __init__(self, env: gym.Env, seed: int) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, seed=seed)
        super().__init__(env)
        self._pending_seed: int | None = seed

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is None:
            seed = self._pending_seed
        self._pending_seed = None
        return self.env.reset(seed=seed, options=options)
