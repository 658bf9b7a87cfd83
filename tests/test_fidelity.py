"""The paper preset against the tables it cites and the DR-SAC authors' code; the diagnosis hooks."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from algorithms.common import Batch, EnsembleCritic, TanhGaussianActor, init_edac
from algorithms.dr_sac import DRSAC, DRSACConfig, kl_robust_value_exact
from algorithms.fast_sac import adam_scales, adam_update, decay_factor
from algorithms.sac import SAC, SACConfig, adam
from robustbench_rl.presets import PAPER, PRESETS

# Table 2 of the paper: (lambda_psi, lambda_eta, critics, latent dim, best delta of C.2, VAE lr)
TABLE_2 = {
    "pendulum": (5e-4, 5e-5, 2, 5, 0.5, 5e-5),
    "cartpole": (3e-4, 5e-4, 2, 5, 0.75, 5e-4),
    "lunarlander": (5e-4, 5e-4, 2, 10, 0.25, 5e-4),
    "halfcheetah": (3e-4, 5e-5, 5, 32, 0.2, 5e-4),
    "reacher": (3e-4, 5e-5, 5, 10, 0.2, 5e-4),
}
# the authors' config/env/sac/<env>.yaml: max_train_steps of a robust run and gen_steps (VAE
# pre-training), and g_lr where it differs from Table 2 (pendulum sets b_lr, so g_lr keeps its
# default 5e-4)
AUTHORS_ROBUST_STEPS = {"pendulum": (15_000, 5_000), "cartpole": (8_000, 0), "lunarlander": (50_000, 10_000),
                        "halfcheetah": (600_000, 100_000), "reacher": (50_000, 5_000)}
AUTHORS_G_LR = {"pendulum": 5e-4}
# Table 3: behavior algorithm, its online steps, epsilon
TABLE_3 = {"pendulum": ("td3", 50_000, 0.5), "cartpole": ("sac", 500_000, 0.5),
           "lunarlander": ("td3", 300_000, 0.5), "halfcheetah": ("td3", 1_000_000, 0.3),
           "reacher": ("td3", 1_000_000, 0.3)}


@pytest.mark.parametrize("env", sorted(TABLE_2))
def test_paper_preset_numbers_equal_the_tables_they_cite(env):
    p = PAPER[env]
    lr, dual_lr, critics, latent, delta, vae_lr = TABLE_2[env]
    assert (p.lr, p.n_critics, p.latent_dim, p.delta, p.vae_lr) == (lr, critics, latent, delta, vae_lr)
    # g's lr: the authors' code where it departs from Table 2, with the paper's value beside it
    assert p.dual_lr == AUTHORS_G_LR.get(env, dual_lr)
    assert p.paper_values.get("dual_lr", p.dual_lr) == dual_lr
    assert (p.behavior, p.behavior_steps, p.epsilon) == TABLE_3[env]
    assert p.samples == 1_000_000 and p.n_next_samples == 200 and p.batch_size == 256
    assert p.vae_pretrain_steps == AUTHORS_ROBUST_STEPS[env][1]
    # the authors' optimizer, initialisation, time-outs and data protocol
    assert (p.weight_decay, p.init, p.log_std_min) == (0.01, "edac", -20.0)
    assert p.timeouts_as_terminals and p.data_protocol == "authors"


@pytest.mark.parametrize("env", sorted(AUTHORS_ROBUST_STEPS))
def test_drsac_policy_steps_are_max_train_steps_minus_gen_steps(env):
    max_train_steps, gen_steps = AUTHORS_ROBUST_STEPS[env]
    assert PAPER[env].steps_for("drsac") == max_train_steps - gen_steps
    quick = PRESETS["quick"][env]
    assert quick.steps_for("drsac") == quick.robust_max_train_steps - quick.vae_pretrain_steps > 0


def test_pendulum_drsac_runs_10k_policy_steps_as_table_5():
    assert PAPER["pendulum"].steps_for("drsac") == 10_000 == PAPER["pendulum"].steps_for("sac")


def test_authors_data_protocol_keeps_the_behavior_actions_in_minus_one_one(tmp_path):
    """No action scaler: TD3's tanh actions span [-1, 1] of Pendulum's [-2, 2]; the epsilon part
    (action_space.sample) spans the whole range. The same seed gives the same arrays."""
    from robustbench_rl.datasets import generate_dataset, load_dataset

    greedy = load_dataset(generate_dataset(tmp_path / "a", "pendulum", "td3", 300, 400, 0.0, 3, False, "authors"))
    assert np.abs(greedy.actions).max() <= 1.0
    assert greedy.manifest["behavior"]["protocol"] == "authors"
    assert greedy.manifest["behavior"]["fit_online"]["update_start_step"] == 10_000
    assert greedy.path.name.endswith("_authors")
    assert greedy.truncated.sum() == 2  # 200-step episodes, the last one whole
    mixed = load_dataset(generate_dataset(tmp_path / "b", "pendulum", "td3", 300, 400, 0.5, 3, False, "authors"))
    assert np.abs(mixed.actions).max() > 1.5
    again = load_dataset(generate_dataset(tmp_path / "c", "pendulum", "td3", 300, 400, 0.5, 3, False, "authors"))
    for k in ("observations", "actions", "rewards"):
        np.testing.assert_array_equal(getattr(mixed, k), getattr(again, k))


def test_edac_init_matches_the_authors_bounds():
    torch.manual_seed(0)
    critic = EnsembleCritic(3, 1, 256, 2, n_critics=2)
    init_edac(critic.net, 3e-3, hidden_fan_out=True)
    first, hidden, out = critic.net.layers
    assert torch.all(first.bias == 0.1) and torch.all(hidden.bias == 0.1)
    # kaiming-uniform on an [in, out] tensor: bound 1/sqrt(out) = 1/16, not 1/sqrt(4) = 0.5
    assert first.weight.abs().max() <= 1 / 16 and first.weight.abs().max() > 0.9 / 16
    assert out.weight.abs().max() <= 3e-3 and out.bias.abs().max() <= 3e-3
    actor = TanhGaussianActor(3, 1, 256, 2)
    init_edac(actor.trunk, 1e-3, hidden_fan_out=False)
    assert actor.trunk.layers[0].weight.abs().max() > 0.4  # nn.Linear's 1/sqrt(3)
    assert actor.trunk.layers[-1].weight.abs().max() <= 1e-3
    sac = SAC(3, 1, SACConfig(init="edac", log_std_min=-20.0))
    assert torch.all(sac.actor.trunk.layers[1].bias == 0.1) and sac.actor.log_std_min == -20.0
    assert not torch.all(sac.value.layers[0].bias == 0.1)  # V keeps PyTorch's default, as theirs


def test_written_out_adamw_equals_torch_adamw():
    torch.manual_seed(1)
    params = [torch.randn(7, 5), torch.randn(5)]
    ours = [p.clone() for p in params]
    theirs = [p.clone().requires_grad_() for p in params]
    opt = adam(theirs, 1e-2, weight_decay=0.01)
    assert isinstance(opt, torch.optim.AdamW) and decay_factor(opt) == pytest.approx(1 - 1e-4)
    m, v, counters = [torch.zeros_like(p) for p in ours], [torch.zeros_like(p) for p in ours], [torch.zeros(())]
    for t in range(30):
        grads = [torch.randn_like(p) for p in ours]
        for p, g in zip(theirs, grads):
            p.grad = g.clone()
        opt.step()
        scales = adam_scales(counters, 1e-2, 0.9, 0.999)[0]
        adam_update(ours, grads, m, v, scales, 0.9, 0.999, 1e-8, decay=1 - 1e-2 * 0.01)
    for a, b in zip(ours, theirs):
        torch.testing.assert_close(a, b.detach(), rtol=1e-5, atol=1e-6)
    assert decay_factor(adam([torch.zeros(1, requires_grad=True)], 1e-2)) == 1.0


def _bandit(n=600, seed=0):
    g = torch.Generator().manual_seed(seed)
    s = torch.rand(n, 2, generator=g) * 2 - 1
    a = torch.rand(n, 1, generator=g) * 2 - 1
    return Batch(s, a, 1.0 - 4.0 * (a - 0.8 * s[:, :1]).pow(2), torch.rand(n, 2, generator=g) * 2 - 1,
                 torch.zeros(n, 1))


TINY_DR = dict(hidden=32, hidden_layers=2, lr=3e-3, batch_size=64, gamma=0.5, latent_dim=2, vae_hidden=32,
               n_next_samples=8, train_precision="float32", sample_precision="float32")


def _batch(data, seed, n=64):
    idx = torch.randint(data.rewards.shape[0], (n,), generator=torch.Generator().manual_seed(seed))
    return Batch(*(x[idx] for x in data))


def test_target_modes_oracle_is_sacs_target_and_nominal_is_the_sample_mean():
    data = _bandit()
    batch = DRSAC(2, 1, DRSACConfig(**TINY_DR)).seed_batch(_batch(data, 0))
    for target in ("robust", "nominal_vae", "oracle"):
        algo = DRSAC(2, 1, DRSACConfig(**TINY_DR, target=target), seed=0)
        for t in range(3):
            algo.update(_batch(data, 10 + t))
        state = algo.generators[0].get_state()
        y, _ = algo.q_target(batch)
        algo.generators[0].set_state(state)
        v_next = algo.robust_next_values(batch)
        with torch.no_grad():
            if target == "oracle":
                want = batch.rewards + 0.5 * algo.value_target(batch.next_observations)
            elif target == "nominal_vae":
                want = batch.rewards + 0.5 * v_next.mean(-1, keepdim=True)
            else:
                want = batch.rewards + 0.5 * kl_robust_value_exact(v_next[0], algo.config.delta).reshape(1, -1, 1)
        if target == "robust":  # the dual at the fitted g* lower-bounds the exact robust value
            assert torch.all(y <= want + 1e-5)
            assert torch.all(y < batch.rewards + 0.5 * v_next.mean(-1, keepdim=True))
        else:
            torch.testing.assert_close(y, want, rtol=1e-6, atol=1e-6)


def test_diagnostics_leave_training_unchanged_and_report_what_they_say():
    data = _bandit()
    plain = DRSAC(2, 1, DRSACConfig(**TINY_DR), seed=(0, 1))
    diag = DRSAC(2, 1, DRSACConfig(**TINY_DR, diagnose_every=2), seed=(0, 1))
    diag.support = lambda x: x[..., 0] > 0.5  # a stand-in support: a fraction of the samples
    batches = [Batch(*(torch.stack([x, x]) for x in _batch(data, t))) for t in range(6)]
    m_plain = [plain.update(b) for b in batches]
    m_diag = [diag.update(b) for b in batches]
    for a, b in zip(m_plain, m_diag):
        for sa, sb in zip(a, b):
            assert {k: v for k, v in sb.items() if not k.startswith("diag/")} == sa
    reported = [m for m in m_diag if "diag/dual_gap" in m[0]]
    assert len(reported) == 3  # steps 2, 4, 6
    for seed_metrics in reported[-1]:
        assert 0.0 <= seed_metrics["diag/off_support"] <= 1.0
        assert seed_metrics["diag/dual_gap"] <= 1e-4  # f(g*) is a lower bound of the exact dual
        assert seed_metrics["diag/beta_q10"] <= seed_metrics["diag/beta_q50"] <= seed_metrics["diag/beta_q90"]
        assert seed_metrics["diag/sample_abs_bias"] >= abs(seed_metrics["diag/sample_bias"])


def test_support_check_flags_states_off_the_data_range_and_off_the_unit_circle():
    from robustbench_rl.training import support_check

    theta = torch.linspace(-math.pi, math.pi, 51)
    obs = torch.stack([theta.cos(), theta.sin(), torch.linspace(-8, 8, 51)], -1)
    data = Batch(obs, torch.zeros(51, 1), torch.zeros(51, 1), obs.roll(1, 0), torch.zeros(51, 1))
    outside = support_check("pendulum", data)
    states = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 9.0], [0.9, 0.0, 0.0], [0.6, 0.8, -8.0]])
    assert outside(states).tolist() == [False, True, True, False]
    assert outside(states.reshape(2, 2, 3)).shape == (2, 2)


def test_timeouts_as_terminals_marks_time_outs_done():
    from robustbench_rl.training import tensors_from_dataset
    from robustbench_rl.datasets import Dataset

    n = 6
    ds = Dataset(path=None, manifest={"action_low": [-2.0], "action_high": [2.0]},
                 observations=np.zeros((n, 3), np.float32), actions=np.zeros((n, 1), np.float32),
                 rewards=np.zeros(n, np.float32), next_observations=np.zeros((n, 3), np.float32),
                 terminated=np.array([0, 0, 1, 0, 0, 0], bool), truncated=np.array([0, 0, 0, 0, 0, 1], bool))
    assert tensors_from_dataset(ds, None).terminals[:, 0].tolist() == [0, 0, 1, 0, 0, 0]
    assert tensors_from_dataset(ds, None, True).terminals[:, 0].tolist() == [0, 0, 1, 0, 0, 1]


def test_preset_configs_reach_the_algorithm():
    from algorithms import ALGORITHMS
    from robustbench_rl.training import build_config

    config = build_config(ALGORITHMS["drsac"], PAPER["pendulum"], 0.5)
    assert (config.weight_decay, config.init, config.log_std_min, config.dual_lr) == (0.01, "edac", -20.0, 5e-4)
    assert config.backend == "fast-compiled"
    for backend in ("reference", "fast"):
        algo = DRSAC(3, 1, dataclasses.replace(config, backend=backend, n_next_samples=4), seed=0)
        assert len(algo.optimizers) == (6 if backend == "reference" else 3)  # one per network, or one fused
        assert all(isinstance(o, torch.optim.AdamW) for o in algo.optimizers.values())


def test_d3rlpy_dataset_takes_time_outs_as_terminals_too():
    from robustbench_rl.datasets import Dataset, to_mdp_dataset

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
