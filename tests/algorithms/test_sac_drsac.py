"""SAC and DR-SAC: learning on a tiny problem, the robust target, determinism, save/load."""

import dataclasses

import numpy as np
import pytest
import torch

from robustbench_rl.algorithms import ALGORITHMS
from robustbench_rl.algorithms.common import Batch
from robustbench_rl.algorithms.d3rlpy_algos import CQL, DDPG, CQLConfig, DDPGConfig
from robustbench_rl.algorithms.dr_sac import DRSAC, DRSACConfig, dual_objective, fit_dual, kl_robust_value_exact
from robustbench_rl.algorithms.fast_dr_sac import fit_dual_by_hand
from robustbench_rl.algorithms.sac import SAC, SACConfig

TINY = dict(hidden=64, hidden_layers=2, lr=3e-3, batch_size=128, gamma=0.5)
TINY_DR = dict(TINY, latent_dim=2, vae_hidden=64, vae_lr=3e-3, n_next_samples=16, dual_lr=1e-2)
AUTHORS = dict(weight_decay=0.01, init="edac", log_std_min=-20.0)  # the paper preset's optimizer and init
# a leading seed axis gives each seed its numbers alone to the bit on avx512 CPUs; on an avx2-only one
# oneDNN's kernels for E seeds and for one may round differently in the last bits
BIT_EXACT_SEED_AXIS = bool(getattr(getattr(torch, "cpu", None), "_is_avx512_supported", lambda: False)())


def same_numbers(a, b) -> bool:
    """Metrics (dicts or lists of dicts) or arrays equal: to the bit where the seed axis is, else to float rounding."""
    if BIT_EXACT_SEED_AXIS:
        return a == b if not isinstance(a, np.ndarray) else np.array_equal(a, b)
    return a == pytest.approx(b, rel=1e-5, abs=1e-6) if not isinstance(a, np.ndarray) else np.allclose(a, b, 1e-5, 1e-6)
TINY_BCQ = dict(actor_hidden=(32, 32), critic_hidden=(32, 32), vae_hidden=(32, 32), batch_size=64, gamma=0.5)
TINY_BY_ALGO = {"fqi": TINY_BCQ, "rfqi": dict(TINY_BCQ, dual_steps=10), "cql": dict(hidden=32, batch_size=64),
                "ddpg": dict(hidden=32, batch_size=64)}


def contextual_bandit(n=4000, seed=0):
    """r = 1 - 4 (a - 0.8 s_0)^2, next state independent of (s, a): the best action is a = 0.8 s_0."""
    g = torch.Generator().manual_seed(seed)
    s = torch.rand(n, 2, generator=g) * 2 - 1
    a = torch.rand(n, 1, generator=g) * 2 - 1
    r = 1.0 - 4.0 * (a - 0.8 * s[:, :1]).pow(2)
    s_next = torch.rand(n, 2, generator=g) * 2 - 1
    return Batch(s, a, r, s_next, torch.zeros(n, 1))


def action_error(algo, seed=1):
    s = torch.rand(500, 2, generator=torch.Generator().manual_seed(seed)) * 2 - 1
    a = algo.act(s.numpy())
    return float(np.abs(a[:, 0] - 0.8 * s[:, 0].numpy()).mean())


def train(algo, data, steps, seed=0):
    g = torch.Generator().manual_seed(seed)
    metrics = []
    for _ in range(steps):
        idx = torch.randint(data.rewards.shape[0], (algo.config.batch_size,), generator=g)
        metrics.append(algo.update(Batch(*(x[idx] for x in data))))
    return metrics


@pytest.mark.parametrize(
    "make",
    [
        lambda: SAC(2, 1, SACConfig(**TINY, train_precision="float32")),
        lambda: SAC(2, 1, SACConfig(**TINY, train_precision="bfloat16")),
        lambda: SAC(2, 1, SACConfig(**TINY, use_v_network=False)),
        lambda: SAC(2, 1, SACConfig(**TINY, train_precision="bfloat16", backend="fast-compiled")),
        lambda: SAC(2, 1, SACConfig(**TINY, backend="reference")),
        lambda: DRSAC(2, 1, DRSACConfig(**TINY_DR, delta=0.1)),
        lambda: DRSAC(2, 1, DRSACConfig(**TINY_DR, delta=0.1, accurate=True)),
        lambda: DRSAC(2, 1, DRSACConfig(**TINY_DR, delta=0.1, backend="reference")),
        lambda: CQL(2, 1, CQLConfig(hidden=64, actor_lr=3e-3, critic_lr=3e-3, temp_lr=3e-3, batch_size=128,
                                    gamma=0.5, conservative_weight=1.0)),
        lambda: DDPG(2, 1, DDPGConfig(hidden=64, actor_lr=3e-3, critic_lr=3e-3, batch_size=128, gamma=0.5)),
    ],
    ids=["sac-fp32", "sac-bf16", "sac-no-v", "sac-bf16-compiled", "sac-reference", "drsac", "drsac-accurate",
         "drsac-reference", "cql", "ddpg"],
)
def test_learns_the_best_action_of_a_contextual_bandit(make):
    algo = make()
    before = action_error(algo)
    metrics = train(algo, contextual_bandit(), 700)
    after = action_error(algo)
    assert before > 0.3
    assert after < 0.12, (before, after)
    assert all(np.isfinite(v) for m in metrics for v in m.values())


def layer(algo):
    """The implementation ``algo.config.backend`` picks: the fast layer, or the reference itself."""
    return algo.fast or algo


@pytest.mark.parametrize("backend", ["reference", "fast"])
def test_drsac_robust_target_is_the_dual_at_the_fitted_g_and_masks_terminals(backend):
    torch.manual_seed(0)
    config = DRSACConfig(**TINY_DR, delta=0.5, backend=backend)
    algo = DRSAC(2, 1, config)
    data = contextual_bandit(256)
    terminals = (torch.arange(256) % 3 == 0).float().unsqueeze(-1)
    batch = data._replace(terminals=terminals)
    state = algo.generators[0].get_state()
    target, info = layer(algo).q_target(algo.seed_batch(batch))
    # recompute by hand from the same samples: r + gamma (1 - d) f~((s,a), g*(s,a))
    algo2 = DRSAC(2, 1, config)
    algo2.generators[0].set_state(state)
    v_next = layer(algo2).robust_next_values(batch)  # [1, B, m]: one seed
    sa = torch.cat([batch.observations, batch.actions], -1).unsqueeze(0)
    fit = fit_dual if backend == "reference" else fit_dual_by_hand
    beta = fit(algo2.dual_net, algo2.optimizers["dual_opt"], sa, v_next, 0.5, algo2.config.dual_steps)
    v_next, beta, target = v_next[0], beta[0], target[0]
    want = batch.rewards + 0.5 * (1 - terminals) * dual_objective(v_next, beta, 0.5).unsqueeze(-1)
    assert torch.allclose(target, want, atol=1e-6)
    assert torch.equal(target[terminals.bool().squeeze()], batch.rewards[terminals.bool().squeeze()])
    # robust <= exact robust <= nominal mean
    robust = dual_objective(v_next, beta, 0.5)
    assert torch.all(robust <= kl_robust_value_exact(v_next, 0.5) + 1e-5)
    assert torch.all(kl_robust_value_exact(v_next, 0.5) <= v_next.mean(-1) + 1e-6)
    assert info["train/dual_value"].item() <= info["train/nominal_value"].item()


@pytest.mark.parametrize("backend", ["reference", "fast"])
def test_accurate_target_uses_the_exact_dual(backend):
    algo = DRSAC(2, 1, DRSACConfig(**TINY_DR, delta=0.5, accurate=True, backend=backend))
    batch = contextual_bandit(64)
    state = algo.generators[0].get_state()
    target, _ = layer(algo).q_target(algo.seed_batch(batch))
    algo.generators[0].set_state(state)
    v_next = layer(algo).robust_next_values(batch)[0]
    want = batch.rewards + 0.5 * kl_robust_value_exact(v_next, 0.5).unsqueeze(-1)
    assert torch.allclose(target[0], want, atol=1e-6)


# the d3rlpy baselines train from d3rlpy's transition picker: tests/algorithms/test_d3rlpy_algos.py
@pytest.mark.parametrize(
    "name, backend",
    [(n, None) for n in sorted(ALGORITHMS) if not n.startswith("d3rlpy-")]
    + [(n, "reference") for n in ("sac", "drsac", "drsac-accurate")],
)
def test_contract_determinism_and_save_load(name, backend, tmp_path):
    spec = ALGORITHMS[name]
    fields = {f.name for f in dataclasses.fields(spec.config_cls)}
    kw = TINY_BY_ALGO.get(name) or {k: v for k, v in TINY_DR.items() if k in fields}
    if "vae_pretrain_steps" in fields:
        kw["vae_pretrain_steps"] = 3
    if backend is not None:
        kw["backend"] = backend
    config = spec.config_cls(**kw, **dict(spec.fixed))
    data = contextual_bandit(512)
    runs = []
    for _ in range(2):
        algo = spec.cls(2, 1, config, seed=3)
        runs.append((algo, train(algo, data, 12, seed=5)))
    (a1, m1), (a2, m2) = runs
    assert m1 == m2  # identical metrics for the same seed
    assert a1.step == 12
    for m in m1[4:]:
        assert all(isinstance(v, float) for v in m.values())
        assert all(np.isfinite(v) for v in m.values())
    obs = np.random.default_rng(0).uniform(-1, 1, (16, 2)).astype(np.float32)
    torch.save(a1.state_dict(), tmp_path / "ckpt.pt")
    fresh = spec.cls(2, 1, config, seed=99)
    fresh.load_state_dict(torch.load(tmp_path / "ckpt.pt", weights_only=False))
    np.testing.assert_array_equal(fresh.act(obs), a1.act(obs))
    assert fresh.step == a1.step
    # and training continues identically after the load (d3rlpy's global RNG state travels in the state)
    state = torch.load(tmp_path / "ckpt.pt", weights_only=False)
    fresh.load_state_dict(state)
    continued = train(fresh, data, 3, seed=8)
    a1.load_state_dict(state)
    assert continued == train(a1, data, 3, seed=8)
    other = spec.cls(2, 1, config, seed=4)
    assert train(other, data, 12, seed=5) != m1  # the seed matters


@pytest.mark.parametrize(
    "cls, config",
    [
        (SAC, SACConfig(**TINY, train_precision="float32")),
        (SAC, SACConfig(**dict(TINY, n_critics=3), use_v_network=False, train_precision="float32")),
        (DRSAC, DRSACConfig(**TINY_DR, train_precision="float32")),
        (SAC, SACConfig(**TINY, **AUTHORS, train_precision="float32")),
        (DRSAC, DRSACConfig(**TINY_DR, **AUTHORS, train_precision="float32")),
    ],
    ids=["sac", "sac-no-v-3-critics", "drsac", "sac-adamw-edac", "drsac-adamw-edac"],
)
def test_compiled_step_follows_the_eager_step(cls, config, tmp_path):
    """Backend fast-compiled (gradients, Adam written out, Polyak in one torch.compile graph) against
    the eager fast step (fused torch Adam): parameters after one step within float rounding, 20 steps later the
    same metrics to 1% (Adam's rounding differs: at lr 3e-3 it grows over the steps); then a
    checkpoint resumes the compiled run exactly."""
    data = contextual_bandit(1000)
    eager, compiled = cls(2, 1, config, seed=1), cls(2, 1, dataclasses.replace(config, backend="fast-compiled"), seed=1)
    steps = [data_batch(data, config.batch_size, seed=t) for t in range(21)]
    eager.update(steps[0]), compiled.update(steps[0])
    for net in ("actor", "critic", "critic_target"):
        for p, q in zip(getattr(eager, net).parameters(), getattr(compiled, net).parameters()):
            torch.testing.assert_close(q, p, rtol=1e-5, atol=1e-6)
    for p, q in zip(eager.optimizers["optimizer"].state.values(), compiled.optimizers["optimizer"].state.values()):
        torch.testing.assert_close(q["exp_avg_sq"], p["exp_avg_sq"], rtol=1e-4, atol=1e-12)
        assert float(q["step"]) == float(p["step"]) == 1.0
    m_eager, m_compiled = [eager.update(b) for b in steps[1:]], [compiled.update(b) for b in steps[1:]]
    assert m_compiled[-1] == pytest.approx(m_eager[-1], rel=1e-2, abs=1e-4)
    torch.save(compiled.state_dict(), tmp_path / "ckpt.pt")
    resumed = cls(2, 1, compiled.config, seed=1)
    resumed.load_state_dict(torch.load(tmp_path / "ckpt.pt", weights_only=False))
    more = [data_batch(data, config.batch_size, seed=100 + t) for t in range(3)]
    assert [resumed.update(b) for b in more] == [compiled.update(b) for b in more]


@pytest.mark.parametrize("cls", [SACConfig, DRSACConfig], ids=["sac", "drsac"])
def test_compiled_step_falls_back_to_the_eager_step_where_it_cannot_compile(cls, monkeypatch):
    """Without a working torch.compile (e.g. no C++ compiler) a fast-compiled run warns once and goes on
    eagerly, with exactly the eager run's numbers (Adam's step count not advanced twice)."""
    import robustbench_rl.algorithms.fast_dr_sac as dr_sac_module
    import robustbench_rl.algorithms.fast_sac as sac_module

    def broken_compile(fn):
        def run(*args, **kwargs):
            raise torch._inductor.exc.InductorError(RuntimeError("no C++ compiler"), None)
        return run

    monkeypatch.setattr(sac_module, "compile_step", broken_compile)
    monkeypatch.setattr(dr_sac_module, "_compiled_dual_fit", lambda: broken_compile(None))
    monkeypatch.setattr(dr_sac_module, "_dual_fit_compiles", True)
    data = contextual_bandit(500)
    config = cls(**(TINY if cls is SACConfig else TINY_DR), train_precision="float32")
    make = SAC if cls is SACConfig else DRSAC
    eager, fallback = make(2, 1, config, seed=2), make(2, 1, dataclasses.replace(config, backend="fast-compiled"), seed=2)
    batches = [data_batch(data, config.batch_size, seed=t) for t in range(3)]
    with pytest.warns(RuntimeWarning, match="no C\\+\\+ compiler"):
        first = fallback.update(batches[0])
    assert first == eager.update(batches[0])
    assert [fallback.update(b) for b in batches[1:]] == [eager.update(b) for b in batches[1:]]
    assert all(float(st["step"]) == 3.0 for st in fallback.optimizers["optimizer"].state.values())
    if make is DRSAC:  # g's 5 dual steps per update, counted once
        assert all(float(st["step"]) == 15.0 for st in fallback.optimizers["dual_opt"].state.values())


def data_batch(data, batch_size, seed):
    idx = torch.randint(data.rewards.shape[0], (batch_size,), generator=torch.Generator().manual_seed(seed))
    return Batch(*(x[idx] for x in data))


def test_bf16_sample_path_keeps_the_robust_target_within_tolerance():
    """Stated tolerance: the bf16 sample path moves the robust value by under 1% of the mean |V|."""
    batch = contextual_bandit(256)
    values = {}
    for precision in ("float32", "bfloat16"):
        algo = DRSAC(2, 1, DRSACConfig(hidden=256, latent_dim=5, n_next_samples=200, delta=0.5,
                                       sample_precision=precision, sample_chunk=4096), seed=0)
        with torch.no_grad():  # V of the size of Pendulum's returns (up to ~100)
            algo.value_target.layers[-1].weight.mul_(300.0)
            algo.value_target.layers[-1].bias.fill_(-40.0)
        v_next = algo.fast.robust_next_values(batch)[0]
        values[precision] = (v_next, kl_robust_value_exact(v_next, 0.5))
    (v32, r32), (v16, r16) = values["float32"], values["bfloat16"]
    scale = v32.abs().mean()
    assert scale > 10
    assert (r16 - r32).abs().max() < 0.01 * scale
    assert (v16 - v32).abs().mean() < 0.01 * scale


def test_auto_precision_resolves_to_a_concrete_one():
    from robustbench_rl.algorithms.common import bf16_is_fast

    native = "bfloat16" if bf16_is_fast() else "float32"
    assert DRSACConfig().sample_precision == native
    assert DRSACConfig().train_precision == SACConfig().train_precision == native
    assert DRSACConfig(sample_precision="float32").sample_precision == "float32"
    assert SACConfig(train_precision="float32").train_precision == "float32"
    with pytest.raises(ValueError, match="valid: auto, float32, bfloat16"):
        DRSACConfig(sample_precision="fp8")
    with pytest.raises(ValueError, match="unknown train_precision 'half'; valid: auto, float32, bfloat16"):
        SACConfig(train_precision="half")


def test_bf16_gradient_step_stays_within_tolerance_of_fp32():
    """Stated tolerance: one step's gradients in bf16 within 10% (relative norm) of fp32 for every
    parameter, 2% for the median one; the losses within 0.1%. At the paper's sizes on a Pendulum-like batch."""
    g = torch.Generator().manual_seed(3)
    obs = torch.randn(256, 3, generator=g)
    batch = Batch(obs, torch.rand(256, 1, generator=g) * 2 - 1, -(obs.pow(2).sum(-1, keepdim=True)),
                  obs + 0.05 * torch.randn(256, 3, generator=g), torch.zeros(256, 1))
    grads, metrics = {}, {}
    for precision in ("float32", "bfloat16"):
        algo = SAC(3, 1, SACConfig(train_precision=precision), seed=0)
        b = algo.seed_batch(batch)
        target, _ = algo.q_target(b)
        step_metrics, grads[precision] = algo.fast.gradients_by_hand(b, target, algo.noise((256, 1)))
        metrics[precision] = {k: v.item() for k, v in step_metrics.items()}
    rel = torch.stack([(lo - hi).norm() / hi.norm() for lo, hi in zip(grads["bfloat16"], grads["float32"])])
    assert rel.max() < 0.10, rel
    assert rel.median() < 0.02, rel
    assert rel.max() > 0  # bf16 did run
    assert metrics["bfloat16"] == pytest.approx(metrics["float32"], rel=1e-3, abs=1e-4)


@pytest.mark.parametrize("backend", ["reference", "fast"])
def test_chunking_does_not_change_the_sample_path_statistics(backend):
    batch = contextual_bandit(64)
    outs = []
    for chunk in (64 * 16, 16 * 3):
        algo = DRSAC(2, 1, DRSACConfig(**TINY_DR, sample_chunk=chunk, backend=backend), seed=0)
        outs.append(layer(algo).robust_next_values(batch))
    assert outs[0].shape == outs[1].shape == (1, 64, 16)
    # the same networks; only the order of the random draws differs
    assert torch.allclose(outs[0].mean(), outs[1].mean(), atol=0.02)


@pytest.mark.parametrize(
    "cls, config",
    [
        (SAC, SACConfig(**TINY, train_precision="float32")),
        (SAC, SACConfig(**TINY, train_precision="bfloat16")),
        (SAC, SACConfig(**dict(TINY, n_critics=5), use_v_network=False)),
        (DRSAC, DRSACConfig(**TINY_DR, vae_pretrain_steps=2)),
        (DRSAC, DRSACConfig(**TINY_DR, accurate=True, sample_precision="bfloat16", sample_chunk=100)),
        (DRSAC, DRSACConfig(**TINY_DR, generative_model="flow")),
        (SAC, SACConfig(**TINY, train_precision="bfloat16", backend="fast-compiled")),
        (DRSAC, DRSACConfig(**TINY_DR, train_precision="float32", backend="fast-compiled")),
        (DRSAC, DRSACConfig(**TINY_DR, **AUTHORS, train_precision="float32", backend="fast-compiled")),
        (SAC, SACConfig(**dict(TINY, n_critics=3), use_v_network=False, backend="reference")),
        (DRSAC, DRSACConfig(**TINY_DR, **AUTHORS, vae_pretrain_steps=2, backend="reference")),
    ],
    ids=["sac-fp32", "sac-bf16", "sac-no-v-5-critics", "drsac", "drsac-accurate-bf16", "drsac-flow",
         "sac-bf16-compiled", "drsac-fp32-compiled", "drsac-adamw-edac-compiled", "sac-no-v-reference",
         "drsac-adamw-edac-reference"],
)
def test_several_seeds_in_one_model_equal_each_seed_trained_alone(cls, config):
    """Seeds 0, 3, 7 as one vectorized model: per seed, the metrics, actions and continuation of each seed alone."""
    data = contextual_bandit(1000)
    seeds, steps = (0, 3, 7), 8
    order = {s: [torch.randint(1000, (config.batch_size,), generator=torch.Generator().manual_seed(50 + s))
                 for _ in range(steps)] for s in seeds}
    together = cls(2, 1, config, seed=seeds)
    metrics = [together.update(Batch(*(torch.stack([x[order[s][t]] for s in seeds]) for x in data)))
               for t in range(steps)]
    assert len(metrics[0]) == 3
    obs = np.random.default_rng(0).uniform(-1, 1, (16, 2)).astype(np.float32)
    assert together.act(obs).shape == (3, 16, 1)
    for k, s in enumerate(seeds):
        alone = cls(2, 1, config, seed=s)
        alone_metrics = [alone.update(Batch(*(x[order[s][t]] for x in data))) for t in range(steps)]
        assert all(same_numbers(a, m[k]) for a, m in zip(alone_metrics, metrics))
        taken = together.member(k)
        assert same_numbers(taken.act(obs), alone.act(obs))
        assert same_numbers(together.act(obs)[k], alone.act(obs))
        batch = Batch(*(x[order[s][0]] for x in data))
        assert same_numbers(taken.update(batch), alone.update(batch))  # optimizer state and RNG came along
    with pytest.raises(ValueError, match="distinct"):
        cls(2, 1, config, seed=(1, 1))


def test_fused_sample_path_equals_decoder_samples_then_v_target():
    """The fast layer's direct VAE -> Vbar path computes what the reference's vae.sample_next followed
    by value_target computes, from the same random numbers."""
    batch = contextual_bandit(100)
    algo = DRSAC(2, 1, DRSACConfig(**TINY_DR, sample_chunk=16 * 7, sample_precision="float32"), seed=0)
    state = algo.generators[0].get_state()
    fast = algo.fast.robust_next_values(batch)[0]
    algo.generators[0].set_state(state)
    reference = algo.robust_next_values(batch)[0]
    assert fast.shape == reference.shape == (100, 16)
    assert not torch.equal(fast, algo.robust_next_values(batch)[0])  # other draws give other samples
    torch.testing.assert_close(fast, reference, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("seeds", [0, (0, 3, 7)], ids=["one-seed", "three-seeds"])
@pytest.mark.parametrize(
    "cls, config",
    [
        (SAC, SACConfig(**TINY, train_precision="float32")),
        (SAC, SACConfig(**dict(TINY, n_critics=3), use_v_network=False, train_precision="float32")),
        (DRSAC, DRSACConfig(**TINY_DR, train_precision="float32", sample_precision="float32")),
        (SAC, SACConfig(**dict(TINY, hidden_layers=4, n_critics=5), train_precision="float32")),
        (SAC, SACConfig(**TINY, **AUTHORS, train_precision="float32")),
    ],
    ids=["sac", "sac-no-v-3-critics", "drsac", "sac-4-layers-5-critics", "sac-adamw-edac"],
)
def test_gradients_by_hand_equal_autograd(cls, config, seeds):
    """The fast layer's chain rule against the gradients the reference's steps 6-9 leave in ``.grad``."""
    data = contextual_bandit(1000)
    n = 1 if seeds == 0 else len(seeds)
    idx = torch.randint(1000, (n, config.batch_size), generator=torch.Generator().manual_seed(5))
    batch = Batch(*(x[idx] for x in data))
    fast = cls(2, 1, config, seed=seeds)
    reference = cls(2, 1, dataclasses.replace(config, backend="reference"), seed=seeds)
    target, _ = reference.q_target(batch)  # the same in both: the same networks and generators
    assert torch.equal(fast.q_target(batch)[0], target)
    _, got = fast.fast.gradients_by_hand(batch, target, fast.noise((config.batch_size, 1)))
    reference.policy_steps(batch, target)  # the same noise: the generators are in the same state
    want = [p.grad for net in fast.fast.trained for p in getattr(reference, _name(fast, net)).parameters()]
    want.append(reference.log_alpha.grad)
    assert len(got) == len(want)
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-7)
    assert all(g.abs().max() > 0 for g in got)


def _name(algo, net):
    return next(name for name in ("actor", "critic", "value") if getattr(algo, name) is net)


@pytest.mark.parametrize("ensemble, out_dim, hidden_layers, shared_input",
                         [(1, 1, 2, False), (3, 1, 1, True), (5, 4, 4, False), (2, 3, 3, True)])
def test_ensemble_mlp_backward_by_hand_equals_autograd(ensemble, out_dim, hidden_layers, shared_input):
    """forward_saved gives forward's numbers; backward_saved gives autograd's gradients (weights and
    input) in fp32, and in bf16 stays near them."""
    from robustbench_rl.algorithms.common import EnsembleMLP

    torch.manual_seed(0)
    net = EnsembleMLP(6, out_dim, 64, hidden_layers, ensemble)
    x = torch.randn(32, 6) if shared_input else torch.randn(ensemble, 32, 6)
    upstream = torch.randn(ensemble, 32, out_dim)
    xg = x.clone().requires_grad_(True)
    (net(xg) * upstream).sum().backward()
    want = [p.grad for p in net.parameters()]
    with torch.no_grad():
        out, saved = net.forward_saved(x)
        assert torch.equal(out, net(x))
        grads, g_in = net.backward_saved(saved, upstream, input_grad=True)
        no_weights, _ = net.backward_saved(saved, upstream, weight_grads=False)
        low, low_saved = net.forward_saved(x, low_precision=True)
        assert torch.equal(low, net(x, low_precision=True))  # one bf16 rule for both passes
        low_grads, _ = net.backward_saved(low_saved, upstream)
    assert no_weights == []
    assert len(grads) == len(want) == len(low_grads)
    for got, ref, lo in zip(grads, want, low_grads):
        assert got.shape == ref.shape and got.dtype == lo.dtype == torch.float32
        torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-6)
        # bf16 moves a few near-zero pre-activations across the ReLU's kink, and at batch 32 one
        # sample carries a few % of a gradient: a loose bound here (measured up to 14%), a tight one
        # at the paper's sizes in test_bf16_gradient_step_stays_within_tolerance_of_fp32
        assert (lo - ref).norm() <= 0.25 * ref.norm() + 1e-6
    input_grad = g_in.sum(0) if shared_input else g_in  # a shared input gets every member's gradient
    torch.testing.assert_close(input_grad, xg.grad, rtol=1e-5, atol=1e-6)
    assert (low - out).abs().max() < 0.05 * out.abs().max()
