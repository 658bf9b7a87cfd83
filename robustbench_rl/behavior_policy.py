"""A dataset's behavior policy on disk, as parameters, read back without running code.

gen-data writes ``behavior_policy.pt`` beside the arrays: d3rlpy's ``save_model`` of the trained
algorithm (a ``torch.save`` of its networks' and optimizers' state_dicts), hashed in the manifest like
the arrays; the manifest's ``behavior_policy`` holds d3rlpy's config of the algorithm with the env's
shapes (JSON), from which the algorithm is rebuilt before the file's state_dicts are loaded into it by
torch's weights-only unpickler (``store.load_tensors``).

A dataset written before holds d3rlpy's ``behavior_policy.d3`` instead (``save_learnable``: a pickle
of ``{"torch": <save_model bytes>, "config": <JSON>, "version": <str>}``). It is never unpickled: its
opcodes are read with ``pickletools`` (which builds no object and imports nothing), and it is used
only if re-pickling the three values read gives back the file byte for byte, which leaves no room in
it for anything else. Such a dataset is left as it is, so its identity (the manifest's SHA-256s) and
that of the runs trained on it do not change.
"""

from __future__ import annotations

import hashlib
import json
import pickle
import pickletools
import shlex
from pathlib import Path

from robustbench_rl import store

FILE = store.BEHAVIOR_POLICY_FILE
LEGACY_FILE = "behavior_policy.d3"  # d3rlpy's save_learnable, datasets written before behavior_policy.pt


def model_state(algo) -> dict:
    """The algorithm's networks and optimizers as state_dicts, what d3rlpy's ``save_model`` saves."""
    return {name: module.state_dict() for name, module in _modules(algo).items()}


def load_model_state(algo, states, what: str) -> None:
    """Load :func:`model_state`'s dicts into ``algo`` (built), as d3rlpy's ``load_model`` does;
    StoreError naming ``what`` if they are not this algorithm's."""
    try:
        for name, module in _modules(algo).items():
            module.load_state_dict(states[name])
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise store.StoreError(f"{what}: not the networks of a {type(algo.config).__name__} of these shapes "
                               f"({type(e).__name__})") from None


def _modules(algo) -> dict:
    return algo.impl.modules.create_checkpointer(algo.impl.device).modules


def config(algo) -> dict:
    """d3rlpy's config of the algorithm with the env's shapes, as plain JSON data."""
    from d3rlpy.base import LearnableConfigWithShape

    return LearnableConfigWithShape(observation_shape=algo.impl.observation_shape, action_size=algo.impl.action_size,
                                    config=algo.config).serialize_to_dict()


def manifest_entry(algo) -> dict:
    """The manifest's ``behavior_policy``: the file and the config that rebuilds its algorithm."""
    return {"file": FILE, "format": "d3rlpy save_model (torch state_dicts)", "d3rlpy_config": config(algo)}


def policy_file(manifest: dict) -> str | None:
    """The name of the behavior policy's file that the manifest hashes (None: it has none)."""
    hashes = manifest.get("sha256") or {}
    return next((name for name in (FILE, LEGACY_FILE) if name in hashes), None)


def regenerate_command(manifest: dict, dataset_dir: Path | None) -> str:
    """The gen-data command that writes this dataset again (``--force``)."""
    return rebuild_command(manifest, dataset_dir) + " --force"


def rebuild_command(manifest: dict, dataset_dir: Path | None) -> str:
    """The gen-data command of this dataset: where only its recipe is kept, it writes the arrays again.
    ``dataset_dir`` None: without ``--data-dir`` (the command of the dataset wherever it lies)."""
    behavior = manifest.get("behavior") or {}
    words = ["robustbench", "gen-data", str(manifest.get("env")), "--behavior", str(behavior.get("algorithm")),
             "--behavior-steps", str(behavior.get("steps")),
             "--samples", str((manifest.get("counts") or {}).get("transitions")),
             "--epsilon", store.fmt_number(float(manifest.get("epsilon", 0.0))), "--seed", str(manifest.get("seed")),
             "--protocol", str(behavior.get("protocol", "project"))]
    if dataset_dir is not None:
        words += ["--data-dir", str(Path(dataset_dir).parent.parent)]
    return " ".join(shlex.quote(w) for w in words)


def load(dataset_dir: Path, manifest: dict):
    """The dataset's behavior policy as a d3rlpy algorithm on the CPU; StoreError (one line naming the
    file and the command that writes it again) where it is missing, not the file the manifest hashes,
    or not plain parameters."""
    try:
        return _load(Path(dataset_dir), manifest)
    except store.StoreError as e:
        raise store.StoreError(f"{e}; regenerate the dataset ({regenerate_command(manifest, dataset_dir)}), "
                               f"or set the env's references in the preset") from None


def _load(dataset_dir: Path, manifest: dict):
    name = policy_file(manifest)
    if name is None:
        raise store.StoreError(f"{dataset_dir}: no behavior policy in its manifest")
    path = dataset_dir / name
    if not path.is_file():
        raise store.StoreError(f"{path}: missing; the normalized score needs the behavior policy")
    raw = path.read_bytes()
    if hashlib.sha256(raw).hexdigest() != manifest["sha256"][name]:
        raise store.StoreError(f"{path}: checksum mismatch with the dataset's manifest")
    if name == FILE:
        spec = (manifest.get("behavior_policy") or {}).get("d3rlpy_config")
        if not isinstance(spec, dict):
            raise store.StoreError(f"{dataset_dir / store.MANIFEST_FILE}: no d3rlpy_config for {FILE}")
        return build(raw, spec, path)
    return build(*read_learnable(raw, path), path)


def build(model: bytes, spec: dict, path: Path):
    """The d3rlpy algorithm of config ``spec`` (``LearnableConfigWithShape``'s dict, as d3rlpy's
    ``params.json`` holds it) on the CPU, with the networks of ``model`` (``save_model``'s bytes)
    read by the weights-only unpickler; StoreError naming ``path`` where either does not fit."""
    from robustbench_rl.algorithms.d3rlpy_algos import import_d3rlpy

    import_d3rlpy()
    from d3rlpy.base import LearnableConfigWithShape

    try:
        algo = LearnableConfigWithShape.deserialize_from_dict(spec).create(device="cpu:0")
    except Exception as e:  # noqa: BLE001 - a config this d3rlpy cannot build, whatever the reason
        raise store.StoreError(f"{path}: its d3rlpy config does not build an algorithm here "
                               f"({type(e).__name__}: {e})") from None
    load_model_state(algo, store.load_tensors(model, str(path)), str(path))
    return algo


def read_learnable(raw: bytes, path: Path) -> tuple[bytes, dict]:
    """The model bytes and the config of d3rlpy's ``save_learnable`` file, read without unpickling it."""
    try:
        ops = [(op.name, arg) for op, arg, _ in pickletools.genops(raw)]
    except Exception:  # noqa: BLE001 - not a pickle at all
        ops = []
    values = [arg for _, arg in ops if isinstance(arg, (bytes, str))]
    plain = dict(zip(values[0::2], values[1::2])) if len(values) == 6 else {}
    expected = {"torch": bytes, "config": str, "version": str}
    try:  # the pickle of these three values and of nothing else: byte for byte d3rlpy's file
        plain_only = (list(plain) == list(expected) and all(isinstance(plain[k], t) for k, t in expected.items())
                      and ops[0][0] == "PROTO" and pickle.dumps(plain, protocol=ops[0][1]) == raw)
    except ValueError:  # a protocol this Python does not write
        plain_only = False
    if not plain_only:
        raise store.StoreError(f"{path}: not loaded: not d3rlpy's plain behavior policy file (it holds more, and "
                               f"this suite never unpickles a file)")
    try:
        spec = json.loads(plain["config"])
    except ValueError:
        raise store.StoreError(f"{path}: not loaded: its config is not JSON") from None
    return plain["torch"], spec
