"""`robustbench bench` in its tiny mode: every entry runs and the JSON has the documented shape."""

import json

import pytest
from typer.testing import CliRunner

from robustbench_rl.bench import TARGETS
from robustbench_rl.cli import app

NAMES = {"sac", "sac-eager", "sac-fp32", "sac-5seeds", "sac-5seeds-eager", "sac-5seeds-fp32", "drsac", "drsac-fp32", "d3rlpy-sac", "rfqi", "eval-env-steps", "raw-env-steps"}


@pytest.mark.slow
@pytest.mark.compile
def test_bench_tiny_writes_every_entry(tmp_path):
    out = tmp_path / "sub" / "bench.json"
    r = CliRunner().invoke(app, ["bench", "--tiny", "--repeats", "2", "--json", str(out), "--no-progress"],
                           catch_exceptions=False)
    assert r.exit_code == 0, r.output
    report = json.loads(out.read_text())
    assert {e["name"] for e in report["results"]} == NAMES
    for e in report["results"]:
        assert e["steps_per_s"] > 0 and len(e["repeats"]) == 2
        assert e["steps_per_s"] == pytest.approx(sum(e["repeats"]) / 2, rel=1e-12)  # the median of two
        assert ("first_call_s" in e) == e["name"].endswith(("sac", "seeds", "eager", "fp32", "rfqi"))
    assert [(t["name"], t["reference"]) for t in report["targets"]] == [(n, ref) for n, ref, _ in TARGETS]
    assert "| sac / d3rlpy-sac |" in r.output and "| drsac |" in r.output


def test_bench_refuses_bad_input_in_one_line(tmp_path):
    r = CliRunner().invoke(app, ["bench", "--env", "pendulm", "--tiny"])
    assert r.exit_code == 2 and r.output.count("\n") == 1 and "pendulum" in r.output
    r = CliRunner().invoke(app, ["bench", "--repeats", "0", "--tiny"])
    assert r.exit_code == 2 and "--repeats" in r.output


@pytest.mark.slow
def test_bench_contention_tiny_measures_both_policies_alone_and_two_at_once(tmp_path):
    out = tmp_path / "contention.json"
    r = CliRunner().invoke(app, ["bench", "--contention", "--tiny", "--repeats", "1", "--seconds", "0.5",
                                 "--json", str(out), "--no-progress"])
    assert r.exit_code == 0, r.output
    report = json.loads(out.read_text())
    assert [e["policy"] for e in report["results"]] == ["torch-default", "suite"]
    for e in report["results"]:
        assert e["alone_steps_per_s"] > 0 and len(e["each_of_two"]) == 2
        assert e["ratio"] == e["each_of_two_steps_per_s"] / e["alone_steps_per_s"]
    assert "| suite |" in r.stdout


def test_trainings_share_the_cores_among_live_robustbench_processes(tmp_path, monkeypatch):
    import os
    import signal
    import subprocess
    import sys

    from robustbench_rl import runtime

    monkeypatch.setenv("ROBUSTBENCH_REGISTRY", str(tmp_path / "procs"))
    monkeypatch.delenv("ROBUSTBENCH_THREADS", raising=False)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(4)))
    runtime.register_process()
    assert runtime.live_processes() == 1 and runtime.fair_threads() == 4
    hold = "import time; from robustbench_rl import runtime; runtime.register_process(); print('in', flush=True); time.sleep(60)"
    env = {**os.environ, "ROBUSTBENCH_REGISTRY": str(tmp_path / "procs")}
    others = [subprocess.Popen([sys.executable, "-c", hold], stdout=subprocess.PIPE, text=True, env=env) for _ in range(2)]
    try:
        for p in others:
            assert p.stdout.readline().strip() == "in"
        assert runtime.live_processes() == 3 and runtime.fair_threads() == 1  # 4 cores // 3
        others[0].send_signal(signal.SIGKILL)
        others[0].wait()
        assert runtime.live_processes() == 2 and runtime.fair_threads() == 2  # a killed one no longer counts
        assert len(list((tmp_path / "procs").glob("*.lock"))) == 2  # and its file is gone
    finally:
        for p in others:
            p.kill()
            p.wait()
    # the user's count wins; "default" leaves torch's
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert runtime.fair_threads() == 3
    monkeypatch.setenv("ROBUSTBENCH_THREADS", "default")
    assert runtime.fair_threads() is None
