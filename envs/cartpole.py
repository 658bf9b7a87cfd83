"""The continuous CartPole of Mehta et al. (2021), used by the DR-SAC paper.

Gymnasium's cart-pole dynamics (same equations, explicit Euler, same termination at |x| > 2.4 or
|theta| > 12 degrees, reward 1 per step) with a continuous action a in [-1, 1] and
force = force_mag * a.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import logger, spaces
from gymnasium.envs.classic_control import utils


class ContinuousCartPoleEnv(gym.Env[np.ndarray, np.ndarray]):
    """Cart-pole with a continuous force. ``length`` is the pole's half-length, as in Gymnasium."""

    metadata = {"render_modes": [], "render_fps": 50}

    x_threshold = 2.4
    theta_threshold_radians = 12 * 2 * math.pi / 360

    def __init__(
        self,
        *,
        force_mag: float = 30.0,
        length: float = 0.5,
        masspole: float = 0.1,
        masscart: float = 1.0,
        gravity: float = 9.8,
        tau: float = 0.02,
        render_mode: str | None = None,
    ) -> None:
        if render_mode is not None:
            raise ValueError(f"ContinuousCartPoleEnv does not render (render_mode={render_mode!r})")
        self.force_mag = force_mag
        self.length = length
        self.masspole = masspole
        self.masscart = masscart
        self.gravity = gravity
        self.tau = tau
        self.render_mode = render_mode
        # observations may reach twice the termination thresholds before an episode ends
        high = np.array(
            [self.x_threshold * 2, np.inf, self.theta_threshold_radians * 2, np.inf], dtype=np.float32
        )
        self.observation_space = spaces.Box(-high, high, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.state: np.ndarray | None = None
        self.steps_beyond_terminated: int | None = None

    def step(self, action: np.ndarray):
        assert self.state is not None, "Call reset before using step method."
        x, x_dot, theta, theta_dot = self.state
        force = self.force_mag * float(np.clip(np.asarray(action).reshape(-1)[0], -1.0, 1.0))
        total_mass = self.masspole + self.masscart
        polemass_length = self.masspole * self.length
        costheta, sintheta = math.cos(theta), math.sin(theta)

        temp = (force + polemass_length * theta_dot**2 * sintheta) / total_mass
        thetaacc = (self.gravity * sintheta - costheta * temp) / (
            self.length * (4.0 / 3.0 - self.masspole * costheta**2 / total_mass)
        )
        xacc = temp - polemass_length * thetaacc * costheta / total_mass

        x = x + self.tau * x_dot
        x_dot = x_dot + self.tau * xacc
        theta = theta + self.tau * theta_dot
        theta_dot = theta_dot + self.tau * thetaacc
        self.state = np.array((x, x_dot, theta, theta_dot), dtype=np.float64)

        terminated = bool(abs(x) > self.x_threshold or abs(theta) > self.theta_threshold_radians)
        if not terminated:
            reward = 1.0
        elif self.steps_beyond_terminated is None:
            self.steps_beyond_terminated = 0
            reward = 1.0
        else:
            if self.steps_beyond_terminated == 0:
                logger.warn("step() called after terminated = True; call reset() first.")
            self.steps_beyond_terminated += 1
            reward = 0.0
        return np.array(self.state, dtype=np.float32), reward, terminated, False, {}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        low, high = utils.maybe_parse_reset_bounds(options, -0.05, 0.05)
        self.state = self.np_random.uniform(low=low, high=high, size=(4,))
        self.steps_beyond_terminated = None
        return np.array(self.state, dtype=np.float32), {}
