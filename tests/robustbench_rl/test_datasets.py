"""Datasets: epsilon-greedy collection, the manifest and its hashes, generation and its behavior policy,
the authors' data protocol, the d3rlpy conversion."""

import json

import numpy as np
import pytest

from robustbench_rl import store
from robustbench_rl.datasets import Dataset, collect, generate_dataset, load_dataset, to_mdp_dataset, write_dataset
from robustbench_rl.store import DatasetSpec


def zero_policy(obs):
    return np.zeros((len(obs), 1), np.float32)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    arrays = collect("pendulum", zero_policy, 1000, epsilon=0.3, seed=0, n_envs=4, progress=False)
    path = tmp_path_factory.mktemp("data") / "pendulum" / "zero_eps0.3"
    return write_dataset(path, "pendulum", arrays, {"algorithm": "zero"}, 0.3, 0), arrays


def test_epsilon_greedy_fraction_and_stored_actions(dataset):
    _, arrays = dataset
    assert arrays["observations"].shape == (1000, 3) and arrays["actions"].shape == (1000, 1)
    random_fraction = float((arrays["actions"][:, 0] != 0.0).mean())  # the policy always says 0
    assert 0.24 < random_fraction < 0.36
    assert np.all(np.abs(arrays["actions"]) <= 2.0)  # env action space, not [-1, 1]
    # consecutive transitions chain within an episode
    cont = ~(arrays["terminated"] | arrays["truncated"])[:-1]
    np.testing.assert_allclose(arrays["next_observations"][:-1][cont], arrays["observations"][1:][cont])


def test_collection_is_seeded():
    a = collect("pendulum", zero_policy, 300, 0.5, seed=3, n_envs=2, progress=False)
    b = collect("pendulum", zero_policy, 300, 0.5, seed=3, n_envs=2, progress=False)
    c = collect("pendulum", zero_policy, 300, 0.5, seed=4, n_envs=2, progress=False)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert not np.array_equal(a["actions"], c["actions"])


def test_manifest_hashes_and_corruption(dataset, tmp_path):
    import shutil

    path, _ = dataset
    ds = load_dataset(path)
    assert len(ds) == 1000 and ds.manifest["counts"]["truncated"] == int(ds.truncated.sum())
    copy = tmp_path / "copy"
    shutil.copytree(path, copy)
    raw = bytearray((copy / "observations.npy").read_bytes())
    raw[200] ^= 0x10
    (copy / "observations.npy").write_bytes(bytes(raw))
    with pytest.raises(store.StoreError, match="observations.npy: checksum mismatch"):
        load_dataset(copy)
    shutil.rmtree(copy)
    shutil.copytree(path, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["format_version"] = 99
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(store.StoreError, match="format version"):
        load_dataset(copy)


def test_d3rlpy_conversion_keeps_terminals_and_timeouts_apart(dataset):
    path, arrays = dataset
    ds = load_dataset(path)
    mdp = to_mdp_dataset(ds, reward_transform="pendulum")
    ends = int((arrays["terminated"] | arrays["truncated"]).sum())
    assert len(mdp.episodes) == ends
    assert sum(ep.terminated for ep in mdp.episodes) == int(arrays["terminated"].sum()) == 0
    assert sum(len(ep.rewards) for ep in mdp.episodes) == 1000
    np.testing.assert_allclose(mdp.episodes[0].rewards[:, 0], (arrays["rewards"][: len(mdp.episodes[0].rewards)] + 8) / 8,
                               rtol=1e-6)
    acts = np.concatenate([ep.actions for ep in mdp.episodes])
    assert acts.min() >= -1.0 and acts.max() <= 1.0


@pytest.mark.slow
@pytest.mark.parametrize("behavior,protocol", [("td3", "project"), ("sac", "authors")])
def test_generation_is_deterministic_per_seed(behavior, protocol, tmp_path):
    def manifest(root, seed):
        path = generate_dataset(tmp_path / root, DatasetSpec(env="pendulum", behavior=behavior, behavior_steps=300, epsilon=0.5, samples=400,
                                                        seed=seed, protocol=protocol), False)
        return load_dataset(path).manifest

    a, b, c = manifest("a", 0), manifest("b", 0), manifest("c", 1)
    assert a["sha256"] == b["sha256"]  # every array and the behavior policy's file
    assert a["sha256"]["actions.npy"] != c["sha256"]["actions.npy"]
    assert a["determinism"]["torch_threads"] >= 1 and a["determinism"]["d3rlpy"] == a["versions"]["d3rlpy"]


@pytest.mark.slow
@pytest.mark.parametrize("behavior", ["td3", "sac"])
def test_behavior_training_is_d3rlpys_fit_online_step_for_step(behavior):
    from robustbench_rl import envs
    from robustbench_rl.algorithms.d3rlpy_algos import import_d3rlpy
    from robustbench_rl.datasets import (_behavior_algo, _model_bytes, _normalized_env, fit_online_settings,
                                         train_behavior_policy)

    d3rlpy = import_d3rlpy()
    ours = train_behavior_policy("pendulum", behavior, 300, 0, progress=False)
    d3rlpy.seed(0)
    env = _normalized_env(envs.make("pendulum", seed=0))
    env.action_space.seed(0)
    env.reset(seed=0)
    algo, explorer = _behavior_algo(behavior, "project")
    buffer = d3rlpy.dataset.create_fifo_replay_buffer(limit=1_000, env=env)
    algo.fit_online(env, buffer, explorer, n_steps=300, n_steps_per_epoch=300, **fit_online_settings("project", 300),
                    logger_adapter=d3rlpy.logging.NoopAdapterFactory(), show_progress=False, save_interval=10**9)
    assert ours.grad_step == algo.grad_step > 0
    assert _model_bytes(ours) == _model_bytes(algo)  # every weight and optimizer state, bit for bit


def AUTHORS_TD3(epsilon: float) -> DatasetSpec:
    return DatasetSpec(env="pendulum", behavior="td3", behavior_steps=300, epsilon=epsilon, samples=400, seed=3,
                       protocol="authors")


def test_authors_data_protocol_keeps_the_behavior_actions_in_minus_one_one(tmp_path):
    """No action scaler: TD3's tanh actions span [-1, 1] of Pendulum's [-2, 2]; the epsilon part
    (action_space.sample) spans the whole range. The same seed gives the same arrays."""
    greedy = load_dataset(generate_dataset(tmp_path / "a", AUTHORS_TD3(epsilon=0.0), False))
    assert np.abs(greedy.actions).max() <= 1.0
    assert greedy.manifest["behavior"]["protocol"] == "authors"
    assert greedy.manifest["behavior"]["fit_online"]["update_start_step"] == 10_000
    assert greedy.path.name.endswith("_authors")
    assert greedy.truncated.sum() == 2  # 200-step episodes, the last one whole
    mixed = load_dataset(generate_dataset(tmp_path / "b", AUTHORS_TD3(epsilon=0.5), False))
    assert np.abs(mixed.actions).max() > 1.5
    again = load_dataset(generate_dataset(tmp_path / "c", AUTHORS_TD3(epsilon=0.5), False))
    for k in ("observations", "actions", "rewards"):
        np.testing.assert_array_equal(getattr(mixed, k), getattr(again, k))


def test_d3rlpy_dataset_takes_time_outs_as_terminals_too():
    n = 8
    ds = Dataset(path=None, manifest={"action_low": [-2.0], "action_high": [2.0]},
                 observations=np.random.default_rng(0).normal(size=(n, 3)).astype(np.float32),
                 actions=np.zeros((n, 1), np.float32), rewards=np.zeros(n, np.float32),
                 next_observations=np.zeros((n, 3), np.float32),
                 terminated=np.array([0, 0, 1, 0, 0, 0, 0, 0], bool), truncated=np.array([0, 0, 0, 0, 0, 1, 0, 1], bool))
    apart = to_mdp_dataset(ds)
    as_done = to_mdp_dataset(ds, timeouts_as_terminals=True)
    assert [bool(e.terminated) for e in apart.episodes] == [True, False, False]
    assert [bool(e.terminated) for e in as_done.episodes] == [True, True, True]
