"""The robustbench/ ids reach a program that imports nothing of the suite: the module:id form, the installed
.pth line and the Gymnasium plugin's registrations."""

import importlib.metadata
import json
import os
import site
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import pytest

from robustbench_rl import envs
import robustbench_rl
from robustbench_rl import gymnasium_plugin
from robustbench_rl.gym_ids import nominal_params

ROOT = Path(robustbench_rl.__file__).resolve().parents[1]

MAKE_AND_PRINT = """
import json, gymnasium
env = gymnasium.make({gym_id!r}, length=1.2, obs_noise=0.05)
obs, info = env.reset(seed=0)
print(json.dumps({{"params": info["params"], "l": env.unwrapped.suite_env.unwrapped.l}}))
"""


def run_fresh(code: str) -> dict:
    """Run ``code`` in a fresh interpreter, this checkout first on its path; its printed JSON."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_module_id_makes_the_env_with_nothing_imported():
    out = run_fresh(MAKE_AND_PRINT.format(gym_id="robustbench_rl.gym_ids:robustbench/Pendulum-v1"))
    assert out["params"] == {**nominal_params("pendulum"), "length": 1.2, "obs_noise": 0.05} and out["l"] == 1.2


PTH = ROOT / "robustbench_rl-gymnasium.pth"


def test_the_pth_line_registers_the_plain_ids_when_gymnasium_is_imported():
    # what the interpreter does with the installed .pth line at start-up, then a program that imports
    # nothing but gymnasium
    out = run_fresh(PTH.read_text() + MAKE_AND_PRINT.format(gym_id="robustbench/Pendulum-v1"))
    assert out["params"] == {**nominal_params("pendulum"), "length": 1.2, "obs_noise": 0.05} and out["l"] == 1.2


def test_an_install_carries_the_pth_line():
    try:
        importlib.metadata.distribution("robustbench-rl")
    except importlib.metadata.PackageNotFoundError:
        pytest.skip("robustbench-rl is not installed (pip install -e .)")
    installed = [Path(d, PTH.name) for d in site.getsitepackages() if Path(d, PTH.name).is_file()]
    assert installed, f"no {PTH.name} in {site.getsitepackages()}: reinstall (pip install -e .)"
    assert installed[0].read_text() == PTH.read_text()
    # and in this installation a fresh program finds the plain id with nothing imported
    out = run_fresh(MAKE_AND_PRINT.format(gym_id="robustbench/Pendulum-v1"))
    assert out["l"] == 1.2


@pytest.mark.slow
def test_the_ids_time_limits_are_the_env_registrys():
    for key, (gym_id, max_steps) in gymnasium_plugin.GYM_IDS.items():
        assert gym.spec(gym_id).max_episode_steps == max_steps == envs.get_spec(key).max_episode_steps
