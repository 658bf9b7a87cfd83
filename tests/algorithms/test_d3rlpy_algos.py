"""The d3rlpy algorithms behind the one adapter: the contract on a tiny real dataset (training from
d3rlpy's transition picker, actions, determinism, save/load), d3rlpy's own defaults, Cal-QL's
returns-to-go from the dataset's episodes, and their typed options."""

import dataclasses
import io

import numpy as np
import pytest
import torch

from robustbench_rl.algorithms import ALGORITHMS
from robustbench_rl.algorithms.common import Batch, save_state
from robustbench_rl.algorithms.d3rlpy_algos import BASELINES, CONFIGS, TEXT_CHOICES, D3RLPyAlgorithm, d3rlpy_field, import_d3rlpy
from robustbench_rl.datasets import REWARD_TRANSFORMS, collect, load_dataset, to_mdp_dataset, write_dataset
from robustbench_rl.options import OptionError, parse_options

D3RLPY = [name for name, spec in ALGORITHMS.items() if issubclass(spec.cls, D3RLPyAlgorithm)]
TINY = dict(hidden=32, hidden_layers=2, batch_size=32)
STEPS = 8


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """1,200 Pendulum transitions of a uniform random policy: 4 streams of one 200-step episode and a
    100-step one cut short, written and read back as the suite's dataset."""
    arrays = collect("pendulum", lambda obs: np.zeros((len(obs), 1), np.float32), 1200, epsilon=1.0, seed=0,
                     n_envs=4, progress=False)
    path = tmp_path_factory.mktemp("data") / "pendulum" / "random"
    return load_dataset(write_dataset(path, "pendulum", arrays, {"algorithm": "random"}, 1.0, 0))


@pytest.fixture(scope="module")
def mdp(dataset):
    return to_mdp_dataset(dataset, "pendulum")


def tiny_config(name: str):
    spec = ALGORITHMS[name]
    fields = {f.name for f in dataclasses.fields(spec.config_cls)}
    # warm-up phases (PLAS's VAE, BEAR's MMD-only actor) end within the few steps
    return spec.config_cls(**TINY, **({"warmup_steps": 3} if "warmup_steps" in fields else {}))


def train(algo, mdp, steps: int) -> list[dict]:
    draw = algo.minibatches(mdp)
    return [algo.update(draw()) for _ in range(steps)]


def checkpoint_bytes(algo) -> bytes:
    buf = io.BytesIO()
    save_state(algo.state_dict(), buf)
    return buf.getvalue()


def test_every_d3rlpy_baseline_is_registered():
    assert set(D3RLPY) == {"cql", "ddpg"} | {f"d3rlpy-{n}" for n in (
        "iql", "td3plusbc", "bcq", "bear", "awac", "crr", "plas", "rebrac", "calql", "bc")}


@pytest.mark.parametrize("name", D3RLPY)
def test_contract_on_a_tiny_dataset(name, dataset, mdp, tmp_path):
    spec = ALGORITHMS[name]
    config = tiny_config(name)
    obs = dataset.observations[:64]
    untrained = spec.cls(3, 1, config, seed=3).act(obs)
    algo = spec.cls(3, 1, config, seed=3)
    metrics = train(algo, mdp, STEPS)
    assert algo.step == STEPS and algo.algo.grad_step == STEPS
    assert all(k.startswith("train/") and isinstance(v, float) and np.isfinite(v) for m in metrics for k, v in m.items())
    assert {"train/actor_loss", "train/loss"} & set().union(*metrics)  # the policy itself trains, past any warm-up

    # the same seed: the same metrics and checkpoint bytes; another seed: others
    again = spec.cls(3, 1, config, seed=3)
    assert train(again, mdp, STEPS) == metrics and checkpoint_bytes(again) == checkpoint_bytes(algo)
    other = spec.cls(3, 1, config, seed=4)
    assert train(other, mdp, STEPS) != metrics

    for deterministic in (True, False):
        a = algo.act(obs, deterministic=deterministic)
        assert a.shape == (64, 1) and np.isfinite(a).all() and np.abs(a).max() <= 1.0
    assert not np.array_equal(algo.act(obs), untrained)

    # state_dict round trip: the same actions, step and continued training
    torch.save(algo.state_dict(), tmp_path / "ckpt.pt")
    state = torch.load(tmp_path / "ckpt.pt", weights_only=False)
    fresh = spec.cls(3, 1, config, seed=99)
    fresh.load_state_dict(state)
    np.testing.assert_array_equal(fresh.act(obs), algo.act(obs))
    assert fresh.step == STEPS and fresh.algo.grad_step == STEPS
    fresh.load_state_dict(state)
    continued = train(fresh, mdp, 3)
    algo.load_state_dict(state)
    algo.act(obs, deterministic=False)  # acting draws from a generator of its own, not training's
    assert continued == train(algo, mdp, 3)


@pytest.mark.parametrize("baseline", BASELINES, ids=[b.name for b in BASELINES])
def test_configs_hold_d3rlpys_defaults_and_the_width(baseline):
    d3rlpy = import_d3rlpy()
    cls = getattr(d3rlpy.algos, baseline.d3rlpy_name)
    theirs = {f.name: f for f in dataclasses.fields(cls)}
    ours = {d3rlpy_field(f.name): f.default for f in dataclasses.fields(CONFIGS[baseline.name])
            if f.name not in ("hidden", "hidden_layers")}
    assert ours == {k: theirs[k].default for k in ours}
    assert all(type(v) is theirs[k].type or theirs[k].type == type(v).__name__ for k, v in ours.items())
    scalar = {k for k, f in theirs.items() if f.type in (int, float, bool, str, "int", "float", "bool", "str")}
    # CQL keeps the fields it had before the others joined; the rest stays at d3rlpy's defaults too
    left = {"cql": {"initial_alpha", "alpha_threshold", "soft_q_backup", "max_q_backup"}}.get(baseline.name, set())
    assert scalar - set(ours) == {"compile_graph"} | left
    built = CONFIGS[baseline.name](hidden=48, hidden_layers=3).d3rlpy_config()
    assert type(built) is cls
    encoders = [k for k in theirs if k.endswith("encoder_factory")]
    assert encoders and all(getattr(built, k).hidden_units == [48, 48, 48] for k in encoders)


def test_calql_trains_on_monte_carlo_returns_to_go_of_the_datasets_episodes(dataset, mdp):
    """d3rlpy's transition picker hands each transition the rewards to its episode's end; the
    return-to-go d3rlpy computes from them is the discounted sum of the (transformed) rewards up to
    the episode's last transition in the suite's arrays, a time-out included."""
    from d3rlpy.torch_utility import TorchMiniBatch

    gamma = 0.9
    rewards = REWARD_TRANSFORMS["pendulum"](dataset.rewards)
    ends = np.flatnonzero(dataset.terminated | dataset.truncated)
    np.random.seed(0)
    batch = mdp.sample_transition_batch(64)
    got = TorchMiniBatch.from_batch(batch, gamma, True, "cpu:0").returns_to_go.numpy()[:, 0]
    for obs, g in zip(batch.observations, got):
        (i,) = np.flatnonzero((dataset.observations == obs).all(1))
        end = ends[np.searchsorted(ends, i)]
        assert g == pytest.approx(float(np.sum(rewards[i:end + 1] * gamma ** np.arange(end + 1 - i))), rel=1e-4)

    # the calibration enters the conservative loss: Cal-QL and CQL part on the same minibatches
    calql = D3RLPyAlgorithm(3, 1, CONFIGS["d3rlpy-calql"](**TINY), seed=0)
    cql = D3RLPyAlgorithm(3, 1, CONFIGS["cql"](**TINY), seed=0)
    assert calql.algo.need_returns_to_go
    first = [train(a, mdp, 1)[0] for a in (calql, cql)]
    assert first[0]["train/conservative_loss"] != first[1]["train/conservative_loss"]
    # a project Batch has no episodes to take returns-to-go from
    x = torch.zeros(4, 3)
    with pytest.raises(ValueError, match="return-to-go"):
        calql.update(Batch(x, torch.zeros(4, 1), torch.zeros(4, 1), x, torch.zeros(4, 1)))


def test_typed_options_of_the_d3rlpy_configs():
    parsed = parse_options(["expectile=0.9", "max_weight=50", "n_critics=3"], CONFIGS["d3rlpy-iql"], "d3rlpy-iql")
    assert parsed == {"expectile": 0.9, "max_weight": 50.0, "n_critics": 3} and type(parsed["max_weight"]) is float
    assert parse_options(["mmd_kernel=gaussian", "warmup_steps=0"], CONFIGS["d3rlpy-bear"], "d3rlpy-bear") == {
        "mmd_kernel": "gaussian", "warmup_steps": 0}
    assert parse_options(["soft_q_backup=true"], CONFIGS["d3rlpy-calql"], "d3rlpy-calql") == {"soft_q_backup": True}
    with pytest.raises(OptionError, match="mmd_kernel takes one of laplacian, gaussian"):
        parse_options(["mmd_kernel=cosine"], CONFIGS["d3rlpy-bear"], "d3rlpy-bear")
    with pytest.raises(OptionError, match=r"expectile takes a number in \(0, 1\)"):
        parse_options(["expectile=1"], CONFIGS["d3rlpy-iql"], "d3rlpy-iql")
    with pytest.raises(OptionError, match="unknown option 'actor_learning_rate' for d3rlpy-awac"):
        parse_options(["actor_learning_rate=1e-3"], CONFIGS["d3rlpy-awac"], "d3rlpy-awac")
    # the checks of the config itself, where the values come from elsewhere than the command line
    with pytest.raises(ValueError, match="weight_type must be one of exp, binary"):
        CONFIGS["d3rlpy-crr"](weight_type="linear")
    with pytest.raises(ValueError, match="soft_q_backup and max_q_backup exclude each other"):
        CONFIGS["d3rlpy-calql"](soft_q_backup=True, max_q_backup=True)
    assert set(TEXT_CHOICES) == {f.name for c in CONFIGS.values() for f in dataclasses.fields(c) if f.type is str}
