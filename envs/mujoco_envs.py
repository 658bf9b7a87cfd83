"""Reacher-v5 and HalfCheetah-v5 with per-joint damping and stiffness set on the compiled model.

Each env instance compiles its own ``mujoco.MjModel``, so writing ``model.dof_damping`` and
``model.jnt_stiffness`` changes that instance only. Joints are looked up by name, and only the named
joints change.
"""

from __future__ import annotations

import contextlib
import warnings

import mujoco
from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv
from gymnasium.envs.mujoco.reacher_v5 import ReacherEnv

REACHER_JOINTS = ("joint0", "joint1")
BACK_JOINTS = ("bthigh", "bshin", "bfoot")
FRONT_JOINTS = ("fthigh", "fshin", "ffoot")


@contextlib.contextmanager
def _gymnasium_xml_warnings_silenced():
    """Gymnasium 1.0's HalfCheetah XML uses ``settotalmass``, which MuJoCo 4 reports as deprecated
    on every model compile (so thousands of lines in a sweep); that one message is dropped while a
    model compiles, and any other MuJoCo warning goes to Python's warnings."""
    previous = mujoco.get_mju_user_warning()

    def handler(message: str) -> None:
        if "settotalmass" not in message:
            warnings.warn(f"MuJoCo: {message}", RuntimeWarning, stacklevel=2)

    mujoco.set_mju_user_warning(handler)
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)


def joint_id(model: mujoco.MjModel, name: str) -> int:
    """The id of joint ``name``; ValueError naming the model's joints if there is none."""
    jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
    if jid < 0:
        names = [model.joint(j).name for j in range(model.njnt)]
        raise ValueError(f"no joint {name!r} in the model; joints: {', '.join(names)}")
    return jid


def dof_address(model: mujoco.MjModel, name: str) -> int:
    """The dof index of a hinge or slide joint (one dof), used to index ``model.dof_damping``."""
    return int(model.jnt_dofadr[joint_id(model, name)])


def reacher_env(*, joint_damping: float, render_mode: str | None = None) -> ReacherEnv:
    """Gymnasium's Reacher-v5 with ``dof_damping`` of joint0 and joint1 set to ``joint_damping``."""
    with _gymnasium_xml_warnings_silenced():
        env = ReacherEnv(render_mode=render_mode)
    for name in REACHER_JOINTS:
        env.model.dof_damping[dof_address(env.model, name)] = joint_damping
    return env


def halfcheetah_env(
    *,
    back_stiff: float,
    back_damping: float,
    front_stiff: float,
    front_damping: float,
    render_mode: str | None = None,
) -> HalfCheetahEnv:
    """Gymnasium's HalfCheetah-v5 with each leg's joint stiffness and damping multiplied by a factor."""
    with _gymnasium_xml_warnings_silenced():
        env = HalfCheetahEnv(render_mode=render_mode)
    model = env.model
    for joints, stiff, damping in ((BACK_JOINTS, back_stiff, back_damping), (FRONT_JOINTS, front_stiff, front_damping)):
        for name in joints:
            model.jnt_stiffness[joint_id(model, name)] *= stiff
            model.dof_damping[dof_address(model, name)] *= damping
    return env
