"""Continuous LunarLander-v3 with per-instance engine powers, wind and gravity.

Gymnasium reads the engine powers from the module constants ``MAIN_ENGINE_POWER`` and
``SIDE_ENGINE_POWER`` inside ``step``. ``PerInstanceLunarLander.step`` sets them to this instance's
values for the duration of its own step and restores them afterwards (under a lock, so landers
stepped from several threads do not see each other's values); the module is never left patched.
"""

from __future__ import annotations

import threading

from gymnasium.envs.box2d import lunar_lander
from gymnasium.utils import EzPickle

_ENGINE_LOCK = threading.Lock()


class PerInstanceLunarLander(lunar_lander.LunarLander):
    """``LunarLander(continuous=True)`` whose engine powers, wind and gravity belong to the instance.

    ``engine_power`` multiplies both engines; ``wind_power`` 0 turns the wind off (the nominal env),
    > 0 turns it on with that power. Gravity is set after construction, so values below Gymnasium's
    asserted range (-12, 0) are allowed for perturbation sweeps.
    """

    def __init__(
        self,
        *,
        engine_power: float = 1.0,
        main_engine_power: float = lunar_lander.MAIN_ENGINE_POWER,
        side_engine_power: float = lunar_lander.SIDE_ENGINE_POWER,
        wind_power: float = 0.0,
        gravity: float = -10.0,
        render_mode: str | None = None,
    ) -> None:
        super().__init__(
            render_mode=render_mode,
            continuous=True,
            enable_wind=wind_power > 0,
            wind_power=wind_power if wind_power > 0 else 15.0,
        )
        EzPickle.__init__(
            self,
            engine_power=engine_power,
            main_engine_power=main_engine_power,
            side_engine_power=side_engine_power,
            wind_power=wind_power,
            gravity=gravity,
            render_mode=render_mode,
        )
        self.gravity = gravity  # read by reset() when it builds the Box2D world
        self.main_engine_power = engine_power * main_engine_power
        self.side_engine_power = engine_power * side_engine_power

    def step(self, action):
        with _ENGINE_LOCK:
            saved = lunar_lander.MAIN_ENGINE_POWER, lunar_lander.SIDE_ENGINE_POWER
            lunar_lander.MAIN_ENGINE_POWER = self.main_engine_power
            lunar_lander.SIDE_ENGINE_POWER = self.side_engine_power
            try:
                return super().step(action)
            finally:
                lunar_lander.MAIN_ENGINE_POWER, lunar_lander.SIDE_ENGINE_POWER = saved
