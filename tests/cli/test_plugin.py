"""An algorithm of another package, registered through the entry-point group robustbench_rl.algorithms:
the example plugin (examples/plugin_algorithm) through train -> sweep -> report, skipped, resumed and
reproduced like a built-in; a plugin that clashes or fails to import is one line, and left out."""

import csv
import importlib
import json
import shutil
import sys
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from typer.testing import CliRunner

from robustbench_rl.algorithms import ALGORITHMS, PLUGIN_GROUP
from robustbench_rl.algorithms.common import Batch
from robustbench_rl.algorithms.protocol import Algorithm
from robustbench_rl import store
from robustbench_rl.cli import app

runner = CliRunner()
EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "plugin_algorithm"
QUICK = ["--preset", "quick", "--no-progress"]
TINY = ["--eval-episodes", "2"]
BUILT_IN = ("sac", "drsac", "drsac-accurate", "cql", "ddpg", "fqi", "rfqi")


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def install(site: Path, name: str, version: str, entry_points: dict[str, str]) -> None:
    """A distribution's metadata as an installer writes it: ``<name>-<version>.dist-info`` with
    ``METADATA`` and ``entry_points.txt``."""
    info = site / f"{name.replace('-', '_')}-{version}.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n")
    lines = [f"[{PLUGIN_GROUP}]", *(f"{k} = {v}" for k, v in entry_points.items())]
    (info / "entry_points.txt").write_text("\n".join(lines) + "\n")


@pytest.fixture
def site(tmp_path, monkeypatch):
    """A site directory on sys.path holding the example's package (not yet its metadata), the
    registry's plugins forgotten before and after."""
    site = tmp_path / "site"
    shutil.copytree(EXAMPLE / "robustbench_bc", site / "robustbench_bc", ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.syspath_prepend(str(site))
    ALGORITHMS.forget_plugins()
    yield site
    ALGORITHMS.forget_plugins()
    for module in ("robustbench_bc", "broken_plugin", "clash_plugin"):
        sys.modules.pop(module, None)


@pytest.fixture
def example(site):
    """The example package installed: its name, version and entry points from its pyproject.toml."""
    project = tomllib.loads((EXAMPLE / "pyproject.toml").read_text())["project"]
    install(site, project["name"], project["version"], project["entry-points"][PLUGIN_GROUP])
    return project


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    r = invoke("gen-data", "pendulum", "--behavior-steps", 200, "--samples", 800, "--data-dir", root, *QUICK)
    assert r.exit_code == 0, r.output
    return root


def train(data, results, *args):
    return invoke("train", "bc-example", *TINY, *args, "--data-dir", data, "--results-dir", results, *QUICK)


def listed(r) -> list[str]:
    """The algorithm names ``robustbench algos`` printed."""
    return [line.split()[0] for line in r.stdout.splitlines()[1:] if line and not line.startswith(" ")]


def warnings_of(r) -> list[str]:
    return [line for line in r.stderr.splitlines() if line.startswith("warning:")]


@pytest.mark.slow
def test_the_example_trains_sweeps_and_reports_as_a_built_in_does(site, example, data, tmp_path):
    r = invoke("algos", "--preset", "quick")
    assert r.exit_code == 0 and r.stderr == "", r.output
    assert {"bc-example", *BUILT_IN} <= set(listed(r))
    assert "from package robustbench-bc 0.1.0" in r.stdout
    results = tmp_path / "results"
    r = train(data, results, "--seeds", "0,1", "--steps", 150)
    assert r.exit_code == 0, r.output
    runs = store.runs_dir(results, "pendulum")
    assert sorted(p.name for p in runs.iterdir()) == ["bc-example_seed0", "bc-example_seed1"]
    for run in runs.iterdir():
        store.verify_checkpoint(run)
        config = json.loads((run / "config.json").read_text())
        assert config["algo"] == "bc-example" and config["versions"]["robustbench-bc"] == example["version"]
        assert config["algo_config"] == {"hidden": 256, "hidden_layers": 2, "lr": 1e-3, "batch_size": 256}
        metrics = pd.read_csv(run / "metrics.csv")
        assert list(metrics["step"]) == [100, 150] and np.isfinite(metrics["train/bc_loss"]).all()
        assert json.loads((run / "evaluation.json").read_text())["episodes"] == 2
    checkpoints = {p.name: (p / "checkpoint.pt").read_bytes() for p in runs.iterdir()}
    assert checkpoints["bc-example_seed0"] != checkpoints["bc-example_seed1"]  # the seed matters

    again = train(data, results, "--seeds", "0,1", "--steps", 150)
    assert again.exit_code == 0 and again.stdout.count("skip (complete)") == 2, again.output

    r = invoke("sweep", "--env", "pendulum", "--param", "length", "--levels", "1.0,1.2", "--episodes", 2,
               "--workers", 1, "--algos", "bc-example", "--results-dir", results, *QUICK)
    assert r.exit_code == 0, r.output
    rows = pd.read_csv(store.sweep_paths(results, "pendulum", "length")[0])
    assert sorted(zip(rows["algo"], rows["seed"], rows["level"])) == [
        ("bc-example", s, lv) for s in (0, 1) for lv in (1.0, 1.2)]
    assert np.isfinite(rows["return_mean"]).all() and (rows["episodes"] == 2).all()
    r = invoke("report", "--results-dir", results, "--data-dir", data, "--preset", "quick")
    assert r.exit_code == 0, r.output
    (times,) = csv.DictReader((results / "tables" / "training_time.csv").read_text().splitlines())
    assert times["env"] == "pendulum" and float(times["bc-example"]) > 0
    assert "bc-example" in (results / "tables" / "leaderboard.md").read_text()
    assert (results / "index.html").is_file()

    # the package uninstalled: its runs are still there, and a sweep over them says what is missing
    shutil.rmtree(next(site.glob("robustbench_bc-*.dist-info")))
    importlib.invalidate_caches()
    ALGORITHMS.forget_plugins()
    r = invoke("sweep", "--env", "pendulum", "--param", "length", "--levels", "1.0", "--episodes", 2,
               "--results-dir", results, *QUICK)
    assert r.exit_code == 2, r.output
    (line,) = r.stderr.splitlines()
    assert "bc-example_seed0: its algorithm is not available: unknown algorithm 'bc-example'; valid: " in line


def test_the_example_resumes_where_it_was_interrupted(example, data, tmp_path, monkeypatch):
    import robustbench_bc

    args = ["--steps", 60, "--checkpoint-every", 10]
    assert train(data, tmp_path / "reference", *args).exit_code == 0
    original = robustbench_bc.BC.update

    def update(self, batch):
        if self.step == 37:
            raise KeyboardInterrupt
        return original(self, batch)

    results = tmp_path / "results"
    with monkeypatch.context() as m:
        m.setattr(robustbench_bc.BC, "update", update)
        assert train(data, results, *args).exit_code == 130
    r = train(data, results, *args)
    assert r.exit_code == 0 and "from step 30 of 60" in r.stderr, r.output
    run, ref = (store.runs_dir(root, "pendulum") / "bc-example_seed0" for root in (results, tmp_path / "reference"))
    for name in ("checkpoint.pt", "evaluation.json", "COMPLETE"):
        assert (run / name).read_bytes() == (ref / name).read_bytes(), name
    no_wall = [pd.read_csv(d / "metrics.csv").drop(columns="wall_time") for d in (run, ref)]
    pd.testing.assert_frame_equal(*no_wall)


@pytest.mark.slow
def test_reproduce_plans_a_preset_that_lists_the_plugin(example, data, tmp_path, monkeypatch):
    from dataclasses import replace

    from robustbench_rl import pipeline, presets

    quick = presets.get_preset("quick", "pendulum")
    monkeypatch.setattr(pipeline, "get_preset", lambda name, env: replace(quick, algorithms=("sac", "bc-example")))
    r = invoke("reproduce", "pendulum", "--dry-run", "--data-dir", data, "--results-dir", tmp_path, *QUICK)
    assert r.exit_code == 0, r.output
    assert "train bc-example on pendulum" in r.stdout and "run " + str(tmp_path / "runs" / "pendulum" /
                                                                      "bc-example_seed0") in r.stdout
    assert not (tmp_path / "runs").exists()


def test_the_example_satisfies_the_contract_and_learns_the_behavior(example):
    """On states s in [-1, 1]^3 with actions a = (0.8 s_0, -0.5 s_1), 300 steps bring the mean
    absolute action error from that of an untrained net to under 0.05."""
    spec = ALGORITHMS["bc-example"]
    config = spec.config_cls(hidden=32, batch_size=64)
    algo = spec.cls(3, 2, config, seed=0)
    assert isinstance(algo, Algorithm) and not algo.uses_mdp_dataset and spec.cls.pretrain_steps(config) == 0
    g = torch.Generator().manual_seed(0)
    obs = torch.rand(2000, 3, generator=g) * 2 - 1
    data = Batch(obs, torch.stack([0.8 * obs[:, 0], -0.5 * obs[:, 1]], -1), torch.zeros(2000, 1), obs,
                 torch.zeros(2000, 1))
    test = data.observations[:200].numpy()

    def error(model) -> float:
        return float(np.abs(model.act(test) - data.actions[:200].numpy()).mean())

    before = error(algo)
    for _ in range(300):
        idx = torch.randint(2000, (64,), generator=g)
        algo.update(Batch(*(x[idx] for x in data)))
    assert algo.step == 300 and before > 0.2 and error(algo) < 0.05, (before, error(algo))
    fresh = spec.cls(3, 2, config, seed=0)
    fresh.load_state_dict(algo.state_dict())
    np.testing.assert_array_equal(fresh.act(test), algo.act(test))


def test_a_plugin_that_clashes_with_a_built_in_is_left_out_in_one_line(site, tmp_path):
    (site / "clash_plugin.py").write_text(
        "import dataclasses\nfrom robustbench_bc import ALGORITHM\nSAC = dataclasses.replace(ALGORITHM, name='sac')\n")
    install(site, "robustbench-clash", "1.0", {"sac": "clash_plugin:SAC"})
    r = invoke("algos", "--preset", "quick")
    assert r.exit_code == 0, r.output
    (line,) = r.stderr.splitlines()
    assert line.startswith("warning: algorithm plugin 'sac'") and "clashes with the built-in algorithm 'sac'" in line
    assert "'sac = clash_plugin:SAC'" in line and "package robustbench-clash 1.0" in line
    assert set(BUILT_IN) <= set(listed(r)) and listed(r).count("sac") == 1
    assert "SAC-N with a V network" in r.stdout and "from package" not in r.stdout
    r = invoke("train", "sac", "--dry-run", "--steps", 10, "--data-dir", tmp_path, "--results-dir", tmp_path, *QUICK)
    assert r.exit_code == 0 and "use_v_network=True" in r.stdout, r.output  # the built-in SAC's config


def test_a_plugin_that_fails_to_import_is_left_out_and_named_by_train(site, tmp_path):
    (site / "broken_plugin.py").write_text("import robustbench_no_such_dependency\nALGORITHM = None\n")
    install(site, "robustbench-broken", "2.0", {"broken-algo": "broken_plugin:ALGORITHM"})
    r = invoke("algos", "--preset", "quick")
    assert r.exit_code == 0, r.output
    (line,) = warnings_of(r)
    assert line.startswith("warning: algorithm plugin 'broken-algo'") and "package robustbench-broken 2.0" in line
    assert "'broken-algo = broken_plugin:ALGORITHM'" in line
    assert "ModuleNotFoundError: No module named 'robustbench_no_such_dependency'" in line
    assert set(BUILT_IN) <= set(listed(r)) and "broken-algo" not in listed(r)
    sweep = ["sweep", "--env", "pendulum", "--param", "length", "--algos", "broken-algo"]
    for args in (["train", "broken-algo"], sweep):
        r = invoke(*args, "--results-dir", tmp_path, *QUICK)
        assert r.exit_code == 2, r.output
        error = r.stderr.splitlines()[-1]
        assert error.startswith("Error: algorithm plugin 'broken-algo'") and "robustbench-broken 2.0" in error
        assert "ModuleNotFoundError" in error and "Traceback" not in r.output
    assert not (tmp_path / "runs").exists()


def test_bench_times_the_plugin_beside_a_built_in(example, tmp_path):
    out = tmp_path / "bench.json"
    r = invoke("bench", "--algos", "bc-example,d3rlpy-bc", "--repeats", "1", "--json", out, "--no-progress")
    assert r.exit_code == 0, r.output
    rates = {e["name"]: e["steps_per_s"] for e in json.loads(out.read_text())["results"]}
    assert set(rates) == {"bc-example", "d3rlpy-bc", "eval-env-steps", "raw-env-steps"}
    assert all(v > 0 for v in rates.values())
    assert invoke("bench", "--algos", "bc-exampel").exit_code == 2


def test_reproduce_takes_the_plugin_in_place_of_the_presets_algorithms(example, data, tmp_path):
    r = invoke("reproduce", "pendulum", "--algos", "sac,bc-example", "--dry-run", "--data-dir", data,
               "--results-dir", tmp_path, *QUICK)
    assert r.exit_code == 0, r.output
    assert "train bc-example on pendulum" in r.stdout and "train sac on pendulum" in r.stdout
    assert "train drsac on pendulum" not in r.stdout and not (tmp_path / "runs").exists()
    bad = invoke("reproduce", "pendulum", "--algos", "bc-exampel", "--dry-run", *QUICK)
    assert bad.exit_code == 2 and "did you mean 'bc-example'" in bad.output


@pytest.mark.parametrize("act, message", [
    (lambda self, obs, deterministic=True: np.full((len(obs), 1), np.nan, np.float32), "returns non-finite actions"),
    (lambda self, obs, deterministic=True: np.zeros((len(obs), 3), np.float32), "returns actions of shape [2, 3]"),
    (lambda self, obs, deterministic=True: 1 / 0, "fails on pendulum's observations"),
], ids=["nan", "shape", "raises"])
def test_a_plugins_wrong_actions_are_one_line_before_any_step(example, data, tmp_path, monkeypatch, act, message):
    import robustbench_bc

    monkeypatch.setattr(robustbench_bc.BC, "act", act)
    r = train(data, tmp_path / "results", "--steps", 5)
    assert r.exit_code == 2
    (line,) = r.output.strip().splitlines()[-1:]
    assert "plugin algorithm bc-example (robustbench-bc 0.1.0)" in line and message in line, r.output
    assert "Traceback" not in r.output
    assert not list(store.runs_dir(tmp_path / "results", "pendulum").glob("*/COMPLETE"))


@pytest.mark.parametrize("update, message", [
    (lambda self, batch: 1 / 0, "update raised at step"),
    (lambda self, batch: [1.0], "update returned list, where the contract takes a dict"),
], ids=["raises", "not-a-dict"])
def test_a_plugins_failing_update_is_one_line_and_the_run_resumes_once_fixed(example, data, tmp_path, monkeypatch,
                                                                              update, message):
    import robustbench_bc

    original = robustbench_bc.BC.update

    def fails_at_step_6(self, batch):
        return update(self, batch) if self.step >= 5 else original(self, batch)

    results = tmp_path / "results"
    with monkeypatch.context() as m:
        m.setattr(robustbench_bc.BC, "update", fails_at_step_6)
        r = train(data, results, "--steps", 9, "--checkpoint-every", 2)
    assert r.exit_code == 2
    line = r.output.strip().splitlines()[-1]
    assert line.startswith("Error: plugin algorithm bc-example (robustbench-bc 0.1.0)") and message in line, r.output
    runs = store.runs_dir(results, "pendulum")
    assert not (runs / "bc-example_seed0" / store.COMPLETE).exists() and list(runs.glob(".resume-*.pt"))
    r = train(data, results, "--steps", 9, "--checkpoint-every", 2)
    assert r.exit_code == 0, r.output
    assert "from step 4 of 9" in r.output and (runs / "bc-example_seed0" / store.COMPLETE).is_file()


def test_a_plugin_whose_trained_policy_returns_nan_is_never_complete(example, data, tmp_path, monkeypatch):
    import robustbench_bc

    act = robustbench_bc.BC.act

    def nan_once_trained(self, obs, deterministic=True):
        out = act(self, obs, deterministic)
        return np.full_like(out, np.nan) if self.step > 0 else out

    monkeypatch.setattr(robustbench_bc.BC, "act", nan_once_trained)
    results = tmp_path / "results"
    r = train(data, results, "--steps", 5)
    assert r.exit_code == 2
    (line,) = r.output.strip().splitlines()[-1:]
    assert "bc-example_seed0 diverged at step 5 (eval/return_mean nan)" in line, r.output
    run = store.runs_dir(results, "pendulum") / "bc-example_seed0"
    assert not (run / store.COMPLETE).exists() and (run / store.DIVERGED).is_file()
    for path in results.rglob("*.json"):  # every JSON the suite wrote is valid JSON
        json.loads(path.read_text(), parse_constant=lambda c: pytest.fail(f"{path}: {c}"))


def test_a_plugin_runs_wrong_actions_are_one_line_before_any_sweep_job(example, data, tmp_path, monkeypatch):
    import robustbench_bc

    results = tmp_path / "results"
    assert train(data, results, "--steps", 5).exit_code == 0
    monkeypatch.setattr(robustbench_bc.BC, "act", lambda self, obs, deterministic=True: np.zeros((len(obs), 3)))
    r = invoke("sweep", "--env", "pendulum", "--param", "length", "--levels", "1.0", "--episodes", 1,
               "--results-dir", results, *QUICK)
    assert r.exit_code == 2
    (line,) = r.output.strip().splitlines()[-1:]
    assert "bc-example_seed0, plugin algorithm bc-example (robustbench-bc 0.1.0)" in line
    assert "returns actions of shape [2, 3]" in line and not (results / "sweeps").exists()
