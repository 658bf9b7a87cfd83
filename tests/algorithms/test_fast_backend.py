"""The fast backends against the reference (the oracle): SAC, SAC without V, DR-SAC, DR-SAC-Accurate."""

import dataclasses

import pytest
import torch

from robustbench_rl.algorithms.common import Batch
from robustbench_rl.algorithms.dr_sac import DRSAC, DRSACConfig
from robustbench_rl.algorithms.sac import SAC, SACConfig

TINY = dict(hidden=64, hidden_layers=2, lr=3e-3, batch_size=128, gamma=0.5, train_precision="float32")
TINY_DR = dict(TINY, latent_dim=2, vae_hidden=64, vae_lr=3e-3, n_next_samples=16, dual_lr=1e-2,
               sample_precision="float32")
ALGORITHMS = {
    "sac": (SAC, SACConfig(**TINY)),
    "sac-no-v": (SAC, SACConfig(**TINY, use_v_network=False)),
    "drsac": (DRSAC, DRSACConfig(**TINY_DR)),
    "drsac-accurate": (DRSAC, DRSACConfig(**TINY_DR, accurate=True)),
    # the authors' units and losses (the paper preset): critics on actions in [-2, 2], mean squared errors
    "sac-env-units": (SAC, SACConfig(**TINY, max_action=2.0, critic_loss_scale=1.0)),
    "drsac-env-units": (DRSAC, DRSACConfig(**TINY_DR, max_action=2.0, critic_loss_scale=1.0,
                                           generative_model="vae_means")),
}


def batches(n_seeds, batch_size, steps, seed=0):
    """``steps`` minibatches of a contextual bandit, ``[B, .]`` for one seed, ``[S, B, .]`` for several."""
    g = torch.Generator().manual_seed(seed)
    shape = (batch_size,) if n_seeds == 1 else (n_seeds, batch_size)
    out = []
    for _ in range(steps):
        s = torch.rand(*shape, 2, generator=g) * 2 - 1
        a = torch.rand(*shape, 1, generator=g) * 2 - 1
        out.append(Batch(s, a, 1.0 - 4.0 * (a - 0.8 * s[..., :1]).pow(2), torch.rand(*shape, 2, generator=g) * 2 - 1,
                         torch.zeros(*shape, 1)))
    return out


def assert_near(got, want, rel, name):
    """``got`` within ``rel`` of ``want``'s norm. Not elementwise: where a gradient is near 0, float
    rounding can flip its sign, and Adam then moves that one element by about lr either way."""
    assert got.shape == want.shape, name
    assert (got - want).norm() <= rel * want.norm() + 1e-12, (name, float((got - want).norm() / want.norm()))


def trained_tensors(algo):
    """Every trained tensor by name, and its Adam state (from whichever optimizer holds it)."""
    state = {id(p): st for opt in algo.optimizers.values() for p, st in opt.state.items()}
    named = {"log_alpha": algo.log_alpha}
    for module in ("actor", "critic", "value", "critic_target", "value_target", "dual_net", "vae"):
        if getattr(algo, module, None) is not None:
            named.update({f"{module}.{k}": p for k, p in getattr(algo, module).named_parameters()})
    return {k: (p, state.get(id(p))) for k, p in named.items()}


@pytest.mark.parametrize("n_seeds", [1, 3], ids=["one-seed", "three-seeds"])
@pytest.mark.parametrize("algo", list(ALGORITHMS))
@pytest.mark.parametrize("backend", ["fast", "fast-compiled"])
def test_fast_backend_equals_the_reference(backend, algo, n_seeds):
    """Parameters and Adam state after 2 steps within float rounding (relative norm 1e-5, moments 1e-4);
    the losses after 20 steps within 1%."""
    cls, config = ALGORITHMS[algo]
    seeds = 0 if n_seeds == 1 else (0, 3, 7)
    reference = cls(2, 1, dataclasses.replace(config, backend="reference"), seed=seeds)
    fast = cls(2, 1, dataclasses.replace(config, backend=backend), seed=seeds)
    assert reference.fast is None and fast.fast is not None
    data = batches(n_seeds, config.batch_size, 20)
    for b in data[:2]:
        fast.update(b), reference.update(b)
    ref_tensors, fast_tensors = trained_tensors(reference), trained_tensors(fast)
    assert ref_tensors.keys() == fast_tensors.keys()
    moved = 0
    for name, (p, st) in ref_tensors.items():
        q, fast_st = fast_tensors[name]
        assert_near(q, p, 1e-5, name)
        if st is None:  # a target network or the VAE's buffers: no optimizer
            continue
        moved += 1
        assert float(fast_st["step"]) == float(st["step"]) > 0, name
        assert_near(fast_st["exp_avg"], st["exp_avg"], 1e-4, name)
        assert_near(fast_st["exp_avg_sq"], st["exp_avg_sq"], 1e-4, name)
    assert moved >= 7
    for b in data[2:]:
        m_ref, m_fast = reference.update(b), fast.update(b)
    for got, want in zip([m_fast] if n_seeds == 1 else m_fast, [m_ref] if n_seeds == 1 else m_ref):
        assert got.keys() == want.keys()
        assert got == pytest.approx(want, rel=1e-2, abs=1e-4)


@pytest.mark.parametrize("module", ["sac", "dr_sac", "seeds"])
def test_the_reference_never_imports_the_fast_layer(module):
    import ast
    import pathlib

    from robustbench_rl import algorithms

    tree = ast.parse((pathlib.Path(algorithms.__file__).parent / f"{module}.py").read_text())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert "robustbench_rl.algorithms.sac" in imported or module != "dr_sac"  # the walk sees the imports
    assert not {m for m in imported if m and m.startswith("robustbench_rl.algorithms.fast")}, imported


def test_the_backend_field_is_checked_and_the_reference_runs_in_fp32():
    assert SACConfig(backend="reference", train_precision="auto").train_precision == "float32"
    assert DRSACConfig(backend="reference").sample_precision == "float32"
    with pytest.raises(ValueError, match="unknown backend 'eager'; valid: reference, fast, fast-compiled"):
        SACConfig(backend="eager")
    with pytest.raises(ValueError, match="runs on the fast backends only"):
        DRSACConfig(backend="reference", sample_precision="bfloat16")
    assert SAC(2, 1, SACConfig(**TINY, backend="reference")).fast is None
    assert type(SAC(2, 1, SACConfig(**TINY, backend="fast")).fast).__name__ == "FastSAC"
    assert type(DRSAC(2, 1, DRSACConfig(**TINY_DR, backend="fast-compiled")).fast).__name__ == "FastDRSAC"


def test_the_command_line_takes_backend_and_says_what_replaced_compile_step():
    from robustbench_rl.options import OptionError, parse_options

    assert parse_options(["backend=reference"], SACConfig, "sac") == {"backend": "reference"}
    with pytest.raises(OptionError, match="backend takes one of reference, fast, fast-compiled"):
        parse_options(["backend=eager"], SACConfig, "sac")
    with pytest.raises(OptionError, match=r"'compile_step' for drsac \(replaced by backend=fast-compiled"):
        parse_options(["compile_step=true"], DRSACConfig, "drsac")
