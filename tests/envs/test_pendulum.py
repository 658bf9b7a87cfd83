"""Pendulum: nominal equals Gymnasium, parameters act per instance."""

import gymnasium as gym
import numpy as np
import pytest

from robustbench_rl.envs import Perturbation, make


def rollout(env: gym.Env, seed: int, actions: np.ndarray) -> np.ndarray:
    obs, _ = env.reset(seed=seed)
    trajectory = [obs]
    for action in actions:
        obs, *_ = env.step(action)
        trajectory.append(obs)
    return np.array(trajectory)


ACTIONS = np.random.default_rng(0).uniform(-2, 2, size=(40, 1)).astype(np.float32)


def test_nominal_equals_gymnasium():
    np.testing.assert_array_equal(rollout(make("pendulum"), 3, ACTIONS), rollout(gym.make("Pendulum-v1"), 3, ACTIONS))
    assert make("pendulum").spec.max_episode_steps == 200


@pytest.mark.parametrize(("name", "attr", "level", "expected"), [
    ("length", "l", 1.2, 1.2), ("mass", "m", 2.2, 2.2), ("gravity", "g", 1.1, 11.0),
])
def test_param_set_on_instance_only(name, attr, level, expected):
    perturbed = make("pendulum", Perturbation.single(name, level))
    nominal = make("pendulum")
    assert getattr(perturbed.unwrapped, attr) == pytest.approx(expected)
    assert getattr(nominal.unwrapped, attr) == pytest.approx(10.0 if attr == "g" else 1.0)
    # interleave the two instances: the nominal one still matches a fresh Gymnasium pendulum
    reference = gym.make("Pendulum-v1")
    perturbed.reset(seed=5)
    nominal_traj, reference_traj, perturbed_traj = [nominal.reset(seed=5)[0]], [reference.reset(seed=5)[0]], []
    for action in ACTIONS:
        perturbed_traj.append(perturbed.step(action)[0])
        nominal_traj.append(nominal.step(action)[0])
        reference_traj.append(reference.step(action)[0])
    np.testing.assert_array_equal(nominal_traj, reference_traj)
    assert not np.allclose(np.array(perturbed_traj), np.array(nominal_traj[1:]))


def test_spec_records_params_and_rebuilds_the_perturbed_env():
    env = make("pendulum", Perturbation(params={"length": 1.3}, obs_noise=0.1), seed=2)
    rebuilt = env.spec.make()
    assert rebuilt.unwrapped.l == pytest.approx(1.3)
    np.testing.assert_array_equal(rollout(env, 1, ACTIONS), rollout(rebuilt, 1, ACTIONS))
