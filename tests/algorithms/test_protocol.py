"""Every registered algorithm satisfies the one contract the suite calls (algorithms.protocol)."""

import dataclasses

import numpy as np
import pytest
import torch

from robustbench_rl.algorithms import ALGORITHMS, AlgoSpec, Registry
from robustbench_rl.algorithms.common import Batch
from robustbench_rl.algorithms.d3rlpy_algos import import_d3rlpy
from robustbench_rl.algorithms.protocol import Algorithm, AlgorithmDefaults, missing_members

OBS, ACT = 3, 2


def tiny_config(spec: AlgoSpec):
    """The entry's config at its defaults, its networks 16 wide and its batches and samples 4 rows."""
    values = {}
    for f in dataclasses.fields(spec.config_cls):
        if f.name == "hidden" or f.name.endswith("_hidden"):
            values[f.name] = (16,) * len(f.default) if isinstance(f.default, tuple) else 16
        elif f.name in ("batch_size", "n_next_samples"):
            values[f.name] = 4
    return spec.config_cls(**{**values, **dict(spec.fixed)})


def transitions(n: int = 64) -> Batch:
    g = torch.Generator().manual_seed(0)
    obs, next_obs = torch.rand(n, OBS, generator=g), torch.rand(n, OBS, generator=g)
    return Batch(obs, torch.rand(n, ACT, generator=g) * 2 - 1, torch.rand(n, 1, generator=g), next_obs,
                 torch.zeros(n, 1))


def draw(algo, data: Batch):
    """One minibatch as training draws it for ``algo``: from d3rlpy's MDPDataset, or the suite's rows."""
    if algo.uses_mdp_dataset:
        n = data.rewards.shape[0]
        timeouts = np.zeros(n, np.float32)
        timeouts[n // 2 - 1] = timeouts[-1] = 1.0  # two episodes
        mdp = import_d3rlpy().dataset.MDPDataset(
            observations=data.observations.numpy(), actions=data.actions.numpy(), rewards=data.rewards.numpy(),
            terminals=np.zeros(n, np.float32), timeouts=timeouts)
        return algo.minibatches(mdp)()
    return Batch(*(x[: algo.batch_size] for x in data))


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_every_registered_algorithm_satisfies_the_contract(name):
    spec = ALGORITHMS[name]
    config = tiny_config(spec)
    algo = spec.cls(OBS, ACT, config, seed=0)
    assert missing_members(spec.cls) == [] and isinstance(algo, Algorithm)
    assert isinstance(algo.uses_mdp_dataset, bool) and algo.batch_size == config.batch_size == 4
    fields = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
    assert torch.device(algo.device) == torch.device(fields.get("device", "cpu"))  # where training puts the data
    pretrain = spec.cls.pretrain_steps(config)
    assert isinstance(pretrain, int) and pretrain >= 0
    if "vae_pretrain_steps" in {f.name for f in dataclasses.fields(config)}:  # DR-SAC's VAE pre-training
        assert spec.cls.pretrain_steps(dataclasses.replace(config, vae_pretrain_steps=7)) == 7
    obs = np.random.default_rng(0).uniform(-1, 1, (5, OBS)).astype(np.float32)
    state = algo.state_dict()  # acting may draw from the algorithm's own generator (BCQ, BEAR, CRR)
    actions = algo.act(obs)
    assert actions.shape == (5, ACT) and np.all(np.abs(actions) <= 1.0)
    algo.load_state_dict(state)
    np.testing.assert_array_equal(algo.member(0).act(obs), actions)
    metrics = algo.update(draw(algo, transitions()))
    assert algo.step == 1 and metrics and all(isinstance(v, float) and np.isfinite(v) for v in metrics.values())
    assert all("/" in k for k in metrics)  # namespaced: train/..., diag/...
    again = spec.cls(OBS, ACT, config, seed=1)
    again.load_state_dict(algo.state_dict())
    assert again.step == 1
    np.testing.assert_array_equal(again.act(obs), algo.act(obs))


def _saved(state: dict) -> bytes:
    import io

    from robustbench_rl.algorithms.common import save_state

    buf = io.BytesIO()
    save_state(state, buf)
    return buf.getvalue()


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_the_policy_state_acts_as_the_whole_state(name):
    """policy.pt (what act needs) in a fresh model gives the trained model's actions, read back by the
    weights-only unpickler; the suite's own algorithms leave the optimizers and target networks out."""
    from robustbench_rl import store

    spec = ALGORITHMS[name]
    config = tiny_config(spec)
    algo = spec.cls(OBS, ACT, config, seed=3)
    data = transitions()
    for _ in range(3):
        algo.update(draw(algo, data))
    obs = np.random.default_rng(1).uniform(-1, 1, (6, OBS)).astype(np.float32)
    policy = _saved(algo.policy_state_dict())
    whole = _saved(algo.state_dict())
    expected = algo.act(obs)
    fresh = spec.cls(OBS, ACT, config, seed=3)
    fresh.load_policy_state_dict(store.load_tensors(policy, "policy.pt"))
    np.testing.assert_array_equal(fresh.act(obs), expected)
    assert fresh.step == 3
    assert len(policy) < 0.75 * len(whole)


@pytest.mark.parametrize("name", sorted(n for n in ALGORITHMS if ALGORITHMS[n].seed_vectorized))
def test_a_vectorized_model_holds_each_seed_as_if_alone(name):
    spec = ALGORITHMS[name]
    config = tiny_config(spec)
    both = spec.cls(OBS, ACT, config, seed=[0, 5])
    assert isinstance(both, Algorithm)
    obs = np.random.default_rng(1).uniform(-1, 1, (5, OBS)).astype(np.float32)
    assert both.act(obs).shape == (2, 5, ACT)
    alone = spec.cls(OBS, ACT, config, seed=5)
    np.testing.assert_array_equal(both.member(1).act(obs), alone.act(obs))


class Incomplete(AlgorithmDefaults):
    """Everything but ``act``."""

    def __init__(self, obs_dim, act_dim, config, seed=0):
        self.config, self.step = config, 0

    def update(self, batch):
        return {}

    def state_dict(self):
        return {}

    def load_state_dict(self, state):
        pass


def test_a_class_without_a_contract_method_is_refused():
    @dataclasses.dataclass(frozen=True)
    class Config:
        batch_size: int = 4

    assert missing_members(Incomplete) == ["act"]
    assert not isinstance(Incomplete(OBS, ACT, Config()), Algorithm)
    with pytest.raises(ValueError, match="'incomplete': Incomplete lacks act"):
        Registry().register(AlgoSpec("incomplete", Incomplete, Config, False, "no act"))


class Complete(Incomplete):
    def act(self, observations, deterministic=True):
        return np.zeros((len(observations), ACT), np.float32)


def test_the_radius_goes_into_the_field_each_robust_algorithm_names():
    from robustbench_rl.presets import get_preset
    from robustbench_rl.training import build_config

    p = get_preset("quick", "pendulum")
    assert {name: ALGORITHMS[name].radius_field for name in ("drsac", "drsac-accurate", "rfqi")} == {
        "drsac": "delta", "drsac-accurate": "delta", "rfqi": "rho"}
    assert build_config(ALGORITHMS["rfqi"], p, 0.3).rho == 0.3  # TV radius: its own field, not a KL flag
    assert build_config(ALGORITHMS["drsac"], p, 0.3).delta == 0.3

    @dataclasses.dataclass(frozen=True)
    class Config:
        radius: float = 0.1

    with pytest.raises(ValueError, match="robust, and Config has no field 'delta'"):
        Registry().register(AlgoSpec("norad", Complete, Config, True, "robust without a delta"))
    spec = Registry().register(AlgoSpec("rad", Complete, Config, True, "its radius field", radius_field="radius"))
    assert build_config(spec, p, 0.7).radius == 0.7
