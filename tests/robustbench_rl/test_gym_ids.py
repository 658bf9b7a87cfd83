"""The robustbench/ Gymnasium ids: checker, physics from keyword arguments, parameters, uncertainty sets."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from robustbench_rl.envs import ENVS, PERTURBATION_KINDS, Perturbation, make
from robustbench_rl.gym_ids import GYM_IDS, nominal_params, uncertainty_set
from robustbench_rl.presets import PAPER

# warnings Gymnasium's checker gives for things that are by design here
EXPECTED = ("different from the unwrapped", "symmetric and normalized", "infinity", "is deprecated")
PERTURBED = {"obs_noise": 0.1, "obs_cauchy": 0.05, "random_action": 0.3}


def perturbed_kwargs(key: str) -> dict[str, float]:
    """Every physical parameter at the top of its uncertainty set, and every perturbation kind on."""
    physical = {name: bounds[1] for name, bounds in uncertainty_set(key).items() if name not in PERTURBATION_KINDS}
    return {**physical, **PERTURBED}


def rollout(env: gym.Env, seed: int, steps: int = 20) -> np.ndarray:
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    trajectory = [obs]
    for _ in range(steps):
        trajectory.append(env.step(env.action_space.sample())[0])
    return np.array(trajectory)


@pytest.mark.parametrize("perturbed", [False, True], ids=["nominal", "perturbed"])
@pytest.mark.parametrize("key", sorted(GYM_IDS))
def test_check_env(key, perturbed):
    env = gym.make(GYM_IDS[key], **(perturbed_kwargs(key) if perturbed else {}))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    unexpected = [str(w.message) for w in caught if not any(e in str(w.message) for e in EXPECTED)]
    assert not unexpected
    assert env.spec.max_episode_steps == ENVS[key].max_episode_steps
    assert env.observation_space.shape == (ENVS[key].obs_dim,) and env.action_space.shape == (ENVS[key].act_dim,)


@pytest.mark.parametrize(("key", "kwargs", "physical"), [
    ("pendulum", {"length": 1.2, "mass": 1.5, "gravity": 12.0}, {"l": 1.2, "m": 1.5, "g": 12.0}),
    # values, not factors: nominal half-length 0.5, force_mag 30
    ("cartpole", {"length": 0.6, "force_mag": 24.0}, {"length": 0.6, "force_mag": 24.0}),
    ("lunarlander", {"gravity": -12.0, "engine_power": 0.8}, {"gravity": -12.0, "main_engine_power": 13.0 * 0.8}),
])
def test_kwargs_set_the_physics(key, kwargs, physical):
    base = gym.make(GYM_IDS[key], **kwargs).unwrapped.suite_env.unwrapped
    for attr, value in physical.items():
        assert getattr(base, attr) == pytest.approx(value)


def test_halfcheetah_factors_multiply_the_model_stiffness_and_damping():
    model = gym.make(GYM_IDS["halfcheetah"], back_stiff=1.5, front_damping=2.0).unwrapped.suite_env.unwrapped.model
    joint = model.joint("bthigh").id
    assert model.jnt_stiffness[joint] == pytest.approx(240 * 1.5)
    assert model.dof_damping[model.jnt_dofadr[model.joint("ffoot").id]] == pytest.approx(1.5 * 2.0)
    assert model.dof_damping[model.jnt_dofadr[model.joint("bfoot").id]] == pytest.approx(3.0)


def test_an_episode_is_the_suite_envs_episode_at_the_same_seed():
    kwargs = {"length": 1.3, "obs_noise": 0.1, "random_action": 0.2}
    suite = make("pendulum", Perturbation(params={"length": 1.3}, obs_noise=0.1, random_action=0.2))
    np.testing.assert_array_equal(rollout(gym.make(GYM_IDS["pendulum"], **kwargs), 3), rollout(suite, 3))
    nominal = rollout(gym.make(GYM_IDS["pendulum"]), 3)
    assert not np.allclose(rollout(gym.make(GYM_IDS["pendulum"], length=1.3), 3), nominal)
    noisy, again, other = (rollout(gym.make(GYM_IDS["pendulum"], obs_noise=0.1), s) for s in (3, 3, 4))
    assert not np.allclose(noisy, nominal)
    np.testing.assert_array_equal(noisy, again)
    assert not np.allclose(noisy, other)


def test_get_set_params_and_reset_options_round_trip():
    env = gym.make(GYM_IDS["pendulum"], length=1.2)
    inner = env.unwrapped
    assert inner.get_params() == {**nominal_params("pendulum"), "length": 1.2}
    inner.set_params(mass=2.0, obs_noise=0.1)
    assert inner.get_params() == {**nominal_params("pendulum"), "length": 1.2, "mass": 2.0, "obs_noise": 0.1}
    assert inner.suite_env.unwrapped.m == 2.0 and inner.suite_env.unwrapped.l == 1.2
    _, info = env.reset(seed=0, options={"params": {"gravity": 14.0, "obs_noise": 0.0}})
    expected = {**nominal_params("pendulum"), "length": 1.2, "mass": 2.0, "gravity": 14.0}
    assert inner.get_params() == expected and info["params"] == expected
    assert inner.suite_env.unwrapped.g == 14.0
    *_, info = env.step(env.action_space.sample())
    assert info["params"] == expected
    info["params"]["length"] = 9.0  # a copy: the env keeps its own
    assert inner.get_params()["length"] == 1.2


def test_new_params_need_a_reset_and_a_seeded_env_stays_reproducible():
    def episode_after_set_params() -> np.ndarray:
        env = gym.make(GYM_IDS["pendulum"], obs_noise=0.1)
        env.reset(seed=7)
        env.unwrapped.set_params(length=1.4)
        with pytest.raises(gym.error.ResetNeeded):
            env.step(env.action_space.sample())
        obs, _ = env.reset()
        return np.array([obs, *(env.step(np.zeros(1, np.float32))[0] for _ in range(5))])

    np.testing.assert_array_equal(episode_after_set_params(), episode_after_set_params())


def test_time_limit_is_gymnasiums_only():
    env = gym.make(GYM_IDS["pendulum"])
    env.reset(seed=0)
    flags = [env.step(np.zeros(1, np.float32))[2:4] for _ in range(ENVS["pendulum"].max_episode_steps)]
    assert flags[-1] == (False, True) and not any(any(f) for f in flags[:-1])
    longer = gym.make(GYM_IDS["pendulum"], max_episode_steps=300)
    longer.reset(seed=0)
    assert not any(any(longer.step(np.zeros(1, np.float32))[2:4]) for _ in range(250))


def test_unknown_or_invalid_params_raise_and_change_nothing():
    with pytest.raises(ValueError, match=r"'lenght'; valid: length, mass, gravity, obs_noise, obs_cauchy, "
                                         r"random_action \(did you mean 'length'\?\)"):
        gym.make(GYM_IDS["pendulum"], lenght=1.2)
    env = gym.make(GYM_IDS["lunarlander"], gravity=-8.0)
    inner = env.unwrapped
    before, suite_env = inner.get_params(), inner.suite_env
    for bad in ({"wind": 5.0}, {"gravity": 5.0}, {"wind_power": -1.0}, {"random_action": 1.5}):
        with pytest.raises(ValueError, match="wind_power|gravity|random_action"):
            inner.set_params(engine_power=1.2, **bad)
        with pytest.raises(ValueError):
            env.reset(options={"params": bad})
    with pytest.raises(ValueError, match="are numbers"):
        inner.set_params(gravity="low")
    with pytest.raises(ValueError, match="takes a dict of parameters"):
        env.reset(options={"params": None})
    assert inner.get_params() == before and inner.suite_env is suite_env
    with pytest.raises(ValueError, match=r"length=1e\+200 .*factor must be in \[0.01, 10\]"):
        gym.make(GYM_IDS["pendulum"], length=1e200)


@pytest.mark.parametrize("key", sorted(GYM_IDS))
def test_uncertainty_set_is_the_paper_sweep_range_in_values(key):
    bounds = gym.make(GYM_IDS[key]).unwrapped.uncertainty_set
    grid = PAPER[key].sweep_levels
    assert set(bounds) == set(grid)
    for name, (low, high) in bounds.items():
        value = ENVS[key].param(name).value if name in ENVS[key].param_names else float
        assert [low, high] == pytest.approx(sorted([value(min(grid[name])), value(max(grid[name]))]))


def test_uncertainty_sets_in_physical_values():
    assert uncertainty_set("pendulum")["gravity"] == pytest.approx([10.0, 16.0])
    assert uncertainty_set("cartpole")["force_mag"] == pytest.approx([6.0, 30.0])
    assert uncertainty_set("lunarlander")["gravity"] == pytest.approx([-12.0, -6.0])
    assert uncertainty_set("reacher")["joint_damping"] == pytest.approx([1.0, 7.0])
    assert uncertainty_set("halfcheetah")["front_stiff"] == pytest.approx([1.0, 1.8])
    assert uncertainty_set("reacher")["random_action"] == pytest.approx([0.0, 1.0])
