"""A trained run as a policy over the env's actions, loaded from its run directory."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from robustbench_rl.algorithms import ALGORITHMS, UnknownAlgorithm
from robustbench_rl import store


def config_from_dict(cls, values: dict):
    """A config back from its JSON form (JSON has no tuples: lists become tuples where the default is one)."""
    defaults = {f.name: f.default for f in dataclasses.fields(cls)}
    fixed = {k: tuple(v) if isinstance(v, list) and isinstance(defaults.get(k), tuple) else v for k, v in values.items()}
    return cls(**fixed)


class Policy:
    """A trained run as a policy over env-space actions: ``policy(obs [N, S]) -> actions [N, A]``: its
    final model, or with ``step`` the model it kept at that gradient step (``train --keep-checkpoints``)."""

    def __init__(self, run_path: Path, step: int | None = None) -> None:
        run_path = Path(run_path)
        if not store.is_complete(run_path):
            raise store.StoreError(f"{run_path}: incomplete run (no {store.COMPLETE} marker); rerun train")
        self.config = store.read_run_config(run_path)
        ckpt = store.verify_checkpoint(run_path) if step is None else store.verify_kept_checkpoint(run_path, step)
        try:
            spec = ALGORITHMS[self.config["algo"]]
        except UnknownAlgorithm as e:  # a plugin's run, the plugin no longer installed (or broken)
            raise store.StoreError(f"{run_path}: its algorithm is not available: {e}") from None
        values = dict(self.config["algo_config"])
        if "device" in values:  # trained on a GPU perhaps: it acts on the CPU (its checkpoint holds CPU tensors)
            values["device"] = "cpu"
        config = config_from_dict(spec.config_cls, values)
        self.algo = spec.cls(self.config["obs_dim"], self.config["act_dim"], config, seed=self.config["seed"])
        try:  # never runs code: tensors and plain data only
            state = store.load_tensors(ckpt)
        except store.StoreError as e:
            raise store.StoreError(f"{e}; retrain it: {store.retrain_command(run_path)}") from None
        if ckpt.name == store.POLICY_FILE:  # a run kept with its policy alone
            self.algo.load_policy_state_dict(state)
        else:
            self.algo.load_state_dict(state)
        self.low = np.asarray(self.config["action_low"], dtype=np.float32)
        self.high = np.asarray(self.config["action_high"], dtype=np.float32)

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        return to_env_action(self.algo.act(np.asarray(observations, dtype=np.float32)), self.low, self.high)


def to_env_action(a: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """[-1, 1] -> the env's action box."""
    return low + (np.clip(a, -1.0, 1.0) + 1.0) * 0.5 * (high - low)
