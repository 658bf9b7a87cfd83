"""The one registry of environments and perturbations.

Each env lists its Gymnasium id, episode length, perturbable physical parameters with their nominal
values, and which observation dimensions noise may touch. ``make`` builds an env with a
``Perturbation`` applied to that instance only.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Literal, NoReturn

import gymnasium as gym
from gymnasium.envs.registration import EnvSpec as GymEnvSpec

from robustbench_rl.envs.wrappers import DefaultSeed, ObservationNoise, RandomAction

PERTURBATION_KINDS: tuple[str, ...] = ("obs_noise", "obs_cauchy", "random_action")
FACTOR_RANGE = (0.01, 10.0)  # a factor's levels: 1% to ten times the nominal value
NOISE_MAX = 100.0  # the largest observation-noise std or Cauchy scale
"""Perturbations every env supports; the level is an absolute std, scale or probability."""


class UnknownChoiceError(ValueError, KeyError):
    """A name that is not one of the valid choices; the message lists them (and a close match)."""

    def __str__(self) -> str:
        return str(self.args[0])


def unknown_choice(what: str, name: str, valid: list[str]) -> UnknownChoiceError:
    """Build the one-line error "unknown <what> 'x'; valid: a, b (did you mean 'a'?)"."""
    message = f"unknown {what} {name!r}; valid: {', '.join(valid)}"
    close = difflib.get_close_matches(name, valid, n=1)
    if close:
        message += f" (did you mean {close[0]!r}?)"
    return UnknownChoiceError(message)


@dataclass(frozen=True)
class ParamSpec:
    """A perturbable physical parameter.

    ``unit == "factor"``: a level multiplies the nominal value (1.2 = +20%).
    ``unit == "absolute"``: the level is the value itself (Reacher's joint_damping 1..7).
    """

    name: str
    nominal: float
    unit: Literal["factor", "absolute"]
    description: str
    high: float | None = None  # the largest level (None: FACTOR_RANGE's for a factor)
    low: float | None = None  # the smallest (None: FACTOR_RANGE's for a factor, 0 for an absolute value)

    @property
    def bounds(self) -> tuple[float, float]:
        """The levels this parameter takes: a factor within FACTOR_RANGE, an absolute value from 0 to
        ``high``, unless the parameter says otherwise; beyond them the physics is no longer the env's
        (or overflows)."""
        if self.unit == "factor":
            return (FACTOR_RANGE[0] if self.low is None else self.low,
                    FACTOR_RANGE[1] if self.high is None else self.high)
        return 0.0 if self.low is None else self.low, float(math.inf if self.high is None else self.high)

    @property
    def nominal_level(self) -> float:
        """The level that leaves the env at its nominal value."""
        return 1.0 if self.unit == "factor" else self.nominal

    def value(self, level: float) -> float:
        """The physical value at a perturbation level."""
        return self.nominal * level if self.unit == "factor" else level

    def level(self, value: float) -> float:
        """The perturbation level at which the parameter has physical ``value`` (inverse of ``value``)."""
        return value / self.nominal if self.unit == "factor" else value

    def validate(self, level: float) -> None:
        """A level within :attr:`bounds`; ValueError naming them otherwise."""
        if not math.isfinite(level):
            raise ValueError(f"{self.name}: level must be finite, got {level}")
        lo, hi = self.bounds
        if self.unit == "factor" and level <= 0 < lo:
            raise ValueError(f"{self.name}: factor must be > 0 (1.0 = nominal), got {level:g}")
        if self.unit == "absolute" and level < 0:
            raise ValueError(f"{self.name}: value must be >= 0, got {level:g}")
        if not lo <= level <= hi:
            what = "factor" if self.unit == "factor" else "value"
            raise ValueError(f"{self.name}: {what} must be in [{lo:g}, {hi:g}]"
                             + (" (1.0 = nominal)" if self.unit == "factor" else "") + f", got {level:g}")


@dataclass(frozen=True)
class EnvSpec:
    """One benchmark environment. ``noise_dims`` None means every observation dimension."""

    key: str
    gym_id: str
    max_episode_steps: int
    obs_dim: int
    act_dim: int
    params: tuple[ParamSpec, ...]
    noise_dims: tuple[int, ...] | None = None
    # pairs of observation dimensions that are (cos, sin) of an angle: on the unit circle
    unit_circle_dims: tuple[tuple[int, int], ...] = ()

    def param(self, name: str) -> ParamSpec:
        """The parameter called ``name``; an error naming the valid ones otherwise."""
        for spec in self.params:
            if spec.name == name:
                return spec
        raise unknown_choice(f"parameter for {self.key}", name, [p.name for p in self.params])

    @property
    def param_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.params)

    def validate(self, perturbation: Perturbation) -> None:
        """Raise ValueError if the perturbation names a parameter this env lacks or a bad level."""
        for name, level in perturbation.params.items():
            if name not in self.param_names:
                valid = [*self.param_names, *PERTURBATION_KINDS]
                raise unknown_choice(f"perturbation for {self.key}", name, valid)
            self.param(name).validate(level)


class _FrozenParams(dict[str, float]):
    """Perturbation.params: an immutable, hashable dict, so Perturbation is hashable and a
    ``dataclasses.asdict`` of it serializes to JSON as is."""

    def __init__(self, items: Mapping[str, float] | Iterable[tuple[str, float]] = ()) -> None:
        super().__init__(sorted((str(k), float(v)) for k, v in dict(items).items()))

    def __hash__(self) -> int:  # type: ignore[override]
        return hash(tuple(self.items()))

    def _immutable(self, *args: object, **kwargs: object) -> NoReturn:
        raise TypeError("perturbation parameters are immutable")

    __setitem__ = __delitem__ = __ior__ = clear = pop = popitem = setdefault = update = _immutable  # type: ignore[assignment]

    def __reduce__(self):
        return (_FrozenParams, (dict(self),))


@dataclass(frozen=True)
class Perturbation:
    """Everything that differs from the nominal env; all kinds compose.

    params: env parameter name -> level (a factor, or the value where the parameter is "absolute").
    obs_noise: std of Gaussian noise added to the noise dims of the observation the agent sees.
    obs_cauchy: scale of Cauchy noise (``scale * standard_cauchy``) added to the same dims.
    random_action: probability that the env executes a uniformly random action instead of the agent's.
    """

    params: Mapping[str, float] = field(default_factory=dict)
    obs_noise: float = 0.0
    obs_cauchy: float = 0.0
    random_action: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "params", _FrozenParams(self.params))
        for name, level in self.params.items():
            if not math.isfinite(level):
                raise ValueError(f"{name}: level must be finite, got {level}")
        for kind in PERTURBATION_KINDS:
            level = getattr(self, kind)
            if not math.isfinite(level) or level < 0:
                raise ValueError(f"{kind} must be a finite number >= 0, got {level}")
            if kind != "random_action" and level > NOISE_MAX:
                raise ValueError(f"{kind} must be in [0, {NOISE_MAX:g}], got {level:g}")
            object.__setattr__(self, kind, float(level))
        if self.random_action > 1:
            raise ValueError(f"random_action is a probability in [0, 1], got {self.random_action}")

    @classmethod
    def single(cls, name: str, level: float) -> Perturbation:
        """One perturbation: ``name`` is an env parameter or one of PERTURBATION_KINDS."""
        if name in PERTURBATION_KINDS:
            return cls(**{name: level})
        return cls(params={name: level})

    @property
    def is_nominal(self) -> bool:
        return not self.params and not (self.obs_noise or self.obs_cauchy or self.random_action)


_PENDULUM = EnvSpec(
    key="pendulum",
    gym_id="Pendulum-v1",
    max_episode_steps=200,
    obs_dim=3,
    act_dim=1,
    params=(
        ParamSpec("length", 1.0, "factor", "pendulum length l"),
        ParamSpec("mass", 1.0, "factor", "pendulum mass m"),
        ParamSpec("gravity", 10.0, "factor", "gravitational acceleration g"),
    ),
    unit_circle_dims=((0, 1),),
)

_CARTPOLE = EnvSpec(
    key="cartpole",
    gym_id="ContinuousCartPole (project)",
    max_episode_steps=500,
    obs_dim=4,
    act_dim=1,
    params=(
        ParamSpec("force_mag", 30.0, "factor", "force at |a| = 1 (force = force_mag * a)"),
        ParamSpec("length", 0.5, "factor", "pole half-length"),
        ParamSpec("masspole", 0.1, "factor", "pole mass"),
        ParamSpec("masscart", 1.0, "factor", "cart mass"),
        ParamSpec("gravity", 9.8, "factor", "gravitational acceleration"),
    ),
)

_LUNARLANDER = EnvSpec(
    key="lunarlander",
    gym_id="LunarLander-v3",
    max_episode_steps=1000,
    obs_dim=8,
    act_dim=2,
    params=(
        ParamSpec("engine_power", 1.0, "factor", "main and side engine power together", low=0.0),  # 0: off
        ParamSpec("main_engine_power", 13.0, "factor", "main engine power", low=0.0),
        ParamSpec("side_engine_power", 0.6, "factor", "side engine power", low=0.0),
        ParamSpec(
            "wind_power", 0.0, "absolute",
            "wind power; 0 = wind off (nominal), > 0 enables wind (Gymnasium's default power is 15)",
            high=20.0,  # Gymnasium's documented bound (it warns above it)
        ),
        ParamSpec("gravity", -10.0, "factor", "gravity (negative: downwards)"),
    ),
    noise_dims=(0, 1, 2, 3, 4, 5),
)

_REACHER = EnvSpec(
    key="reacher",
    gym_id="Reacher-v5",
    max_episode_steps=50,
    obs_dim=10,
    act_dim=2,
    params=(ParamSpec("joint_damping", 1.0, "absolute", "dof_damping of joint0 and joint1", high=100.0),),
    noise_dims=(4, 5, 6, 7, 8, 9),
)

_HALFCHEETAH = EnvSpec(
    key="halfcheetah",
    gym_id="HalfCheetah-v5",
    max_episode_steps=1000,
    obs_dim=17,
    act_dim=6,
    params=(
        ParamSpec("back_stiff", 1.0, "factor", "stiffness of bthigh/bshin/bfoot (240/180/120)"),
        ParamSpec("back_damping", 1.0, "factor", "damping of bthigh/bshin/bfoot (6/4.5/3)"),
        ParamSpec("front_stiff", 1.0, "factor", "stiffness of fthigh/fshin/ffoot (180/120/60)"),
        ParamSpec("front_damping", 1.0, "factor", "damping of fthigh/fshin/ffoot (4.5/3/1.5)"),
    ),
)

ENVS: dict[str, EnvSpec] = {
    spec.key: spec for spec in (_PENDULUM, _CARTPOLE, _LUNARLANDER, _REACHER, _HALFCHEETAH)
}

# Gymnasium entry points, called with every parameter of the env as a keyword (its physical value).
# Strings, so that listing envs imports neither Box2D nor MuJoCo, and so that ``env.spec`` records
# the parameters and ``env.spec.make()`` rebuilds the same perturbed env.
_ENTRY_POINTS: dict[str, str] = {
    "pendulum": "robustbench_rl.envs.pendulum:pendulum_env",
    "cartpole": "robustbench_rl.envs.cartpole:ContinuousCartPoleEnv",
    "lunarlander": "robustbench_rl.envs.lunarlander:PerInstanceLunarLander",
    "reacher": "robustbench_rl.envs.mujoco_envs:reacher_env",
    "halfcheetah": "robustbench_rl.envs.mujoco_envs:halfcheetah_env",
}


def gym_spec_id(key: str) -> str:
    """The Gymnasium id of the envs ``make`` builds (``env.spec.id``): ``robustbench/<key>-v0``."""
    return f"robustbench/{key}-v0"


def key_of_gym_id(gym_id: str) -> str | None:
    """The env key of a Gymnasium id: the suite's own (:func:`gym_spec_id`) or the env's Gymnasium
    id (``Pendulum-v1``); None for any other."""
    for key, spec in ENVS.items():
        if gym_id in (gym_spec_id(key), spec.gym_id):
            return key
    return None


def get_spec(key: str) -> EnvSpec:
    """The spec of env ``key``; a ValueError naming the valid keys otherwise."""
    try:
        return ENVS[key]
    except KeyError:
        raise unknown_choice("env", key, sorted(ENVS)) from None


def envs_with_param(name: str) -> list[str]:
    """Env keys that have parameter ``name`` (every env for a PERTURBATION_KINDS name)."""
    if name in PERTURBATION_KINDS:
        return sorted(ENVS)
    return sorted(key for key, spec in ENVS.items() if name in spec.param_names)


def make(
    key: str, perturbation: Perturbation | None = None, seed: int | None = None, *, time_limit: bool = True
) -> gym.Env:
    """Build env ``key`` with ``perturbation`` applied to this instance only.

    The env has a TimeLimit of ``max_episode_steps`` (none with ``time_limit=False``, for an env whose
    caller sets its own); actions are in the env's own action space.
    With ``seed``, the noise and random-action streams, the action space and the first ``reset()``
    (when called without a seed) are seeded; ``reset(seed=s)`` always reseeds every stream from s.
    """
    spec = get_spec(key)
    perturbation = perturbation or Perturbation()
    spec.validate(perturbation)
    values = {p.name: p.value(perturbation.params.get(p.name, p.nominal_level)) for p in spec.params}
    gym_spec = GymEnvSpec(
        id=gym_spec_id(key),
        entry_point=_ENTRY_POINTS[key],
        max_episode_steps=spec.max_episode_steps if time_limit else None,
    )
    env = gym.make(gym_spec, **values)
    if perturbation.random_action > 0:
        env = RandomAction(env, perturbation.random_action, seed=seed)
    if perturbation.obs_noise > 0 or perturbation.obs_cauchy > 0:
        env = ObservationNoise(
            env, std=perturbation.obs_noise, cauchy_scale=perturbation.obs_cauchy,
            dims=spec.noise_dims, seed=seed,
        )
    if seed is not None:
        env = DefaultSeed(env, seed)
        env.action_space.seed(seed)
    return env


def _format_dims(dims: tuple[int, ...] | None) -> str:
    if dims is None:
        return "all"
    if list(dims) == list(range(dims[0], dims[-1] + 1)):
        return f"{dims[0]}-{dims[-1]}"
    return ",".join(map(str, dims))


def describe() -> list[dict[str, str]]:
    """One row per env for a listing: key, Gymnasium id, steps, dims, params, noise dims."""
    rows = []
    for spec in ENVS.values():
        params = ", ".join(f"{p.name}={p.nominal:g} ({p.unit})" for p in spec.params)
        dims = _format_dims(spec.noise_dims)
        rows.append({
            "env": spec.key,
            "gym_id": spec.gym_id,
            "max_episode_steps": str(spec.max_episode_steps),
            "obs_dim": str(spec.obs_dim),
            "act_dim": str(spec.act_dim),
            "params": params,
            "noise_dims": dims,
        })
    return rows
