"""The fast layer of DR-SAC: the reference step of :mod:`algorithms.dr_sac`, computed faster.

On top of SAC's fast step (:mod:`algorithms.fast_sac`): g's fit (eq. 20) with its gradients by hand
(:func:`dual_gradients`), as one torch.compile graph under ``fast-compiled``; the B x m sample path
with ``sample_precision`` (bf16 hidden layers), and for the VAE with a V network one fused pass per
chunk, decoder then V, through oneDNN's fused linear + ReLU where oneDNN has bf16 primitives.
Chosen by ``DRSACConfig.backend``; tests hold it equal to the reference.
"""

from __future__ import annotations

import functools
import math

import torch

from robustbench_rl.algorithms.common import FAST_LAYERS, Batch, EnsembleMLP, TransitionVAE
from robustbench_rl.algorithms.dr_sac import DRSAC, LOG_BETA_MAX, dual_value
from robustbench_rl.algorithms.fast_sac import FastSAC, adam_update, compile_step, init_adam_state, run_compiled_adam
from robustbench_rl.algorithms.sac import adam


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, relu: bool) -> torch.Tensor:
    """``x @ weight.T + bias``, then ReLU; in bf16 through oneDNN's fused linear + ReLU (bias and
    activation applied in the matmul's epilogue, no extra pass over the output)."""
    if x.dtype == torch.bfloat16 and _MKLDNN_LINEAR:
        return torch.ops.mkldnn._linear_pointwise(x, weight, bias, "relu" if relu else "none", [], "")
    y = torch.addmm(bias, x, weight.T)
    return y.relu_() if relu else y


def _onednn_runs_bf16() -> bool:
    """Whether oneDNN has bf16 primitives on this CPU (avx512, native bf16 or not); on others, such as an
    avx2-only CPU, it has none, and bf16 goes through torch's own matmul."""
    check = getattr(getattr(torch, "cpu", None), "_is_avx512_supported", None)
    return check is not None and check()


_MKLDNN_LINEAR = (torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")
                  and _onednn_runs_bf16())


def fp32_linear(x: torch.Tensor, bias: torch.Tensor, weight: torch.Tensor, block: int = 512) -> torch.Tensor:
    """``bias + x @ weight`` in fp32 (weight ``[in, out]``) for x in any precision.

    A bf16 x is converted ``block`` rows at a time into one reused buffer that stays in cache: converting
    a whole 8000-row chunk at once writes 8 MB that the matmul then reads back from memory (measured:
    0.57 ms instead of 0.90 ms per chunk, 1 thread).
    """
    if x.dtype == torch.float32:
        return torch.addmm(bias, x, weight)
    out = torch.empty((x.shape[0], weight.shape[1]))
    buf = torch.empty((min(block, x.shape[0]), x.shape[1]))
    for start in range(0, x.shape[0], block):
        part = x[start : start + block]
        torch.addmm(bias, buf[: part.shape[0]].copy_(part), weight, out=out[start : start + part.shape[0]])
    return out


def fit_dual_by_hand(
    dual_net: EnsembleMLP, optimizer: torch.optim.Optimizer, sa: torch.Tensor, v_next: torch.Tensor,
    delta: float, steps: int, compiled: bool = False, log_bound: float | None = LOG_BETA_MAX,
) -> torch.Tensor:
    """The reference's :func:`~algorithms.dr_sac.fit_dual` with the gradients from :func:`dual_gradients`;
    ``compiled`` (the optimizer's state created, :func:`init_adam_state`) runs the steps, Adam written
    out, as one torch.compile graph. Returns g*(s, a) ``[S, B, 1]``."""
    v_next = v_next.detach()
    global _dual_fit_compiles
    if compiled and steps > 0 and _dual_fit_compiles:
        beta = run_compiled_adam(_compiled_dual_fit(), optimizer, steps, dual_net, sa, v_next, delta, log_bound)
        if beta is not None:
            return beta
        _dual_fit_compiles = False
    with torch.no_grad():
        for _ in range(steps):
            for p, grad in zip(dual_net.parameters(), dual_gradients(dual_net, sa, v_next, delta, log_bound)):
                # torch's fused CPU Adam reads a gradient as flat memory, ignoring its strides: a sliced
                # view would feed it another element's gradient (a test catches it)
                p.grad = grad.contiguous()
            optimizer.step()
        return dual_value(dual_net, sa, log_bound)


@torch.no_grad()
def _dual_fit_steps(
    net: EnsembleMLP, sa: torch.Tensor, v_next: torch.Tensor, delta: float, log_bound: float | None,
    exp_avgs: list[torch.Tensor], exp_avg_sqs: list[torch.Tensor], scales: torch.Tensor,
    hyper: tuple[float, float, float, float],
) -> torch.Tensor:
    """fit_dual_by_hand's steps (one per row of ``scales``, :func:`run_compiled_adam`) and g*(s, a), for torch.compile."""
    params = list(net.parameters())
    for k in range(scales.shape[0]):
        adam_update(params, dual_gradients(net, sa, v_next, delta, log_bound), exp_avgs, exp_avg_sqs, scales[k],
                    *hyper)
    return dual_value(net, sa, log_bound)


_dual_fit_compiles = True  # False once torch.compile has failed in this process


@functools.cache
def _compiled_dual_fit():
    return compile_step(_dual_fit_steps)


@torch.no_grad()
def dual_gradients(
    net: EnsembleMLP, sa: torch.Tensor, v_next: torch.Tensor, delta: float, log_bound: float | None = LOG_BETA_MAX
) -> list[torch.Tensor]:
    r"""Gradients of :math:`-\sum_{seeds} \mathrm{mean}_b \tilde f(v_b, g(s_b, a_b))` for every parameter of g.

    The loss of the reference's :func:`~algorithms.dr_sac.fit_dual`, by hand (a 256-row MLP is bound by
    per-op overhead: no graph, no temporaries of the loss's own backward). With
    :math:`z_j = -v_j/\beta` and :math:`p = \mathrm{softmax}(z)`,

    .. math::
        \partial \tilde f / \partial \beta = -(\mathrm{logsumexp}(z) - \log m + \delta) - E_p[v] / \beta,

    then :math:`\beta = \exp(u)`, u the clamped output (no gradient outside the clamp's range), and
    the ReLU layers. sa ``[S, B, in]``, v_next ``[S, B, m]``; the list follows ``net.parameters()``.
    """
    u, inputs = net.forward_saved(sa)  # [S, B, 1]
    bounded = log_bound is not None
    beta = (u.clamp(-log_bound, log_bound) if bounded else u).exp()
    z = v_next / beta.neg()
    lse = torch.logsumexp(z, -1, keepdim=True)
    expected_v = (torch.exp(z - lse) * v_next).sum(-1, keepdim=True)
    df_dbeta = -(lse - math.log(v_next.shape[-1]) + delta) - expected_v / beta
    g = df_dbeta * beta
    if bounded:
        g = torch.where((u >= -log_bound) & (u <= log_bound), g, 0.0)
    g = g / -v_next.shape[1]  # d loss / d u, [S, B, 1]
    return net.backward_saved(inputs, g)[0]


class FastDRSAC(FastSAC):
    """DR-SAC's step for the backends ``fast`` and ``fast-compiled``, on the networks of ``algo``."""

    algo: DRSAC

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        c = self.algo.config
        dual_opt = adam(self.algo.dual_net.parameters(), c.dual_lr, c.weight_decay)
        init_adam_state(dual_opt)
        return {**super().optimizers(), "vae_opt": adam(self.algo.vae.parameters(), c.vae_lr, c.weight_decay),
                "dual_opt": dual_opt}

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        algo = self.algo
        vae_loss = algo.vae_update(batch)
        if algo.vae_steps <= algo.config.vae_pretrain_steps:  # VAE pre-training phase
            return {"train/vae_loss": vae_loss}
        metrics = super().update(batch)
        metrics["train/vae_loss"] = vae_loss
        return metrics

    def q_target(self, batch: Batch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        algo, c = self.algo, self.algo.config
        v_next = self.robust_next_values(batch)  # [S, B, m]
        beta = None
        if not c.accurate:
            sa = torch.cat([batch.observations, batch.actions], -1)
            beta = fit_dual_by_hand(algo.dual_net, algo.optimizers["dual_opt"], sa, v_next, c.delta, c.dual_steps,
                                    self.compiled, c.dual_log_bound)
        return algo.robust_target(batch, v_next, beta)

    def robust_next_values(self, batch: Batch) -> torch.Tensor:
        """The reference's :meth:`DRSAC.robust_next_values` (the same random numbers), ``[S, B, m]``.

        With ``sample_precision="bfloat16"`` the hidden layers run in bf16 (AMX on these CPUs) and
        V's output layer in fp32; a test bounds the effect on the robust target. The paper's
        configuration (VAE and V network) takes a direct path: weights cast once per step, bias and
        ReLU applied in place on each chunk.
        """
        algo = self.algo
        batch = algo.seed_batch(batch)
        c = algo.config
        m = c.n_next_samples
        rows = max(1, c.sample_chunk // m)
        bf16 = c.sample_precision == "bfloat16"
        per_seed = []
        with torch.no_grad():
            for i, (vae, g) in enumerate(zip(algo.vae, algo.generators)):
                obs, act = batch.observations[i], batch.actions[i]
                if isinstance(vae, TransitionVAE) and algo.value_target is not None:
                    per_seed.append(self._vae_value_path(i, obs, act, m, rows, torch.bfloat16 if bf16 else torch.float32))
                    continue
                out = []
                for s, a in zip(obs.split(rows), act.split(rows)):
                    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                        samples = vae.sample_next(s, a, m, g)  # [r, m, D]
                    flat = samples.float().reshape(1, -1, samples.shape[-1])
                    out.append(algo.next_state_value(flat, seed=i, low_precision=bf16).reshape(-1, m))
                per_seed.append(torch.cat(out))
        return torch.stack(per_seed)

    def _vae_value_path(
        self, i: int, obs: torch.Tensor, act: torch.Tensor, m: int, rows: int, dtype: torch.dtype
    ) -> torch.Tensor:
        """Seed i's decoder then Vbar on its m samples per row, chunk by chunk: ``[B, m]``.

        The same math as ``vae.sample_next`` followed by ``value_target`` (a test checks it), every
        layer one fused linear (+ ReLU) over the chunk's rows [s, a, z]. Hidden layers and the
        decoder output run in ``dtype``; V's output layer in fp32.
        """
        algo = self.algo
        vae = algo.vae[i]
        dec = [layer for layer in vae.decoder if isinstance(layer, torch.nn.Linear)]
        sa = torch.cat([obs, act], -1)
        # (weight [out, in], bias, relu after) of every layer, decoder then V's hidden layers
        layers = [(layer.weight.to(dtype).contiguous(), layer.bias.to(dtype), k < len(dec) - 1)
                  for k, layer in enumerate(dec)]
        v_layers = algo.value_target.layers
        layers += [(layer.weight[i].T.to(dtype).contiguous(), layer.bias[i, 0].to(dtype), True)
                   for layer in v_layers[:-1]]
        v_out = (v_layers[-1].bias[i, 0], v_layers[-1].weight[i])  # fp32
        out = []
        for start in range(0, obs.shape[0], rows):
            r = min(rows, obs.shape[0] - start)
            z = torch.randn((r, m, vae.latent_dim), generator=algo.generators[i])
            x = torch.cat([sa[start : start + r].unsqueeze(1).expand(-1, m, -1), z], -1)
            h = x.reshape(r * m, -1).to(dtype)
            for w, b, relu in layers:
                h = linear(h, w, b, relu)
            out.append(fp32_linear(h, *v_out).reshape(r, m))
        return torch.cat(out)


FAST_LAYERS[DRSAC] = FastDRSAC
