r"""DR-SAC: Distributionally Robust Soft Actor-Critic (Algorithm 1) with a KL uncertainty set.

The robust soft Bellman target replaces :math:`\bar V(s')` by the worst case over next-state
distributions within KL radius :math:`\delta` of the nominal one, through its dual (Prop. 3.3, eq. 18):

.. math::
    \tilde f((s,a), \beta) = -\beta \log \tfrac1m \sum_{j=1}^m \exp(-\bar V(\tilde s'_j)/\beta) - \beta\delta,
    \qquad \inf_{KL(p\|p^0)\le\delta} E_p[V] = \sup_{\beta \ge 0} \tilde f((s,a), \beta).

The nominal distribution is the empirical measure of m next states drawn from a transition VAE
(eq. 28). DR-SAC-Functional (Algorithm 1) fits one function :math:`g_\eta(s,a) > 0` (an MLP with an
exp output) by a few gradient steps on the batch mean of :math:`\tilde f` (eq. 20); the Q target is
:math:`r + \gamma (1-d) \tilde f((s,a), g^*(s,a))`. DR-SAC-Accurate (section C.3.1) instead solves the
scalar problem over :math:`\beta` for every (s, a): :func:`kl_robust_value_exact`.

This file is the reference (autograd, the authors' AdamW per network, fp32 samples);
:mod:`algorithms.fast_dr_sac` computes the same step faster (``backend``), held equal by a test.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from robustbench_rl.algorithms.common import Batch, EnsembleMLP, resolve_backend_precision
from robustbench_rl.algorithms.generative import GENERATIVE_MODELS, make_generative_model
from robustbench_rl.algorithms.sac import SAC, SACConfig, adam, gradient_step
from robustbench_rl.algorithms.seeds import seed_mean

LOG_BETA_MIN, LOG_BETA_MAX = -12.0, 12.0
TARGETS = ("robust", "nominal_vae", "oracle")


def dual_objective(v_next: torch.Tensor, beta: torch.Tensor, delta: float) -> torch.Tensor:
    """Eq. 18: ``-beta (logsumexp_j(-v_j / beta) - log m) - beta delta``.

    v_next ``[..., m]`` (values of m equally likely next states), beta ``[..., 1]`` > 0 -> ``[...]``.
    For every beta > 0 this lower-bounds the KL-robust value inf_{KL(p||p0)<=delta} E_p[V].
    """
    m = v_next.shape[-1]
    beta = beta.reshape(*v_next.shape[:-1], 1)
    lse = torch.logsumexp(-v_next / beta, dim=-1) - math.log(m)
    return -beta.squeeze(-1) * (lse + delta)


def _dual_weighted(v: torch.Tensor, log_w: torch.Tensor, beta: torch.Tensor, delta: float) -> torch.Tensor:
    """Eq. 18 for a discrete distribution with log-probabilities log_w ``[B, m]``; beta ``[B, K]`` -> ``[B, K]``."""
    z = -v.unsqueeze(1) / beta.unsqueeze(-1) + log_w.unsqueeze(1)  # [B, K, m]
    return -beta * (torch.logsumexp(z, dim=-1) + delta)


@torch.no_grad()
def kl_robust_value_exact(
    v_next: torch.Tensor, delta: float, weights: torch.Tensor | None = None, iterations: int = 80
) -> torch.Tensor:
    """sup over beta >= 0 of the dual objective (eq. 18), solved per row: ``[B, m]`` -> ``[B]``.

    This is DR-SAC-Accurate's operator and the reference solution for tests. The objective is
    concave in beta, equals min_j v_j in the limit beta -> 0 (the value when the KL ball already
    contains the point mass on the minimum, delta >= -log p0(argmin)), and its maximizer lies in
    [0, (max v - min v) / delta]. Every row is solved at once by a golden-section search over
    log(beta) (the objective is unimodal there too), in float64, then compared with the beta -> 0
    limit. ``weights`` (rows summing to 1) gives a non-uniform nominal distribution.
    """
    if delta <= 0:
        raise ValueError(f"delta must be > 0, got {delta}")
    v = v_next.to(torch.float64)
    if weights is None:
        log_w = torch.full_like(v, -math.log(v.shape[-1]))
    else:
        w = weights.to(torch.float64)
        log_w = torch.where(w > 0, w.clamp_min(1e-300).log(), torch.full_like(w, -math.inf))
        v = torch.where(w > 0, v, torch.full_like(v, math.inf))  # atoms of zero mass play no part
    v_min = v.min(-1).values  # [B]
    v_max = torch.where(torch.isfinite(v), v, torch.full_like(v, -math.inf)).max(-1).values
    spread = (v_max - v_min).clamp_min(1e-12)
    # bracket log(beta) between a tiny fraction of the spread and spread / delta
    hi = (spread / delta).log() + 1.0
    lo = hi - 60.0
    ratio = (math.sqrt(5.0) - 1.0) / 2.0

    def f(log_beta: torch.Tensor) -> torch.Tensor:
        return _dual_weighted(v - v_min.unsqueeze(-1), log_w, log_beta.exp().unsqueeze(-1), delta).squeeze(-1)

    x1, x2 = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
    f1, f2 = f(x1), f(x2)
    for _ in range(iterations):
        left = f1 >= f2  # the maximum lies in [lo, x2]
        hi = torch.where(left, x2, hi)
        lo = torch.where(left, lo, x1)
        x2_new = torch.where(left, x1, lo + ratio * (hi - lo))
        x1_new = torch.where(left, hi - ratio * (hi - lo), x2)
        f2_new = torch.where(left, f1, f(x2_new))
        f1_new = torch.where(left, f(x1_new), f2)
        x1, x2, f1, f2 = x1_new, x2_new, f1_new, f2_new
    best = torch.maximum(torch.maximum(f1, f2), torch.zeros_like(f1))  # 0 is the beta -> 0 limit (shifted)
    return (best + v_min).to(v_next.dtype)


def fit_dual(
    dual_net: torch.nn.Module, optimizer: torch.optim.Optimizer, sa: torch.Tensor, v_next: torch.Tensor,
    delta: float, steps: int, log_bound: float | None = LOG_BETA_MAX,
) -> torch.Tensor:
    """Eq. 20: ``steps`` gradient steps of g_eta on the batch mean of the dual objective (eq. 18), by
    autograd; returns g*(s, a).

    sa ``[S, B, .]``, v_next ``[S, B, m]`` (computed once by the caller, reused across the steps)
    -> ``[S, B, 1]``. The objective is each seed's batch mean, summed over seeds. ``log_bound``:
    :func:`dual_value`'s.
    """
    v_next = v_next.detach()
    for _ in range(steps):
        gradient_step(optimizer, -seed_mean(dual_objective(v_next, dual_value(dual_net, sa, log_bound), delta)))
    with torch.no_grad():
        return dual_value(dual_net, sa, log_bound)


def dual_value(dual_net: torch.nn.Module, sa: torch.Tensor, log_bound: float | None = LOG_BETA_MAX) -> torch.Tensor:
    """g_eta(s, a) = exp(net(s, a)) > 0, its log clamped to [-log_bound, log_bound] (none where
    ``log_bound`` is None, as in the authors' code)."""
    u = dual_net(sa)
    return (u if log_bound is None else u.clamp(-log_bound, log_bound)).exp()


@dataclass(frozen=True)
class DRSACConfig(SACConfig):
    delta: float = 0.5  # KL radius (section C.2)
    dual_lr: float = 5e-5  # lambda_eta (Table 2)
    dual_steps: int = 5
    # g = exp(u) with u clamped to [-dual_log_bound, dual_log_bound] (no gradient outside); None: no
    # clamp, as in the authors' code, where g underflows to 0 once its log passes about -103 (fp32)
    dual_log_bound: float | None = LOG_BETA_MAX
    n_next_samples: int = 200  # m
    vae_lr: float = 5e-5
    latent_dim: int = 5
    vae_hidden: int = 256
    vae_hidden_layers: int = 2
    vae_pretrain_steps: int = 0  # VAE-only updates before the first policy update
    accurate: bool = False  # DR-SAC-Accurate: solve the dual per (s, a) instead of fitting g_eta
    generative_model: str = "vae"  # vae | vae_means (the authors' VAE loss) | diffusion | flow (Figures 9, 10)
    # the fast layer's B x m sample path (generative model + V target on the samples), the cost of
    # DR-SAC: "bfloat16": hidden layers in bf16 (AMX), V's output layer in fp32, within a tested
    # tolerance of "float32"; "auto" (the default) is bfloat16 where the CPU has native bf16, else
    # float32 (always float32 on the reference backend), and is recorded resolved in the run's config
    sample_precision: str = "auto"
    sample_chunk: int = 8192  # rows of B x m per pass, so activations stay in cache
    # the Q target's next-state value, for the diagnosis of DR-SAC against SAC: "robust" (Algorithm 1),
    # "nominal_vae" (mean_j Vbar(s'_j) over the m samples, no dual) or "oracle" (SAC's Vbar of the
    # dataset's s'); the VAE, its samples and g train the same in all three
    target: str = "robust"
    # every N steps, metrics from samples of their own generator (training's numbers unchanged):
    # mean_j Vbar(s'_j) - Vbar(s'), the fraction of samples outside the data's support (see
    # DRSAC.support), f(g*) minus the exact dual value, beta's quantiles; 0: none
    diagnose_every: int = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.target not in TARGETS:
            raise ValueError(f"unknown target '{self.target}'; valid: {', '.join(TARGETS)}")
        if self.diagnose_every < 0:
            raise ValueError(f"diagnose_every must be >= 0, got {self.diagnose_every}")
        if not self.delta > 0:
            raise ValueError(f"delta must be > 0, got {self.delta}")
        if self.dual_log_bound is not None and not (math.isfinite(self.dual_log_bound) and self.dual_log_bound > 0):
            raise ValueError(f"dual_log_bound must be a finite number > 0 (or None: no clamp), got {self.dual_log_bound}")
        if self.n_next_samples < 1 or self.dual_steps < 0 or self.latent_dim < 1 or self.vae_pretrain_steps < 0:
            raise ValueError("n_next_samples and latent_dim must be >= 1; dual_steps, vae_pretrain_steps >= 0")
        object.__setattr__(self, "sample_precision",
                           resolve_backend_precision("sample_precision", self.sample_precision, self.backend))
        if self.sample_chunk < 1:
            raise ValueError(f"sample_chunk must be >= 1, got {self.sample_chunk}")
        if self.generative_model not in GENERATIVE_MODELS:
            raise ValueError(f"unknown generative_model '{self.generative_model}'; valid: {', '.join(GENERATIVE_MODELS)}")


class DRSAC(SAC):
    """Algorithm 1. Per step: VAE step, m next-state samples, Vbar on them once, g fit, robust Q target.

    The dual network g is vectorized over seeds like SAC's networks; the generative model is one
    module per seed, looped over (its B x m sample path is large enough to gain nothing from stacking).
    """

    name = "drsac"
    config: DRSACConfig
    # ``support(samples [..., D]) -> bool [...]``: whether a next state lies outside the data's
    # support, for the diagnostics (built from the dataset where they run: offer_support)
    support = None

    def __init__(self, obs_dim: int, act_dim: int, config: DRSACConfig, seed: int | Sequence[int] = 0) -> None:
        super().__init__(obs_dim, act_dim, config, seed)
        self.vae_steps = 0
        # the diagnostics' samples come from generators of their own: training's random numbers are unchanged
        self.diag_generators = [torch.Generator().manual_seed(10_009 * s + 7) for s in self.seeds]

    @classmethod
    def pretrain_steps(cls, config: DRSACConfig) -> int:
        """The VAE pre-training: updates of the VAE alone before the policy's first."""
        return config.vae_pretrain_steps

    def offer_support(self, build) -> None:
        if self.config.diagnose_every:
            self.support = build()

    def _networks(self, n_seeds: int) -> dict:
        c = self.config
        return {**super()._networks(n_seeds),
                "dual_net": EnsembleMLP(self.obs_dim + self.act_dim, 1, c.hidden, c.hidden_layers, n_seeds)}

    def _per_seed_networks(self) -> dict:
        c = self.config
        return {"vae": make_generative_model(c.generative_model, self.obs_dim, self.act_dim, c.latent_dim,
                                             c.vae_hidden, c.vae_hidden_layers)}

    def _optimizers(self) -> dict[str, torch.optim.Optimizer]:
        c = self.config
        return {**super()._optimizers(), "vae_opt": adam(self.vae.parameters(), c.vae_lr, c.weight_decay),
                "dual_opt": adam(self.dual_net.parameters(), c.dual_lr, c.weight_decay)}

    def update(self, batch: Batch) -> dict[str, float] | list[dict[str, float]]:
        """One step of Algorithm 1 (steps 3-10) for every seed; VAE steps only during pre-training."""
        batch = self.network_batch(batch)
        if self.fast is not None:
            return self.finish(self.fast.update(batch))
        vae_loss = self.vae_update(batch)  # 3
        if self.vae_steps <= self.config.vae_pretrain_steps:
            return self.finish({"train/vae_loss": vae_loss})
        target, metrics = self.q_target(batch)  # 4, 5 and the target of eq. 19
        metrics.update(self.policy_steps(batch, target))  # 6-10
        metrics["train/vae_loss"] = vae_loss
        return self.finish(metrics)

    def vae_update(self, batch: Batch) -> torch.Tensor:
        """Step 3: one step of every seed's generative model (eq. 28); the losses ``[S]``."""
        losses = torch.stack(
            [vae.loss(Batch(*(x[i] for x in batch)), g) for i, (vae, g) in enumerate(zip(self.vae, self.generators))]
        )
        gradient_step(self.optimizers["vae_opt"], losses)
        self.vae_steps += 1
        return losses

    def q_target(self, batch: Batch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Steps 4 and 5, then the robust target (:meth:`robust_target`), ``[S, B, 1]``."""
        v_next = self.robust_next_values(batch)  # 4: [S, B, m]
        beta = None
        if not self.config.accurate:  # 5 (eq. 20)
            c, sa = self.config, torch.cat([batch.observations, batch.actions], -1)
            beta = fit_dual(self.dual_net, self.optimizers["dual_opt"], sa, v_next, c.delta, c.dual_steps,
                            c.dual_log_bound)
        return self.robust_target(batch, v_next, beta)

    @torch.no_grad()
    def robust_next_values(self, batch: Batch) -> torch.Tensor:
        """Step 4: Vbar at m next states sampled per (s, a) from each seed's model, ``[S, B, m]``.

        Sampled ``sample_chunk // m`` rows at a time, so that the activations stay in cache; the fast
        layer draws the same random numbers in the same order.
        """
        batch = self.seed_batch(batch)
        m = self.config.n_next_samples
        rows = max(1, self.config.sample_chunk // m)
        per_seed = []
        for i, (vae, g) in enumerate(zip(self.vae, self.generators)):
            out = []
            for s, a in zip(batch.observations[i].split(rows), batch.actions[i].split(rows)):
                samples = vae.sample_next(s, a, m, g)  # [r, m, D]
                out.append(self.next_state_value(samples.reshape(1, -1, samples.shape[-1]), seed=i).reshape(-1, m))
            per_seed.append(torch.cat(out))
        return torch.stack(per_seed)

    @torch.no_grad()
    def robust_target(
        self, batch: Batch, v_next: torch.Tensor, beta: torch.Tensor | None
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """y = r + gamma (1 - terminated) f~((s, a), g*(s, a))  (eqs. 17-20), ``[S, B, 1]``, and its metrics.

        v_next ``[S, B, m]``, beta = g*(s, a) ``[S, B, 1]``, or None for DR-SAC-Accurate (the sup
        over beta solved per row). ``config.target`` swaps the robust value for the diagnosis's.
        """
        c = self.config
        n_seeds, b, m = v_next.shape
        metrics = {"train/nominal_value": seed_mean(v_next)}
        if beta is None:
            robust = kl_robust_value_exact(v_next.reshape(-1, m), c.delta).reshape(n_seeds, b, 1)
        else:
            robust = dual_objective(v_next, beta, c.delta).unsqueeze(-1)
            metrics["train/beta"] = seed_mean(beta)
        metrics["train/dual_value"] = seed_mean(robust)
        if c.diagnose_every and (self.step + 1) % c.diagnose_every == 0:
            metrics.update(self.diagnostics(batch, v_next, robust, beta))
        if c.target == "oracle":
            value = self.next_state_value(batch.next_observations)
        elif c.target == "nominal_vae":
            value = v_next.mean(-1, keepdim=True)
        else:
            value = robust
        return batch.rewards + c.gamma * (1.0 - batch.terminals) * value, metrics

    @torch.no_grad()
    def diagnostics(
        self, batch: Batch, v_next: torch.Tensor, robust: torch.Tensor, beta: torch.Tensor | None
    ) -> dict[str, torch.Tensor]:
        """What separates DR-SAC's target from SAC's, per seed (``diagnose_every``).

        - ``diag/sample_bias``, ``diag/sample_abs_bias``: mean_j Vbar(s'_j) - Vbar(s'), its batch mean
          and mean absolute value, on m fresh samples per row;
        - ``diag/off_support``: the fraction of those samples outside the data's support;
        - ``diag/dual_gap``: f(g*) minus the exact dual value (:func:`kl_robust_value_exact`) on the
          training samples, batch mean (<= 0 up to the exact solver's tolerance);
        - ``diag/beta_q10``, ``_q50``, ``_q90``: quantiles of g*(s, a) over the batch.

        The samples come from generators of their own (``diag_generators``), so training's random
        numbers are unchanged.
        """
        c = self.config
        m = c.n_next_samples
        v_data = self.next_state_value(batch.next_observations)  # [S, B, 1]
        bias, off = [], []
        for i, (vae, g) in enumerate(zip(self.vae, self.diag_generators)):
            samples = vae.sample_next(batch.observations[i], batch.actions[i], m, g)  # [B, m, D]
            v = self.next_state_value(samples.reshape(1, -1, samples.shape[-1]), seed=i).reshape(-1, m)
            bias.append(v.mean(-1) - v_data[i, :, 0])
            off.append(self.support(samples).float().mean() if self.support is not None
                       else torch.tensor(float("nan")))
        bias = torch.stack(bias)
        n_seeds, b, _ = v_next.shape
        exact = kl_robust_value_exact(v_next.reshape(-1, m), c.delta).reshape(n_seeds, b, 1)
        out = {"diag/sample_bias": seed_mean(bias), "diag/sample_abs_bias": seed_mean(bias.abs()),
               "diag/off_support": torch.stack(off), "diag/dual_gap": seed_mean(robust - exact)}
        if beta is not None:
            q = torch.quantile(beta.reshape(n_seeds, -1), torch.tensor([0.1, 0.5, 0.9]), dim=1)  # [3, S]
            out.update({"diag/beta_q10": q[0], "diag/beta_q50": q[1], "diag/beta_q90": q[2]})
        return out

    def member(self, i: int) -> DRSAC:
        single = super().member(i)
        single.diag_generators[0].set_state(self.diag_generators[i].get_state())
        return single

    def _copy_counters(self, single: SAC) -> None:
        super()._copy_counters(single)
        single.vae_steps = self.vae_steps

    def state_dict(self) -> dict:
        return {**super().state_dict(), "vae_steps": self.vae_steps,
                "diag_generators": [g.get_state() for g in self.diag_generators]}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.vae_steps = int(state["vae_steps"])
        for g, s in zip(self.diag_generators, state.get("diag_generators", [])):  # none in older checkpoints
            g.set_state(s)
