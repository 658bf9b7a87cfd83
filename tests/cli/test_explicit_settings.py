"""Explicit settings are kept: --dataset-seed names one dataset (that one, or one line and exit 2, never
another), and the command suggested for a corrupt run makes that run again, every setting included."""

import json
import shlex

import pytest
from typer.testing import CliRunner

from robustbench_rl.cli import app

runner = CliRunner()
COMMON = ["--preset", "quick", "--no-progress"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("explicit") / "d"
    out = runner.invoke(app, ["gen-data", "pendulum", "--behavior-steps", "200", "--samples", "600",
                              "--data-dir", str(d), *COMMON])
    assert out.exit_code == 0, out.output
    return d


def train(data, tmp_path, *extra):
    return runner.invoke(app, ["train", "sac", "--steps", "2", "--eval-episodes", "0", "--data-dir", str(data),
                               "--results-dir", str(tmp_path / "r"), *COMMON, *extra])


@pytest.mark.parametrize("seed", ["5", "0"])
def test_a_dataset_seed_given_is_that_dataset_or_an_error(data, tmp_path, seed):
    out = train(data, tmp_path, "--dataset-seed", seed)
    assert out.exit_code == 2
    (line,) = out.output.strip().splitlines()
    assert f"no dataset of seed {seed} for pendulum" in line and "td3200_eps0.5_n600_seed0" in line
    assert ("--seed 5" in line) == (seed == "5") and "robustbench gen-data pendulum" in line
    assert not (tmp_path / "r").exists()


def test_without_it_the_envs_one_dataset_is_used(data, tmp_path):
    out = train(data, tmp_path)
    assert out.exit_code == 0, out.output
    assert (tmp_path / "r" / "runs" / "pendulum" / "sac_seed0" / "COMPLETE").is_file()


@pytest.mark.slow
def test_the_suggested_retrain_command_makes_the_same_run_again(data, tmp_path):
    out = train(data, tmp_path, "--steps", "7", "--eval-episodes", "2", "--eval-every", "3", "--seed", "4",
                "--timeouts-as-terminals", "--option", "hidden=16")
    assert out.exit_code == 0, out.output
    (run,) = (tmp_path / "r" / "runs" / "pendulum").iterdir()
    before = {f: (run / f).read_bytes() for f in ("config.json", "checkpoint.pt", "policy.pt", "evaluation.json")}
    (run / "checkpoint.pt").write_bytes(b"corrupt")
    out = runner.invoke(app, ["sweep", "--env", "pendulum", "--param", "length", "--levels", "1.0", "--episodes", "1",
                              "--results-dir", str(tmp_path / "r"), *COMMON])
    assert out.exit_code == 2
    (line,) = out.output.strip().splitlines()
    command = line.split("retrain it: ", 1)[1]
    words = shlex.split(command)
    assert words[:2] == ["robustbench", "train"] and "--steps" in words and "--eval-episodes" in words
    out = runner.invoke(app, [*words[1:], "--no-progress"])
    assert out.exit_code == 0, out.output
    after = {f: (run / f).read_bytes() for f in before}
    assert json.loads(after["config.json"]) == json.loads(before["config.json"])
    assert after["checkpoint.pt"] == before["checkpoint.pt"] and after["policy.pt"] == before["policy.pt"]
    assert after["evaluation.json"] == before["evaluation.json"]


@pytest.mark.parametrize("levels, message", [
    ("1e9", "factor must be in [0.01, 10]"), ("1e300", "factor must be in [0.01, 10]"),
    ("1.0,nan", "finite"), ("1e400", "finite")])
def test_a_sweep_level_outside_its_parameters_range_is_one_line(tmp_path, levels, message):
    out = runner.invoke(app, ["sweep", "--env", "pendulum", "--param", "length", "--levels", levels,
                              "--results-dir", str(tmp_path / "r"), *COMMON])
    assert out.exit_code == 2
    (line,) = out.output.strip().splitlines()
    assert message in line and "Traceback" not in out.output, line
    assert not (tmp_path / "r").exists()


def test_an_experiment_files_level_outside_its_range_is_one_line(tmp_path):
    exp = tmp_path / "e.yaml"
    exp.write_text("envs: [pendulum]\nalgorithms: [sac]\nsweeps: [{param: length, levels: [1.0, 50.0]}]\n")
    out = runner.invoke(app, ["run", str(exp), "--data-dir", str(tmp_path / "d"), "--results-dir", str(tmp_path / "r"),
                              "--dry-run"])
    assert out.exit_code == 2
    (line,) = out.output.strip().splitlines()
    assert "length: factor must be in [0.01, 10]" in line and "got 50" in line, line


@pytest.mark.slow
def test_a_rate_measured_on_more_workers_than_cores_is_not_kept(data, tmp_path, monkeypatch):
    import os
    from pathlib import Path

    from robustbench_rl import costs

    out = train(data, tmp_path)
    assert out.exit_code == 0, out.output
    rates = Path(os.environ["ROBUSTBENCH_RATES"])

    def sweep(*extra):
        return runner.invoke(app, ["sweep", "--env", "pendulum", "--param", "length", "--levels", "1.0,1.1,1.2,1.3",
                                   "--episodes", "1", "--results-dir", str(tmp_path / "r"), *COMMON, *extra])

    rates.unlink(missing_ok=True)
    monkeypatch.setattr("robustbench_rl.executors.default_workers", lambda: 2)
    assert sweep("--workers", "100000").exit_code == 0  # four jobs: four workers on two cores
    assert costs.eval_key("pendulum") not in costs.load_rates()
    monkeypatch.setattr("robustbench_rl.runtime.live_processes", lambda: 3)  # two other jobs share the cores
    assert sweep("--workers", "1", "--episodes", "2").exit_code == 0
    assert costs.eval_key("pendulum") not in costs.load_rates()
    monkeypatch.setattr("robustbench_rl.runtime.live_processes", lambda: 1)
    assert sweep("--workers", "1", "--episodes", "3").exit_code == 0
    assert costs.load_rates()[costs.eval_key("pendulum")]["rate"] > 0


def _descendants(pid: int) -> set[int]:
    from pathlib import Path

    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    out, todo = set(), [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            out.add(child)
            todo.append(child)
    return out


@pytest.mark.slow
def test_a_killed_sweep_leaves_no_worker_behind(data, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    if not Path("/proc/self/stat").exists():
        pytest.skip("needs /proc")
    out = train(data, tmp_path, "--seeds", "0,1")
    assert out.exit_code == 0, out.output
    command = [sys.executable, "-m", "robustbench_rl.cli", "sweep", "--env", "pendulum", "--param", "length",
               "--levels", "1.0,1.1,1.2,1.3,1.4,1.5", "--episodes", "200", "--workers", "2",
               "--results-dir", str(tmp_path / "r"), *COMMON]
    sweep = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.monotonic() + 120
    workers: set[int] = set()
    while time.monotonic() < deadline and len(workers) < 3:  # the forkserver and two workers
        time.sleep(0.5)
        workers = _descendants(sweep.pid)
    assert len(workers) >= 3, "the sweep's workers did not start"
    sweep.send_signal(signal.SIGKILL)
    sweep.wait()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and any(Path(f"/proc/{w}").exists() for w in workers):
        time.sleep(0.5)
    alive = [w for w in workers if Path(f"/proc/{w}").exists()
             and Path(f"/proc/{w}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"]
    assert not alive, f"workers left behind: {alive}"


def test_a_job_that_would_not_fit_in_memory_is_refused_before_work(data, tmp_path, monkeypatch):
    monkeypatch.setattr("robustbench_rl.pipeline._available_memory", lambda: 2**30)  # 1 GiB free
    out = train(data, tmp_path, "--seeds", ",".join(map(str, range(200))))
    assert out.exit_code == 2
    (line,) = out.output.strip().splitlines()
    assert "200 seeds in one model need about" in line and "1.0 GiB available" in line, line
    assert "train at most about" in line and not list((tmp_path / "r").glob("runs/*/*"))
    out = train(data, tmp_path, "--seeds", "0,1", "--dry-run")  # two fit
    assert out.exit_code == 0, out.output
