"""The two reference returns of the normalized score, per dataset: 0 = a uniform-random policy and
100 = the dataset's behavior policy with epsilon 0 (its deterministic action), both on the nominal
env and on the sweeps' episode seeds (``EVAL_SEED + i``, see :mod:`robustbench_rl.evaluation`).

They are measured when a report first needs them and kept in
``results/references/<env>/<dataset>.json`` (written atomically); a file made from another behavior
policy or another number of episodes is measured again. A preset may instead fix them per env
(``EnvPreset.references``), e.g. to normalize by published numbers.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from robustbench_rl import behavior_policy as policy_file
from robustbench_rl import envs
from robustbench_rl import store
from robustbench_rl.evaluation import EVAL_SEED, evaluate


def references_path(results_dir: Path, env_key: str, dataset_name: str) -> Path:
    return store.references_path(results_dir, env_key, dataset_name)


def random_policy(env_key: str, seed: int = EVAL_SEED):
    """Uniformly random actions over the env's action box, from a fixed random state."""
    space = envs.make(env_key).action_space
    low, high = space.low.astype(np.float64), space.high.astype(np.float64)
    rng = np.random.default_rng(seed)
    return lambda obs: rng.uniform(low, high, size=(len(obs), low.size)).astype(space.dtype)


def behavior_sha256(manifest: dict) -> str | None:
    """The SHA-256 of the dataset's behavior policy file (``behavior_policy.pt``, or an older dataset's
    ``behavior_policy.d3``), which names the references made from it."""
    name = policy_file.policy_file(manifest)
    return None if name is None else manifest["sha256"][name]


def behavior_policy(dataset_dir: Path, manifest: dict):
    """The dataset's behavior policy (robustbench_rl.behavior_policy, read without running code) acting
    as it did at collection, without the epsilon-random actions: the ``authors`` protocol passes its
    action to the env as it is, the ``project`` protocol maps it from [-1, 1] to the env's action box."""
    from robustbench_rl.policy import to_env_action

    algo = policy_file.load(dataset_dir, manifest)
    if manifest["behavior"].get("protocol", "project") == "authors":
        return lambda obs: np.asarray(algo.predict(np.asarray(obs, dtype=np.float32)))
    low = np.asarray(manifest["action_low"], dtype=np.float32)
    high = np.asarray(manifest["action_high"], dtype=np.float32)
    return lambda obs: to_env_action(algo.predict(np.asarray(obs, dtype=np.float32)), low, high)


def _summary(returns: np.ndarray) -> dict:
    return {"return_mean": float(returns.mean()), "return_std": float(returns.std()), "episodes": int(returns.size)}


def measure(env_key: str, dataset_dir: Path, episodes: int) -> dict:
    """Both references on the nominal env, episode i reset with seed ``EVAL_SEED + i``."""
    manifest = store.read_json(Path(dataset_dir) / store.MANIFEST_FILE)
    behavior = evaluate(behavior_policy(dataset_dir, manifest), env_key, None, episodes)
    random = evaluate(random_policy(env_key), env_key, None, episodes)
    return {"env": env_key, "dataset": Path(dataset_dir).name, "source": "measured", "eval_seed": EVAL_SEED,
            "behavior_sha256": behavior_sha256(manifest), "epsilon": 0.0,
            "random": _summary(random), "behavior": _summary(behavior)}


def load_or_measure(results_dir: Path, env_key: str, dataset_dir: Path, episodes: int) -> dict:
    """The stored references of the dataset, measured (and stored) when absent or made otherwise."""
    path = references_path(results_dir, env_key, Path(dataset_dir).name)
    manifest = store.read_json(Path(dataset_dir) / store.MANIFEST_FILE)
    if path.is_file():
        try:
            ref = store.read_json(path)
            store.check_seal(ref, path)
        except store.StoreError as e:
            if path.exists() and "changed since" in str(e):
                print(f"warning: {e}; measured again", file=sys.stderr, flush=True)
            ref = {}
        if (ref.get("behavior_sha256") == behavior_sha256(manifest)
                and ref.get("behavior", {}).get("episodes") == episodes and ref.get("eval_seed") == EVAL_SEED):
            return ref
    ref = store.sealed(measure(env_key, dataset_dir, episodes))
    store.atomic_write_json(path, ref)
    return ref


def from_preset(env_key: str, values) -> dict:
    """References fixed by a preset: ``{"random": R_random, "behavior": R_behavior}``."""
    return {"env": env_key, "dataset": "(preset)", "source": "preset",
            "random": {"return_mean": float(values["random"])}, "behavior": {"return_mean": float(values["behavior"])}}
