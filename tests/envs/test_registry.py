"""Registry API: lookups, error messages, Perturbation validation; every env it makes, nominal and under
each perturbation kind, passes Gymnasium's env checker."""

import re
import pickle
import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from robustbench_rl.envs import ENVS, PERTURBATION_KINDS, Perturbation, describe, envs_with_param, get_spec, make


def test_registry_lists_the_five_envs_with_consistent_dims():
    assert set(ENVS) == {"pendulum", "cartpole", "lunarlander", "reacher", "halfcheetah"}
    for spec in ENVS.values():
        for dim in spec.noise_dims or ():
            assert 0 <= dim < spec.obs_dim


def test_unknown_env_names_valid_choices_and_close_match():
    with pytest.raises(ValueError, match=r"unknown env 'pendulm'; valid: cartpole, .*did you mean 'pendulum'"):
        get_spec("pendulm")
    with pytest.raises(ValueError, match="valid: cartpole"):
        make("nope")


def test_unknown_param_names_valid_choices():
    with pytest.raises(ValueError, match=r"valid: length, mass, gravity.*did you mean 'length'"):
        get_spec("pendulum").param("lenght")
    with pytest.raises(ValueError, match=r"valid: length, mass, gravity, obs_noise"):
        make("pendulum", Perturbation.single("force_mag", 1.1))


def test_envs_with_param():
    assert envs_with_param("back_damping") == ["halfcheetah"]
    assert envs_with_param("gravity") == ["cartpole", "lunarlander", "pendulum"]
    assert envs_with_param("obs_noise") == sorted(ENVS)
    assert envs_with_param("nope") == []


def test_param_value_by_unit():
    assert get_spec("pendulum").param("length").value(1.2) == pytest.approx(1.2)
    assert get_spec("pendulum").param("gravity").value(1.2) == pytest.approx(12.0)
    assert get_spec("reacher").param("joint_damping").value(5.0) == 5.0


def test_single_routes_kinds_and_params():
    assert Perturbation.single("obs_noise", 0.1) == Perturbation(obs_noise=0.1)
    assert Perturbation.single("random_action", 0.3).random_action == 0.3
    assert Perturbation.single("length", 1.2).params == {"length": 1.2}
    assert set(PERTURBATION_KINDS) == {"obs_noise", "obs_cauchy", "random_action"}


def test_perturbation_is_frozen_hashable_and_picklable():
    a = Perturbation(params={"mass": 2.0, "length": 1.1}, obs_noise=0.1)
    b = Perturbation(params={"length": 1.1, "mass": 2.0}, obs_noise=0.1)
    assert a == b and hash(a) == hash(b) and len({a, b}) == 1
    assert pickle.loads(pickle.dumps(a)) == a
    with pytest.raises(TypeError):
        a.params["mass"] = 3.0  # type: ignore[index]
    assert Perturbation() != a


@pytest.mark.parametrize(
    "kwargs",
    [
        {"obs_noise": -0.1},
        {"obs_cauchy": float("nan")},
        {"random_action": 1.5},
        {"random_action": -0.1},
        {"params": {"length": float("inf")}},
    ],
)
def test_perturbation_rejects_bad_levels(kwargs):
    with pytest.raises(ValueError):
        Perturbation(**kwargs)


def test_make_rejects_non_positive_factor_and_negative_absolute():
    with pytest.raises(ValueError, match="factor must be > 0"):
        make("pendulum", Perturbation.single("mass", 0.0))
    with pytest.raises(ValueError, match=">= 0"):
        make("reacher", Perturbation.single("joint_damping", -1.0))


@pytest.mark.parametrize("env, name, level, message", [
    ("pendulum", "length", 1e9, "factor must be in [0.01, 10]"),
    ("pendulum", "length", 1e-300, "factor must be in [0.01, 10]"),
    ("lunarlander", "wind_power", 25.0, "value must be in [0, 20]"),
    ("reacher", "joint_damping", 1e200, "value must be in [0, 100]"),
    ("cartpole", "obs_noise", 1e300, "obs_noise must be in [0, 100]"),
])
def test_a_level_outside_its_parameters_range_is_refused(env, name, level, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        make(env, Perturbation.single(name, level))


def test_every_preset_level_is_within_its_parameters_range():
    from robustbench_rl.presets import PRESETS

    for table in PRESETS.values():
        for key, preset in table.items():
            for param, levels in preset.sweep_levels.items():
                for level in levels:
                    ENVS[key].validate(Perturbation.single(param, level))


def test_describe_has_one_row_per_env():
    rows = {row["env"]: row for row in describe()}
    assert set(rows) == set(ENVS)
    assert rows["lunarlander"]["noise_dims"] == "0-5"
    assert "length=1 (factor)" in rows["pendulum"]["params"]


def test_perturbation_asdict_is_json_and_round_trips():
    import dataclasses
    import json

    p = Perturbation(params={"length": 1.2}, obs_cauchy=0.05)
    data = json.loads(json.dumps(dataclasses.asdict(p)))
    assert data == {"params": {"length": 1.2}, "obs_noise": 0.0, "obs_cauchy": 0.05, "random_action": 0.0}
    assert Perturbation(**data) == p


def test_gymnasium_ids_map_back_to_env_keys():
    from robustbench_rl.envs import key_of_gym_id

    for key in ENVS:
        assert key_of_gym_id(make(key).spec.id) == key
    assert key_of_gym_id("Pendulum-v1") == "pendulum" and key_of_gym_id("HalfCheetah-v5") == "halfcheetah"
    assert key_of_gym_id("MountainCarContinuous-v0") is None


# -- Gymnasium's env checker -----------------------------------------------------------------------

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
