"""Pendulum-v1 with per-instance length, mass and gravity.

Gymnasium's PendulumEnv reads ``self.l``, ``self.m`` and ``self.g`` inside ``step``, so setting them
on the instance perturbs that instance only.
"""

from __future__ import annotations

from gymnasium.envs.classic_control.pendulum import PendulumEnv


def pendulum_env(*, length: float, mass: float, gravity: float, render_mode: str | None = None) -> PendulumEnv:
    """Gymnasium's PendulumEnv with the given physical length, mass and gravity."""
    env = PendulumEnv(render_mode=render_mode, g=gravity)
    env.l = length
    env.m = mass
    return env
