"""``robustbench doctor``: the facts of this machine, every env made, a problem as one line with its fix."""

import importlib.metadata
import json

import pytest
from typer.testing import CliRunner

from robustbench_rl import doctor, envs
from robustbench_rl.cli import app

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def test_every_env_is_made_here_and_the_json_holds_the_installed_versions(tmp_path):
    out = tmp_path / "doctor.json"
    result = invoke("doctor", "--json", out)
    assert result.exit_code == 0, result.output
    for key, spec in envs.ENVS.items():
        assert any(line.split()[:2] == [key, "ok"] for line in result.output.splitlines()), key
    assert "Traceback" not in result.output
    facts = json.loads(out.read_text(), parse_constant=lambda c: pytest.fail(f"{c} in the JSON"))
    env = facts["environment"]
    for name in doctor.PACKAGES:
        assert env["versions"][name] == importlib.metadata.version(name)
    assert [c["env"] for c in facts["envs"]] == list(envs.ENVS)
    assert all(c["made"] and c["error"] is None for c in facts["envs"])
    assert env["precision_auto"] in ("float32", "bfloat16")
    assert env["threads"]["suite"] >= 1 and env["threads"]["torch"] >= 1
    assert set(env["extras"]) == {"test", "ray", "minari", "tensorboard", "wandb", "mlflow"}
    assert env["extras"]["test"]["installed"]  # pytest runs this


def test_environment_is_fast_and_has_the_same_keys_every_time():
    import time

    doctor.environment()  # the imports
    t0 = time.perf_counter()
    first = doctor.environment()
    assert time.perf_counter() - t0 < 0.5
    second = doctor.environment()
    assert list(first) == list(second) and list(first["versions"]) == ["python", *doctor.PACKAGES]
    assert {k: list(v) if isinstance(v, dict) else None for k, v in first.items()} == \
        {k: list(v) if isinstance(v, dict) else None for k, v in second.items()}


def test_a_missing_package_is_one_line_with_its_pip_install(monkeypatch):
    real = importlib.metadata.version

    def version(name):
        if name.lower() == "box2d":
            raise importlib.metadata.PackageNotFoundError(name)
        return real(name)

    monkeypatch.setattr(importlib.metadata, "version", version)
    monkeypatch.setattr(doctor, "check_envs", lambda: [])
    result = invoke("doctor")
    assert result.exit_code == 0, result.output
    lines = [line for line in result.output.splitlines() if "box2d" in line]
    assert lines == ["  box2d        MISSING; fix: pip install 'box2d>=2.3.10'"]
    assert "1 problem(s)" in result.output


def test_an_env_that_cannot_be_made_is_one_line_and_exit_code_1(monkeypatch, tmp_path):
    real = envs.make

    def make(key, *args, **kwargs):
        if key == "lunarlander":
            raise RuntimeError("Box2D world exploded\nsecond line of the error")
        return real(key, *args, **kwargs)

    monkeypatch.setattr(envs, "make", make)
    out = tmp_path / "doctor.json"
    result = invoke("doctor", "--json", out)
    assert result.exit_code == 1, result.output
    lines = [line for line in result.output.splitlines() if "lunarlander" in line]
    assert len(lines) == 1 and "RuntimeError: Box2D world exploded; fix: pip install -e ." in lines[0], lines
    assert "second line" not in result.output and "Traceback" not in result.output
    assert "4 of 5 envs made" in result.output
    check = {c["env"]: c for c in json.loads(out.read_text())["envs"]}["lunarlander"]
    assert not check["made"] and check["error"] == "RuntimeError: Box2D world exploded"


def test_a_failed_import_names_the_requirement_to_install(monkeypatch):
    def make(key, *args, **kwargs):
        try:
            import Box2D_not_here  # noqa: F401
        except ImportError as e:
            e.name = "Box2D"  # as gymnasium's DependencyNotInstalled, raised from the ImportError
            raise RuntimeError("Box2D is not installed") from e

    monkeypatch.setattr(envs, "make", make)
    checks = doctor.check_envs()
    assert {c["fix"] for c in checks} == {"pip install 'box2d>=2.3.10'"}
    assert not any(c["made"] for c in checks)


@pytest.mark.parametrize("where", ["file-in-the-way", "directory"])
def test_json_to_an_unwritable_path_is_one_line_and_exit_code_2(tmp_path, where):
    if where == "file-in-the-way":
        (tmp_path / "a-file").write_text("")
        path = tmp_path / "a-file" / "doctor.json"
    else:
        path = tmp_path
    result = invoke("doctor", "--json", path)
    assert result.exit_code == 2, result.output
    assert len(result.output.strip().splitlines()) == 1 and result.output.startswith("Error: --json")
    assert "Traceback" not in result.output
