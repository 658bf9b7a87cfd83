"""The contention measurement's worker environments and its printed table (the measurement itself runs in
tests/cli/test_bench.py)."""

from robustbench_rl.contention import TARGET, _worker_env, format_contention


def test_each_policy_gives_its_workers_their_own_thread_settings(monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    monkeypatch.setenv("ROBUSTBENCH_THREADS", "1")
    monkeypatch.setenv("PATH_KEPT", "yes")
    default, suite = _worker_env("torch-default"), _worker_env("suite")
    assert default["ROBUSTBENCH_THREADS"] == "default" and "ROBUSTBENCH_THREADS" not in suite
    for env in (default, suite):
        assert "OMP_NUM_THREADS" not in env and env["PATH_KEPT"] == "yes"


def test_the_table_has_one_row_per_policy_with_its_ratio_against_the_target():
    row = dict(threads_alone=2, threads_each_of_two=[1, 1], alone_steps_per_s=100.0, target=TARGET)
    report = {"env": "pendulum", "cpus": 2, "repeats": 3, "seconds": 10.0, "results": [
        {**row, "policy": "torch-default", "each_of_two_steps_per_s": 30.0, "ratio": 0.3, "met": False},
        {**row, "policy": "suite", "each_of_two_steps_per_s": 48.0, "ratio": 0.48, "met": True}]}
    lines = format_contention(report).splitlines()
    assert lines[0] == ("contention pendulum: SAC (paper preset) gradient steps/s per process, 2 CPUs, "
                        "median of 3 repeats of 10 s")
    assert lines[-2:] == [f"| torch-default | 2; 1, 1 | 100.0 | 30.0 | 0.30 | >= {TARGET} (not met) |",
                          f"| suite | 2; 1, 1 | 100.0 | 48.0 | 0.48 | >= {TARGET} (met) |"]
