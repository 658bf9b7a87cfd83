"""Building blocks shared by the project's own algorithms.

Everything here sees shapes and tensors only: no env, no file layout. Shapes are noted as
``# [E, B, D]`` where E is an ensemble axis (critics), B the batch and D a feature size.
"""

from __future__ import annotations

import math
import sys
from typing import NamedTuple

import torch
from torch import nn
from torch.nn import functional as F


class Batch(NamedTuple):
    """A minibatch of transitions; actions are normalized to [-1, 1]."""

    observations: torch.Tensor  # [B, S]
    actions: torch.Tensor  # [B, A]
    rewards: torch.Tensor  # [B, 1]
    next_observations: torch.Tensor  # [B, S]
    terminals: torch.Tensor  # [B, 1], 1.0 where the episode terminated (not truncated)


PRECISIONS = ("auto", "float32", "bfloat16")


def bf16_is_fast() -> bool:
    """Whether this CPU has native bf16 matmul (AMX tiles or avx512-bf16): then "auto" means bf16."""
    cpu = getattr(torch, "cpu", None)
    checks = [getattr(cpu, name, None) for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")]
    return any(check() for check in checks if check is not None)


# the implementations of SAC's and DR-SAC's gradient step: "reference" (the losses through autograd,
# one AdamW per network, fp32: algorithms.sac, algorithms.dr_sac), "fast" (gradients by hand, one
# fused Adam, bf16 where the precision fields say: algorithms.fast_sac, algorithms.fast_dr_sac) and
# "fast-compiled" ("fast" as one torch.compile graph)
BACKENDS = ("reference", "fast", "fast-compiled")

# algorithm class -> its fast layer, a class built as ``layer(algorithm)``; filled by the fast modules
FAST_LAYERS: dict[type, type] = {}


def resolve_backend_precision(field: str, value: str, backend: str) -> str:
    """A precision field for ``backend``: the reference runs in fp32 ("auto" is float32 there)."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend '{backend}'; valid: {', '.join(BACKENDS)}")
    if backend != "reference":
        return resolve_precision(field, value)
    if resolve_precision(field, "float32" if value == "auto" else value) != "float32":
        raise ValueError(f"{field} '{value}' runs on the fast backends only; valid with backend 'reference': "
                         "auto, float32")
    return "float32"


def resolve_precision(field: str, value: str) -> str:
    """A config's precision field: "float32" or "bfloat16" as given, "auto" resolved for this CPU."""
    if value not in PRECISIONS:
        raise ValueError(f"unknown {field} '{value}'; valid: {', '.join(PRECISIONS)}")
    if value == "auto":
        return "bfloat16" if bf16_is_fast() else "float32"
    return value


def mlp(in_dim: int, out_dim: int, hidden: int, hidden_layers: int) -> nn.Sequential:
    """``[in] + [hidden] * hidden_layers + [out]`` with ReLU between layers."""
    dims = [in_dim] + [hidden] * hidden_layers
    layers: list[nn.Module] = []
    for d_in, d_out in zip(dims[:-1], dims[1:]):
        layers += [nn.Linear(d_in, d_out), nn.ReLU()]
    layers.append(nn.Linear(dims[-1], out_dim))
    return nn.Sequential(*layers)


class EnsembleLinear(nn.Module):
    """E independent linear layers as one weight tensor ``[E, in, out]`` (SAC-N style)."""

    def __init__(self, in_dim: int, out_dim: int, ensemble: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(ensemble, in_dim, out_dim))
        self.bias = nn.Parameter(torch.empty(ensemble, 1, out_dim))
        # the same init as nn.Linear, per member
        bound = 1.0 / math.sqrt(in_dim)
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # x: [E, B, in] -> [E, B, out]
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleMLP(nn.Module):
    """E MLPs evaluated in one batched matmul per layer.

    The ensemble axis holds critics, seeds, or both (seed-major: member ``k * n + j`` is seed k's
    j-th critic). ``members`` (a slice) evaluates a contiguous subset; ``low_precision`` runs the
    layers between hidden layers in bf16 (AMX on these CPUs), the first and the output layer in fp32.
    """

    def __init__(self, in_dim: int, out_dim: int, hidden: int, hidden_layers: int, ensemble: int) -> None:
        super().__init__()
        dims = [in_dim] + [hidden] * hidden_layers + [out_dim]
        self.layers = nn.ModuleList(EnsembleLinear(a, b, ensemble) for a, b in zip(dims[:-1], dims[1:]))
        self.ensemble = ensemble

    def forward(self, x: torch.Tensor, members: slice | None = None, low_precision: bool = False) -> torch.Tensor:
        params = [(layer.bias, layer.weight) for layer in self.layers]
        if members is not None:
            params = [(b[members], w[members]) for b, w in params]
        return _layers_forward(x, params, low_precision)

    def forward_saved(
        self, x: torch.Tensor, low_precision: bool = False
    ) -> tuple[torch.Tensor, list[tuple[torch.Tensor, torch.Tensor]]]:
        """``forward(x)`` of every member, the same numbers, with per layer its input and the weight
        it was multiplied by, kept for :meth:`backward_saved`: ``[E, B, out]`` and
        ``[([E, B, in], [E, in, out])]``."""
        saved: list[tuple[torch.Tensor, torch.Tensor]] = []
        out = _layers_forward(x, [(layer.bias, layer.weight) for layer in self.layers], low_precision, saved)
        return out, saved

    def backward_saved(
        self,
        saved: list[tuple[torch.Tensor, torch.Tensor]],
        grad: torch.Tensor,
        weight_grads: bool = True,
        input_grad: bool = False,
    ) -> tuple[list[torch.Tensor], torch.Tensor | None]:
        """The chain rule through the network by hand, from ``grad`` = d loss / d output ``[E, B, out]``.

        Returns the gradients of every parameter in fp32 (following ``parameters()``; empty without
        ``weight_grads``) and d loss / d input in fp32 (``None`` without ``input_grad``). The same
        products autograd forms for ``baddbmm`` and ReLU, without a graph (the step of a 256-unit MLP
        at batch 256 is bound by per-op overhead and memory traffic as much as by its matmuls). After
        a low-precision forward pass, every product but the first layer's forward runs in bf16 (the
        first layer's gradients too: its bf16 input and weight are small).
        """
        grads: list[torch.Tensor] = []
        x, out_w = saved[-1]
        # (the output layer's backward stays two matmuls when traced too: written elementwise, inductor
        # fused its sums with the forward pass's, and a seed's numbers came to depend on the ensemble size)
        g = grad.to(x.dtype)
        if out_w.shape[-1] == 1:  # two columns (the second's gradient 0), as the forward pass
            g, out_w = F.pad(g, (0, 1)), F.pad(out_w, (0, 1))
        if weight_grads:
            grads = [torch.bmm(x.transpose(1, 2), g), g.sum(1, keepdim=True)]
            grads = [gr[..., : grad.shape[-1]] for gr in grads]
        g = torch.bmm(g, out_w.transpose(1, 2))
        fused = torch.compiler.is_compiling()
        for k in range(len(saved) - 2, -1, -1):
            g = torch.ops.aten.threshold_backward(g, saved[k + 1][0], 0)  # where the ReLU's output > 0
            x, weight = saved[k]
            dtype = torch.bfloat16 if torch.bfloat16 in (g.dtype, weight.dtype) else torch.float32
            g, x, weight = g.to(dtype), x.to(dtype), weight.to(dtype)
            if weight_grads:
                if fused and x.shape[-1] <= SMALL_K:
                    w_grad = (x.unsqueeze(-1) * g.unsqueeze(-2)).sum(1)
                else:
                    w_grad = torch.bmm(x.transpose(1, 2), g)
                grads = [w_grad, g.sum(1, keepdim=True)] + grads
            if k or input_grad:
                g = torch.bmm(g, weight.transpose(1, 2))
        return [gr.float() for gr in grads], g.float() if input_grad else None


def _layers_forward(
    x: torch.Tensor,
    params: list[tuple[torch.Tensor, torch.Tensor]],
    low_precision: bool,
    saved: list[tuple[torch.Tensor, torch.Tensor]] | None = None,
) -> torch.Tensor:
    """x through (bias, weight) layers with ReLU between them, ``[E, B, in]`` (or ``[B, in]`` shared by
    every member) -> ``[E, B, out]``; each layer's input and weight appended to ``saved``.

    ``low_precision`` runs the layers between hidden layers in bf16 (inputs, weights and outputs;
    AMX on these CPUs). The first layer (a few input features, too few for AMX to pay) stays in
    fp32, and so does the output: the output layer's products and sums are fp32.
    """
    if x.dim() == 2:
        x = x.unsqueeze(0).expand(params[0][1].shape[0], -1, -1)
    for k, (bias, weight) in enumerate(params[:-1]):
        if low_precision and k > 0:
            x, weight, bias = x.to(torch.bfloat16), weight.to(torch.bfloat16), bias.to(torch.bfloat16)
        if saved is not None:
            saved.append((x, weight))
        x = _linear_relu(x, bias, weight)
    bias, weight = params[-1]
    if saved is not None:
        saved.append((x, weight.to(x.dtype)))
    return _output_layer(x, bias, weight)


# below this many input features a traced layer is written as a sum of outer products (elementwise,
# fused by inductor with the bias and the ReLU) rather than a matmul, which would be mostly overhead
SMALL_K = 8


def _linear_relu(x: torch.Tensor, bias: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """relu(bias + x @ weight), ``[E, B, in]`` -> ``[E, B, out]``.

    Eager: ``baddbmm`` then an in-place ReLU, the fewest ops. Traced by torch.compile: the product
    alone (for a few input features, outer products) and the bias and ReLU as elementwise ops that
    inductor fuses into one pass (with the next layer's bf16 conversion); the lowering of
    ``baddbmm`` would first copy the broadcast bias into its output.
    """
    if not torch.compiler.is_compiling():
        return torch.baddbmm(bias, x, weight).relu_()
    if x.shape[-1] <= SMALL_K:
        y = bias
        for k in range(x.shape[-1]):
            y = y + x[..., k : k + 1] * weight[:, k : k + 1, :]
        return y.relu()
    return (torch.bmm(x, weight) + bias).relu()


def _output_layer(x: torch.Tensor, bias: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``bias + x @ weight`` in fp32 for x in fp32 or bf16: ``[E, B, out]``."""
    if weight.shape[-1] == 1:
        # a product and a row sum (bf16 x is promoted inside the product, no converted copy of x):
        # the same reduction for every ensemble size, where a one-column matmul would go to gemv at
        # E = 1 and to gemm otherwise, with different rounding; and 2-3x faster than either here
        return (x * weight.transpose(1, 2)).sum(-1, keepdim=True) + bias
    return torch.baddbmm(bias, x.to(weight.dtype), weight)


class EnsembleCritic(nn.Module):
    """n Q functions Q_i(s, a) per seed, for S seeds, as one vectorized ensemble of S * n members."""

    def __init__(
        self, obs_dim: int, act_dim: int, hidden: int, hidden_layers: int, n_critics: int, seeds: int = 1
    ) -> None:
        super().__init__()
        self.n_critics, self.seeds = n_critics, seeds
        self.net = EnsembleMLP(obs_dim + act_dim, 1, hidden, hidden_layers, n_critics * seeds)

    def forward(
        self, obs: torch.Tensor, act: torch.Tensor, seed: int | None = None, low_precision: bool = False
    ) -> torch.Tensor:
        """obs ``[S, B, .]`` (or ``[B, .]`` for one seed) -> ``[S, n, B, 1]``; ``seed`` picks one seed's critics."""
        x = torch.cat([obs, act], dim=-1)
        s = 1 if seed is not None else (x.shape[0] if x.dim() == 3 else self.seeds)
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(s, -1, -1)
        n = self.n_critics
        x = x.unsqueeze(1).expand(-1, n, -1, -1).reshape(s * n, *x.shape[1:])
        members = None if seed is None else slice(seed * n, (seed + 1) * n)
        return self.net(x, members, low_precision).reshape(s, n, *x.shape[1:-1], 1)


LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
INITS = ("pytorch", "edac")


@torch.no_grad()
def init_edac(net: EnsembleMLP, output_bound: float, hidden_fan_out: bool) -> None:
    """The DR-SAC authors' EDAC-style initialisation of a critic or actor network, in place.

    Hidden-layer biases 0.1; the output layer's weight and bias U(-output_bound, output_bound)
    (3e-3 for the critics, 1e-3 for the actor's mean and log-std heads). ``hidden_fan_out`` draws the
    hidden weights as the authors' vectorized critic does: PyTorch's kaiming-uniform applied to an
    ``[in, out]`` tensor takes its fan-in from the second axis, so the bound is 1/sqrt(out), not
    1/sqrt(in) (their actor's ``nn.Linear`` layers keep 1/sqrt(in), this class's default).
    """
    for layer in net.layers[:-1]:
        if hidden_fan_out:
            bound = 1.0 / math.sqrt(layer.weight.shape[-1])
            layer.weight.uniform_(-bound, bound)
        layer.bias.fill_(0.1)
    net.layers[-1].weight.uniform_(-output_bound, output_bound)
    net.layers[-1].bias.uniform_(-output_bound, output_bound)


class TanhGaussianActor(nn.Module):
    """pi(a|s): a = tanh(mu + sigma * eps), the reparameterized squashed Gaussian of SAC, one per seed.

    The trunk's output holds the mean and the log-std heads side by side; the log-std is clamped to
    [log_std_min, LOG_STD_MAX].
    """

    def __init__(
        self, obs_dim: int, act_dim: int, hidden: int, hidden_layers: int, seeds: int = 1,
        log_std_min: float = LOG_STD_MIN,
    ) -> None:
        super().__init__()
        self.trunk = EnsembleMLP(obs_dim, 2 * act_dim, hidden, hidden_layers, seeds)
        self.act_dim = act_dim
        self.log_std_min = log_std_min

    def forward(
        self, obs: torch.Tensor, eps: torch.Tensor, members: slice | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """a ~ pi(.|s) from standard-normal noise ``eps`` with its log-probability: ``[S, B, A]``, ``[S, B, 1]``."""
        mu, log_std = self.trunk(obs, members).chunk(2, dim=-1)
        log_std = log_std.clamp(self.log_std_min, LOG_STD_MAX)
        pre_tanh = mu + log_std.exp() * eps
        action = torch.tanh(pre_tanh)
        # log N(pre_tanh; mu, sigma) - sum log(1 - tanh^2), the latter in its stable form
        log_prob = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1, keepdim=True)
        log_prob = log_prob - (2 * (math.log(2) - pre_tanh - F.softplus(-2 * pre_tanh))).sum(-1, keepdim=True)
        return action, log_prob

    def mean_action(self, obs: torch.Tensor) -> torch.Tensor:
        mu, _ = self.trunk(obs).chunk(2, dim=-1)
        return torch.tanh(mu)


class TransitionVAE(nn.Module):
    """Conditional VAE of the nominal transition: q(z|s,a,s') and a decoder (s,a,z) -> s' (eq. 28)."""

    def __init__(self, obs_dim: int, act_dim: int, latent_dim: int, hidden: int, hidden_layers: int) -> None:
        super().__init__()
        self.encoder = mlp(2 * obs_dim + act_dim, 2 * latent_dim, hidden, hidden_layers)
        self.decoder = mlp(obs_dim + act_dim + latent_dim, obs_dim, hidden, hidden_layers)
        self.latent_dim = latent_dim

    def loss(self, batch: Batch, generator: torch.Generator | None = None) -> torch.Tensor:
        """``||s' - s'_hat||^2 + KL(q(z|s,a,s') || N(0, I))``, batch mean (eq. 28)."""
        s, a, s_next = batch.observations, batch.actions, batch.next_observations
        mu, logvar = self.encoder(torch.cat([s, a, s_next], -1)).chunk(2, dim=-1)
        logvar = logvar.clamp(-10.0, 10.0)
        eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)
        z = mu + (0.5 * logvar).exp() * eps
        recon = self.decoder(torch.cat([s, a, z], -1))
        recon_loss = (recon - s_next).pow(2).sum(-1)
        kl = 0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar).sum(-1)
        return (recon_loss + kl).mean()

    def sample_next(
        self, obs: torch.Tensor, act: torch.Tensor, m: int, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """m next states per (s, a) from the decoder with z ~ N(0, I): ``[B, m, S]``.

        The first decoder layer is linear in [s, a, z], so its (s, a) part is computed once per
        row and broadcast over the m latent draws.
        """
        first = self.decoder[0]
        assert isinstance(first, nn.Linear)
        b = obs.shape[0]
        sa_dim = obs.shape[-1] + act.shape[-1]
        w_sa, w_z = first.weight[:, :sa_dim], first.weight[:, sa_dim:]
        h_sa = torch.cat([obs, act], -1) @ w_sa.T + first.bias  # [B, H]
        z = torch.randn((b, m, self.latent_dim), generator=generator, dtype=obs.dtype, device=obs.device)
        h = h_sa.unsqueeze(1) + z @ w_z.T  # [B, m, H]
        return self.decoder[1:](h)  # [B, m, S]


class TransitionVAEMeans(TransitionVAE):
    """The same VAE with the loss and encoder of the DR-SAC authors' code.

    Three differences from :class:`TransitionVAE`, nothing else: the reconstruction error and the KL
    are means over their dimensions (``mse(s', s'_hat) + mean_k KL_k``), which weighs the KL by
    ``obs_dim / latent_dim`` relative to the sums of eq. 28 (3/5 on Pendulum); the encoder has no
    activation after its last hidden layer; log-variance is not clamped. The decoder, and so every
    sample, is computed the same way.
    """

    def __init__(self, obs_dim: int, act_dim: int, latent_dim: int, hidden: int, hidden_layers: int) -> None:
        super().__init__(obs_dim, act_dim, latent_dim, hidden, hidden_layers)
        layers = list(self.encoder)
        del layers[-2]  # the ReLU between the last hidden layer and the (mu, logvar) heads
        self.encoder = nn.Sequential(*layers)

    def loss(self, batch: Batch, generator: torch.Generator | None = None) -> torch.Tensor:
        """``mean((s' - s'_hat)^2) + mean(KL_k)``: both averaged over the batch and their dimensions."""
        s, a, s_next = batch.observations, batch.actions, batch.next_observations
        mu, logvar = self.encoder(torch.cat([s, a, s_next], -1)).chunk(2, dim=-1)
        eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype, device=mu.device)
        z = mu + (0.5 * logvar).exp() * eps
        recon = self.decoder(torch.cat([s, a, z], -1))
        kl = 0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar)
        return (recon - s_next).pow(2).mean() + kl.mean()


def check_device(device: str) -> None:
    """A ValueError naming the valid devices unless ``device`` is "cpu", or a CUDA device present here."""
    count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    valid = ["cpu"] + (["cuda"] + [f"cuda:{i}" for i in range(count)] if count else [])
    if device not in valid:
        here = "" if count else " (no CUDA device here)"
        raise ValueError(f"device must be one of {', '.join(valid)}{here}, got {device!r}")


@torch.no_grad()
def polyak_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """target <- tau * source + (1 - tau) * target."""
    torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), tau)


def frozen_copy(module: nn.Module) -> nn.Module:
    """A target network: a deep copy whose parameters take no gradient."""
    import copy

    target = copy.deepcopy(module)
    for p in target.parameters():
        p.requires_grad_(False)
    return target


def save_state(state, f) -> None:
    """``torch.save(state, f)`` such that equal states give equal bytes: strings interned and
    containers rebuilt first (pickle stores an object met twice once, by identity, and a loaded
    state's strings are other objects than the code's own), tensors as they are."""
    torch.save(_canonical(state), f)


def _canonical(x):
    if isinstance(x, str):
        return sys.intern(x)
    if isinstance(x, dict):
        return {_canonical(k): _canonical(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)) and type(x) in (list, tuple):
        return type(x)(_canonical(v) for v in x)
    return x
