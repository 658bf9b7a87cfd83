"""What training builds from a dataset and a preset: the support check, the tensors, the algorithm's config."""

import dataclasses
import math

import numpy as np
import torch

from robustbench_rl.algorithms import ALGORITHMS
from robustbench_rl.algorithms.common import Batch
from robustbench_rl.algorithms.dr_sac import DRSAC
from robustbench_rl.datasets import Dataset
from robustbench_rl.presets import PAPER
from robustbench_rl.training import build_config, support_check, tensors_from_dataset


def test_support_check_flags_states_off_the_data_range_and_off_the_unit_circle():
    theta = torch.linspace(-math.pi, math.pi, 51)
    obs = torch.stack([theta.cos(), theta.sin(), torch.linspace(-8, 8, 51)], -1)
    data = Batch(obs, torch.zeros(51, 1), torch.zeros(51, 1), obs.roll(1, 0), torch.zeros(51, 1))
    outside = support_check("pendulum", data)
    states = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 9.0], [0.9, 0.0, 0.0], [0.6, 0.8, -8.0]])
    assert outside(states).tolist() == [False, True, True, False]
    assert outside(states.reshape(2, 2, 3)).shape == (2, 2)


def test_timeouts_as_terminals_marks_time_outs_done():
    n = 6
    ds = Dataset(path=None, manifest={"action_low": [-2.0], "action_high": [2.0]},
                 observations=np.zeros((n, 3), np.float32), actions=np.zeros((n, 1), np.float32),
                 rewards=np.zeros(n, np.float32), next_observations=np.zeros((n, 3), np.float32),
                 terminated=np.array([0, 0, 1, 0, 0, 0], bool), truncated=np.array([0, 0, 0, 0, 0, 1], bool))
    assert tensors_from_dataset(ds, None).terminals[:, 0].tolist() == [0, 0, 1, 0, 0, 0]
    assert tensors_from_dataset(ds, None, True).terminals[:, 0].tolist() == [0, 0, 1, 0, 0, 1]


def test_preset_configs_reach_the_algorithm():
    config = build_config(ALGORITHMS["drsac"], PAPER["pendulum"], 0.5)
    assert (config.weight_decay, config.init, config.log_std_min, config.dual_lr) == (0.01, "edac", -20.0, 5e-4)
    assert config.backend == "fast-compiled"
    for backend in ("reference", "fast"):
        # fp32: the reference backend has no other precision, and "auto" resolved to bf16 on a CPU with it
        fp32 = {"train_precision": "float32", "sample_precision": "float32"}
        algo = DRSAC(3, 1, dataclasses.replace(config, backend=backend, n_next_samples=4, **fp32), seed=0)
        assert len(algo.optimizers) == (6 if backend == "reference" else 3)  # one per network, or one fused
        assert all(isinstance(o, torch.optim.AdamW) for o in algo.optimizers.values())


def test_a_resume_checkpoint_outlives_a_change_to_another_algorithms_preset_entries():
    """The fingerprint holds the preset as the run's algorithm reads it: another algorithm's steps or
    options may change (a new release of its preset) and DR-SAC's checkpoint still resumes; its own,
    or a setting every algorithm reads, may not."""
    from types import MappingProxyType

    from robustbench_rl.training import _fingerprint

    p = PAPER["pendulum"]
    spec = ALGORITHMS["drsac"]
    config = build_config(spec, p, p.delta)
    runs = [("drsac_delta0.5_seed0", {"algo": "drsac", "seed": 0, "delta": p.delta})]
    data = type("D", (), {"manifest": {"sha256": {"observations.npy": "0" * 64}}})()

    def fingerprint(preset):
        return _fingerprint(runs, 10_000, config, data, preset, 100, 50, 1000, True)

    def with_options(preset, algo, **kw):
        return dataclasses.replace(preset, algo_options=MappingProxyType(
            {**preset.algo_options, algo: {**preset.algo_options.get(algo, {}), **kw}}))

    base = fingerprint(p)
    assert fingerprint(with_options(p, "fqi", n_target_actions=10)) == base
    assert fingerprint(dataclasses.replace(p, train_steps=MappingProxyType({**p.train_steps, "fqi": 5}))) == base
    assert fingerprint(with_options(p, "drsac", n_next_samples=100)) != base
    assert fingerprint(dataclasses.replace(p, reward_transform=None)) != base
    assert fingerprint(dataclasses.replace(p, train_steps=MappingProxyType({**p.train_steps, "default": 5}))) != base
