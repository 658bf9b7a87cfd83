"""FQI, and RFQI as the FQI it extends: learning on tiny problems, the nominal and robust values of a chain,
PQL-BCQ's backup and state filter against direct computations, determinism, save/load, config validation."""

from __future__ import annotations

import copy
import io
import math

import numpy as np
import pytest
import torch

from robustbench_rl.algorithms.common import Batch
from robustbench_rl.algorithms.fqi import FQI, LATENT_CLIP, FQIConfig, StateVAE, soft_clipped_q
from robustbench_rl.algorithms.rfqi import RFQI, RFQIConfig

PQL = {"backup": "ql", "ql_noise": 0.15, "state_filter": True, "state_vae_steps": 2}  # the authors' FQI, tiny


# -- learning ----------------------------------------------------------------------------------------


def bandit_batch(gen: torch.Generator, b: int) -> Batch:
    """One-step problem: s ~ U[-1, 1]^2, a ~ U[-1, 1], r = 1 - (a - s_0 / 2)^2, every episode terminates."""
    s = torch.rand(b, 2, generator=gen) * 2 - 1
    a = torch.rand(b, 1, generator=gen) * 2 - 1
    r = 1.0 - (a - 0.5 * s[:, :1]).pow(2)
    return Batch(s, a, r, torch.rand(b, 2, generator=gen) * 2 - 1, torch.ones(b, 1))


@pytest.mark.slow
@pytest.mark.parametrize("cls, overrides", [(FQI, {}), (RFQI, {}), (FQI, {**PQL, "state_vae_steps": 0}),
                                            (FQI, {**PQL, "state_vae_steps": 0, "max_action": 2.0})],
                         ids=["fqi", "rfqi", "pql-bcq", "pql-bcq-in-units-of-2"])
def test_learns_a_one_step_problem(cls, overrides, fqi_config) -> None:
    cfg = fqi_config(cls, critic_lr=3e-3, **overrides)
    torch.manual_seed(123)  # the algorithm must not depend on it
    algo = cls(2, 1, cfg, seed=0)
    gen = torch.Generator().manual_seed(6)
    test = bandit_batch(torch.Generator().manual_seed(7), 512)

    def critic_error() -> float:
        with torch.no_grad():
            # the critic takes actions in its units (max_action M): M a
            return (algo.critic(test.observations, cfg.max_action * test.actions) - test.rewards).pow(2).mean().item()

    before = critic_error()
    for _ in range(300):
        metrics = algo.update(bandit_batch(gen, cfg.batch_size))
    assert all(math.isfinite(x) for x in metrics.values())
    assert algo.step == 300
    assert critic_error() < 0.01 < before
    # acting: the argmax of Q_1 over VAE candidates beats the behavior policy's mean reward (2/3 here)
    s = test.observations.numpy()
    a = algo.act(s)
    assert a.shape == (512, 1) and np.all(np.abs(a) <= 1.0)
    reward = 1.0 - (a - 0.5 * s[:, :1]) ** 2
    assert reward.mean() > 0.9


def chain_batch(gen: torch.Generator, b: int) -> Batch:
    """Two steps: from s_0 = (1, 0) reward 0 to s_1 = (0, 1); from s_1 reward 1, terminal. One next state per (s, a)."""
    first = (torch.rand(b, 1, generator=gen) < 0.5).float()
    s = torch.cat([first, 1 - first], -1)
    a = torch.rand(b, 1, generator=gen) * 2 - 1
    s_next = torch.cat([torch.zeros(b, 1), torch.ones(b, 1)], -1)
    return Batch(s, a, 1.0 - first, s_next, 1.0 - first)


@pytest.mark.slow
def test_robust_and_nominal_values_of_a_two_step_chain(fqi_config) -> None:
    """Q(s_0) -> gamma V(s_1) = gamma for FQI; RFQI's per-(s, a) dual optimum eta = V(s_1) gives
    gamma (1 - rho) V(s_1) (a TV ball lets the adversary move mass rho to a state of value 0)."""
    gamma, rho = 0.9, 0.5
    common = dict(gamma=gamma, tau=0.05, critic_lr=3e-3)
    s0 = torch.tensor([[1.0, 0.0]]).repeat(64, 1)
    acts = torch.linspace(-1, 1, 64)[:, None]
    for cls, cfg, expected in (
        (FQI, fqi_config(FQI, **common), gamma),
        (RFQI, fqi_config(RFQI, **common, rho=rho, dual_lr=1e-2, reset_dual=False), gamma * (1 - rho)),
    ):
        algo = cls(2, 1, cfg, seed=1)
        gen = torch.Generator().manual_seed(8)
        for _ in range(400):
            algo.update(chain_batch(gen, cfg.batch_size))
        with torch.no_grad():
            q0 = algo.critic(s0, acts).mean().item()
        assert q0 == pytest.approx(expected, abs=0.08), cls.name


# -- determinism, save/load, config ------------------------------------------------------------------


@pytest.mark.parametrize("cls, overrides", [(FQI, {}), (RFQI, {}), (FQI, PQL)], ids=["fqi", "rfqi", "pql-bcq"])
def test_same_seed_same_metrics(cls, overrides, fqi_config, random_batch) -> None:
    cfg = fqi_config(cls, **overrides)
    runs = []
    for global_seed in (0, 1):
        torch.manual_seed(global_seed)  # the global RNG plays no part
        algo = cls(3, 1, cfg, seed=11)
        gen = torch.Generator().manual_seed(9)
        runs.append([algo.update(random_batch(gen)) for _ in range(3)])
    assert runs[0] == runs[1]
    other = cls(3, 1, cfg, seed=12).update(random_batch(torch.Generator().manual_seed(9)))
    assert other != runs[0][0]


@pytest.mark.parametrize("cls, overrides", [(FQI, {}), (RFQI, {"reset_dual": False}), (FQI, PQL)],
                         ids=["fqi", "rfqi", "pql-bcq"])
def test_save_load_gives_the_same_actions(cls, overrides, fqi_config, random_batch) -> None:
    cfg = fqi_config(cls, **overrides)
    gen = torch.Generator().manual_seed(10)
    algo = cls(3, 1, cfg, seed=0)
    for _ in range(3):
        algo.update(random_batch(gen))
    buf = io.BytesIO()
    torch.save(algo.state_dict(), buf)
    buf.seek(0)
    clone = cls(3, 1, cfg, seed=99)
    clone.load_state_dict(torch.load(buf))
    obs = np.random.default_rng(0).normal(size=(8, 3)).astype(np.float32)
    np.testing.assert_array_equal(algo.act(obs), clone.act(obs))
    np.testing.assert_array_equal(algo.act(obs), algo.act(obs))  # deterministic: a function of the state
    np.testing.assert_array_equal(algo.act(obs, deterministic=False), clone.act(obs, deterministic=False))
    batch = random_batch(gen)
    assert algo.update(batch) == clone.update(batch)  # optimizers, generator and eta state restored
    assert clone.step == 4


def test_config_validation() -> None:
    with pytest.raises(ValueError):
        RFQIConfig(rho=0.0)
    with pytest.raises(ValueError):
        RFQIConfig(dual_steps=-1)
    with pytest.raises(ValueError):
        FQIConfig(critic_hidden=())
    with pytest.raises(ValueError):
        FQIConfig(lmbda=1.5)
    assert FQIConfig(actor_hidden=[8, 8]).actor_hidden == (8, 8)  # JSON lists become tuples
    for bad in (0.0, -1.0, math.inf):
        with pytest.raises(ValueError, match="max_action must be a finite number > 0"):
            FQIConfig(max_action=bad)
    with pytest.raises(ValueError, match="backup must be one of bcq, ql"):
        FQIConfig(backup="sarsa")
    with pytest.raises(ValueError, match="needs state_filter"):
        FQIConfig(state_vae_steps=10)
    with pytest.raises(ValueError, match="RFQI's target has none"):
        RFQIConfig(state_filter=True)
    assert RFQIConfig(rho=0.5, gamma=0.99).eta_max == pytest.approx(200.0)


# -- PQL-BCQ: the "ql" backup and the state filter ---------------------------------------------------


def test_state_score_is_the_public_codes_mean_over_copies_of_each_row() -> None:
    """score(s) = mean over n copies of s of -(mean_d (s_d - decoder(mu + std eps_j)_d)^2) - 0.5 KL, with
    KL = -0.5 mean_l (1 + log std_l^2 - mu_l^2 - std_l^2), computed on the n copies as the public code does."""
    torch.manual_seed(0)
    vae = StateVAE(3, 6, (16, 16))
    obs = torch.randn(5, 3)
    n = 7
    got = vae.score(obs, n, torch.Generator().manual_seed(4))
    eps = torch.randn((5, n, 6), generator=torch.Generator().manual_seed(4)).reshape(-1, 6)
    with torch.no_grad():
        copies = torch.repeat_interleave(obs, n, 0)
        h = vae.encoder(copies)
        mu, log_std = h[:, :6], h[:, 6:].clamp(-4, 15)
        std = torch.exp(log_std)
        recon = vae.decoder(mu + std * eps)
        recon_loss = ((recon - copies) ** 2).mean(dim=1)
        kl = -0.5 * (1 + torch.log(std.pow(2)) - mu.pow(2) - std.pow(2)).mean(dim=1)
        expected = (-recon_loss - 0.5 * kl).reshape(5, n).mean(1, keepdim=True)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)


def test_filter_weight_one_keeps_the_target_and_zero_gives_vmin(fqi_config, random_batch) -> None:
    batch = random_batch(torch.Generator().manual_seed(3))
    plain = FQI(3, 1, fqi_config(FQI, backup="ql", ql_noise=0.15), seed=5)
    target, _ = plain.q_target(batch)
    for beta, expected in ((-1e9, target), (1e9, batch.rewards + 0.99 * (1 - batch.terminals) * -3.0)):
        algo = FQI(3, 1, fqi_config(FQI, backup="ql", ql_noise=0.15, state_filter=True, filter_beta=beta, vmin=-3.0), seed=5)
        got, metrics = algo.q_target(batch)
        torch.testing.assert_close(got, expected, rtol=0, atol=0)
        assert metrics["train/filter_weight"] == (1.0 if beta < 0 else 0.0)
    # in between, the weight is the sigmoid of the score against beta, row by row
    algo = FQI(3, 1, fqi_config(FQI, state_filter=True, filter_beta=0.0, vmin=-3.0), seed=5)
    score = algo.state_vae.score(batch.next_observations, 10, torch.Generator().manual_seed(0))
    algo.config = fqi_config(FQI, state_filter=True, filter_beta=float(score.median()), vmin=-3.0)
    _, metrics = algo.q_target(batch)
    assert 0.05 < metrics["train/filter_weight"] < 0.95


def test_ql_backup_takes_the_vaes_actions_unperturbed_by_the_actor(fqi_config, random_batch) -> None:
    """With noise 0, V(s') = max_j soft-clipped Qbar(s', G(s', z_j)) on the same latents, the actor not involved."""
    cfg = fqi_config(FQI, backup="ql", ql_noise=0.0, n_target_actions=6)
    algo = FQI(3, 1, cfg, seed=2)
    next_obs = random_batch(torch.Generator().manual_seed(1), b=8).next_observations
    state = algo.generator.get_state()
    got = algo.next_state_value(next_obs)
    z = torch.randn((48, algo.vae.latent_dim), generator=torch.Generator().set_state(state)).clamp(-LATENT_CLIP, LATENT_CLIP)
    with torch.no_grad():
        rows = torch.repeat_interleave(next_obs, 6, 0)
        q = soft_clipped_q(algo.critic_target(rows, algo.vae.decode(rows, z)), cfg.lmbda)
    torch.testing.assert_close(got, q.reshape(8, 6).max(1, keepdim=True).values)
    with torch.no_grad():
        for p in algo.actor_target.parameters():
            p.add_(1.0)
    algo.generator.set_state(state)
    torch.testing.assert_close(algo.next_state_value(next_obs), got)  # the target actor plays no part
    noisy = FQI(3, 1, fqi_config(FQI, backup="ql", ql_noise=0.5, n_target_actions=6), seed=2)
    assert not torch.equal(noisy.next_state_value(next_obs), got)


@pytest.mark.parametrize("cls", [FQI, RFQI])
def test_max_action_runs_the_networks_in_its_units_and_acts_in_normalized_ones(cls, fqi_config, random_batch) -> None:
    """With M = 2 (Pendulum's torque bound, as the public code runs it): the VAE decodes M tanh, the actor
    perturbs by phi M and clips at M, the ql noise is ql_noise M, the losses see M a, and act returns a / M."""
    m, phi, sigma, n = 2.0, 0.1, 0.15, 6
    cfg = fqi_config(cls, max_action=m, phi=phi, n_target_actions=n,
                     **({} if cls is RFQI else {"backup": "ql", "ql_noise": sigma}))
    algo = cls(3, 1, cfg, seed=4)
    batch = random_batch(torch.Generator().manual_seed(2), b=8)
    obs, act = batch.observations, batch.actions
    with torch.no_grad():
        z = torch.randn(8, algo.vae.latent_dim, generator=torch.Generator().manual_seed(0))
        unit = torch.tanh(algo.vae.decoder(torch.cat([obs, z], -1)))
        torch.testing.assert_close(algo.vae.decode(obs, z), m * unit)
        raw = algo.actor.net(torch.cat([obs, m * act], -1))
        torch.testing.assert_close(algo.actor(obs, m * act), (m * act + phi * m * torch.tanh(raw)).clamp(-m, m))
        assert algo.actor(obs, torch.full_like(act, m)).max().item() <= m  # clipped at M, not 1
    if cls is FQI:  # the ql candidates: latents first, then the noise, one pass of 8 * 6 rows
        state = algo.generator.get_state()
        got = algo.next_state_value(batch.next_observations)
        gen = torch.Generator().set_state(state)
        zs = torch.randn((8 * n, algo.vae.latent_dim), generator=gen).clamp(-LATENT_CLIP, LATENT_CLIP)
        rows = torch.repeat_interleave(batch.next_observations, n, 0)
        with torch.no_grad():
            a = algo.vae.decode(rows, zs)
            a = (a + sigma * m * torch.randn(a.shape, generator=gen)).clamp(-m, m)
            q = soft_clipped_q(algo.critic_target(rows, a), cfg.lmbda).reshape(8, n).max(1, keepdim=True).values
        torch.testing.assert_close(got, q)
    before = copy.deepcopy(algo)
    metrics = algo.update(batch)
    with torch.no_grad():  # the VAE's loss is the first draw of an update; the critic's Q before its step
        vae_loss = before.vae.loss(obs, m * act, before.generator).item()
        q_mean = before.critic(obs, m * act).mean().item()
    assert metrics["train/vae_loss"] == pytest.approx(vae_loss, rel=1e-6)
    assert metrics["train/q_mean"] == pytest.approx(q_mean, rel=1e-5, abs=1e-7)
    s = random_batch(torch.Generator().manual_seed(3), b=16).observations
    with torch.no_grad():  # the deterministic act's candidates, from the latents its seed fixes
        k = cfg.n_act_samples
        zs = torch.randn((1, k, algo.vae.latent_dim), generator=torch.Generator().manual_seed(4))
        zs = zs.expand(16, -1, -1).reshape(16 * k, -1).clamp(-LATENT_CLIP, LATENT_CLIP)
        rows = s.repeat_interleave(k, 0)
        cand = algo.actor(rows, algo.vae.decode(rows, zs))
        best = algo.critic.q1(rows, cand).reshape(16, k).argmax(-1)
        expected = cand.reshape(16, k, 1)[torch.arange(16), best] / m
    got = algo.act(s.numpy())
    np.testing.assert_allclose(got, expected.numpy(), rtol=1e-6)
    assert np.abs(got).max() <= 1.0


def test_state_vae_trains_alone_first_then_stays_fixed(fqi_config, random_batch) -> None:
    cfg = fqi_config(FQI, **PQL)
    assert FQI.pretrain_steps(cfg) == 2
    algo = FQI(3, 1, cfg, seed=0)
    gen = torch.Generator().manual_seed(2)

    def snapshot(module):
        return [p.detach().clone() for p in module.parameters()]

    others = snapshot(algo.critic) + snapshot(algo.actor) + snapshot(algo.vae)
    vae0 = snapshot(algo.state_vae)
    for _ in range(2):
        metrics = algo.update(random_batch(gen))
        assert set(metrics) == {"train/state_vae_loss"}
    assert all(torch.equal(a, b) for a, b in zip(others, snapshot(algo.critic) + snapshot(algo.actor) + snapshot(algo.vae)))
    vae1 = snapshot(algo.state_vae)
    assert not all(torch.equal(a, b) for a, b in zip(vae0, vae1))
    metrics = algo.update(random_batch(gen))
    assert "train/critic_loss" in metrics and 0.0 <= metrics["train/filter_weight"] <= 1.0 and algo.step == 3
    assert all(torch.equal(a, b) for a, b in zip(vae1, snapshot(algo.state_vae)))
    assert not all(torch.equal(a, b) for a, b in zip(others[:2], snapshot(algo.critic)[:2]))


def test_state_vae_learns_the_states_it_is_trained_on(fqi_config) -> None:
    """After its steps on states of a circle, the score of those states is above that of states far off it."""
    cfg = fqi_config(FQI, state_filter=True, state_vae_steps=300, vae_lr=3e-3)
    algo = FQI(3, 1, cfg, seed=0)
    gen = torch.Generator().manual_seed(0)

    def circle(b):
        theta = torch.rand(b, 1, generator=gen) * 6.2832
        return torch.cat([theta.cos(), theta.sin(), torch.zeros(b, 1)], -1)

    for _ in range(300):
        s = circle(cfg.batch_size)
        algo.update(Batch(s, torch.zeros(cfg.batch_size, 1), torch.zeros(cfg.batch_size, 1), circle(cfg.batch_size),
                          torch.zeros(cfg.batch_size, 1)))
    on = algo.state_vae.score(circle(256), 10, gen).mean()
    off = algo.state_vae.score(3.0 * torch.randn(256, 3, generator=gen), 10, gen).mean()
    assert on > off + 0.5


# -- the device ----------------------------------------------------------------------------------------
CASES = [(FQI, {}), (RFQI, {}), (FQI, PQL)]
IDS = ["fqi", "rfqi", "pql-bcq"]


@pytest.mark.parametrize("cls, overrides", CASES, ids=IDS)
def test_no_tensor_is_made_on_an_implicit_device(cls, overrides, fqi_config, random_batch) -> None:
    """With the default device set to "meta", a tensor made without naming its device would be a meta
    tensor, and the first op mixing it with the model's raises: on a GPU it would be a CPU tensor
    among CUDA ones. Updating, acting and saving name every device (the optimizers' own lazily made
    state comes first, outside)."""
    algo = cls(3, 1, fqi_config(cls, **overrides), seed=0)
    gen = torch.Generator().manual_seed(0)
    for _ in range(4):  # the state-VAE phase, then the optimizers' states made
        algo.update(random_batch(gen))
    batch = random_batch(gen)
    obs = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    with torch.device("meta"):
        metrics = algo.update(batch)
        actions = [algo.act(obs), algo.act(obs, deterministic=False), algo.act(obs[0])]
        state = algo.state_dict()
    assert all(math.isfinite(v) for v in metrics.values())
    assert [a.shape for a in actions] == [(5, 1), (5, 1), (1,)]
    clone = cls(3, 1, fqi_config(cls, **overrides), seed=1)
    clone.load_state_dict(state)
    np.testing.assert_array_equal(clone.act(obs), actions[0])


def test_device_validation() -> None:
    with pytest.raises(ValueError, match="device must be one of cpu"):
        FQIConfig(device="gpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match=r"no CUDA device here\), got 'cuda'"):
            RFQIConfig(device="cuda")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("cls, overrides", CASES, ids=IDS)
def test_a_model_trained_on_the_gpu_saves_cpu_tensors_and_acts_alike_on_the_cpu(cls, overrides, fqi_config,
                                                                                 random_batch) -> None:
    """Same seed, same initial weights on both devices; after GPU steps the state holds CPU tensors only,
    and loaded into a CPU model it acts as the GPU model does (up to float rounding of the argmax's Q)."""
    cpu = cls(3, 1, fqi_config(cls, **overrides), seed=0)
    gpu = cls(3, 1, fqi_config(cls, **overrides, device="cuda"), seed=0)
    for a, b in zip(cpu.critic.parameters(), gpu.critic.parameters()):
        assert torch.equal(a, b.cpu())
    gen = torch.Generator().manual_seed(0)
    for _ in range(6):
        metrics = gpu.update(Batch(*(x.cuda() for x in random_batch(gen))))
    assert all(math.isfinite(v) for v in metrics.values())
    state = gpu.state_dict()

    def tensors(x):
        if isinstance(x, torch.Tensor):
            yield x
        elif isinstance(x, dict):
            for v in x.values():
                yield from tensors(v)
        elif isinstance(x, (list, tuple)):
            for v in x:
                yield from tensors(v)

    assert all(t.device.type == "cpu" for t in tensors(state))
    cpu.load_state_dict(state)
    obs = np.random.default_rng(0).normal(size=(64, 3)).astype(np.float32)
    act = torch.rand(64, 1, generator=gen) * 2 - 1
    with torch.no_grad():
        q_cpu = cpu.critic(torch.from_numpy(obs), act)
        q_gpu = gpu.critic(torch.from_numpy(obs).cuda(), act.cuda()).cpu()
    torch.testing.assert_close(q_cpu, q_gpu, rtol=1e-4, atol=1e-5)
    # the argmax over candidates may flip where two Q values tie to float rounding: most rows agree
    assert np.mean(np.abs(cpu.act(obs) - gpu.act(obs)) < 1e-4) >= 0.9
    resumed = cls(3, 1, fqi_config(cls, **overrides, device="cuda"), seed=5)
    resumed.load_state_dict(state)  # the GPU generator's state too: a resumed run continues the same draws
    batch = Batch(*(x.cuda() for x in random_batch(gen)))
    assert resumed.update(batch) == pytest.approx(gpu.update(batch), rel=1e-5)
