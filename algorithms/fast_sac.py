r"""The fast layer of SAC: the reference step of :mod:`algorithms.sac`, computed faster.

The same losses and gradients, by the chain rule instead of autograd (each network's backward is
:meth:`~algorithms.common.EnsembleMLP.backward_saved`), optionally with bf16 matmuls between hidden
layers (``train_precision``), and one fused Adam over every network and alpha instead of one AdamW
per network (Adam is elementwise, and the four losses touch disjoint parameters at the same
parameters: the same update). Backend ``fast-compiled`` runs the whole step (the Q target where it
can be traced, the gradients, Adam written out, the Polyak steps) as one torch.compile graph.

Chosen by ``SACConfig.backend``; tests hold it equal to the reference (parameters, optimizer state,
losses).
"""

from __future__ import annotations

import math
import warnings

import torch
from torch import nn
from torch.nn import functional as F

from robustbench_rl.algorithms.common import FAST_LAYERS, LOG_STD_MAX, Batch, polyak_update
from robustbench_rl.algorithms.sac import SAC, actor_loss, adam, alpha_loss, q_loss, v_loss
from robustbench_rl.algorithms.seeds import seed_mean


def compile_step(fn):
    """``torch.compile`` for one step on a CPU: shapes static, the generated kernels called from C++
    (inductor's ``cpp_wrapper``, which drops Python's per-kernel dispatch).

    Each model shape and config is one more compiled variant of the same function. Past dynamo's
    recompile limit (8 by default) a function silently runs eagerly, with other rounding: a process
    that trains several configurations (the tests, a grid in one worker) would then mix compiled
    and eager steps, so the limit is raised here.
    """
    limit = "recompile_limit" if hasattr(torch._dynamo.config, "recompile_limit") else "cache_size_limit"
    setattr(torch._dynamo.config, limit, max(getattr(torch._dynamo.config, limit), 256))
    return torch.compile(fn, dynamic=False, options={"cpp_wrapper": True})


def decay_factor(optimizer: torch.optim.Optimizer) -> float:
    """AdamW's per-step shrink of every parameter, ``1 - lr * weight_decay`` (1 for plain Adam)."""
    group = optimizer.param_groups[0]
    decoupled = group.get("decoupled_weight_decay", isinstance(optimizer, torch.optim.AdamW))
    if group["weight_decay"] and not decoupled:
        raise ValueError("the written-out Adam step supports decoupled weight decay (AdamW) only")
    return 1.0 - group["lr"] * group["weight_decay"] if decoupled else 1.0


def init_adam_state(optimizer: torch.optim.Adam) -> None:
    """Adam's state of every parameter, created now as ``Adam.step`` would on its first call (zero
    moments, a float32 step counter): so that a fresh model's state can be sliced by seed and the
    compiled step can update it in place from the first step."""
    for group in optimizer.param_groups:
        for p in group["params"]:
            optimizer.state[p] = {"step": torch.zeros((), dtype=torch.float32), "exp_avg": torch.zeros_like(p),
                                  "exp_avg_sq": torch.zeros_like(p)}


def adam_update(
    params: list[torch.Tensor], grads: list[torch.Tensor], exp_avgs: list[torch.Tensor],
    exp_avg_sqs: list[torch.Tensor], scales: torch.Tensor, beta1: float, beta2: float, eps: float,
    decay: float = 1.0,
) -> None:
    """``torch.optim.Adam.step`` written out (no amsgrad), in place on its state; ``decay`` < 1 is
    AdamW's decoupled weight decay, ``p *= 1 - lr * weight_decay`` before the step (:func:`decay_factor`).

    ``scales`` holds this step's ``lr / (1 - beta1^t)`` and ``1 / sqrt(1 - beta2^t)``, a row of
    :func:`adam_scales`, computed outside (inside a compiled loop they were recomputed every iteration).
    """
    for p, g, m, v in zip(params, grads, exp_avgs, exp_avg_sqs):
        if decay != 1.0:
            p.mul_(decay)
        m.lerp_(g, 1 - beta1)
        v.mul_(beta2).addcmul_(g, g, value=1 - beta2)
        p.sub_(m / (v.sqrt() * scales[1] + eps) * scales[0])


def adam_scales(steps: list[torch.Tensor], lr: float, beta1: float, beta2: float, n: int = 1) -> torch.Tensor:
    """Count ``n`` steps (every parameter's counter; they step together) and return Adam's step size
    and second-moment bias correction for each, ``[n, 2]`` (the ``scales`` of :func:`adam_update`)."""
    rows = []
    for _ in range(n):
        torch._foreach_add_(steps, 1.0)
        t = float(steps[0])
        rows.append([lr / (1 - beta1**t), 1 / math.sqrt(1 - beta2**t)])
    return torch.tensor(rows)


def run_compiled_adam(fn, optimizer: torch.optim.Adam, n_steps: int, *args):
    """``fn(*args, exp_avgs, exp_avg_sqs, scales, (beta1, beta2, eps, decay))`` for a compiled function that
    takes ``n_steps`` Adam steps (:func:`adam_update`) on ``optimizer``'s state, its step counters
    advanced here. Returns fn's result, or None where torch.compile cannot compile on this machine
    (e.g. no C++ compiler): then nothing ran, the counters are put back and a warning says so."""
    group = optimizer.param_groups[0]
    states = [optimizer.state[p] for p in group["params"]]  # read here: dynamo would guard on the optimizer's id
    (beta1, beta2), eps = group["betas"], group["eps"]
    counters = [st["step"] for st in states]
    scales = adam_scales(counters, group["lr"], beta1, beta2, n_steps)
    moments = [[st[k] for st in states] for k in ("exp_avg", "exp_avg_sq")]
    try:
        return fn(*args, *moments, scales, (beta1, beta2, eps, decay_factor(optimizer)))
    except torch._dynamo.exc.BackendCompilerFailed as err:  # InductorError included
        torch._foreach_add_(counters, -float(n_steps))
        warnings.warn(f"backend fast-compiled: torch.compile failed here ({type(err).__name__}: "
                      f"{str(err).splitlines()[0][:200]}); running eagerly", RuntimeWarning, stacklevel=3)
        return None


class FastSAC:
    """SAC's step for the backends ``fast`` and ``fast-compiled``, on the networks of ``algo``."""

    def __init__(self, algo: SAC) -> None:
        self.algo = algo
        self.compiled = algo.config.backend == "fast-compiled"
        self._compiled_step = None  # compiled on first use; False where compiling failed
        # the networks in the order of the gradients gradients_by_hand returns, then alpha
        self.trained = [algo.actor, algo.critic] + ([algo.value] if algo.value is not None else [])

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        """One fused Adam (lambda_psi) over the actor, the critics, V and alpha, its state created now."""
        algo = self.algo
        params = [p for net in self.trained for p in net.parameters()] + [algo.log_alpha]
        self.optimizer = adam(params, algo.config.lr, algo.config.weight_decay)
        init_adam_state(self.optimizer)
        return {"optimizer": self.optimizer}

    def q_target(self, batch: Batch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        return self.algo.q_target(batch)

    def target_compiles(self) -> bool:
        """Whether q_target can be traced into the compiled step: SAC's own, with a V network (the
        target without V draws a' from the seeds' generators, which a graph cannot)."""
        return type(self) is FastSAC and self.algo.value_target is not None

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        """The Q target and steps 6-10 of the reference (:meth:`SAC.policy_steps`); ``batch`` ``[S, B, .]``."""
        algo = self.algo
        compiled = self.compiled and self._compiled_step is not False
        # SAC's V target draws no noise: inside the compiled step it is part of the same graph
        target, metrics = (None, {}) if compiled and self.target_compiles() else self.q_target(batch)
        eps = algo.noise((batch.observations.shape[1], algo.act_dim))
        if not (compiled and self._run_compiled(batch, target, eps, metrics)):
            if target is None:  # the compiled step could not run: the target eagerly, as it would have
                target, metrics = self.q_target(batch)
            step_metrics, grads = self.gradients_by_hand(batch, target, eps)
            metrics.update(step_metrics)
            for p, g in zip(self.optimizer.param_groups[0]["params"], grads):
                p.grad = g.contiguous()  # fused CPU Adam reads .grad as flat memory
            # the four losses touch disjoint parameters (the actor's reaches Qbar, which is frozen) and
            # are all taken at the same parameters: one fused Adam step updates them all
            self.optimizer.step()
            polyak_update(algo.critic_target, algo.critic, algo.config.tau)
            if algo.value is not None:
                polyak_update(algo.value_target, algo.value, algo.config.tau)
        if "train/q_target_mean" not in metrics:
            metrics["train/q_target_mean"] = seed_mean(target)
        return metrics

    def _run_compiled(
        self, batch: Batch, target: torch.Tensor | None, eps: torch.Tensor, metrics: dict[str, torch.Tensor]
    ) -> bool:
        """The step as one compiled graph, its metrics into ``metrics``; False where torch.compile
        cannot compile here (then, and from then on, the eager step)."""
        if self._compiled_step is None:
            self._compiled_step = compile_step(type(self)._whole_step)
        step_metrics = run_compiled_adam(self._compiled_step, self.optimizer, 1, self, batch, target, eps)
        if step_metrics is None:
            self._compiled_step = False
            return False
        metrics.update(step_metrics)
        return True

    @torch.no_grad()
    def _whole_step(
        self, batch: Batch, target: torch.Tensor | None, eps: torch.Tensor, exp_avgs: list[torch.Tensor],
        exp_avg_sqs: list[torch.Tensor], scales: torch.Tensor, hyper: tuple[float, float, float, float],
    ) -> dict[str, torch.Tensor]:
        """The step of ``fast-compiled``: the Q target where ``target`` is None, the gradients by hand,
        Adam on them (the state from :func:`run_compiled_adam`, updated in place) and the Polyak
        steps, as one function for torch.compile."""
        algo = self.algo
        if target is None:
            target, _ = self.q_target(batch)
        metrics, grads = self.gradients_by_hand(batch, target, eps)
        metrics["train/q_target_mean"] = seed_mean(target)
        params = [p for net in self.trained for p in net.parameters()] + [algo.log_alpha]  # the optimizer's order
        adam_update(params, grads, exp_avgs, exp_avg_sqs, scales[0], *hyper)
        targets = [(algo.critic_target, algo.critic), (algo.value_target, algo.value)]
        for target_net, net in targets[: 2 if algo.value is not None else 1]:
            torch._foreach_lerp_(list(target_net.parameters()), list(net.parameters()), algo.config.tau)
        return metrics

    @torch.no_grad()
    def gradients_by_hand(
        self, batch: Batch, target: torch.Tensor, eps: torch.Tensor
    ) -> tuple[dict[str, torch.Tensor], list[torch.Tensor]]:
        r"""The losses of :meth:`SAC.policy_steps` and their gradients by the chain rule: the metrics,
        and the gradients of the optimizer's parameters in its order (fp32).

        With :math:`u = \mu + \sigma\epsilon` and :math:`a = \tanh u`, :math:`\partial \log\pi / \partial u =
        2a` (from :math:`-\log(1 - \tanh^2 u)`) and :math:`\partial \log\pi / \partial \log\sigma = -1`
        directly; the actor's :math:`-\min_i \bar Q_i` reaches the action through the critic that
        attains the min. Each network's backward is :meth:`EnsembleMLP.backward_saved`.
        """
        algo = self.algo
        n, obs = algo.config.n_critics, batch.observations
        s, b, obs_dim = obs.shape
        alpha = algo.log_alpha.exp().view(-1, 1, 1)
        lp = algo.config.train_precision == "bfloat16"

        def critic_input(act: torch.Tensor) -> torch.Tensor:
            x = torch.cat([obs, act], -1)  # [S, B, in] -> [S * n, B, in], seed-major as EnsembleCritic
            return x.unsqueeze(1).expand(-1, n, -1, -1).reshape(s * n, b, -1)

        out, actor_in = algo.actor.trunk.forward_saved(obs, lp)
        mu, log_std_raw = out.chunk(2, dim=-1)
        log_std_min = algo.config.log_std_min
        log_std = log_std_raw.clamp(log_std_min, LOG_STD_MAX)
        std = log_std.exp()
        pre_tanh = mu + std * eps
        action = torch.tanh(pre_tanh)
        log_prob = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1, keepdim=True)
        log_prob = log_prob - (2 * (math.log(2) - pre_tanh - F.softplus(-2 * pre_tanh))).sum(-1, keepdim=True)

        q_pi, qbar_in = algo.critic_target.net.forward_saved(critic_input(algo.to_env_units(action)), lp)
        q_pi_min, argmin = q_pi.reshape(s, n, b, 1).min(1)  # [S, B, 1]
        q, q_in = algo.critic.net.forward_saved(critic_input(batch.actions), lp)
        q = q.reshape(s, n, b, 1)

        scale = algo.config.critic_loss_scale
        metrics = {"train/q_loss": q_loss(q, target, scale), "train/actor_loss": actor_loss(alpha, log_prob, q_pi_min),
                   "train/alpha_loss": alpha_loss(algo.log_alpha, log_prob, algo.target_entropy),
                   "train/alpha": alpha.reshape(-1)}
        grads: dict[nn.Module, list[torch.Tensor]] = {}
        # Q: d/dQ_i of 1/2 mean_b sum_i (Q_i - y)^2
        # d/dx of scale * x^2 is 2 scale x (written as the step always wrote it where scale is 1/2)
        g_scale = 1.0 if scale == 0.5 else 2.0 * scale
        g_q = (q - target.unsqueeze(1)) / b
        g_q = g_q if g_scale == 1.0 else g_q * g_scale
        grads[algo.critic] = algo.critic.net.backward_saved(q_in, g_q.reshape(s * n, b, 1))[0]
        if algo.value is not None:
            v, v_in = algo.value.forward_saved(obs, lp)
            metrics["train/v_loss"] = v_loss(v, q_pi_min, alpha, log_prob, scale)
            g_v = (v - (q_pi_min - alpha * log_prob)) / b
            grads[algo.value] = algo.value.backward_saved(v_in, g_v if g_scale == 1.0 else g_v * g_scale)[0]
        # actor: mean_b alpha log pi - min_i Qbar_i(s, a); Qbar frozen, only d/d action
        g_q_pi = torch.zeros_like(q_pi).reshape(s, n, b, 1).scatter_(1, argmin.unsqueeze(1), -1.0 / b)
        _, g_x = algo.critic_target.net.backward_saved(qbar_in, g_q_pi.reshape(s * n, b, 1), weight_grads=False,
                                                       input_grad=True)
        g_action = algo.to_env_units(g_x.reshape(s, n, b, -1)[..., obs_dim:].sum(1))  # [S, B, A], d/d tanh(u)
        g_log_prob = alpha / b
        g_pre = g_action * (1 - action.pow(2)) + g_log_prob * 2 * action
        g_log_std = (g_pre * std * eps - g_log_prob) * ((log_std_raw >= log_std_min) & (log_std_raw <= LOG_STD_MAX))
        grads[algo.actor] = algo.actor.trunk.backward_saved(actor_in, torch.cat([g_pre, g_log_std], -1))[0]
        # alpha (27): d/dlog_alpha of -mean_b log_alpha (log pi + H_bar)
        g_log_alpha = seed_mean(-(log_prob + algo.target_entropy))
        return metrics, [g for net in self.trained for g in grads[net]] + [g_log_alpha]


FAST_LAYERS[SAC] = FastSAC
