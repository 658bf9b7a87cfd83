"""Gymnasium ids for the suite's envs, their physical parameters and perturbations as keyword arguments.

    import gymnasium
    env = gymnasium.make("robustbench/Pendulum-v1", length=1.2, obs_noise=0.05)

An installed robustbench-rl registers the ids in every program that imports gymnasium
(:mod:`robustbench_rl.gymnasium_plugin`); from a source checkout that is not installed, use the
``module:id`` form, ``"robustbench_rl.gym_ids:robustbench/Pendulum-v1"``, or import this module first.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym

from robustbench_rl import envs
from robustbench_rl.envs.registry import PERTURBATION_KINDS, unknown_choice
from robustbench_rl.envs.wrappers import noisy_observation_space
from robustbench_rl import gymnasium_plugin
from robustbench_rl.gymnasium_plugin import register
from robustbench_rl.presets import get_preset

GYM_IDS: dict[str, str] = {key: gym_id for key, (gym_id, _) in gymnasium_plugin.GYM_IDS.items()}


def nominal_params(env_key: str) -> dict[str, float]:
    """Every parameter of env ``env_key`` at its nominal value: physical ones, then the perturbation kinds."""
    spec = envs.get_spec(env_key)
    return {**{p.name: p.nominal for p in spec.params}, **dict.fromkeys(PERTURBATION_KINDS, 0.0)}


def uncertainty_set(env_key: str) -> dict[str, list[float]]:
    """``{param: [min, max]}`` over the paper preset's sweep grid of env ``env_key``, in physical values
    (the grid's levels through ``ParamSpec.value``; perturbation kinds as they are)."""
    spec = envs.get_spec(env_key)
    bounds = {}
    for name, levels in get_preset("paper", env_key).sweep_levels.items():
        values = [spec.param(name).value(level) for level in levels] if name in spec.param_names else levels
        bounds[name] = [float(min(values)), float(max(values))]
    return bounds


class PerturbedEnv(gym.Env):
    """One of the suite's envs (``envs.make``) whose parameters can change from one episode to the next.

    The keyword arguments, ``get_params``/``set_params``, ``reset(options={"params": {...}})``,
    ``info["params"]`` and ``uncertainty_set`` share names and units: each physical parameter of the env
    registry in physical values (Pendulum's ``length=1.2`` is 1.2, LunarLander's ``gravity=-12`` is -12;
    the registry defines HalfCheetah's stiffness and damping as factors on the model's own values and
    Reacher's ``joint_damping`` as the damping itself), plus ``obs_noise`` (Gaussian std), ``obs_cauchy``
    (Cauchy scale) and ``random_action`` (probability). All are optional and default to nominal.

    New parameters rebuild the suite env, so an episode must start (``reset``) after ``set_params``. The
    rebuilt env's default seed is drawn from this env's ``np_random``, so an env seeded once stays
    reproducible; ``reset(seed=s)`` seeds the suite env, physics, noise and random actions, with ``s``.
    The noise dims of the observation space are unbounded whatever ``obs_noise`` is, so the space does
    not change with the parameters. Build it with ``gymnasium.make``, which adds the episode's time limit.
    """

    metadata = {"render_modes": []}

    def __init__(self, env_key: str, render_mode: str | None = None, **params: float) -> None:
        if render_mode is not None:
            raise ValueError(f"{GYM_IDS[env_key]} does not render (render_mode={render_mode!r})")
        self.env_key = env_key
        self.render_mode = render_mode
        self._params = nominal_params(env_key)
        self._params = self._with(params)
        self.suite_env = self._build(self._params)
        self.action_space = self.suite_env.action_space
        self.observation_space = noisy_observation_space(
            self.suite_env.observation_space, envs.get_spec(env_key).noise_dims
        )

    @property
    def uncertainty_set(self) -> dict[str, list[float]]:
        """``{param: [min, max]}``, the paper's sweep range of each parameter (see ``uncertainty_set``)."""
        return uncertainty_set(self.env_key)

    def get_params(self) -> dict[str, float]:
        """The current value of every parameter."""
        return dict(self._params)

    def set_params(self, **params: float) -> None:
        """Set some parameters (the others keep their values) and rebuild the suite env with them.

        A name that is not a parameter, or an invalid value, raises ValueError and changes nothing.
        """
        values = self._with(params)
        suite_env = self._build(values)
        self.suite_env.close()
        self.suite_env, self._params = suite_env, values

    def _with(self, params: Mapping[str, float]) -> dict[str, float]:
        """The current parameters updated with ``params``; a ValueError naming the valid ones for a name
        that is not one."""
        for name in params:
            if name not in self._params:
                raise unknown_choice(f"parameter of {GYM_IDS[self.env_key]}", name, list(self._params))
        try:
            return {**self._params, **{name: float(value) for name, value in params.items()}}
        except (TypeError, ValueError):
            raise ValueError(f"parameters of {GYM_IDS[self.env_key]} are numbers, got {dict(params)}") from None

    def _build(self, values: Mapping[str, float]) -> gym.Env:
        """The suite env at these values, its default seed drawn from ``np_random``; no time limit."""
        perturbation = self._perturbation(values)
        return envs.make(self.env_key, perturbation, seed=int(self.np_random.integers(2**32)), time_limit=False)

    def _perturbation(self, values: Mapping[str, float]) -> envs.Perturbation:
        """The suite's Perturbation at these values; a ValueError in the values' own terms otherwise."""
        gym_id, spec = GYM_IDS[self.env_key], envs.get_spec(self.env_key)
        levels = {p.name: p.level(values[p.name]) for p in spec.params}
        for p in spec.params:
            try:
                p.validate(levels[p.name])
            except ValueError as err:
                message = f"invalid {p.name}={values[p.name]:g} for {gym_id} (nominal {p.nominal:g}): {err}"
                raise ValueError(message) from None
        try:
            return envs.Perturbation(params=levels, **{kind: values[kind] for kind in PERTURBATION_KINDS})
        except ValueError as err:
            raise ValueError(f"invalid parameters for {gym_id}: {err}") from None

    def _info(self, info: dict[str, Any]) -> dict[str, Any]:
        return {**info, "params": self.get_params()}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Reset; ``options["params"]``, a dict of parameters, is applied (``set_params``) first."""
        super().reset(seed=seed)
        options = dict(options or {})
        if "params" in options:
            params = options.pop("params")
            if not isinstance(params, Mapping):
                raise ValueError(f"reset(options={{'params': ...}}) takes a dict of parameters of "
                                 f"{GYM_IDS[self.env_key]}, got {params!r}")
            self.set_params(**params)
        obs, info = self.suite_env.reset(seed=seed, options=options or None)
        return obs, self._info(info)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.suite_env.step(action)
        return obs, reward, terminated, truncated, self._info(info)

    def close(self) -> None:
        self.suite_env.close()


register()
