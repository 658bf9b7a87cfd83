"""d3rlpy's FQE of a suite policy against closed forms: a chain whose discounted return is a
geometric sum, and one-step episodes whose value is the reward at the policy's action."""

from pathlib import Path

import numpy as np
import pytest
import torch

from robustbench_rl import fqe
from robustbench_rl.datasets import Dataset


def dataset(obs, act, rew, nxt, terminated, truncated=None):
    n = len(rew)
    return Dataset(path=Path("unused"), manifest={"action_low": [-2.0], "action_high": [2.0]},
                   observations=np.asarray(obs, np.float32).reshape(n, -1),
                   actions=np.asarray(act, np.float32).reshape(n, -1), rewards=np.asarray(rew, np.float32),
                   next_observations=np.asarray(nxt, np.float32).reshape(n, -1),
                   terminated=np.asarray(terminated, bool),
                   truncated=np.zeros(n, bool) if truncated is None else np.asarray(truncated, bool))


def constant(c):
    return lambda obs: np.full((len(obs), 1), c, np.float32)


@pytest.fixture(scope="module")
def chain():
    """Episodes of H steps, the observation the step's fraction t / H, reward 1 a step, terminal at the
    end; actions uniform in the env's [-2, 2] and irrelevant."""
    H, episodes = 10, 300
    t = np.tile(np.arange(H), episodes)
    act = np.random.default_rng(0).uniform(-2, 2, len(t))
    return H, dataset(t / H, act, np.ones(len(t)), (t + 1) / H, t == H - 1)


def test_the_initial_state_value_of_a_chain_is_its_geometric_sum(chain):
    H, ds = chain
    gamma = 0.9
    est = fqe.initial_state_value(constant(0.0), ds, steps=1_500, gamma=gamma, seed=0)
    assert est.initial_states == 300 and est.steps == 1_500
    assert est.value == pytest.approx((1 - gamma ** H) / (1 - gamma), rel=0.02)


def test_one_step_episodes_value_the_reward_at_the_policys_action():
    rng = np.random.default_rng(1)
    obs = rng.uniform(-1, 1, 3_000)
    act = rng.uniform(-2, 2, 3_000)  # env actions; the policy acts in [-1, 1]: a = act / 2
    ds = dataset(obs, act, -(act / 2 - 0.5) ** 2, obs, np.ones(3_000, bool))
    values = {c: fqe.initial_state_value(constant(c), ds, steps=1_000, seed=0).value for c in (0.5, 0.0, -0.5)}
    for c, v in values.items():
        assert v == pytest.approx(-(c - 0.5) ** 2, abs=0.03), (c, v)
    assert values[0.5] > values[0.0] > values[-0.5]


def test_a_fit_is_deterministic_per_seed_and_leaves_the_global_rngs_alone(chain):
    _, ds = chain
    np.random.seed(7)
    torch.manual_seed(7)
    before = np.random.get_state()[1].copy(), torch.get_rng_state().clone()
    a = fqe.initial_state_value(constant(0.3), ds, steps=200, seed=5)
    assert np.array_equal(np.random.get_state()[1], before[0]) and torch.equal(torch.get_rng_state(), before[1])
    assert fqe.initial_state_value(constant(0.3), ds, steps=200, seed=5).value == a.value
    assert fqe.initial_state_value(constant(0.3), ds, steps=200, seed=6).value != a.value


def test_initial_states_follow_every_terminal_and_time_out():
    obs = np.arange(7)
    ds = dataset(obs, np.zeros(7), np.zeros(7), obs + 1, [0, 1, 0, 0, 0, 0, 0], [0, 0, 0, 1, 0, 1, 0])
    assert fqe.initial_states(ds).ravel().tolist() == [0, 2, 4, 6]
