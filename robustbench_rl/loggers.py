"""Where ``train --logger`` sends a run's metrics besides metrics.csv: TensorBoard, W&B, MLflow.

metrics.csv is the run's record and is always written (``csv``); each other backend gets, per run
directory, exactly its rows: at each row's gradient step, every column but ``step`` that the row has
(``wall_time``, the training losses, the ``--eval-every`` points), as 64-bit floats. A backend's run
is named by the run directory's name; its files go to ``<results>/logs/<backend>/<env>/<run>/``
(``store.logs_dir``), MLflow's to the file store ``<results>/logs/mlflow`` (``store.logs_root``).

- ``tensorboard``: torch's ``SummaryWriter`` (it needs the ``tensorboard`` package, which reads and
  shows the files too), each value a double-precision scalar.
- ``wandb``: offline (``WANDB_MODE=offline``) unless ``WANDB_MODE`` says otherwise; project
  ``$WANDB_PROJECT``, else ``robustbench``; group the env.
- ``mlflow``: the local file store unless ``MLFLOW_TRACKING_URI`` names another; experiment
  ``$MLFLOW_EXPERIMENT_NAME``, else ``robustbench``.

Resuming rewrites: whenever a training job starts, from step 0 or from its resume checkpoint, each
backend's run of each run directory starts again (an earlier attempt's files removed, its MLflow run
deleted) and gets the checkpoint's rows first, then the new rows as they come. A kill at any moment
thus leaves, once the job completes, every point of metrics.csv exactly once. (A W&B run uploaded
as it trains, ``WANDB_MODE=online``, is resumed instead: it keeps one id per run directory and
settings, and only the rows after its last step are sent.)

A backend is no part of what a run is: its calls run with the global random generators restored
afterwards, and it writes nothing into the run directory, so config.json, metrics.csv and
checkpoint.pt are the bytes of the same run trained without it.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import os
import shutil
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Protocol

from robustbench_rl import store
from robustbench_rl.options import OptionError, check_choice

CSV = "csv"
# each backend but csv: the module its import needs, which its extra of the same name installs
BACKENDS = {"tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}
LOGGERS = (CSV, *BACKENDS)


class LoggerError(store.StoreError):
    """A backend that could not start its run: one line naming it; training has not begun."""


class MetricLogger(Protocol):
    """One run directory's points in one backend."""

    def log(self, step: int, metrics: Mapping[str, float]) -> None: ...

    def close(self) -> None: ...


def parse_loggers(text: str, what: str = "--logger") -> tuple[str, ...]:
    """``--logger csv,tensorboard``: the backends, csv first (always), each once; else OptionError."""
    names = [name.strip() for name in str(text).split(",")]
    if not any(names) or "" in names:
        raise OptionError(f"{what} takes a comma list of {', '.join(LOGGERS)}, e.g. {what} csv,tensorboard; "
                          f"got '{text}'")
    for name in names:
        check_choice(name, LOGGERS, "logger")
    return tuple(dict.fromkeys([CSV, *names]))


def install_command(backend: str) -> str:
    return f"pip install 'robustbench-rl[{backend}]'"


def need_loggers(names: Sequence[str]) -> None:
    """Each backend of ``names`` importable; else OptionError naming the install that brings it."""
    for name in names:
        if name == CSV:
            continue
        try:
            importlib.import_module(BACKENDS[name])
        except ImportError:
            raise OptionError(f"--logger {name} needs the {BACKENDS[name]} package; install it with: "
                              f"{install_command(name)}") from None


@contextlib.contextmanager
def _rngs_untouched() -> Iterator[None]:
    """The global generators (Python's, numpy's, torch's) as they were before the block."""
    from robustbench_rl.resume import global_rng_state, set_global_rng_state

    state = global_rng_state()
    try:
        yield
    finally:
        set_global_rng_state(state)


def _run_key(run: Path) -> str:
    """A run directory's identity in a store shared by several results directories."""
    return hashlib.sha256(str(Path(run).resolve()).encode()).hexdigest()[:20]


class TensorBoardLogger:
    def __init__(self, run: Path, config: dict, identity: str) -> None:
        from torch.utils.tensorboard import SummaryWriter

        folder = store.logs_dir(run, "tensorboard")
        shutil.rmtree(folder, ignore_errors=True)
        self.writer = SummaryWriter(log_dir=str(folder), flush_secs=30)

    def log(self, step: int, metrics: Mapping[str, float]) -> None:
        for key, value in metrics.items():
            self.writer.add_scalar(key, value, step, new_style=True, double_precision=True)

    def close(self) -> None:
        self.writer.close()


class WandbLogger:
    def __init__(self, run: Path, config: dict, identity: str) -> None:
        import wandb

        folder = store.logs_dir(run, "wandb")
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir(parents=True)
        settings = wandb.Settings(console="off", silent=True, save_code=False, x_disable_stats=True,
                                  x_disable_meta=True)
        self.run = wandb.init(
            project=os.environ.get("WANDB_PROJECT", "robustbench"), group=Path(run).parent.name, name=Path(run).name,
            id=hashlib.sha256(f"{_run_key(run)}/{identity}".encode()).hexdigest()[:24], resume="allow",
            dir=str(folder), config=config, reinit="create_new", settings=settings,
            **({} if "WANDB_MODE" in os.environ else {"mode": "offline"}))
        self.first = self.run.step  # 0, or past the steps a resumed online run holds

    def log(self, step: int, metrics: Mapping[str, float]) -> None:
        if step >= self.first:
            self.run.log(dict(metrics), step=step)

    def close(self) -> None:
        self.run.finish()


class MlflowLogger:
    def __init__(self, run: Path, config: dict, identity: str) -> None:
        from mlflow.entities import ViewType
        from mlflow.exceptions import MlflowException
        from mlflow.tracking import MlflowClient

        uri = os.environ.get("MLFLOW_TRACKING_URI")
        if not uri:
            root = store.logs_root(Path(run).parents[2], "mlflow")
            root.mkdir(parents=True, exist_ok=True)
            uri = root.resolve().as_uri()
            os.environ.setdefault("MLFLOW_ALLOW_FILE_STORE", "true")  # MLflow 3 keeps it, in maintenance mode
        self.client = MlflowClient(tracking_uri=uri)
        name = os.environ.get("MLFLOW_EXPERIMENT_NAME") or "robustbench"
        experiment = self.client.get_experiment_by_name(name)
        if experiment is None:
            try:
                experiment_id = self.client.create_experiment(name)
            except MlflowException:  # another process made it meanwhile
                experiment_id = self.client.get_experiment_by_name(name).experiment_id
        else:
            experiment_id = experiment.experiment_id
        key = _run_key(run)
        for old in self.client.search_runs([experiment_id], f"tags.`robustbench.run_key` = '{key}'",
                                           run_view_type=ViewType.ACTIVE_ONLY):
            self.client.delete_run(old.info.run_id)
        tags = {"robustbench.run_key": key, "robustbench.run_dir": str(Path(run).resolve()),
                "env": str(config.get("env")), "algo": str(config.get("algo")), "seed": str(config.get("seed"))}
        self.run_id = self.client.create_run(experiment_id, run_name=Path(run).name, tags=tags).info.run_id

    def log(self, step: int, metrics: Mapping[str, float]) -> None:
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        self.client.log_batch(self.run_id, metrics=[Metric(k, v, now, step) for k, v in metrics.items()])

    def close(self) -> None:
        self.client.set_terminated(self.run_id)


OPENERS = {"tensorboard": TensorBoardLogger, "wandb": WandbLogger, "mlflow": MlflowLogger}


class Loggers:
    """The chosen backends' loggers of the runs a training job trains now (:meth:`start`); a
    backend that fails while logging is dropped with one warning line (metrics.csv stays complete).
    Closes what is open on exit from its ``with`` block."""

    def __init__(self, names: Sequence[str] = ()) -> None:
        self.backends = [name for name in names if name != CSV]
        self.open: list[dict[str, MetricLogger]] = []

    def start(self, runs: Sequence[tuple[Path, dict]], rows: Sequence[Sequence[dict]], identity: str) -> None:
        """A fresh backend run for each of ``runs`` (``identity``: the job's settings), given ``rows``
        (one list per run: the rows so far, from a resume checkpoint); LoggerError if one cannot start."""
        from robustbench_rl.external_policy import first_line

        self.close()
        for run, config in runs:
            opened = {}
            for name in self.backends:
                try:
                    with _rngs_untouched():
                        opened[name] = OPENERS[name](Path(run), config, identity)
                except Exception as e:  # noqa: BLE001 - the backend's own failure, whatever it is
                    self.open.append(opened)
                    self.close()
                    raise LoggerError(f"--logger {name}: could not start the run of {run}: {first_line(e)}") from None
            self.open.append(opened)
        for k, run_rows in enumerate(rows):
            for row in run_rows:
                self.log(k, row)

    def log(self, k: int, row: Mapping) -> None:
        """Row ``row`` of metrics.csv of the ``k``-th run started: its values but ``step``, at ``step``."""
        if not self.open or not self.open[k]:
            return
        metrics = {key: float(value) for key, value in row.items() if key != "step"}
        for name, logger in list(self.open[k].items()):
            try:
                with _rngs_untouched():
                    logger.log(int(row["step"]), metrics)
            except Exception as e:  # noqa: BLE001
                self._drop(k, name, e)

    def _drop(self, k: int, name: str, error: Exception) -> None:
        from robustbench_rl.external_policy import first_line

        sys.stderr.write(f"warning: --logger {name} stopped logging ({first_line(error)}); metrics.csv has every "
                         f"point\n")
        logger = self.open[k].pop(name)
        with contextlib.suppress(Exception), _rngs_untouched():
            logger.close()

    def close(self) -> None:
        """Every open logger closed (its files flushed)."""
        for k, opened in enumerate(self.open):
            for name, logger in opened.items():
                try:
                    with _rngs_untouched():
                        logger.close()
                except Exception as e:  # noqa: BLE001
                    sys.stderr.write(f"warning: --logger {name} could not close its run of the job's run {k + 1} "
                                     f"({type(e).__name__}: {e})\n")
        self.open = []

    def __enter__(self) -> Loggers:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
