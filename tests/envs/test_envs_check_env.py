"""Every env, nominal and under each perturbation kind, passes Gymnasium's env checker."""

import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from envs import ENVS, Perturbation, make

# one parameter perturbation per env, every parameter off-nominal where it makes sense
PARAM_CHANGES = {
    "pendulum": {"length": 1.2, "mass": 1.5, "gravity": 0.9},
    "cartpole": {"force_mag": 0.8, "length": 1.2, "masspole": 1.5, "masscart": 0.9, "gravity": 1.1},
    "lunarlander": {"engine_power": 0.8, "main_engine_power": 1.1, "side_engine_power": 0.9,
                    "wind_power": 10.0, "gravity": 1.25},
    "reacher": {"joint_damping": 5.0},
    "halfcheetah": {"back_stiff": 1.2, "back_damping": 1.5, "front_stiff": 1.8, "front_damping": 0.7},
}
KINDS = {
    "nominal": Perturbation(),
    "params": None,
    "obs_noise": Perturbation(obs_noise=0.1),
    "obs_cauchy": Perturbation(obs_cauchy=0.1),
    "random_action": Perturbation(random_action=0.5),
}
# warnings Gymnasium's checker gives for things that are by design here
EXPECTED = ("different from the unwrapped", "symmetric and normalized", "infinity", "is deprecated")


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("key", sorted(ENVS))
def test_check_env(key, kind):
    perturbation = KINDS[kind] or Perturbation(params=PARAM_CHANGES[key])
    env = make(key, perturbation, seed=0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    unexpected = [str(w.message) for w in caught if not any(e in str(w.message) for e in EXPECTED)]
    assert not unexpected
    obs, _ = env.reset(seed=1)
    assert obs.shape == (ENVS[key].obs_dim,) and env.action_space.shape == (ENVS[key].act_dim,)
    assert env.spec.max_episode_steps == ENVS[key].max_episode_steps


def test_param_changes_cover_every_param():
    for key, spec in ENVS.items():
        assert set(PARAM_CHANGES[key]) == set(spec.param_names)


@pytest.mark.parametrize("key", ["pendulum", "reacher", "halfcheetah"])
def test_time_limit_truncates_at_max_episode_steps(key):
    env = make(key, seed=0)
    env.reset(seed=0)
    action = np.zeros(ENVS[key].act_dim, dtype=np.float32)
    flags = [env.step(action)[2:4] for _ in range(ENVS[key].max_episode_steps)]
    assert flags[-1] == (False, True)
    assert not any(terminated or truncated for terminated, truncated in flags[:-1])
