"""Benchmark environments and their perturbations.

``make(key, Perturbation(...), seed)`` builds an env; ``ENVS`` / ``describe()`` list them.
"""

from robustbench_rl.envs.registry import (
    ENVS,
    FACTOR_RANGE,
    NOISE_MAX,
    PERTURBATION_KINDS,
    EnvSpec,
    ParamSpec,
    Perturbation,
    UnknownChoiceError,
    describe,
    envs_with_param,
    get_spec,
    gym_spec_id,
    key_of_gym_id,
    make,
)

__all__ = [
    "ENVS",
    "FACTOR_RANGE",
    "NOISE_MAX",
    "PERTURBATION_KINDS",
    "EnvSpec",
    "ParamSpec",
    "Perturbation",
    "UnknownChoiceError",
    "describe",
    "envs_with_param",
    "get_spec",
    "gym_spec_id",
    "key_of_gym_id",
    "make",
]
