"""Sweeps are jobs: resumable after a crash at any point, and the same rows on every executor."""

import json
import os
import signal
import subprocess
import sys
import time

import pandas as pd
import pytest
from typer.testing import CliRunner

from robustbench_rl.cli import app

runner = CliRunner()
LEVELS = "1.0,1.1,1.2,1.3,1.4,1.5"


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("resume")
    common = ["--preset", "quick", "--no-progress"]
    for args in (["gen-data", "pendulum", "--behavior-steps", "200", "--samples", "800", "--data-dir", str(root / "d")],
                 ["train", "sac", "--steps", "20", "--eval-episodes", "0", "--data-dir", str(root / "d"),
                  "--results-dir", str(root / "r")],
                 ["train", "ddpg", "--steps", "20", "--eval-episodes", "0", "--data-dir", str(root / "d"),
                  "--results-dir", str(root / "r")]):
        r = runner.invoke(app, args + common)
        assert r.exit_code == 0, r.output
    return root


def sweep(results, *extra):
    r = runner.invoke(app, ["sweep", "--env", "pendulum", "--param", "mass", "--levels", LEVELS, "--episodes", "3",
                            "--results-dir", str(results), "--no-progress", "--preset", "quick", *extra])
    assert r.exit_code == 0, r.output
    return pd.read_csv(results / "sweeps" / "pendulum" / "mass.csv")


def fresh_results(trained, tmp_path):
    import shutil

    out = tmp_path / "results"
    shutil.copytree(trained / "r" / "runs", out / "runs")
    return out


@pytest.mark.slow
def test_resume_after_crashes_at_several_points(trained, tmp_path):
    reference = sweep(fresh_results(trained, tmp_path / "a"), "--workers", "1")
    assert len(reference) == 2 * 6
    results = fresh_results(trained, tmp_path / "b")
    sweep(results, "--workers", "1")
    jobs = sorted((results / "sweeps" / "pendulum" / ".jobs" / "mass").glob("*.json"))
    assert len(jobs) == 12
    # crash points: some jobs never ran, one was half-written, the summary CSV never written
    for j in jobs[::3]:
        j.unlink()
    jobs[1].write_text(jobs[1].read_text()[:20])
    (results / "sweeps" / "pendulum" / "mass.csv").unlink()
    pd.testing.assert_frame_equal(sweep(results, "--workers", "1"), reference)
    # a retrained run invalidates its finished jobs: its checkpoint hash no longer matches
    marker = results / "runs" / "pendulum" / "sac_seed0" / "COMPLETE"
    stale = json.loads(marker.read_text())
    job = next((results / "sweeps" / "pendulum" / ".jobs" / "mass").glob("sac_seed0*"))
    data = json.loads(job.read_text())
    data["returns"] = [0.0] * len(data["returns"])
    data["checkpoint_sha256"] = "0" * 64
    job.write_text(json.dumps(data))
    assert stale["checkpoint_sha256"] != data["checkpoint_sha256"]
    pd.testing.assert_frame_equal(sweep(results, "--workers", "1"), reference)


@pytest.mark.slow
def test_sigkill_mid_sweep_then_rerun_gives_the_uninterrupted_rows(trained, tmp_path):
    reference = sweep(fresh_results(trained, tmp_path / "a"), "--workers", "1")
    results = fresh_results(trained, tmp_path / "b")
    jobs_dir = results / "sweeps" / "pendulum" / ".jobs" / "mass"
    cmd = [sys.executable, "-m", "robustbench_rl.cli", "sweep", "--env", "pendulum", "--param", "mass", "--levels",
           LEVELS, "--episodes", "3", "--results-dir", str(results), "--no-progress", "--preset", "quick",
           "--workers", "1"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.time() + 120
    while time.time() < deadline and len(list(jobs_dir.glob("*.json"))) < 3 and proc.poll() is None:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    finished = len(list(jobs_dir.glob("*.json")))
    assert finished < 12, "the sweep ended before it could be killed"
    assert not (results / "sweeps" / "pendulum" / "mass.csv").exists()
    pd.testing.assert_frame_equal(sweep(results, "--workers", "1"), reference)


@pytest.mark.slow
def test_process_pool_gives_the_same_rows_as_one_process(trained, tmp_path):
    reference = sweep(fresh_results(trained, tmp_path / "a"), "--workers", "1")
    pd.testing.assert_frame_equal(sweep(fresh_results(trained, tmp_path / "b"), "--workers", "2"), reference)


@pytest.mark.slow
@pytest.mark.ray
def test_ray_gives_the_same_rows_as_the_local_executor(trained, tmp_path):
    """On a local Ray instance (the README's test command installs the ray extra)."""
    pytest.importorskip("ray")
    reference = sweep(fresh_results(trained, tmp_path / "a"), "--workers", "1")
    pd.testing.assert_frame_equal(
        sweep(fresh_results(trained, tmp_path / "c"), "--executor", "ray", "--workers", "2"), reference)


def test_unknown_executor_is_refused(trained, tmp_path):
    r = runner.invoke(app, ["sweep", "--env", "pendulum", "--param", "mass", "--executor", "dask",
                            "--results-dir", str(trained / "r")])
    assert r.exit_code == 2 and "valid: local, ray" in r.stderr


@pytest.mark.slow
def test_sigkill_at_ten_random_points_then_rerun_gives_the_uninterrupted_files(trained, tmp_path):
    import random

    cmd = [sys.executable, "-m", "robustbench_rl.cli", "sweep", "--env", "pendulum", "--param", "mass", "--levels",
           LEVELS, "--episodes", "3", "--no-progress", "--preset", "quick", "--workers", "1"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    reference = fresh_results(trained, tmp_path / "a")
    t0 = time.perf_counter()
    subprocess.run(cmd + ["--results-dir", str(reference)], check=True, capture_output=True, env=env)
    whole = time.perf_counter() - t0
    results = fresh_results(trained, tmp_path / "b")
    rng = random.Random(17)
    for _ in range(10):  # kill points anywhere in a whole run's time: imports, jobs, the summary's writes
        proc = subprocess.Popen(cmd + ["--results-dir", str(results)], stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, env=env)
        try:
            proc.wait(timeout=rng.uniform(0.0, whole))
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
    subprocess.run(cmd + ["--results-dir", str(results)], check=True, capture_output=True, env=env)
    for name in ("mass.csv", "mass_episodes.csv"):
        assert (results / "sweeps" / "pendulum" / name).read_bytes() == (reference / "sweeps" / "pendulum" / name).read_bytes()
