"""Observation noise and random-action wrappers: what they touch, and seeding."""

import numpy as np
import pytest

from robustbench_rl.envs import Perturbation, make
from robustbench_rl.envs.wrappers import ObservationNoise, RandomAction

ACTIONS = np.random.default_rng(1).uniform(-2, 2, size=(30, 1)).astype(np.float32)


def run(env, seed, actions=ACTIONS, reset_seed=True):
    obs, _ = env.reset(seed=seed) if reset_seed else env.reset()
    out = [obs]
    for action in actions:
        out.append(env.step(action)[0])
    return np.array(out)


def test_noise_touches_only_noise_dims_and_not_the_true_state():
    clean = make("pendulum")
    noisy = ObservationNoise(make("pendulum"), std=0.5, dims=[2], seed=0)
    clean_obs, _ = clean.reset(seed=4)
    noisy_obs, _ = noisy.reset(seed=4)
    for action in ACTIONS:
        np.testing.assert_array_equal(noisy_obs[:2], clean_obs[:2])
        assert noisy_obs[2] != clean_obs[2]
        # the env's own state is the clean one: angular velocity is the clean obs's third entry
        np.testing.assert_allclose(noisy.unwrapped.state[1], clean_obs[2], rtol=1e-6)
        clean_obs = clean.step(action)[0]
        noisy_obs = noisy.step(action)[0]
    assert noisy_obs.dtype == clean_obs.dtype == np.float32
    assert noisy.observation_space.high[2] == np.inf and noisy.observation_space.high[0] == 1.0


def test_gaussian_noise_has_the_requested_std():
    env = make("pendulum", Perturbation(obs_noise=0.3), seed=0)
    clean = make("pendulum")
    diffs = []
    for seed in range(3):
        diffs.append(run(env, seed) - run(clean, seed))
    assert np.std(np.concatenate(diffs)) == pytest.approx(0.3, rel=0.15)


def test_cauchy_noise_is_heavy_tailed():
    env = make("pendulum", Perturbation(obs_cauchy=0.1), seed=0)
    diff = run(env, 0) - run(make("pendulum"), 0)
    # median |Cauchy| = scale; the max over ~90 draws is far beyond a Gaussian's
    assert np.median(np.abs(diff)) == pytest.approx(0.1, rel=0.5)
    assert np.abs(diff).max() > 1.0


def test_noise_dims_restricted_by_registry():
    env = make("lunarlander", Perturbation(obs_noise=0.2), seed=0)
    clean = make("lunarlander")
    noisy_obs, clean_obs = env.reset(seed=3)[0], clean.reset(seed=3)[0]
    assert np.all(noisy_obs[:6] != clean_obs[:6])
    np.testing.assert_array_equal(noisy_obs[6:], clean_obs[6:])


def test_random_action_p1_ignores_the_agent():
    env = make("pendulum", Perturbation(random_action=1.0), seed=0)
    a = run(env, 7, ACTIONS)
    b = run(env, 7, -ACTIONS)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, run(make("pendulum"), 7, ACTIONS))


def test_random_action_p0_equals_nominal():
    env = RandomAction(make("pendulum"), prob=0.0, seed=0)
    np.testing.assert_array_equal(run(env, 7), run(make("pendulum"), 7))


def test_random_action_rate_and_info():
    env = make("pendulum", Perturbation(random_action=0.3), seed=0)
    env.reset(seed=0)
    replaced = [env.step(ACTIONS[0])[4]["random_action"] for _ in range(200)]
    assert 0.2 < np.mean(replaced) < 0.4


def test_same_seed_same_trajectory_and_reset_seed_reseeds():
    perturbation = Perturbation(params={"mass": 1.5}, obs_noise=0.1, obs_cauchy=0.01, random_action=0.5)
    first = make("pendulum", perturbation, seed=11)
    second = make("pendulum", perturbation, seed=11)
    # a seeded make makes the first unseeded reset reproducible
    np.testing.assert_array_equal(run(first, None, reset_seed=False), run(second, None, reset_seed=False))
    # reset(seed=s) restarts every stream, whatever happened before
    np.testing.assert_array_equal(run(first, 3), run(second, 3))
    np.testing.assert_array_equal(run(first, 3), run(make("pendulum", perturbation), 3))
    assert not np.allclose(run(first, 3), run(first, 4))
    assert not np.allclose(run(make("pendulum", perturbation, seed=12), None, reset_seed=False),
                           run(make("pendulum", perturbation, seed=11), None, reset_seed=False))


def test_seeded_make_seeds_the_action_space():
    assert np.array_equal(make("pendulum", seed=5).action_space.sample(), make("pendulum", seed=5).action_space.sample())
