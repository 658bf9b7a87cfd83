"""The on-disk layout, in one place, and the crash-safe primitives every writer uses.

Layout under ``--data-dir`` (default ``./datasets``) and ``--results-dir`` (default ``./results``)::

    datasets/<env>/<behavior><steps>_eps<epsilon>_n<samples>_seed<seed>/  arrays *.npy + manifest.json
    datasets/<env>/.<dataset>.resume/                  an unfinished gen-data's checkpoints (robustbench_rl.resume)
                                                       (a dataset's recipe: manifest.json and its behavior policy
                                                       alone, which gen-data writes the arrays of again)
    results/runs/<env>/<algo>[_delta<delta>][_<options>]_seed<seed>/   config.json, metrics.csv, checkpoint.pt,
                                                          policy.pt, training_time.json, provenance.json, COMPLETE
                                                          (a diverged run: config.json, metrics.csv, DIVERGED)
    results/runs/<env>/.resume-<hash of the job's run names>.pt   a training job's resume checkpoint, deleted
                                                          once its run directories are complete
    results/logs/<backend>/<env>/<run>/                train --logger tensorboard|wandb: the run's metrics.csv points
                                                          in that backend's own files (robustbench_rl.loggers)
    results/logs/mlflow/                               train --logger mlflow: MLflow's file store, a run per run directory
    results/sweeps/<env>/<param>.csv, <param>_episodes.csv
    results/references/<env>/<dataset>.json            the normalized score's references (robustbench_rl.references)
    results/policies/<env>/<name>.json                 an external policy that robustbench evaluate swept: its form,
                                                          source and content hash (robustbench_rl.external_policy)
    results/figures/<name>.png, <name>.pdf             written by robustbench_rl.report
    results/tables/<name>.csv, <name>.md, <name>.tex   written by robustbench_rl.report
    results/index.html                                 every figure and table on one page
    results/.locks/, datasets/.locks/                  a lock file per run, sweep and dataset (store.locked)

A dataset exported to Minari goes to Minari's local datasets path (``$MINARI_DATASETS_PATH``, else
``~/.minari/datasets``) in Minari's own layout, ``<namespace>/<name>-v<N>/data/`` (robustbench_rl.minari_datasets),
with its lock in that path's ``.locks/``.

Every file is written to a temporary name in the same directory, fsynced and renamed into place;
a run's ``COMPLETE`` marker is written last, so a half-written run is never taken as done. A run
that stopped on a non-finite loss or parameter has a ``DIVERGED`` marker (the step, the offending
values) and never a ``COMPLETE`` one.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import threading
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

DATASET_FORMAT_VERSION = 1  # dataset directories (manifest.json)
RUN_FORMAT_VERSION = 2  # run directories; 2: checkpoints with a seed axis
COMPLETE = "COMPLETE"
DIVERGED = "DIVERGED"
# a run directory's files (see the layout above)
CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.csv"
EVALUATION_FILE = "evaluation.json"
TRAINING_TIME_FILE = "training_time.json"
PROVENANCE_FILE = "provenance.json"
KEPT_DIR = "checkpoints"  # the models kept at the evaluation points (train --keep-checkpoints)
RESUME_GLOB = ".resume-*.pt"  # a training job's resume checkpoint, under runs/<env>/
# a dataset directory's files
MANIFEST_FILE = "manifest.json"
BEHAVIOR_POLICY_FILE = "behavior_policy.pt"
CARD_FILE = "DATASET.md"


class StoreError(Exception):
    """A file on disk is missing, corrupt or foreign; the message names the file and the reason."""


class LockedError(StoreError):
    """Another live process holds the lock of a run, a dataset or a sweep."""


class Diverged(StoreError):
    """A run stopped on a non-finite loss or parameter; its directory holds a ``DIVERGED`` marker.
    A StoreError, so that the CLI reports it as one line on stderr and exit code 2."""


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


_UMASK_LOCK = threading.Lock()


def _umask() -> int:
    """The process's umask (read by setting it and setting it back)."""
    with _UMASK_LOCK:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Call ``write(tmp_path)``, fsync the file, then rename it to ``path`` in one step."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        write(tmp_path)
        os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes 0600; a plain open() follows the umask
        with open(tmp_path, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp_path, path)
        _fsync_dir(path.parent)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda p: p.write_text(text, encoding="utf-8"))


def atomic_write_json(path: Path, obj) -> None:
    """``obj`` as JSON, valid JSON only: a NaN or an infinity is an error here, never a file that
    JSON readers refuse."""
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=str, allow_nan=False) + "\n")


SEAL = "sealed_sha256"  # a JSON file's own checksum, over the rest of it


def _seal_of(obj: dict) -> str:
    body = {k: v for k, v in obj.items() if k != SEAL}
    return hashlib.sha256(json.dumps(body, sort_keys=True, default=str).encode()).hexdigest()


def sealed(obj: dict) -> dict:
    """``obj`` with its seal: the SHA-256 of the rest of it, which :func:`check_seal` holds it to. It
    shows a file edited by hand or damaged since it was written (not one rewritten with its seal)."""
    return {**{k: v for k, v in obj.items() if k != SEAL}, SEAL: _seal_of(obj)}


def check_seal(obj: dict, path: Path) -> bool:
    """Whether ``obj`` (read from ``path``) carries a seal (an earlier version's file does not);
    StoreError naming the file where it carries one that does not match."""
    if SEAL not in obj:
        return False
    if obj[SEAL] != _seal_of(obj):
        raise StoreError(f"{path}: changed since it was written (its content is not the one its {SEAL} seals)")
    return True


def atomic_write_checked(path: Path, data: bytes) -> None:
    """``data`` behind a header of its SHA-256, written atomically: :func:`read_checked` refuses a
    truncated or altered copy."""
    digest = hashlib.sha256(data).hexdigest().encode("ascii")
    atomic_write(path, lambda p: p.write_bytes(digest + b"\n" + data))


def read_checked(path: Path) -> bytes:
    """The data of a file written by :func:`atomic_write_checked`; StoreError naming the file when it
    is missing or its SHA-256 does not match."""
    try:
        raw = Path(path).read_bytes()
    except FileNotFoundError:
        raise StoreError(f"{path}: missing") from None
    digest, data = raw[:64], raw[65:]
    if raw[64:65] != b"\n" or hashlib.sha256(data).hexdigest().encode("ascii") != digest:
        raise StoreError(f"{path}: checksum mismatch (truncated or corrupt)")
    return data


def read_json(path: Path) -> dict:
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise StoreError(f"{path}: missing") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise StoreError(f"{path}: not valid JSON ({e.msg if hasattr(e, 'msg') else e})") from None


@contextmanager
def staging_dir(final: Path):
    """A temporary sibling directory, renamed to ``final`` when the block succeeds (replacing it)."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".tmp", dir=final.parent))
    try:
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700; a plain mkdir() follows the umask
        yield tmp
        if final.exists():
            old = final.with_name(f".{final.name}.old")
            if old.exists():
                _rmtree(old)
            os.replace(final, old)
            os.replace(tmp, final)
            _rmtree(old)
        else:
            os.replace(tmp, final)
        _fsync_dir(final.parent)
    except BaseException:
        if tmp.exists():
            _rmtree(tmp)
        raise


def _rmtree(path: Path) -> None:
    import shutil

    shutil.rmtree(path, ignore_errors=True)


# -- checks before work ----------------------------------------------------------------------------
def check_output_dir(path: Path, need_bytes: int, what: str) -> Path:
    """Make sure ``path`` is (or can be made) a directory this process can write, with at least
    ``need_bytes`` free, before any work that would write there: StoreError naming the path and
    the reason otherwise (a file in the way, no permission, a read-only or full filesystem)."""
    import errno
    import shutil

    path = Path(path)
    for part in [path, *path.parents]:
        if part.exists() or part.is_symlink():
            if not part.is_dir():
                raise StoreError(f"{what} {path}: {part} is a file, not a directory; choose another {what}")
            break
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-check.", dir=path)
        try:
            os.write(fd, b"0")
            os.fsync(fd)
        finally:
            os.close(fd)
            os.unlink(probe)
    except OSError as e:
        reason = {errno.EACCES: "no permission to write there", errno.EPERM: "no permission to write there",
                  errno.EROFS: "a read-only filesystem", errno.ENOSPC: "no space left"}.get(e.errno, e.strerror)
        raise StoreError(f"{what} {path}: cannot write there ({reason}); choose another {what}") from None
    free = shutil.disk_usage(path).free
    if free < need_bytes:
        raise StoreError(f"{what} {path}: {free / 2**20:,.0f} MiB free, this needs about {need_bytes / 2**20:,.0f} "
                         f"MiB; free some space or choose another {what}")
    return path


# -- locks -----------------------------------------------------------------------------------------
def lock_path(target: Path, root: Path) -> Path:
    """The lock file of ``target`` (a run directory, a dataset directory, a sweep file) under ``root``
    (its ``--results-dir`` or ``--data-dir``): ``<root>/.locks/<target's path under root>.lock``."""
    target, root = Path(target), Path(root)
    try:
        rel = target.relative_to(root)
    except ValueError:
        rel = Path(target.name)
    return root / ".locks" / rel.parent / f"{rel.name}.lock"


@contextmanager
def locked(target: Path, root: Path, what: str):
    """Hold the lock of ``target`` for the block, or raise LockedError naming the holder's PID.

    An advisory ``flock`` on its lock file (``lock_path``), which holds the holder's PID and start
    time. The kernel releases it when its process ends, however it ends, so a lock left by a killed
    process is taken over by the next one (its file's stale PID is overwritten).
    """
    import fcntl
    import time

    path = lock_path(target, root)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode("utf-8", "replace").split()
            pid = holder[0] if holder else "?"
            raise LockedError(f"{what} {target} is in use by process {pid} (lock {path}); wait for it to end "
                              f"or stop it (kill {pid}), then rerun") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()} {time.strftime('%Y-%m-%dT%H:%M:%S')}\n".encode(), 0)
        yield path
    finally:
        os.close(fd)  # releases the flock


# -- keys and paths -------------------------------------------------------------------------------
def fmt_number(x: float) -> str:
    """A stable short text for a number in a key: 0.5 -> '0.5', 50000 -> '50000', 1e-05 -> '1e-05'."""
    return f"{x:g}"


@dataclass(frozen=True, kw_only=True)
class DatasetSpec:
    """A generated dataset's identity: the settings its name and its bits come from (the machine's
    determinism facts aside, see ``datasets.generation_settings``)."""

    env: str
    behavior: str  # td3 | sac
    behavior_steps: int
    epsilon: float
    samples: int
    seed: int
    protocol: str = "project"  # project | authors

    @classmethod
    def of_preset(cls, env: str, preset, seed: int = 0) -> "DatasetSpec":
        """The dataset an env preset (``presets.EnvPreset``) makes with ``seed``."""
        return cls(env=env, behavior=preset.behavior, behavior_steps=preset.behavior_steps, epsilon=preset.epsilon,
                   samples=preset.samples, seed=seed, protocol=preset.data_protocol)

    @property
    def name(self) -> str:
        """Its directory name; the authors' data protocol adds ``_authors``."""
        name = f"{self.behavior}{self.behavior_steps}_eps{fmt_number(self.epsilon)}_n{self.samples}_seed{self.seed}"
        return name if self.protocol == "project" else f"{name}_{self.protocol}"

    def path(self, data_dir: Path) -> Path:
        return dataset_dir(data_dir, self.env, self.name)

    def resume_dir(self, data_dir: Path) -> Path:
        """Where its unfinished generation keeps its checkpoints."""
        return dataset_resume_dir(data_dir, self.env, self.name)


def dataset_dir(data_dir: Path, env: str, name: str) -> Path:
    return Path(data_dir) / env / name


def dataset_resume_dir(data_dir: Path, env: str, name: str) -> Path:
    """Where an unfinished generation of dataset ``name`` keeps its checkpoints (removed once it is written)."""
    return Path(data_dir) / env / f".{name}.resume"


def options_tag(options: dict | None) -> str:
    """Non-default algorithm options as text for names and labels: 'latent_dim=20,use_v_network=False'
    (numbers as ``fmt_number`` writes them: -5.0 and -5 are one name)."""
    def text(v) -> str:
        return fmt_number(v) if isinstance(v, float) else str(v)

    return ",".join(f"{k}={text(options[k])}" for k in sorted(options or {}))


def run_labels(configs: list[dict]) -> list[str]:
    """The algorithm name of each run, with its delta where an algorithm has runs of several deltas,
    and its non-default options (ablations) in brackets: 'drsac-delta0.25', 'sac[use_v_network=False]'."""
    deltas_of: dict[str, set] = {}
    for c in configs:
        deltas_of.setdefault(c["algo"], set()).add(c.get("delta"))
    labels = []
    for c in configs:
        label = c["algo"]
        if len(deltas_of[c["algo"]]) > 1 and c.get("delta") is not None:
            label += f"-delta{fmt_number(c['delta'])}"
        if c.get("options"):
            label += f"[{options_tag(c['options'])}]"
        labels.append(label)
    return labels


def run_name(algo: str, delta: float | None, seed: int, options: dict | None = None) -> str:
    tag = "" if delta is None else f"_delta{fmt_number(delta)}"
    if options:
        tag += "_" + options_tag(options).replace("/", "-")
    return f"{algo}{tag}_seed{seed}"


def runs_dir(results_dir: Path, env: str) -> Path:
    return Path(results_dir) / "runs" / env


def run_dir(results_dir: Path, env: str, algo: str, delta: float | None, seed: int, options: dict | None = None) -> Path:
    return runs_dir(results_dir, env) / run_name(algo, delta, seed, options)


def logs_root(results_dir: Path, backend: str) -> Path:
    """Where ``train --logger BACKEND`` writes (MLflow: its file store)."""
    return Path(results_dir) / "logs" / backend


def logs_dir(run: Path, backend: str) -> Path:
    """A run directory's points in a backend's files: ``<results>/logs/<backend>/<env>/<run>/``."""
    run = Path(run)
    return logs_root(run.parents[2], backend) / run.parent.name / run.name


def sweeps_root(results_dir: Path) -> Path:
    return Path(results_dir) / "sweeps"


def sweeps_dir(results_dir: Path, env: str) -> Path:
    return sweeps_root(results_dir) / env


def sweep_paths(results_dir: Path, env: str, param: str) -> tuple[Path, Path]:
    base = sweeps_dir(results_dir, env)
    return base / f"{param}.csv", base / f"{param}_episodes.csv"


def sweep_record_path(results_dir: Path, env: str, param: str) -> Path:
    """What the sweep that wrote ``<param>.csv`` recorded of it: the summaries' SHA-256s and the model
    (checkpoint hash) of every run with rows in them."""
    return sweeps_dir(results_dir, env) / f".{param}.record.json"


JOBS_DIR = ".jobs"  # under sweeps/<env>/: one folder per parameter, one file per evaluation job


def jobs_dir(results_dir: Path, env: str, param: str) -> Path:
    return sweeps_dir(results_dir, env) / JOBS_DIR / param


def job_key(run: str, param: str, level: float, episodes: int) -> str:
    """An evaluation job's file stem: ``<run>__<param>=<level>__ep<episodes>``."""
    return f"{run}__{param}={fmt_number(level)}__ep{episodes}"


def parse_job_key(stem: str) -> tuple[str, str, float, int] | None:
    """(run, param, level, episodes) of a job file's stem (``job_key``), or None for another name."""
    try:
        run, lv, ep = stem.rsplit("__", 2)
        param, level = lv.split("=", 1)
        if not ep.startswith("ep"):
            return None
        return run, param, float(level), int(ep[2:])
    except ValueError:
        return None


def references_path(results_dir: Path, env: str, dataset: str) -> Path:
    """The normalized score's references of a dataset (robustbench_rl.references)."""
    return Path(results_dir) / "references" / env / f"{dataset}.json"


def selection_dir(results_dir: Path, env: str) -> Path:
    return Path(results_dir) / "selection" / env


def selection_path(results_dir: Path, env: str, name: str) -> Path:
    """A checkpoint selection's choice for a run (``name``: the run's, with the selection's tag)."""
    return selection_dir(results_dir, env) / f"{name}.json"


def experiment_copy(results_dir: Path, name: str) -> Path:
    """The experiment file as ``robustbench run`` ran it."""
    return Path(results_dir) / "experiments" / f"{name}.yaml"


def policies_dir(results_dir: Path, env: str) -> Path:
    return Path(results_dir) / "policies" / env


def policy_record(results_dir: Path, env: str, name: str) -> Path:
    """The record of the external policy ``name`` evaluated on ``env`` (robustbench_rl.external_policy)."""
    return policies_dir(results_dir, env) / f"{name}.json"


def is_complete(run: Path) -> bool:
    return (Path(run) / COMPLETE).is_file()


def resume_path(runs: list[Path]) -> Path:
    """The resume checkpoint of the training job of ``runs`` (run directories of one env):
    ``runs/<env>/.resume-<hash of their names>.pt``."""
    key = ",".join(Path(r).name for r in runs)
    return Path(runs[0]).parent / f".resume-{hashlib.sha256(key.encode()).hexdigest()[:20]}.pt"


def recovery_root() -> Path:
    """``$ROBUSTBENCH_RECOVERY``, default this user's own ``robustbench/recovery`` under
    ``$XDG_STATE_HOME`` (else ``~/.local/state``; with no home directory, the system's temporary
    directory's ``robustbench-recovery-<uid>``)."""
    if os.environ.get("ROBUSTBENCH_RECOVERY"):
        return Path(os.environ["ROBUSTBENCH_RECOVERY"])
    state = os.environ.get("XDG_STATE_HOME")
    if state and os.path.isabs(state):
        return Path(state) / "robustbench" / "recovery"
    try:
        return Path.home() / ".local" / "state" / "robustbench" / "recovery"
    except RuntimeError:  # no home directory to be found
        return Path(tempfile.gettempdir()) / f"robustbench-recovery-{os.getuid()}"


def _own_recovery_root(create: bool) -> Path | None:
    """The recovery location, made (mode 0700) when ``create`` and it is missing; None where it is
    missing. StoreError naming it where it is not this user's alone: owned by another user, or
    writable by group or others (whoever can write there can plant the checkpoints a rerun loads)."""
    import stat

    root = recovery_root()
    if create and not os.path.lexists(root):
        try:
            root.parent.mkdir(parents=True, exist_ok=True)
            os.mkdir(root, 0o700)
            os.chmod(root, 0o700)  # mkdir's mode is cut by the umask
        except FileExistsError:
            pass
        except OSError:
            return None  # it cannot be made: a checkpoint saved there fails as the folder it stands in for did
    try:
        link, st = os.lstat(root), os.stat(root)
    except FileNotFoundError:
        return None
    fix = "set ROBUSTBENCH_RECOVERY to a directory of your own (mode 0700)"
    if not stat.S_ISDIR(st.st_mode):
        raise StoreError(f"recovery location {root}: not a directory; {fix}")
    for what in (link, st):
        if what.st_uid != os.getuid():
            raise StoreError(f"recovery location {root}: owned by another user (uid {what.st_uid}); a checkpoint "
                             f"kept there could be anyone's; {fix}")
    if st.st_mode & 0o022:
        mode = stat.S_IMODE(st.st_mode)
        raise StoreError(f"recovery location {root}: writable by group or others (mode {mode:04o}); a checkpoint "
                         f"kept there could be anyone's; chmod 700 it or {fix}")
    return root


def recovery_path(resume: Path) -> Path:
    """Where a resume checkpoint goes when its results directory cannot take it (a full disk, a lost
    permission): under :func:`recovery_root` (made, this user's alone, or StoreError), in a folder
    named by a hash of the checkpoint's own path, so a rerun finds it."""
    key = hashlib.sha256(str(Path(resume).resolve()).encode()).hexdigest()[:20]
    return (_own_recovery_root(create=True) or recovery_root()) / key / Path(resume).name


def recovered(folder: Path, pattern: str) -> list[Path]:
    """The checkpoints named like ``pattern`` (a glob) that belong in ``folder`` but were saved in
    the recovery location (:func:`recovery_path`) because the folder could not take them (none where
    it does not exist; StoreError where it is not this user's alone)."""
    root = _own_recovery_root(create=False)
    if root is None or not root.is_dir():
        return []
    return sorted(p for p in root.glob(f"*/{pattern}") if recovery_path(Path(folder) / p.name) == p)


def option_words(options: dict) -> list[str]:
    """A run's options (``config.json``'s ``options``) as the ``train`` arguments that give them."""
    words = []
    for k, v in sorted(options.items()):
        if k == "timeouts_as_terminals":
            words.append("--timeouts-as-terminals" if v else "--timeouts-apart")
        else:
            words += ["--option", f"{k}={json.dumps(v) if isinstance(v, bool) or v is None else v}"]
    return words


def _evaluation_episodes(run: Path) -> int | None:
    """The nominal-env episodes a run was evaluated on after training (its evaluation.json; 0: a
    complete run without one), None where that is not known."""
    try:
        return int(json.loads((Path(run) / "evaluation.json").read_text(encoding="utf-8"))["episodes"])
    except (OSError, ValueError, KeyError, TypeError):
        return 0 if (Path(run) / COMPLETE).is_file() and not (Path(run) / "evaluation.json").exists() else None


def retrain_command(run: Path, cfg: dict | None = None) -> str:
    """The full ``robustbench train`` command that writes this run directory again (``--force``):
    its algo, env, seed, delta, options, steps, evaluation and time-out setting from its config.json
    (or, unreadable, its name), its results directory and its dataset."""
    import shlex

    run = Path(run)
    if cfg is None:
        try:
            cfg = json.loads((run / CONFIG_FILE).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            cfg = {}
    words = ["robustbench", "train", str(cfg.get("algo") or run.name.split("_")[0]), "--env", run.parent.name]
    seed = cfg.get("seed", run.name.rsplit("_seed", 1)[-1] if "_seed" in run.name else None)
    if seed is not None:
        words += ["--seed", str(seed)]
    if cfg.get("delta") is not None:
        words += ["--delta", fmt_number(cfg["delta"])]
    words += option_words(cfg.get("options") or {})
    if cfg.get("steps"):
        words += ["--steps", str(cfg["steps"])]
    if cfg.get("eval_every"):
        words += ["--eval-every", str(cfg["eval_every"])]
    episodes = _evaluation_episodes(run)
    if episodes is not None:
        words += ["--eval-episodes", str(episodes)]
    if cfg.get("timeouts_as_terminals") is not None:
        words += ["--timeouts-as-terminals" if cfg["timeouts_as_terminals"] else "--timeouts-apart"]
    if cfg.get("keep_checkpoints"):
        words += ["--keep-checkpoints"]
    if cfg.get("preset") and cfg["preset"] != "paper":
        words += ["--preset", str(cfg["preset"])]
    source = cfg.get("dataset") or {}
    dataset = f"minari:{source['minari']['id']}" if source.get("minari") else source.get("path")
    if dataset:
        words += ["--dataset", str(dataset)]
    results = run.parent.parent.parent
    if results != Path("results"):
        words += ["--results-dir", str(results)]
    return " ".join(shlex.quote(w) for w in words + ["--force"])


def read_run_config(run: Path) -> dict:
    """A complete run's config.json, refused (StoreError naming the file) when it was written by
    another format version or belongs to another env than the ``runs/<env>/`` directory it is in."""
    path = Path(run) / CONFIG_FILE
    cfg = read_json(path)
    if cfg.get("format_version") != RUN_FORMAT_VERSION:
        raise StoreError(f"{path}: run of format version {cfg.get('format_version')}, this suite reads "
                         f"{RUN_FORMAT_VERSION}; retrain it: {retrain_command(run, cfg)}")
    env_dir = Path(run).parent.name
    if cfg.get("env") != env_dir:
        raise StoreError(f"{path}: run of env '{cfg.get('env')}' under runs/{env_dir}/; a results directory "
                         f"from another env? keep each env's runs under runs/<env>/")
    try:
        expected = read_json(Path(run) / COMPLETE).get("config_sha256")
    except StoreError:
        expected = None
    if expected is not None and sha256_file(path) != expected:
        raise StoreError(f"{path}: changed since the run was written (its SHA-256 is not the one its {COMPLETE} "
                         f"marker holds); retrain it: {retrain_command(run, cfg)}")
    return cfg


def load_tensors(source, what: str | None = None):
    """A file torch.save wrote (a path, or its bytes), read as tensors and plain data only: torch's
    weights-only unpickler, which also lets numpy arrays of numbers (a generator's state) through and
    nothing else. A file that would need any other object to load is refused (StoreError naming ``what``);
    it never runs code."""
    import io

    import numpy as np
    import torch

    try:
        from numpy._core.multiarray import _reconstruct
    except ImportError:  # numpy 1
        from numpy.core.multiarray import _reconstruct
    numeric = [type(np.dtype(t)) for t in ("bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32",
                                           "uint64", "float16", "float32", "float64")]
    data = io.BytesIO(source) if isinstance(source, bytes) else source
    try:
        with torch.serialization.safe_globals([_reconstruct, np.ndarray, np.dtype, *numeric]):
            return torch.load(data, map_location="cpu", weights_only=True)
    except Exception as e:
        name = what or (str(source) if not isinstance(source, bytes) else "a checkpoint")
        raise StoreError(f"{name}: not loaded: it holds more than tensors and plain data "
                         f"({type(e).__name__})") from None


def kept_checkpoints(run: Path) -> dict[int, str]:
    """The models a run kept at its evaluation points (``train --keep-checkpoints``): gradient step ->
    SHA-256, from its COMPLETE marker; empty for a run that kept none."""
    kept = read_json(Path(run) / COMPLETE).get("kept_checkpoints") or {}
    return {int(step): sha for step, sha in sorted(kept.items(), key=lambda kv: int(kv[0]))}


def verify_kept_checkpoint(run: Path, step: int) -> Path:
    """The model ``run`` kept at gradient step ``step``, refused (StoreError naming it) unless its
    SHA-256 is the one the run's COMPLETE marker recorded."""
    kept = kept_checkpoints(run)
    path = Path(run) / KEPT_DIR / f"step_{step}.pt"
    if step not in kept:
        steps = ", ".join(map(str, kept)) or "none"
        raise StoreError(f"{run}: no model kept at step {step} (kept: {steps})")
    if not path.is_file():
        raise StoreError(f"{path}: missing")
    if sha256_file(path) != kept[step]:
        raise StoreError(f"{path}: checksum mismatch with the run's {COMPLETE} marker; retrain it: "
                         f"{retrain_command(run)}")
    return path


CHECKPOINT_FILE = "checkpoint.pt"  # a run's whole final state
POLICY_FILE = "policy.pt"  # what its policy acts with (the algorithm's policy_state_dict), kept where the whole is not


def verify_checkpoint(run: Path) -> Path:
    """The run's final model: its checkpoint.pt, else (a run kept without it, in a repository of
    results) its policy.pt; refused (StoreError naming it) unless its SHA-256 is the one its COMPLETE
    marker recorded: a flipped byte, a truncated copy or a swapped file never loads."""
    ckpt = Path(run) / CHECKPOINT_FILE
    marker = read_json(Path(run) / COMPLETE)
    policy = Path(run) / POLICY_FILE
    if not ckpt.is_file() and policy.is_file() and marker.get("policy_sha256"):
        if sha256_file(policy) != marker["policy_sha256"]:
            raise StoreError(f"{policy}: checksum mismatch with the run's {COMPLETE} marker; retrain it: "
                             f"{retrain_command(run)}")
        return policy
    if not ckpt.is_file():
        raise StoreError(f"{ckpt}: missing")
    if sha256_file(ckpt) != marker.get("checkpoint_sha256"):
        raise StoreError(f"{ckpt}: checksum mismatch with the run's {COMPLETE} marker; retrain it: "
                         f"{retrain_command(run)}")
    return ckpt
