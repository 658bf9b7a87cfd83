"""Reacher and HalfCheetah: joint lookups change exactly the named dofs, per instance."""

import gymnasium as gym
import numpy as np
import pytest

from robustbench_rl.envs import Perturbation, make
from robustbench_rl.envs.mujoco_envs import dof_address, joint_id


def run(env, seed=0, steps=20):
    actions = np.random.default_rng(1).uniform(-1, 1, size=(steps, env.action_space.shape[0]))
    obs, _ = env.reset(seed=seed)
    return np.array([obs] + [env.step(a.astype(np.float32))[0] for a in actions])


def dofs_by_joint(model, names):
    return {name: model.dof_damping[model.joint(name).dofadr[0]] for name in names}


def test_reacher_joint_damping_changes_joint0_joint1_only():
    nominal = make("reacher").unwrapped.model
    model = make("reacher", Perturbation.single("joint_damping", 5.0)).unwrapped.model
    changed = np.flatnonzero(model.dof_damping != nominal.dof_damping)
    expected = sorted(int(nominal.joint(name).dofadr[0]) for name in ("joint0", "joint1"))
    assert changed.tolist() == expected
    assert dofs_by_joint(model, ["joint0", "joint1"]) == {"joint0": 5.0, "joint1": 5.0}
    assert dofs_by_joint(nominal, ["joint0", "joint1"]) == {"joint0": 1.0, "joint1": 1.0}
    np.testing.assert_array_equal(model.jnt_stiffness, nominal.jnt_stiffness)


@pytest.mark.parametrize(("param", "joints", "field"), [
    ("back_stiff", ("bthigh", "bshin", "bfoot"), "stiffness"),
    ("back_damping", ("bthigh", "bshin", "bfoot"), "damping"),
    ("front_stiff", ("fthigh", "fshin", "ffoot"), "stiffness"),
    ("front_damping", ("fthigh", "fshin", "ffoot"), "damping"),
])
def test_halfcheetah_factor_scales_exactly_the_named_joints(param, joints, field):
    nominal = make("halfcheetah").unwrapped.model
    model = make("halfcheetah", Perturbation.single(param, 1.5)).unwrapped.model
    if field == "stiffness":
        before, after = nominal.jnt_stiffness, model.jnt_stiffness
        index = sorted(int(nominal.joint(name).id) for name in joints)
        np.testing.assert_array_equal(model.dof_damping, nominal.dof_damping)
    else:
        before, after = nominal.dof_damping, model.dof_damping
        index = sorted(int(nominal.joint(name).dofadr[0]) for name in joints)
        np.testing.assert_array_equal(model.jnt_stiffness, nominal.jnt_stiffness)
    assert np.flatnonzero(after != before).tolist() == index
    np.testing.assert_allclose(after[index], 1.5 * before[index])


def test_halfcheetah_nominal_values_are_the_papers():
    model = make("halfcheetah").unwrapped.model
    names = ("bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot")
    assert [model.jnt_stiffness[joint_id(model, n)] for n in names] == [240, 180, 120, 180, 120, 60]
    assert [model.dof_damping[dof_address(model, n)] for n in names] == [6, 4.5, 3, 4.5, 3, 1.5]


def test_unknown_joint_names_the_joints():
    model = make("reacher").unwrapped.model
    with pytest.raises(ValueError, match="joints: joint0, joint1"):
        joint_id(model, "joint2")


@pytest.mark.parametrize(("key", "gym_id", "param", "level"), [
    ("reacher", "Reacher-v5", "joint_damping", 7.0),
    ("halfcheetah", "HalfCheetah-v5", "back_damping", 2.0),
])
def test_nominal_equals_gymnasium_and_perturbation_is_isolated(key, gym_id, param, level):
    perturbed = make(key, Perturbation.single(param, level))
    nominal = make(key)
    np.testing.assert_array_equal(run(nominal), run(gym.make(gym_id)))
    assert not np.allclose(run(perturbed), run(nominal))


def test_gymnasium_xml_deprecation_is_not_printed_per_env(capfd):
    from robustbench_rl import envs as registry

    for _ in range(3):
        registry.make("halfcheetah").close()
    out, err = capfd.readouterr()
    assert "settotalmass" not in out + err
