r"""SAC-N with a V network (SAC-v1), the non-robust baseline of DR-SAC (section 3.3, appendix A.2).

Losses, with n critics :math:`Q_i`, their targets :math:`\bar Q_i`, V network :math:`V_\psi` and its
target :math:`\bar V`:

- V (24):      :math:`\tfrac12 (V(s) - [\min_i \bar Q_i(s, a) - \alpha \log\pi(a|s)])^2,\ a \sim \pi`
- Q:           :math:`\tfrac12 \sum_i (Q_i(s,a) - [r + \gamma (1 - d) \bar V(s')])^2`
- actor (26):  :math:`\alpha \log\pi(f(\epsilon;s)|s) - \min_i \bar Q_i(s, f(\epsilon;s))`
- alpha (27):  :math:`-\alpha (\log\pi(a|s) + \bar{\mathcal H})`

Several seeds train as one model: every network carries a leading seed axis S (the critics' ensemble
axis holds S x n members, seed-major), each seed with its own initialization, random generator and
optimizer state, and the losses are summed over seeds so that no gradient crosses seeds. Training
seeds 0..4 together gives, seed by seed, exactly the numbers of training each alone; ``member(i)``
takes one seed out as a single-seed model.

``use_v_network=False`` is the ablation of section C.3.3: the Q target becomes
:math:`r + \gamma (1-d) (\min_i \bar Q_i(s', a') - \alpha \log\pi(a'|s'))`, :math:`a' \sim \pi(s')`.
"""

from __future__ import annotations

import copy
import math
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from algorithms.common import (
    INITS,
    LOG_STD_MAX,
    LOG_STD_MIN,
    Batch,
    EnsembleCritic,
    EnsembleMLP,
    TanhGaussianActor,
    frozen_copy,
    init_edac,
    polyak_update,
    resolve_precision,
)
from algorithms.protocol import AlgorithmDefaults


@dataclass(frozen=True)
class SACConfig:
    hidden: int = 256
    hidden_layers: int = 2  # the authors' `[256, 256] * layers` with layers=1
    n_critics: int = 2
    lr: float = 5e-4  # lambda_psi: V, Q, actor and alpha (Table 2)
    gamma: float = 0.99
    tau: float = 0.005
    init_alpha: float = 0.12
    target_entropy: float | None = None  # None: -dim(A)
    use_v_network: bool = True
    batch_size: int = 256
    # the gradient step's matmuls between hidden layers: "bfloat16" runs them in bf16 (AMX; inputs,
    # weights and activations rounded to bf16, products accumulated in fp32, master weights and Adam
    # in fp32), within a tested tolerance of "float32"; "auto" (the default) is bfloat16 where the
    # CPU has native bf16, else float32, and is recorded resolved in the run's config
    train_precision: str = "auto"
    # run the whole gradient step (the gradients by hand, Adam and the target networks' Polyak step;
    # in DR-SAC also g's dual fit) as one torch.compile graph: inductor's C++ kernels fuse the
    # elementwise passes and drop the per-op overhead that bounds this step on a CPU. It costs a
    # compilation of 10-30 s, once per network shape and process (inductor caches it on disk), so
    # it pays on long runs: the paper preset turns it on, the library default and the quick preset
    # leave it off. Where torch.compile cannot compile (no C++ compiler) the step runs eagerly
    compile_step: bool = False
    # AdamW's decoupled weight decay on every network and on log alpha (the authors' code: one
    # torch.optim.AdamW per network at PyTorch's default 0.01); 0 is plain Adam
    weight_decay: float = 0.0
    # "edac": the authors' initialisation of the actor and critics (algorithms.common.init_edac);
    # "pytorch": nn.Linear's default everywhere
    init: str = "pytorch"
    log_std_min: float = LOG_STD_MIN  # the actor's log-std clamp [log_std_min, 2]; the authors' -20

    def __post_init__(self) -> None:
        object.__setattr__(self, "train_precision", resolve_precision("train_precision", self.train_precision))
        if self.init not in INITS:
            raise ValueError(f"unknown init '{self.init}'; valid: {', '.join(INITS)}")
        if self.weight_decay < 0 or not self.log_std_min < LOG_STD_MAX:
            raise ValueError(f"weight_decay must be >= 0 and log_std_min < {LOG_STD_MAX}")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        for name in ("hidden", "hidden_layers", "n_critics", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.lr <= 0 or self.init_alpha <= 0:
            raise ValueError("lr and init_alpha must be > 0")


def _compile(fn):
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


# Each loss takes tensors with a leading seed axis and returns one loss per seed, ``[S]``.


def seed_mean(x: torch.Tensor) -> torch.Tensor:
    """Mean over everything but the seed axis, ``[S]``.

    One full reduction per seed, so that a seed's number does not depend on how many seeds share
    the model (a row-wise reduction over ``[S, N]`` sums in another order than one over ``[N]``).
    Traced by torch.compile it stays these eager reductions (an opaque op): inductor's own kernel
    for them picks its summation order by shape, and a seed's loss then changed in the last bit
    with the number of seeds.
    """
    if torch.compiler.is_compiling():
        return _seed_mean_op(x.reshape(x.shape[0], -1))
    return _row_means(x.reshape(x.shape[0], -1))


def _row_means(x: torch.Tensor) -> torch.Tensor:
    return torch.stack([row.mean() for row in x])


@torch.library.custom_op("robustbench::seed_mean", mutates_args=())
def _seed_mean_op(x: torch.Tensor) -> torch.Tensor:
    return _row_means(x)


@_seed_mean_op.register_fake
def _(x: torch.Tensor) -> torch.Tensor:
    return x.new_empty(x.shape[:1])


def v_loss(v: torch.Tensor, q_pi_min: torch.Tensor, alpha: torch.Tensor, log_prob: torch.Tensor) -> torch.Tensor:
    """Eq. 24: 1/2 (V(s) - [min_i Qbar_i(s, a) - alpha log pi(a|s)])^2; ``[S, B, 1]`` -> ``[S]``."""
    target = (q_pi_min - alpha * log_prob).detach()
    return seed_mean(0.5 * (v - target).pow(2))


def q_loss(q: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """1/2 sum_i (Q_i(s, a) - y)^2, batch mean; q ``[S, n, B, 1]``, target ``[S, B, 1]`` -> ``[S]``."""
    return seed_mean(0.5 * (q - target.detach().unsqueeze(1)).pow(2).sum(1))


def actor_loss(alpha: torch.Tensor, log_prob: torch.Tensor, q_pi_min: torch.Tensor) -> torch.Tensor:
    """Eq. 26: alpha log pi(f(eps; s)|s) - min_i Qbar_i(s, f(eps; s)); ``[S, B, 1]`` -> ``[S]``."""
    return seed_mean(alpha.detach() * log_prob - q_pi_min)


def alpha_loss(log_alpha: torch.Tensor, log_prob: torch.Tensor, target_entropy: float) -> torch.Tensor:
    """Eq. 27 in log-space: -log_alpha (log pi(a|s) + H_bar); log_alpha ``[S]`` -> ``[S]``."""
    return seed_mean(-(log_alpha.view(-1, 1, 1) * (log_prob.detach() + target_entropy)))


def adam(params, lr: float, weight_decay: float = 0.0) -> torch.optim.Adam:
    """Adam with the fused CPU kernel (one pass over each parameter); AdamW where ``weight_decay`` > 0."""
    if weight_decay > 0:
        return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay, fused=True)
    return torch.optim.Adam(params, lr=lr, fused=True)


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
        warnings.warn(f"compile_step: torch.compile failed here ({type(err).__name__}: "
                      f"{str(err).splitlines()[0][:200]}); running eagerly", RuntimeWarning, stacklevel=3)
        return None


def gradient_step(optimizer: torch.optim.Optimizer, loss: torch.Tensor) -> None:
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()


class SAC(AlgorithmDefaults):
    """SAC-N with a V network for one seed or several at once; the learner composes the losses above.

    ``seed`` is an int (one seed) or a sequence of seeds trained together. ``update`` takes a batch
    ``[B, .]`` (one seed) or ``[S, B, .]`` (one minibatch per seed) and returns the metrics, a dict
    of floats for one seed or a list of such dicts, one per seed.
    """

    name = "sac"
    # gradients by the chain rule; False switches to autograd, their test oracle, which runs in fp32
    # whatever train_precision says
    by_hand = True

    def __init__(self, obs_dim: int, act_dim: int, config: SACConfig, seed: int | Sequence[int] = 0) -> None:
        self.config, self.obs_dim, self.act_dim = config, obs_dim, act_dim
        self.seeds = (int(seed),) if isinstance(seed, (int, np.integer)) else tuple(int(s) for s in seed)
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must be distinct and at least one, got {self.seeds}")
        self.seed = self.seeds[0]
        n_seeds = len(self.seeds)
        self.generators = [torch.Generator().manual_seed(s) for s in self.seeds]
        # each seed's networks are initialized exactly as if it were trained alone, then stacked
        members = []
        with torch.random.fork_rng(devices=[]):
            for s in self.seeds:
                torch.manual_seed(s)
                members.append((self._networks(1), self._per_seed_networks()))
            nets = members[0][0] if n_seeds == 1 else self._networks(n_seeds)
        for name, net in nets.items():
            if n_seeds > 1 and net is not None:
                with torch.no_grad():
                    for pname, p in net.named_parameters():
                        p.copy_(torch.cat([m[0][name].get_parameter(pname) for m in members]))
            setattr(self, name, net)
        self._vectorized = tuple(nets)
        self._per_seed = tuple(members[0][1])
        for name in self._per_seed:
            setattr(self, name, nn.ModuleList(m[1][name] for m in members))
        self.critic_target = frozen_copy(self.critic)
        self.value_target = frozen_copy(self.value) if self.value is not None else None
        self.log_alpha = nn.Parameter(torch.full((n_seeds,), math.log(config.init_alpha)))
        self.target_entropy = float(-act_dim if config.target_entropy is None else config.target_entropy)
        self._make_optimizers()
        init_adam_state(self.optimizer)
        self._compiled_step = None  # compiled on first use; False where compiling failed
        self.step = 0

    # -- construction hooks -------------------------------------------------------------------------
    def _networks(self, n_seeds: int) -> dict[str, nn.Module | None]:
        """The vectorized networks for ``n_seeds`` seeds (subclasses add theirs), initialised as
        ``config.init`` says (V keeps PyTorch's default, as in the authors' code)."""
        c = self.config
        actor = TanhGaussianActor(self.obs_dim, self.act_dim, c.hidden, c.hidden_layers, n_seeds, c.log_std_min)
        critic = EnsembleCritic(self.obs_dim, self.act_dim, c.hidden, c.hidden_layers, c.n_critics, n_seeds)
        if c.init == "edac":
            init_edac(actor.trunk, 1e-3, hidden_fan_out=False)
            init_edac(critic.net, 3e-3, hidden_fan_out=True)
        return {
            "actor": actor,
            "critic": critic,
            "value": EnsembleMLP(self.obs_dim, 1, c.hidden, c.hidden_layers, n_seeds) if c.use_v_network else None,
        }

    def _per_seed_networks(self) -> dict[str, nn.Module]:
        """Networks kept one module per seed (looped over, not stacked); none in SAC."""
        return {}

    def _make_optimizers(self) -> None:
        """One Adam (lambda_psi) over the actor, the critics, V and alpha."""
        # the networks in the order of the gradients _gradients_by_hand returns, then alpha
        self._trained = [self.actor, self.critic] + ([self.value] if self.value is not None else [])
        params = [p for net in self._trained for p in net.parameters()] + [self.log_alpha]
        self.optimizer = adam(params, self.config.lr, self.config.weight_decay)

    # -- helpers over the seed axis -----------------------------------------------------------------
    @property
    def n_seeds(self) -> int:
        return len(self.seeds)

    def noise(self, shape: tuple[int, ...], seed: int | None = None) -> torch.Tensor:
        """Standard-normal noise ``[S, *shape]``, each seed's from its own generator (or ``[1, *shape]``)."""
        gens = self.generators if seed is None else [self.generators[seed]]
        return torch.stack([torch.randn(shape, generator=g) for g in gens])

    def _seed_batch(self, batch: Batch) -> Batch:
        if batch.observations.dim() == 2:
            if self.n_seeds != 1:
                raise ValueError(f"a model of {self.n_seeds} seeds takes batches [S, B, .], one per seed")
            return Batch(*(x.unsqueeze(0) for x in batch))
        return batch

    def _report(self, metrics: dict[str, torch.Tensor]) -> dict[str, float] | list[dict[str, float]]:
        values = torch.stack([v.detach().reshape(self.n_seeds).float() for v in metrics.values()]).T.tolist()
        per_seed = [dict(zip(metrics, row)) for row in values]
        return per_seed[0] if self.n_seeds == 1 else per_seed

    # -- the value of a next state, non-robust ------------------------------------------------------
    def next_state_value(
        self, next_obs: torch.Tensor, seed: int | None = None, low_precision: bool = False
    ) -> torch.Tensor:
        """V(s') for the target: Vbar(s'), or min_i Qbar_i(s', a') - alpha log pi(a'|s') without V.

        next_obs ``[S, R, D]`` for every seed, or ``[1, R, D]`` for seed index ``seed`` -> ``[., R, 1]``.
        """
        members = None if seed is None else slice(seed, seed + 1)
        if self.value_target is not None:
            return self.value_target(next_obs, members, low_precision)
        eps = self.noise((next_obs.shape[1], self.act_dim), seed)
        a_next, logp_next = self.actor(next_obs, eps, members)
        q_next = self.critic_target(next_obs, a_next, seed, low_precision).min(1).values
        alpha = self.log_alpha.exp()[members if members is not None else slice(None)].view(-1, 1, 1)
        return q_next - alpha * logp_next

    def q_target(self, batch: Batch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """y = r + gamma (1 - terminated) V(s'), ``[S, B, 1]``."""
        with torch.no_grad():
            v_next = self.next_state_value(batch.next_observations)
            return batch.rewards + self.config.gamma * (1.0 - batch.terminals) * v_next, {}

    def update(self, batch: Batch) -> dict[str, float] | list[dict[str, float]]:
        """One gradient step of every network of every seed (Algorithm 1, steps 6-10)."""
        return self._report(self._update(self._seed_batch(batch)))

    def _update(self, batch: Batch) -> dict[str, torch.Tensor]:
        c = self.config
        compiled = c.compile_step and self.by_hand and self._compiled_step is not False
        # SAC's V target draws no noise: inside the compiled step it is part of the same graph
        target, metrics = (None, {}) if compiled and self._target_compiles() else self.q_target(batch)
        eps = self.noise((batch.observations.shape[1], self.act_dim))
        if not (compiled and self._run_compiled(batch, target, eps, metrics)):
            if target is None:  # the compiled step could not run: the target eagerly, as it would have
                target, metrics = self.q_target(batch)
            if self.by_hand:
                step_metrics, grads = self._gradients_by_hand(batch, target, eps)
                metrics.update(step_metrics)
                for p, g in zip(self.optimizer.param_groups[0]["params"], grads):
                    p.grad = g.contiguous()  # fused CPU Adam reads .grad as flat memory
            else:
                metrics.update(self._gradients_by_autograd(batch, target, eps))
            self._optimizer_step()
        self.step += 1
        if "train/q_target_mean" not in metrics:
            metrics["train/q_target_mean"] = seed_mean(target)
        return metrics

    def _run_compiled(
        self, batch: Batch, target: torch.Tensor | None, eps: torch.Tensor, metrics: dict[str, torch.Tensor]
    ) -> bool:
        """The step as one compiled graph, its metrics into ``metrics``; False where torch.compile
        cannot compile here (then, and from then on, the eager step)."""
        if self._compiled_step is None:
            self._compiled_step = _compile(type(self)._whole_step)
        step_metrics = run_compiled_adam(self._compiled_step, self.optimizer, 1, self, batch, target, eps)
        if step_metrics is None:
            self._compiled_step = False
            return False
        metrics.update(step_metrics)
        return True

    def _target_compiles(self) -> bool:
        """Whether q_target can be traced into the compiled step: SAC's own, with a V network (the
        target without V draws a' from the seeds' generators, which a graph cannot)."""
        return type(self).q_target is SAC.q_target and self.value_target is not None

    def _optimizer_step(self) -> None:
        # the four losses touch disjoint parameters (the actor's reaches Qbar, which is frozen) and
        # are all taken at the same parameters: one fused Adam step updates them all
        self.optimizer.step()
        polyak_update(self.critic_target, self.critic, self.config.tau)
        if self.value is not None:
            polyak_update(self.value_target, self.value, self.config.tau)

    @torch.no_grad()
    def _whole_step(
        self, batch: Batch, target: torch.Tensor | None, eps: torch.Tensor, exp_avgs: list[torch.Tensor],
        exp_avg_sqs: list[torch.Tensor], scales: torch.Tensor, hyper: tuple[float, float, float, float],
    ) -> dict[str, torch.Tensor]:
        """The step of ``compile_step``: the Q target where ``target`` is None, the gradients by hand,
        Adam on them (the state from :func:`run_compiled_adam`, updated in place) and the Polyak
        steps, as one function for torch.compile."""
        if target is None:
            target, _ = self.q_target(batch)
        metrics, grads = self._gradients_by_hand(batch, target, eps)
        metrics["train/q_target_mean"] = seed_mean(target)
        params = [p for net in self._trained for p in net.parameters()] + [self.log_alpha]  # the optimizer's order
        adam_update(params, grads, exp_avgs, exp_avg_sqs, scales[0], *hyper)
        targets = [(self.critic_target, self.critic), (self.value_target, self.value)]
        for target_net, net in targets[: 2 if self.value is not None else 1]:
            torch._foreach_lerp_(list(target_net.parameters()), list(net.parameters()), self.config.tau)
        return metrics

    def _gradients_by_autograd(self, batch: Batch, target: torch.Tensor, eps: torch.Tensor) -> dict[str, torch.Tensor]:
        """Every loss of the step, its gradients in ``.grad`` by one backward pass."""
        alpha = self.log_alpha.exp().view(-1, 1, 1)
        obs = batch.observations
        action, log_prob = self.actor(obs, eps)
        q_pi_min = self.critic_target(obs, action).min(1).values  # [S, B, 1]

        loss_q = q_loss(self.critic(obs, batch.actions), target)
        loss_pi = actor_loss(alpha, log_prob, q_pi_min)
        loss_alpha = alpha_loss(self.log_alpha, log_prob, self.target_entropy)
        total = loss_q.sum() + loss_pi.sum() + loss_alpha.sum()
        metrics = {"train/q_loss": loss_q, "train/actor_loss": loss_pi, "train/alpha_loss": loss_alpha,
                   "train/alpha": alpha.detach().reshape(-1)}
        if self.value is not None:
            loss_v = v_loss(self.value(obs), q_pi_min, alpha, log_prob)
            total = total + loss_v.sum()
            metrics["train/v_loss"] = loss_v
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        return metrics

    @torch.no_grad()
    def _gradients_by_hand(
        self, batch: Batch, target: torch.Tensor, eps: torch.Tensor
    ) -> tuple[dict[str, torch.Tensor], list[torch.Tensor]]:
        r"""The same losses and gradients as :meth:`_gradients_by_autograd`, by the chain rule: the
        metrics, and the gradients of the optimizer's parameters in its order (fp32).

        With :math:`u = \mu + \sigma\epsilon` and :math:`a = \tanh u`, :math:`\partial \log\pi / \partial u =
        2a` (from :math:`-\log(1 - \tanh^2 u)`) and :math:`\partial \log\pi / \partial \log\sigma = -1`
        directly; the actor's :math:`-\min_i \bar Q_i` reaches the action through the critic that
        attains the min. Each network's backward is :meth:`EnsembleMLP.backward_saved`.
        """
        n, obs = self.config.n_critics, batch.observations
        s, b, obs_dim = obs.shape
        alpha = self.log_alpha.exp().view(-1, 1, 1)
        lp = self.config.train_precision == "bfloat16"

        def critic_input(act: torch.Tensor) -> torch.Tensor:
            x = torch.cat([obs, act], -1)  # [S, B, in] -> [S * n, B, in], seed-major as EnsembleCritic
            return x.unsqueeze(1).expand(-1, n, -1, -1).reshape(s * n, b, -1)

        out, actor_in = self.actor.trunk.forward_saved(obs, lp)
        mu, log_std_raw = out.chunk(2, dim=-1)
        log_std_min = self.config.log_std_min
        log_std = log_std_raw.clamp(log_std_min, LOG_STD_MAX)
        std = log_std.exp()
        pre_tanh = mu + std * eps
        action = torch.tanh(pre_tanh)
        log_prob = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1, keepdim=True)
        log_prob = log_prob - (2 * (math.log(2) - pre_tanh - F.softplus(-2 * pre_tanh))).sum(-1, keepdim=True)

        q_pi, qbar_in = self.critic_target.net.forward_saved(critic_input(action), lp)
        q_pi_min, argmin = q_pi.reshape(s, n, b, 1).min(1)  # [S, B, 1]
        q, q_in = self.critic.net.forward_saved(critic_input(batch.actions), lp)
        q = q.reshape(s, n, b, 1)

        metrics = {"train/q_loss": q_loss(q, target), "train/actor_loss": actor_loss(alpha, log_prob, q_pi_min),
                   "train/alpha_loss": alpha_loss(self.log_alpha, log_prob, self.target_entropy),
                   "train/alpha": alpha.reshape(-1)}
        grads: dict[nn.Module, list[torch.Tensor]] = {}
        # Q: d/dQ_i of 1/2 mean_b sum_i (Q_i - y)^2
        grads[self.critic] = self.critic.net.backward_saved(q_in, ((q - target.unsqueeze(1)) / b).reshape(s * n, b, 1))[0]
        if self.value is not None:
            v, v_in = self.value.forward_saved(obs, lp)
            metrics["train/v_loss"] = v_loss(v, q_pi_min, alpha, log_prob)
            grads[self.value] = self.value.backward_saved(v_in, (v - (q_pi_min - alpha * log_prob)) / b)[0]
        # actor: mean_b alpha log pi - min_i Qbar_i(s, a); Qbar frozen, only d/d action
        g_q_pi = torch.zeros_like(q_pi).reshape(s, n, b, 1).scatter_(1, argmin.unsqueeze(1), -1.0 / b)
        _, g_x = self.critic_target.net.backward_saved(qbar_in, g_q_pi.reshape(s * n, b, 1), weight_grads=False,
                                                       input_grad=True)
        g_action = g_x.reshape(s, n, b, -1)[..., obs_dim:].sum(1)  # [S, B, A]
        g_log_prob = alpha / b
        g_pre = g_action * (1 - action.pow(2)) + g_log_prob * 2 * action
        g_log_std = (g_pre * std * eps - g_log_prob) * ((log_std_raw >= log_std_min) & (log_std_raw <= LOG_STD_MAX))
        grads[self.actor] = self.actor.trunk.backward_saved(actor_in, torch.cat([g_pre, g_log_std], -1))[0]
        # alpha (27): d/dlog_alpha of -mean_b log_alpha (log pi + H_bar)
        g_log_alpha = seed_mean(-(log_prob + self.target_entropy))
        return metrics, [g for net in self._trained for g in grads[net]] + [g_log_alpha]

    @torch.inference_mode()
    def act(self, observations: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """Normalized actions in [-1, 1] for observations ``[N, S]``: ``[N, A]`` (one seed) or ``[S, N, A]``."""
        obs = torch.as_tensor(observations, dtype=torch.float32)
        if deterministic:
            action = self.actor.mean_action(obs)
        else:
            action = self.actor(obs, self.noise((obs.shape[0], self.act_dim)))[0]
        return action[0].numpy() if self.n_seeds == 1 else action.numpy()

    # -- one seed out of several --------------------------------------------------------------------
    def member(self, i: int) -> SAC:
        """Seed ``seeds[i]`` as a single-seed model: its slices of every network and optimizer state."""
        single = type(self)(self.obs_dim, self.act_dim, self.config, seed=self.seeds[i])
        n = self.n_seeds
        pairs: list[tuple[torch.Tensor, torch.Tensor, bool]] = []  # (ours, its, sliced)
        with torch.no_grad():
            for name in (*self._vectorized, "critic_target", "value_target"):
                ours, its = getattr(self, name), getattr(single, name)
                if ours is None:
                    continue
                for p, q in zip(ours.parameters(), its.parameters()):
                    q.copy_(p.chunk(n)[i])
                    pairs.append((p, q, True))
            for name in self._per_seed:
                ours, its = getattr(self, name)[i], getattr(single, name)[0]
                its.load_state_dict(ours.state_dict())
                pairs += [(p, q, False) for p, q in zip(ours.parameters(), its.parameters())]
            single.log_alpha.copy_(self.log_alpha[i : i + 1])
            pairs.append((self.log_alpha, single.log_alpha, True))
        by_param = {id(p): (q, sliced) for p, q, sliced in pairs}
        for name, opt in self._modules().items():
            if not isinstance(opt, torch.optim.Optimizer):
                continue
            its_opt = getattr(single, name)
            for p, st in opt.state.items():
                if id(p) not in by_param:  # another seed's per-seed module
                    continue
                q, sliced = by_param[id(p)]
                its_opt.state[q] = {
                    k: (v.chunk(n)[i].clone() if sliced and v.dim() > 0 else v.clone()) for k, v in st.items()
                }
        single.generators[0].set_state(self.generators[i].get_state())
        self._copy_counters(single)
        return single

    def _copy_counters(self, single: SAC) -> None:
        single.step = self.step

    # -- checkpoints --------------------------------------------------------------------------------
    def _modules(self) -> dict[str, nn.Module | torch.optim.Optimizer | None]:
        return {
            **{name: getattr(self, name) for name in (*self._vectorized, *self._per_seed)},
            "critic_target": self.critic_target,
            "value_target": self.value_target,
            "optimizer": self.optimizer,
        }

    def state_dict(self) -> dict:
        state = {k: m.state_dict() for k, m in self._modules().items() if m is not None}
        state["log_alpha"] = self.log_alpha.detach().clone()
        state["step"] = self.step
        state["seeds"] = list(self.seeds)
        state["generators"] = [g.get_state() for g in self.generators]
        state["config"] = asdict(self.config)
        return state

    def load_state_dict(self, state: dict) -> None:
        if len(state["seeds"]) != self.n_seeds:
            raise ValueError(f"checkpoint holds {len(state['seeds'])} seeds, this model {self.n_seeds}")
        state = copy.deepcopy(state)  # optimizers keep the loaded tensors: never alias the caller's
        for k, m in self._modules().items():
            if m is not None:
                m.load_state_dict(state[k])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.step = int(state["step"])
        for g, s in zip(self.generators, state["generators"]):
            g.set_state(s)
