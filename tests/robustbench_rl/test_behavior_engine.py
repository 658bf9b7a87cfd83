"""The suite's behavior engine against d3rlpy's: the same updates, replay buffer and datasets, bit for bit."""

import dataclasses
import io

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from robustbench_rl import datasets, envs, store
from robustbench_rl.algorithms.d3rlpy_algos import import_d3rlpy
from robustbench_rl.behavior_engine import Batch, Learner, TransitionBuffer
from robustbench_rl.cli import app
from robustbench_rl.datasets import ARRAYS, _behavior_algo, _model_bytes, _normalized_env, load_dataset
from robustbench_rl.progress import Progress

runner = CliRunner()
B = 256


def _twins(behavior: str):
    """Two d3rlpy algorithms with the same initial weights and optimizer states."""
    env = _normalized_env(envs.make("pendulum", seed=0))
    algos = []
    for _ in range(2):
        import_d3rlpy().seed(0)
        algo, _ = _behavior_algo(behavior, "project")
        algo.build_with_env(env)
        algos.append(algo)
    assert _model_bytes(algos[0]) == _model_bytes(algos[1])
    return algos


def _batches(n: int):
    rng = np.random.default_rng(0)
    for _ in range(n):
        obs, nxt = rng.normal(size=(2, B, 3)).astype(np.float32)
        yield (obs, rng.uniform(-1, 1, (B, 1)).astype(np.float32), rng.normal(size=(B, 1)).astype(np.float32),
               nxt, (rng.random((B, 1)) < 0.1).astype(np.float32))


def _d3rlpy_batch(obs, act, rew, nxt, term):
    from d3rlpy.dataset import TransitionMiniBatch

    return TransitionMiniBatch(observations=obs, actions=act, rewards=rew, next_observations=nxt, next_actions=act,
                               terminals=term, intervals=np.ones((B, 1), np.float32), transitions=[])


def _run_both(behavior: str, updates: int, tau: float | None = None):
    """d3rlpy's ``update`` and the suite's on the same batches and the same torch draws; the losses of
    each update and the two algorithms."""
    theirs, ours = _twins(behavior)
    learner = Learner(ours, B)
    if tau is not None:  # a planted change, which the comparison must see
        learner.config = dataclasses.replace(learner.config, tau=tau)
    losses = []
    for i, arrays in enumerate(_batches(updates)):
        torch.manual_seed(i)
        a = theirs.update(_d3rlpy_batch(*arrays))
        torch.manual_seed(i)
        b = learner.update(Batch(*(torch.from_numpy(x) for x in arrays)))
        losses.append(({k: a[k] for k in b}, b))
    return losses, theirs, ours, learner


def _same_state(theirs, ours) -> bool:
    """Every weight and optimizer state, as d3rlpy saves them."""
    return _model_bytes(theirs) == _model_bytes(ours)


@pytest.mark.parametrize("behavior", ["td3", "sac"])
def test_updates_are_d3rlpys_bit_for_bit(behavior):
    losses, theirs, ours, learner = _run_both(behavior, 100)
    assert learner.grad_step == theirs.grad_step == 100
    assert all(a == b for a, b in losses)  # every loss of every update, exactly
    assert {"critic_loss", "actor_loss"} <= set(losses[0][1])
    assert _same_state(theirs, ours)


@pytest.mark.parametrize("behavior", ["td3", "sac"])
def test_the_comparison_sees_a_wrong_tau(behavior):
    losses, theirs, ours, _ = _run_both(behavior, 4, tau=0.006)
    assert losses[0][0] == losses[0][1]  # the first update reads the targets before they move
    assert not _same_state(theirs, ours) and any(a != b for a, b in losses[1:])


def _steps(n: int, seed: int):
    """A stream of env steps with terminations and time-outs: (obs, action, reward, next, terminated, truncated)."""
    rng = np.random.default_rng(seed)
    obs, t = rng.normal(size=4).astype(np.float32), 0
    for _ in range(n):
        nxt, t = rng.normal(size=4).astype(np.float32), t + 1
        terminated, truncated = bool(rng.random() < 0.05), t == 30
        yield obs, rng.uniform(-1, 1, 1), float(rng.normal()), nxt, terminated, truncated
        obs, t = (rng.normal(size=4).astype(np.float32), 0) if terminated or truncated else (nxt, t)


def _replay_buffers(n: int):
    d3rlpy = import_d3rlpy()
    env = envs.make("cartpole", seed=0)
    theirs = d3rlpy.dataset.create_fifo_replay_buffer(limit=1000, env=env)
    ours = TransitionBuffer(1000, 4, 1)
    for obs, act, r, nxt, term, trunc in _steps(n, 0):
        theirs.append(obs, act, r)
        if term or trunc:
            theirs.clip_episode(term)
        ours.store(obs, act, r, nxt, term, trunc)
    return theirs, ours


def _sampled(buffer, n: int = 3) -> list:
    np.random.seed(7)
    if isinstance(buffer, TransitionBuffer):
        return [[x.numpy() for x in buffer.sample(B)] for _ in range(n)]
    out = []
    for _ in range(n):
        b = buffer.sample_transition_batch(B)
        out.append([b.observations, b.actions, b.rewards, b.next_observations, b.terminals])
    return out


def _equal(a: list, b: list) -> bool:
    return all(np.array_equal(x, y) for xs, ys in zip(a, b) for x, y in zip(xs, ys))


@pytest.mark.parametrize("n", [437, 450])  # two stream lengths: other pending steps and episode ends
def test_replay_buffer_holds_and_samples_d3rlpys_transitions(n):
    theirs, ours = _replay_buffers(n)
    assert ours.count == theirs.transition_count
    reference = _sampled(theirs)
    assert _equal(_sampled(ours), reference)  # the same draws of numpy's generator pick the same rows
    converted = TransitionBuffer.from_d3rlpy(theirs, 1000, 4, 1)  # a d3rlpy checkpoint resumed by the suite
    assert (converted.pending is None) == (ours.pending is None)
    if ours.pending is not None:  # as d3rlpy stores them: float32
        assert all(np.array_equal(np.float32(x), np.float32(y)) for x, y in zip(converted.pending, ours.pending))
    assert all(np.array_equal(getattr(converted, k)[:n], getattr(ours, k)[:n]) for k in ("observations", "actions",
                                                                                         "rewards", "terminals"))
    back = TransitionBuffer.from_state(ours.state(), 1000).to_d3rlpy(envs.make("cartpole"), 1000)
    assert back.transition_count == theirs.transition_count
    assert _equal(_sampled(back), reference)  # a suite checkpoint resumed by d3rlpy
    step = next(_steps(1, 1))  # both go on alike
    for buffer in (back, theirs):
        buffer.append(*step[:3])
    assert _equal(_sampled(back), _sampled(theirs))


# -- gen-data, both engines -------------------------------------------------------------------------------

TINY = ["--behavior-steps", "300", "--samples", "400", "--preset", "quick", "--no-progress"]


@pytest.fixture
def early_updates(monkeypatch):
    """The authors' schedule with its updates from step 150 instead of 10,000, so that a tiny run updates."""
    monkeypatch.setitem(datasets.AUTHORS_FIT_ONLINE, "update_start_step", 150)


def _gen_data(data_dir, behavior, protocol, engine, *extra):
    r = runner.invoke(app, ["gen-data", "pendulum", *TINY, "--data-dir", str(data_dir), "--behavior", behavior,
                            "--protocol", protocol, "--behavior-engine", engine, *extra])
    return r


def _dataset(data_dir, behavior, protocol):
    name = store.DatasetSpec(env="pendulum", behavior=behavior, behavior_steps=300, epsilon=0.5, samples=400, seed=0, protocol=protocol).name
    ds = load_dataset(store.dataset_dir(data_dir, "pendulum", name))
    return ds.manifest, {k: getattr(ds, k) for k in ARRAYS}


@pytest.mark.slow
@pytest.mark.parametrize("behavior,protocol", [("td3", "project"), ("td3", "authors"), ("sac", "project"),
                                               ("sac", "authors")])
def test_gen_data_writes_the_d3rlpy_engines_dataset(behavior, protocol, early_updates, tmp_path):
    made = {}
    for engine in ("d3rlpy", "suite"):
        r = _gen_data(tmp_path / engine, behavior, protocol, engine)
        assert r.exit_code == 0, r.output
        made[engine] = _dataset(tmp_path / engine, behavior, protocol)
    (theirs, their_arrays), (ours, our_arrays) = made["d3rlpy"], made["suite"]
    assert ours["sha256"] == theirs["sha256"]  # every array and the behavior policy's file
    assert all(np.array_equal(our_arrays[k], their_arrays[k]) for k in ARRAYS)
    assert (ours["behavior"]["engine"], theirs["behavior"]["engine"]) == ("suite", "d3rlpy")


def _interrupted_at_behavior_step(monkeypatch, done: int) -> None:
    update = Progress.update

    def update_or_interrupt(self, n, *args, **kwargs):
        if self.label.startswith("behavior") and n >= done:
            raise KeyboardInterrupt
        return update(self, n, *args, **kwargs)

    monkeypatch.setattr(Progress, "update", update_or_interrupt)


@pytest.mark.slow
@pytest.mark.parametrize("behavior,protocol", [("td3", "project"), ("sac", "authors")])
@pytest.mark.parametrize("first,then", [("suite", "suite"), ("d3rlpy", "suite"), ("suite", "d3rlpy"),
                                        ("d3rlpy", "d3rlpy")])
def test_interrupted_then_resumed_by_either_engine_gives_the_uninterrupted_dataset(
        behavior, protocol, first, then, early_updates, tmp_path, monkeypatch):
    r = _gen_data(tmp_path / "whole", behavior, protocol, "suite")
    assert r.exit_code == 0, r.output
    reference = _dataset(tmp_path / "whole", behavior, protocol)[0]["sha256"]
    args = (behavior, protocol)
    with monkeypatch.context() as m:
        _interrupted_at_behavior_step(m, 290)
        r = _gen_data(tmp_path / "cut", *args, first, "--checkpoint-every", "40")
    assert r.exit_code == 130, r.output
    r = _gen_data(tmp_path / "cut", *args, then, "--checkpoint-every", "40")
    assert r.exit_code == 0, r.output
    assert "resume: behavior training from step 280" in r.output and "warning" not in r.output
    assert _dataset(tmp_path / "cut", *args)[0]["sha256"] == reference


def test_an_unknown_engine_is_one_line_and_exit_2(tmp_path):
    r = _gen_data(tmp_path, "td3", "project", "jax")
    assert r.exit_code == 2
    (line,) = [ln for ln in r.output.splitlines() if ln.strip()]
    assert "unknown behavior engine 'jax'" in line and "valid: d3rlpy, suite" in line
    assert not tmp_path.exists() or not any(tmp_path.iterdir())


def test_a_resumed_d3rlpy_model_loads_into_the_suite_learner():
    """The suite reads the d3rlpy algorithm's own modules: a model loaded into it is what it updates."""
    theirs, ours = _twins("td3")
    theirs.update(_d3rlpy_batch(*next(_batches(1))))
    ours.impl.load_model(io.BytesIO(_model_bytes(theirs)))
    learner = Learner(ours, B)
    assert all(torch.equal(p, q) for p, q in zip(learner.m.policy.parameters(), theirs.impl.modules.policy.parameters()))
