"""The ``robustbench/`` Gymnasium ids, registered in every program that imports gymnasium.

Gymnasium 1.0 reads no plugin entry points: an id is known only once the module that registers it has
been imported. The installed distribution therefore ships ``robustbench_rl-gymnasium.pth``, whose one
line imports this module when the interpreter starts (and does nothing where another ``robustbench_rl``
without it comes first on the path). It imports nothing itself: it puts a finder on
``sys.meta_path`` that lets ``gymnasium`` load as it would, then registers the ids. The envs behind them
(:mod:`robustbench_rl.gym_ids`) are imported only when one of them is made.

    import gymnasium
    env = gymnasium.make("robustbench/Pendulum-v1", length=1.2, obs_noise=0.05)
"""

from __future__ import annotations

import importlib.abc
import importlib.util
import sys
import warnings

# env key of the suite -> (Gymnasium id, the episode's time limit as the env registry sets it)
GYM_IDS: dict[str, tuple[str, int]] = {
    "pendulum": ("robustbench/Pendulum-v1", 200),
    "cartpole": ("robustbench/ContinuousCartPole-v0", 500),
    "lunarlander": ("robustbench/LunarLanderContinuous-v3", 1000),
    "reacher": ("robustbench/Reacher-v5", 50),
    "halfcheetah": ("robustbench/HalfCheetah-v5", 1000),
}
ENTRY_POINT = "robustbench_rl.gym_ids:PerturbedEnv"


def register() -> None:
    """Register the ids of ``GYM_IDS`` with Gymnasium; ids already registered are left as they are."""
    import gymnasium

    for key, (gym_id, max_steps) in GYM_IDS.items():
        if gym_id not in gymnasium.registry:
            gymnasium.register(gym_id, entry_point=ENTRY_POINT, max_episode_steps=max_steps,
                               kwargs={"env_key": key})


class _AfterGymnasium(importlib.abc.MetaPathFinder):
    """Finds ``gymnasium`` through the other finders and registers the ids once it has loaded."""

    def find_spec(self, name, path=None, target=None):
        if name != "gymnasium":
            return None
        sys.meta_path.remove(self)  # once: the real finders take it from here
        spec = importlib.util.find_spec(name)
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec
        load = spec.loader.exec_module

        def exec_module(module) -> None:
            load(module)
            try:
                register()
            except Exception as e:  # a broken install must not break gymnasium for other programs
                warnings.warn(f"robustbench-rl could not register its Gymnasium ids: {e}", stacklevel=2)

        spec.loader.exec_module = exec_module
        return spec


def install() -> None:
    """Register now if gymnasium is loaded, else as soon as it is (what the ``.pth`` line calls)."""
    if "gymnasium" in sys.modules:
        register()
    elif not any(isinstance(f, _AfterGymnasium) for f in sys.meta_path):
        sys.meta_path.insert(0, _AfterGymnasium())
