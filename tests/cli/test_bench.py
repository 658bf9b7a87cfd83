"""`robustbench bench` in its tiny mode: every entry runs and the JSON has the documented shape."""

import json

import pytest
from typer.testing import CliRunner

from robustbench_rl.bench import TARGETS
from robustbench_rl.cli import app

NAMES = {"sac", "sac-eager", "sac-fp32", "sac-5seeds", "sac-5seeds-eager", "sac-5seeds-fp32", "drsac", "drsac-fp32", "d3rlpy-sac", "rfqi", "eval-env-steps", "raw-env-steps"}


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


def test_every_robustbench_process_waits_passively_unless_told_otherwise():
    import os
    import subprocess
    import sys

    show = "import os, robustbench_rl; print(os.environ.get('OMP_WAIT_POLICY'))"
    base = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "ROBUSTBENCH_OMP_WAIT")}
    run = lambda env: subprocess.run([sys.executable, "-c", show], env=env, capture_output=True, text=True).stdout.strip()  # noqa: E731
    assert run(base) == "PASSIVE"
    assert run({**base, "OMP_WAIT_POLICY": "ACTIVE"}) == "ACTIVE"
    assert run({**base, "ROBUSTBENCH_OMP_WAIT": "default"}) == "None"
