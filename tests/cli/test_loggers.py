"""train --logger: every row of metrics.csv in TensorBoard's, W&B's and MLflow's own files, read back
with each backend's own reader; the same run with or without them; exactly once after resumes;
bad names and missing extras refused before any work; the experiment file's train.logger."""

import csv
import importlib.util
import json
import random
import subprocess
import sys

import numpy as np
import pytest
import torch
import yaml
from typer.testing import CliRunner

from robustbench_rl import store
from robustbench_rl.algorithms.sac import SAC
from robustbench_rl.cli import app

runner = CliRunner()
BACKENDS = ("tensorboard", "wandb", "mlflow")
INSTALLED = [name for name in BACKENDS if importlib.util.find_spec(name) is not None]
TINY = ["--option", "hidden=32", "--option", "batch_size=32"]
RUNS = ("sac_batch_size=32,hidden=32_seed0", "sac_batch_size=32,hidden=32_seed1")


def needs(*names):
    missing = [name for name in names if name not in INSTALLED]
    return pytest.mark.skipif(bool(missing), reason=f"the {', '.join(missing)} package is not installed "
                              f"(pip install -e '.[test]' brings it)")


@pytest.fixture(autouse=True)
def local_backends(monkeypatch):
    """The backends' defaults (W&B offline, MLflow's store under the results), whatever this shell sets."""
    for var in ("WANDB_MODE", "WANDB_PROJECT", "MLFLOW_TRACKING_URI", "MLFLOW_EXPERIMENT_NAME",
                "MLFLOW_ALLOW_FILE_STORE"):
        monkeypatch.setenv(var, "")  # restored after the test, even where the training sets it (MLflow's)
        monkeypatch.delenv(var)


def train(data, results, *args, steps=30, eval_every=10, checkpoint_every=1000):
    return runner.invoke(app, ["train", "sac", "--seeds", "0,1", "--steps", str(steps), *TINY, "--eval-every",
                               str(eval_every), "--eval-episodes", "2", "--checkpoint-every", str(checkpoint_every),
                               "--data-dir", str(data), "--results-dir", str(results), "--preset", "quick",
                               "--no-progress", *args])


# -- each backend's points, read with its own library ---------------------------------------------
def csv_points(run) -> dict[str, list[tuple[int, float]]]:
    """metrics.csv as {column: [(step, value), ...]}, the cells a row has."""
    points: dict[str, list] = {}
    with open(run / "metrics.csv", newline="") as f:
        for row in csv.DictReader(f):
            for key, value in row.items():
                if key != "step" and value != "":
                    points.setdefault(key, []).append((int(row["step"]), float(value)))
    return points


def tensorboard_points(run) -> dict:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.util import tensor_util

    events = EventAccumulator(str(store.logs_dir(run, "tensorboard")), size_guidance={"tensors": 0, "scalars": 0})
    events.Reload()
    assert not events.Tags()["scalars"]  # every value a double, none a float32 scalar
    return {tag: [(e.step, tensor_util.make_ndarray(e.tensor_proto).item()) for e in events.Tensors(tag)]
            for tag in events.Tags()["tensors"]}


def wandb_points(run) -> dict:
    """The offline run's history, as W&B's own reader of its .wandb file gives it (``wandb leet history``)."""
    runs = sorted((store.logs_dir(run, "wandb") / "wandb").glob("offline-run-*"))
    assert len(runs) == 1, runs
    out = subprocess.run([sys.executable, "-m", "wandb", "leet", "history", str(runs[0]), "--keys", "*",
                          "--limit", "1000"], capture_output=True, text=True, timeout=120)
    if out.returncode and "No such command" in out.stderr:
        pytest.skip("this wandb has no `wandb leet history`, the reader of offline runs")
    assert out.returncode == 0, out.stderr
    history = json.loads(out.stdout)
    assert history["run_name"] == run.name and not history["has_more"]
    points: dict[str, list] = {}
    for row in history["rows"]:
        for key, value in row.items():
            if not key.startswith("_"):
                points.setdefault(key, []).append((row["_step"], value))
    return points


def mlflow_points(run, uri=None) -> dict:
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=uri or store.logs_root(run.parents[2], "mlflow").resolve().as_uri())
    experiment = client.get_experiment_by_name("robustbench")
    found = [r for r in client.search_runs([experiment.experiment_id]) if r.info.run_name == run.name]
    assert len(found) == 1, found  # an earlier attempt's run deleted
    run_id = found[0].info.run_id
    return {key: [(m.step, m.value) for m in client.get_metric_history(run_id, key)]
            for key in found[0].data.metrics}


READERS = {"tensorboard": tensorboard_points, "wandb": wandb_points, "mlflow": mlflow_points}


def assert_backends_hold_metrics_csv(results, backends):
    for name in RUNS:
        run = store.runs_dir(results, "pendulum") / name
        expected = csv_points(run)
        assert {"wall_time", "train/q_loss", "eval/return_mean"} <= set(expected)
        for backend in backends:
            assert READERS[backend](run) == expected, f"{backend}: {name}"


@pytest.mark.slow
@pytest.mark.parametrize("backend", [pytest.param(b, marks=needs(b)) for b in BACKENDS])
def test_every_row_of_metrics_csv_is_in_the_backend(backend, data, tmp_path):
    r = train(data, tmp_path, "--logger", backend)
    assert r.exit_code == 0, r.output
    assert_backends_hold_metrics_csv(tmp_path, [backend])
    assert [p.name for p in (tmp_path / "logs").iterdir()] == [backend]


def run_files(results) -> dict[str, bytes]:
    """Every file of the run directories, metrics.csv without wall_time; the training's time and the
    provenance's time aside."""
    out = {}
    for path in sorted(store.runs_dir(results, "pendulum").rglob("*")):
        if path.is_file() and path.name not in ("training_time.json", "provenance.json"):
            text = path.read_bytes()
            if path.name == "metrics.csv":
                rows = list(csv.DictReader(open(path, newline="")))
                text = json.dumps([{k: v for k, v in row.items() if k != "wall_time"} for row in rows]).encode()
            out[str(path.relative_to(results))] = text
    return out


@pytest.mark.slow
@pytest.mark.skipif(not INSTALLED, reason="no logger backend installed (pip install -e '.[test]')")
def test_a_run_with_every_backend_is_the_run_without_them(data, tmp_path):
    plain = train(data, tmp_path / "csv", "--logger", "csv")
    logged = train(data, tmp_path / "all", "--logger", ",".join(["csv", *INSTALLED]))
    assert plain.exit_code == 0 and logged.exit_code == 0, plain.output + logged.output
    a, b = run_files(tmp_path / "csv"), run_files(tmp_path / "all")
    assert sorted(a) == sorted(b) and any(k.endswith("checkpoint.pt") for k in a)
    for key in a:
        assert a[key] == b[key], key
    assert not (tmp_path / "csv" / "logs").exists()
    assert_backends_hold_metrics_csv(tmp_path / "all", INSTALLED)


@pytest.mark.slow
@pytest.mark.skipif(not INSTALLED, reason="no logger backend installed (pip install -e '.[test]')")
def test_a_resumed_training_logs_every_point_once(data, tmp_path, monkeypatch):
    """Killed at steps 17 and 33 (checkpoints every 10 steps, rows every 5): the rows at 15 and 30 were
    logged before each kill and come again from the checkpoint; each backend holds each point once."""
    args = ("--logger", ",".join(INSTALLED))
    original = SAC.update
    for kill in (17, 33):
        def update(self, batch, kill=kill):
            if self.step == kill:
                raise KeyboardInterrupt
            return original(self, batch)

        with monkeypatch.context() as m:
            m.setattr(SAC, "update", update)
            r = train(data, tmp_path, *args, steps=40, eval_every=5, checkpoint_every=10)
        assert r.exit_code == 130, r.output
    status = runner.invoke(app, ["status", "--data-dir", str(data), "--results-dir", str(tmp_path)])
    assert f"--logger {','.join(INSTALLED)}" in status.stdout, status.stdout  # the command that resumes it
    r = train(data, tmp_path, *args, steps=40, eval_every=5, checkpoint_every=10)
    assert r.exit_code == 0, r.output
    assert "from step 30 of 40" in r.stderr
    assert_backends_hold_metrics_csv(tmp_path, INSTALLED)
    steps = [step for step, _ in csv_points(store.runs_dir(tmp_path, "pendulum") / RUNS[0])["eval/return_mean"]]
    assert steps == [5, 10, 15, 20, 25, 30, 35, 40]


@pytest.mark.slow
@needs("mlflow")
def test_mlflow_tracking_uri_is_used_where_it_is_set(data, tmp_path, monkeypatch):
    uri = (tmp_path / "elsewhere").as_uri()
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.setenv("MLFLOW_ALLOW_FILE_STORE", "true")  # MLflow 3 takes a file store of the user's so only
    r = train(data, tmp_path / "results", "--logger", "mlflow", steps=10, eval_every=5)
    assert r.exit_code == 0, r.output
    run = store.runs_dir(tmp_path / "results", "pendulum") / RUNS[0]
    assert mlflow_points(run, uri) == csv_points(run)
    assert not (tmp_path / "results" / "logs").exists()


def test_a_backend_draws_nothing_the_training_sees(tmp_path, monkeypatch):
    """The global generators (d3rlpy's algorithms draw from them) as they were, whatever a backend draws."""
    from robustbench_rl import loggers
    from robustbench_rl.resume import global_rng_state

    def draw(*args, **kwargs):
        random.random(), np.random.rand(), torch.rand(1)

    drawing = type("Drawing", (), {"__init__": draw, "log": draw, "close": draw})
    monkeypatch.setitem(loggers.OPENERS, "tensorboard", drawing)
    before = global_rng_state()
    with loggers.Loggers(["csv", "tensorboard"]) as sinks:
        sinks.start([(tmp_path / "runs" / "pendulum" / "sac_seed0", {})], [[{"step": 1, "train/q_loss": 0.5}]], "")
        sinks.log(0, {"step": 2, "train/q_loss": 0.25})
    after = global_rng_state()
    assert after["python"] == before["python"] and torch.equal(after["torch"], before["torch"])
    assert all(np.array_equal(a, b) for a, b in zip(after["numpy"], before["numpy"]))


def test_a_backend_that_fails_is_one_line(tmp_path, monkeypatch, capsys):
    """One that cannot start its run: LoggerError (one line, exit 2 from train) before any step; one that
    fails while logging: a warning, and the others and metrics.csv go on."""
    from robustbench_rl import loggers

    logged = []

    class Failing:
        def __init__(self, run, config, identity):
            if config.get("fail") == "start":
                raise RuntimeError("no room\nsecond line")

        def log(self, step, metrics):
            if step == 2:
                raise OSError("disk full")
            logged.append(step)

        def close(self):
            logged.append("closed")

    monkeypatch.setitem(loggers.OPENERS, "tensorboard", Failing)
    run = tmp_path / "runs" / "pendulum" / "sac_seed0"
    with pytest.raises(loggers.LoggerError, match=r"^--logger tensorboard: could not start the run of .*sac_seed0: "
                                                  r"RuntimeError: no room$"):
        loggers.Loggers(["tensorboard"]).start([(run, {"fail": "start"})], [[]], "")
    with loggers.Loggers(["csv", "tensorboard"]) as sinks:
        sinks.start([(run, {})], [[{"step": 1, "x": 1.0}]], "")
        for step in (2, 3):
            sinks.log(0, {"step": step, "x": 1.0})
    assert logged == [1, "closed"]
    assert capsys.readouterr().err == ("warning: --logger tensorboard stopped logging (OSError: disk full); "
                                       "metrics.csv has every point\n")


# -- refused before any work -----------------------------------------------------------------------
@pytest.mark.parametrize("value, message", [
    ("csv,tensorbord", "unknown logger 'tensorbord' (did you mean 'tensorboard'?); valid: csv, mlflow, "
                       "tensorboard, wandb"),
    ("csv,,wandb", "--logger takes a comma list of csv, tensorboard, wandb, mlflow"),
    ("", "--logger takes a comma list"),
])
def test_an_unknown_logger_is_one_line_and_exit_2(value, message, tmp_path):
    r = train(tmp_path / "data", tmp_path / "results", "--logger", value)
    assert r.exit_code == 2
    (line,) = r.stderr.strip().splitlines()
    assert message in line, line
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_missing_extra_names_its_install(backend, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, backend, None)  # its import fails, as where the package is absent
    r = train(tmp_path / "data", tmp_path / "results", "--logger", f"csv,{backend}")
    assert r.exit_code == 2
    (line,) = r.stderr.strip().splitlines()
    assert line == (f"Error: --logger {backend} needs the {backend} package; install it with: "
                    f"pip install 'robustbench-rl[{backend}]'")
    assert not list(tmp_path.iterdir())


# -- experiment files ------------------------------------------------------------------------------
EXPERIMENT = {"name": "tiny", "preset": "quick", "envs": ["pendulum"], "algorithms": ["sac"],
              "train": {"steps": 40}, "report": {"enabled": False}}


@pytest.mark.parametrize("logger, flag", [(["csv", "wandb"], "--logger csv,wandb"),
                                          ("tensorboard,mlflow", "--logger tensorboard,mlflow"),
                                          (None, None)])
def test_train_logger_of_an_experiment_is_the_flag(logger, flag, tmp_path):
    train_settings = {**EXPERIMENT["train"], **({"logger": logger} if logger else {})}
    (tmp_path / "tiny.yaml").write_text(yaml.safe_dump({**EXPERIMENT, "train": train_settings}))
    r = runner.invoke(app, ["run", str(tmp_path / "tiny.yaml"), "--data-dir", str(tmp_path / "d"), "--results-dir",
                            str(tmp_path / "r"), "--dry-run"])
    assert r.exit_code == 0, r.output
    (line,) = [ln for ln in r.stdout.splitlines() if ln.strip().startswith("robustbench train")]
    assert (flag in line) if flag else ("--logger" not in line), line


@pytest.mark.parametrize("logger, message", [
    (["csv", "tensorbord"], "train.logger.1: unknown logger 'tensorbord' (did you mean 'tensorboard'?)"),
    ("csv,,wandb", "train.logger: an empty element in 'csv,,wandb'"),
    ([], "train.logger: takes a non-empty list"),
])
def test_a_bad_train_logger_is_one_line_and_exit_2(logger, message, tmp_path):
    (tmp_path / "tiny.yaml").write_text(yaml.safe_dump({**EXPERIMENT, "train": {"logger": logger}}))
    r = runner.invoke(app, ["run", str(tmp_path / "tiny.yaml"), "--data-dir", str(tmp_path / "d"), "--results-dir",
                            str(tmp_path / "r"), "--dry-run"])
    assert r.exit_code == 2
    (line,) = r.stderr.strip().splitlines()
    assert message in line, line
