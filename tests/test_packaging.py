"""What ``pip install`` puts in site-packages: one package, ``robustbench_rl``, and the .pth line that
registers the Gymnasium ids; the repository's ``algorithms/`` and ``envs/`` inside it, so the names
``algorithms`` and ``envs`` stay free for the distributions that own them on PyPI."""

import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import pytest

import robustbench_rl

ROOT = Path(robustbench_rl.__file__).resolve().parents[1]
PTH = "robustbench_rl-gymnasium.pth"

pytestmark = pytest.mark.slow  # a wheel built, and a venv made and installed into


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    done = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                           "-w", str(out), str(ROOT)], capture_output=True, text=True, timeout=600, cwd=out)
    assert done.returncode == 0, done.stderr
    (path,) = out.glob("*.whl")
    return path


def test_the_wheel_holds_one_package_and_the_pth_line(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names}
    assert top == {"robustbench_rl", "robustbench_rl-0.1.0.dist-info", PTH}, top
    assert "robustbench_rl/algorithms/dr_sac.py" in names and "robustbench_rl/envs/registry.py" in names


def test_a_fresh_venv_resolves_neither_envs_nor_algorithms_to_the_suite(wheel, tmp_path):
    env = tmp_path / "venv"
    venv.EnvBuilder(with_pip=True).create(env)
    python = env / "bin" / "python"
    done = subprocess.run([str(python), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)],
                          capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    probe = ("import importlib.util as u, json, site; "
             "print(json.dumps({n: u.find_spec(n) is not None for n in ('envs', 'algorithms')}))")
    done = subprocess.run([str(python), "-c", probe], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == '{"envs": false, "algorithms": false}'
    site_packages = next(env.glob("lib/python*/site-packages"))
    assert (site_packages / "robustbench_rl" / "envs" / "registry.py").is_file()
    assert not (site_packages / "envs").exists() and not (site_packages / "algorithms").exists()
