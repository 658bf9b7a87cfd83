"""A policy the suite did not train, as ``robustbench evaluate`` sweeps it: a TorchScript file, a
d3rlpy file, or a Python callable that the user names.

Every form acts as the suite's own policies do in a sweep: observations ``[N, obs_dim]`` (float32)
to actions ``[N, act_dim]`` in the env's action space. Each is named by a content hash that its
sweep rows carry where a run's carry its checkpoint's SHA-256 (``EvalJob.checkpoint_sha256``), so a
changed policy is evaluated again rather than read from the job files of the one before.

- TorchScript (``torch.jit.load``): the file's TorchScript graph runs; no pickled Python object is
  built and no Python code of the file runs. Hash: the file's SHA-256.
- d3rlpy's ``save_learnable`` file (``.d3``): read by its opcodes and never unpickled, then its
  networks by the weights-only unpickler; d3rlpy's ``save_model`` file (``.pt``) with the
  ``params.json`` that d3rlpy's ``fit`` writes beside its logs: the algorithm rebuilt from that
  config and the networks read the same way (both by :mod:`robustbench_rl.behavior_policy`). The
  policy is d3rlpy's ``predict``. Hash: the file's SHA-256 (``+`` the config's).
- ``module:callable``: the module is imported, which runs its code, the user's own, at the user's
  explicit request (the current directory is searched after the installed packages). Hash: the
  SHA-256 of the module's source file and the callable's qualified name; a change in another module
  that it imports is not seen.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import inspect
import io
import json
import os
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from robustbench_rl import behavior_policy, store

FORMS = ("torchscript", "d3rlpy-learnable", "d3rlpy-model", "callable")
CALLABLE = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_][\w.]*$")
NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+-]{0,63}$")
NAME_RULE = "1-64 letters, digits, '.', '_', '+' or '-', starting with a letter or digit"
KINDS_TEXT = ("a TorchScript file, d3rlpy's save_learnable .d3 file, d3rlpy's save_model .pt file with "
              "--d3rlpy-config params.json, or module:callable")


class PolicyError(store.StoreError):
    """A policy that cannot be loaded, or that does not act in the env; the message is one line."""


@dataclass(frozen=True)
class ExternalPolicy:
    """An external policy as an evaluation job ships it: what it is, where, and its content hash."""

    name: str  # the label of its sweep rows
    form: str  # one of FORMS
    source: str  # its file (an absolute path), or module:qualname
    sha256: str  # its content hash (see the module's docstring)
    config: str | None = None  # d3rlpy-model: the params.json of its algorithm

    def load(self) -> Callable[[np.ndarray], np.ndarray]:
        """The policy as a sweep calls it: observations ``[N, obs_dim]`` -> actions as an array;
        PolicyError where it cannot be loaded or its content is no longer the one hashed."""
        if self.form == "callable":
            fn, digest = _import(self.source)
        else:
            raw, digest = read_file(Path(self.source), self.config)
        if digest != self.sha256:
            raise PolicyError(f"policy {self.source}: changed since it was checked (hash {self.sha256[:12]} -> "
                              f"{digest[:12]}); rerun robustbench evaluate")
        if self.form == "callable":
            return lambda obs: np.asarray(fn(np.asarray(obs, dtype=np.float32)))
        if self.form == "torchscript":
            return _torchscript(raw, self.source)
        if self.form == "d3rlpy-learnable":
            algo = behavior_policy.build(*behavior_policy.read_learnable(raw, Path(self.source)), Path(self.source))
        else:
            algo = behavior_policy.build(raw, _config(Path(self.config)), Path(self.source))
        return lambda obs: np.asarray(algo.predict(np.asarray(obs, dtype=np.float32)))


def resolve(policy: str, d3rlpy_config: Path | None = None) -> ExternalPolicy:
    """POLICY as the command line gives it: a file (TorchScript; a ``.d3``; with ``d3rlpy_config``,
    a ``save_model`` file), else ``module:callable`` (imported here). Named by :func:`default_name`."""
    path = Path(policy)
    if path.exists():
        if not path.is_file():
            raise PolicyError(f"POLICY {policy}: not a file; give {KINDS_TEXT}")
        if d3rlpy_config is not None and path.suffix == ".d3":
            raise PolicyError(f"--d3rlpy-config goes with d3rlpy's save_model file; {policy}, a save_learnable "
                              f".d3 file, holds its own config: leave --d3rlpy-config out")
        if d3rlpy_config is not None:
            form = "d3rlpy-model"
            config = str(Path(d3rlpy_config).resolve())
        else:
            form, config = ("d3rlpy-learnable" if path.suffix == ".d3" else "torchscript"), None
        _, digest = read_file(path, config)
        source = str(path.resolve())
    elif CALLABLE.match(policy):
        if d3rlpy_config is not None:
            raise PolicyError(f"--d3rlpy-config goes with d3rlpy's save_model file, not with module:callable "
                              f"{policy}")
        _, digest = _import(policy)
        form, source, config = "callable", policy, None
    else:
        raise PolicyError(f"POLICY {policy}: no such file, and not module:callable; give {KINDS_TEXT}")
    return ExternalPolicy(default_name(form, source), form, source, digest, config)


def default_name(form: str, source: str) -> str:
    """A file's stem, or a callable's qualified name, with what a name cannot hold as '-'."""
    text = source.split(":", 1)[1] if form == "callable" else Path(source).stem
    return re.sub(r"[^A-Za-z0-9._+-]", "-", text).lstrip("._+-")[:64] or "policy"


def name_problem(name: str) -> str | None:
    """Why ``name`` cannot label sweep rows (None where it can): its characters, or a part that the
    report reads as a run's (a ``-delta``, a run directory's ``_seed<N>``)."""
    from robustbench_rl.publish import split_label

    if not NAME.match(name):
        return f"a name is {NAME_RULE}"
    if split_label(name) != (name, None, None) or re.search(r"_seed\d+$", name):
        return "'-delta' and a trailing '_seed<N>' belong to the suite's run labels and names"
    return None


def read_file(path: Path, config: str | None = None) -> tuple[bytes, str]:
    """A policy file's bytes and its content hash (with a d3rlpy config: ``<file's>+<config's>``)."""
    raw = _read(path)
    digest = hashlib.sha256(raw).hexdigest()
    if config is not None:
        digest += "+" + hashlib.sha256(_read(Path(config), "--d3rlpy-config")).hexdigest()
    return raw, digest


def _read(path: Path, what: str = "POLICY") -> bytes:
    try:
        return Path(path).read_bytes()
    except OSError as e:
        raise PolicyError(f"{what} {path}: cannot be read ({e.strerror or e})") from None


def _config(path: Path) -> dict:
    try:
        spec = json.loads(_read(path, "--d3rlpy-config"))
    except ValueError:
        spec = None
    if not isinstance(spec, dict):
        raise PolicyError(f"--d3rlpy-config {path}: not the JSON object of d3rlpy's params.json (what d3rlpy's fit "
                          f"writes in its log directory)")
    return spec


def _torchscript(raw: bytes, source: str) -> Callable[[np.ndarray], np.ndarray]:
    import torch

    try:
        module = torch.jit.load(io.BytesIO(raw), map_location="cpu")
    except Exception as e:  # noqa: BLE001 - whatever torch.jit.load makes of a file that is not TorchScript
        raise PolicyError(f"POLICY {source}: not a TorchScript file (torch.jit.load: {first_line(e)}); give "
                          f"{KINDS_TEXT}") from None
    module.eval()

    def act(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            out = module(torch.as_tensor(np.asarray(obs, dtype=np.float32)))
        return out.numpy() if isinstance(out, torch.Tensor) else np.asarray(out)

    return act


def _import(text: str) -> tuple[Callable, str]:
    """The callable of ``module:qualname`` and its hash; the module imported (its code runs)."""
    module_name, qualname = text.split(":", 1)
    if os.getcwd() not in sys.path:  # after the installed packages: a local file shadows none of them
        sys.path.append(os.getcwd())
    try:
        module = importlib.import_module(module_name)
    except Exception as e:  # noqa: BLE001 - the user's module, whatever it raises on import
        raise PolicyError(f"POLICY {text}: module {module_name} does not import ({first_line(e)}); give "
                          f"module:callable of a module on PYTHONPATH or in the current directory") from None
    obj = module
    for part in qualname.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            break
    if not callable(obj):
        found = sorted(n for n, v in vars(module).items() if callable(v) and not n.startswith("_")
                       and getattr(v, "__module__", None) == module.__name__)
        why = "no" if obj is None else f"{type(obj).__name__}, not a callable,"
        raise PolicyError(f"POLICY {text}: {module_name} has {why} {qualname}; its callables: "
                          f"{', '.join(found[:12]) or 'none'}")
    try:
        source = inspect.getsourcefile(module) or module.__file__
    except TypeError:  # a built-in module
        source = None
    if not source or not Path(source).is_file():
        raise PolicyError(f"POLICY {text}: module {module_name} has no source file to hash; give a callable of a "
                          f"module with a .py file")
    return obj, f"{store.sha256_file(Path(source))}:{module_name}:{qualname}"


TORCHSCRIPT_TRACEBACK = "The following operation failed in the TorchScript interpreter."


def first_line(e: BaseException, limit: int = 160) -> str:
    """An exception as one line: its type and the first line of its message (of the TorchScript
    interpreter's, which starts with its traceback, the last line: the error it ends in)."""
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    if lines and lines[0] == TORCHSCRIPT_TRACEBACK:
        text = lines[-1]
    else:
        text = f"{type(e).__name__}: {lines[0]}" if lines else type(e).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


# -- records: which external policies a results directory holds rows of ---------------------------
def save(results_dir: Path, env_key: str, policy: ExternalPolicy) -> None:
    store.atomic_write_json(store.policy_record(results_dir, env_key, policy.name), dataclasses.asdict(policy))


def saved(results_dir: Path, env_key: str) -> list[ExternalPolicy]:
    """The external policies evaluated on the env, as their last evaluation recorded them (a record
    that cannot be read is passed over: its rows are then left out of the summaries written next)."""
    out = []
    for path in sorted(store.policies_dir(results_dir, env_key).glob("*.json")):
        try:
            policy = ExternalPolicy(**store.read_json(path))
        except (store.StoreError, TypeError):
            continue
        if policy.name == path.stem and policy.form in FORMS:
            out.append(policy)
    return out
