"""LunarLander: engine powers, wind and gravity are per instance; the module is never left patched."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.box2d import lunar_lander

from robustbench_rl.envs import Perturbation, make

ACTIONS = np.random.default_rng(0).uniform(-1, 1, size=(60, 2)).astype(np.float32)
MAIN = np.array([1.0, 0.0], dtype=np.float32)  # main engine full, side engines off
SIDE = np.array([-1.0, 1.0], dtype=np.float32)  # main engine off, right side engine full


def run(env, actions, seed=3):
    obs, _ = env.reset(seed=seed)
    return np.array([obs] + [env.step(a)[0] for a in actions])


def test_nominal_reproduces_gymnasium_while_a_perturbed_lander_steps():
    ours, reference = make("lunarlander"), gym.make("LunarLander-v3", continuous=True)
    weak = make("lunarlander", Perturbation.single("engine_power", 0.5))
    strong = make("lunarlander", Perturbation.single("engine_power", 1.5))
    for env in (ours, reference, weak, strong):
        env.reset(seed=3)
    for action in ACTIONS:
        weak.step(action)
        obs, reward, *_ = ours.step(action)
        strong.step(action)
        ref_obs, ref_reward, *_ = reference.step(action)
        np.testing.assert_array_equal(obs, ref_obs)
        assert reward == ref_reward
    assert (lunar_lander.MAIN_ENGINE_POWER, lunar_lander.SIDE_ENGINE_POWER) == (13.0, 0.6)


@pytest.mark.parametrize(("param", "action", "dim"), [
    ("engine_power", MAIN, 3),       # vertical velocity
    ("main_engine_power", MAIN, 3),
    ("engine_power", SIDE, 5),       # angular velocity
    ("side_engine_power", SIDE, 5),
])
def test_engine_power_acts_in_both_directions(param, action, dim):
    def effect(level):
        env = make("lunarlander", Perturbation.single(param, level))
        return run(env, [action] * 10)[-1, dim]

    low, nominal, high = effect(0.7), effect(1.0), effect(1.3)
    lift = [abs(v - effect(1e-6)) for v in (low, nominal, high)]  # ~no engine: free fall only
    assert lift[0] < lift[1] < lift[2]
    assert lift[0] == pytest.approx(0.7 * lift[1], rel=0.1) and lift[2] == pytest.approx(1.3 * lift[1], rel=0.1)


def test_main_power_leaves_side_engines_alone():
    env = make("lunarlander", Perturbation.single("main_engine_power", 0.5))
    assert env.unwrapped.main_engine_power == pytest.approx(6.5)
    assert env.unwrapped.side_engine_power == pytest.approx(0.6)
    # side-engine-only flight is the nominal one (main engine off)
    np.testing.assert_array_equal(run(env, [SIDE] * 10), run(make("lunarlander"), [SIDE] * 10))


def test_module_restored_after_a_failing_step():
    lander = make("lunarlander", Perturbation.single("engine_power", 2.0)).unwrapped
    with pytest.raises(AssertionError):
        lander.step(MAIN)  # before reset: Gymnasium's step asserts
    assert (lunar_lander.MAIN_ENGINE_POWER, lunar_lander.SIDE_ENGINE_POWER) == (13.0, 0.6)


def test_wind_power_is_absolute_and_zero_means_off():
    assert make("lunarlander").unwrapped.enable_wind is False
    windy = make("lunarlander", Perturbation.single("wind_power", 5.0))
    assert windy.unwrapped.enable_wind is True and windy.unwrapped.wind_power == 5.0
    calm = [np.zeros(2, dtype=np.float32)] * 30
    np.testing.assert_array_equal(run(make("lunarlander", Perturbation.single("wind_power", 0.0)), calm),
                                  run(make("lunarlander"), calm))
    drift = run(windy, calm)[-1, 2] - run(make("lunarlander"), calm)[-1, 2]
    assert abs(drift) > 1e-3  # wind pushes horizontally


def test_gravity_factor_outside_gymnasiums_asserted_range():
    env = make("lunarlander", Perturbation.single("gravity", 1.3))
    env.reset(seed=0)
    assert tuple(env.unwrapped.world.gravity) == pytest.approx((0.0, -13.0))
    assert make("lunarlander").unwrapped.gravity == -10.0
