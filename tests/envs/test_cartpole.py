"""The continuous CartPole against hand-computed Euler steps of the cart-pole equations."""

import math

import numpy as np
import pytest

from robustbench_rl.envs import Perturbation, make


def euler_step(state, force, *, gravity=9.8, masscart=1.0, masspole=0.1, half_length=0.5, tau=0.02):
    """Florian (2005) cart-pole equations, as in Barto et al. / Gymnasium, one explicit Euler step."""
    x, x_dot, th, th_dot = state
    m_total = masscart + masspole
    c, s = math.cos(th), math.sin(th)
    b = (force + masspole * half_length * th_dot**2 * s) / m_total
    th_acc = (gravity * s - c * b) / (half_length * (4 / 3 - masspole * c**2 / m_total))
    x_acc = b - masspole * half_length * th_acc * c / m_total
    return np.array([x + tau * x_dot, x_dot + tau * x_acc, th + tau * th_dot, th_dot + tau * th_acc])


def test_spaces():
    env = make("cartpole")
    assert env.action_space.low.tolist() == [-1.0] and env.action_space.high.tolist() == [1.0]
    assert env.observation_space.shape == (4,)


@pytest.mark.parametrize(
    ("params", "physics"),
    [
        ({}, {}),
        ({"force_mag": 0.5, "length": 2.0}, {"half_length": 1.0}),
        ({"masspole": 3.0, "masscart": 0.5, "gravity": 1.5},
         {"masspole": 0.3, "masscart": 0.5, "gravity": 14.7}),
    ],
)
def test_matches_hand_computed_euler_steps(params, physics):
    force_mag = 30.0 * params.get("force_mag", 1.0)
    env = make("cartpole", Perturbation(params=params))
    obs, _ = env.reset(seed=0)
    state = env.unwrapped.state.copy()
    np.testing.assert_allclose(obs, state, rtol=1e-6)
    for a in [0.3, -1.0, 0.7, 2.5, -0.2]:  # 2.5 is clipped to 1
        obs, reward, terminated, truncated, _ = env.step(np.array([a], dtype=np.float32))
        state = euler_step(state, force_mag * float(np.clip(np.float32(a), -1, 1)), **physics)
        np.testing.assert_allclose(env.unwrapped.state, state, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(obs, state.astype(np.float32))
        assert reward == 1.0 and not terminated and not truncated


@pytest.mark.parametrize(
    ("state", "terminated"),
    [
        ([2.39, 0.0, 0.0, 0.0], False),
        ([2.40, 1.0, 0.0, 0.0], True),  # x passes 2.4
        ([0.0, 0.0, math.radians(11.9), 0.0], False),
        ([0.0, 0.0, math.radians(12.0), 1.0], True),  # theta passes 12 degrees
        ([0.0, 0.0, -math.radians(12.0), -1.0], True),
    ],
)
def test_termination_thresholds(state, terminated):
    env = make("cartpole")
    env.reset(seed=0)
    env.unwrapped.state = np.array(state)
    _, reward, done, _, _ = env.step(np.array([0.0], dtype=np.float32))
    assert done is terminated
    assert reward == 1.0


def test_balanced_episode_runs_500_steps():
    env = make("cartpole")
    env.reset(seed=0)
    steps = 0
    while True:
        env.unwrapped.state = np.zeros(4)  # hold the pole upright: zero force keeps it there
        _, _, terminated, truncated, _ = env.step(np.array([0.0], dtype=np.float32))
        steps += 1
        if terminated or truncated:
            break
    assert (steps, terminated, truncated) == (500, False, True)


def test_params_are_per_instance():
    perturbed = make("cartpole", Perturbation.single("force_mag", 0.5))
    nominal = make("cartpole")
    assert perturbed.unwrapped.force_mag == 15.0 and nominal.unwrapped.force_mag == 30.0
