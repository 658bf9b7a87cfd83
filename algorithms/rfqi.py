r"""RFQI: robust fitted Q iteration with a total-variation uncertainty set (Panaganti et al. 2022).

For a TV ball of radius :math:`\rho` around the nominal next-state distribution :math:`p^0`, and
values with :math:`\inf_s V(s) = 0`, the worst-case expectation has the dual used by RFQI

.. math::
    \inf_{TV(p, p^0) \le \rho} E_p[V] = \sup_{\eta \in \mathbb R}\ E_{p^0}\big[-(\eta - V(s'))_+\big] + (1 - \rho)\,\eta ,

the sup attained at the :math:`(1 - \rho)`-quantile of V under :math:`p^0`. RFQI fits one function
:math:`\eta_\theta(s, a)` (a 64-64 MLP, fresh at every update as in the public code) by ``dual_steps``
Adam steps on the batch mean of :func:`tv_dual_objective`, with :math:`V(s')` the FQI value
(:mod:`algorithms.fqi`) of the sampled next state, evaluated once. The critic target is

.. math::
    y = r + \gamma (1 - d) \big( -(\eta(s,a) - V(s'))_+ + (1 - \rho)\,\eta(s,a) \big), \qquad
    \eta(s,a) \in [0, 1 / (\rho (1 - \gamma))] \ \text{(clipped)} .

Unlike the public code, eta has shape ``[B, 1]`` like V (the public ``[B]`` broadcasts to ``[B, B]`` and
fits every pair of rows) and the robust target is masked on terminal transitions. The clip at 0 keeps the
paper's behaviour where V(s') < 0 (negative rewards, e.g. Pendulum): the per-(s, a) optimum is then eta = 0,
where the bracket is V(s') itself, the nominal value (the dual assumes a state of value 0 below all others).

Speed: 1000 dual steps on a 64-64 MLP are bound by per-op overhead and small matmuls, so :class:`EtaNetwork` does
them with a hand-written forward/backward into preallocated buffers and Adam's update on one flat
parameter vector: the same floating-point operations as autograd + ``torch.optim.Adam`` (the tests check
that the two agree), about 3x faster. V(s') is computed once per update, outside the dual loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from robustbench_rl.algorithms.common import Batch
from robustbench_rl.algorithms.fqi import FQI, FQIConfig


def tv_dual_objective(v_next: torch.Tensor, eta: torch.Tensor, rho: float) -> torch.Tensor:
    """The TV dual's integrand ``-(eta - V)_+ + (1 - rho) eta``, elementwise (torch broadcasting only).

    Its mean over equally likely samples of V is, for every eta, at most the TV-robust value; RFQI
    calls it with v_next and eta both ``[B, 1]``.
    """
    return -(eta - v_next).clamp(min=0) + (1.0 - rho) * eta


@torch.no_grad()
def tv_robust_value_exact(
    v_next: torch.Tensor, rho: float, eta_max: float | None = None, eta_min: float | None = None
) -> torch.Tensor:
    """max over eta in [eta_min, eta_max] of the mean of :func:`tv_dual_objective` per row: ``[B, m] -> [B]``.

    With sorted values v_(1) <= ... <= v_(m), the mean F(eta) is concave and piecewise linear, with
    slope (1 - rho) - #{v_j < eta} / m between kinks. It is maximal at eta* = v_(k),
    k = max(ceil((1 - rho) m), 1), the (1 - rho)-quantile, where

        F(eta*) = (1/m) sum_{j <= k} v_(j) + (1 - rho - k/m) v_(k),

    the integral of V over the lowest (1 - rho) of the probability mass: the worst case moves mass rho
    from the highest values to a state of value 0 (the paper's inf V = 0; the tests check it against
    that primal, solved as an LP). On a bounded interval the maximum of the
    concave F is at eta* clipped to it (RFQI's interval is [0, 1 / (rho (1 - gamma))]; None: unbounded).
    """
    if not 0.0 < rho <= 1.0:
        raise ValueError(f"rho must be in (0, 1], got {rho}")
    v = v_next.to(torch.float64)
    m = v.shape[-1]
    k = max(math.ceil((1.0 - rho) * m), 1)  # an exact integer (1-rho) m makes v_(k) and v_(k+1) both optimal
    eta = v.sort(dim=-1).values[..., k - 1 : k]  # [B, 1]
    eta = eta.clamp(min=eta_min, max=eta_max) if eta_min is not None or eta_max is not None else eta
    return tv_dual_objective(v, eta, rho).mean(-1).to(v_next.dtype)


def _dual_grads(b: int, rho: float, dtype: torch.dtype, device: torch.device | str = "cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """d loss / d eta_b of loss = -mean_b tv_dual_objective, where eta_b >= v_b and where eta_b < v_b.

    That is (1 - (1 - rho)) / B and -(1 - rho) / B, rounded as autograd rounds them (1/B, times
    (1 - rho), summed in ``dtype``). Rounding matters: at the optimum the bias's gradient is a sum of
    B such terms that nearly cancel, and one ulp there sends Adam elsewhere on the flat maximum.
    """
    unit = torch.ones((), dtype=dtype, device=device) / b
    scaled = unit * (1.0 - rho)
    return unit - scaled, -scaled


class EtaNetwork(nn.Module):
    """eta_theta(s, a): an MLP ``[S+A] -> hidden -> hidden -> 1`` with its own Adam state, fitted by hand.

    Parameters live in one flat buffer (views W1 ``[in, H]``, b1, W2 ``[H, H]``, b2, w3 ``[H, 1]``, b3;
    weights stored in-by-out as in ``EnsembleLinear``), Adam's moments in two more, so
    ``state_dict()`` holds the whole dual state. :meth:`as_module` returns the same function as a
    plain ``nn.Sequential`` (for checks against autograd).
    """

    def __init__(self, in_dim: int, hidden: int) -> None:
        super().__init__()
        self.in_dim, self.hidden = in_dim, hidden
        self.shapes = [(in_dim, hidden), (hidden,), (hidden, hidden), (hidden,), (hidden, 1), (1,)]
        self.fan_in = [in_dim, in_dim, hidden, hidden, hidden, hidden]
        n = sum(math.prod(s) for s in self.shapes)
        self.register_buffer("params", torch.zeros(n))
        self.register_buffer("exp_avg", torch.zeros(n))
        self.register_buffer("exp_avg_sq", torch.zeros(n))
        self.register_buffer("adam_step", torch.zeros((), dtype=torch.int64))
        self.reset()

    def _views(self, flat: torch.Tensor) -> list[torch.Tensor]:
        out, i = [], 0
        for shape in self.shapes:
            size = math.prod(shape)
            out.append(flat[i : i + size].view(shape))
            i += size
        return out

    @torch.no_grad()
    def reset(self, generator: torch.Generator | None = None) -> None:
        """nn.Linear's init (U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weights and biases) and a fresh Adam."""
        for view, fan_in in zip(self._views(self.params), self.fan_in):
            bound = 1.0 / math.sqrt(fan_in)
            view.uniform_(-bound, bound, generator=generator)
        self.exp_avg.zero_()
        self.exp_avg_sq.zero_()
        self.adam_step.zero_()

    def forward(self, sa: torch.Tensor) -> torch.Tensor:
        w1, b1, w2, b2, w3, b3 = self._views(self.params)
        h = torch.addmm(b1, sa, w1).relu()
        h = torch.addmm(b2, h, w2).relu()
        return torch.addmm(b3, h, w3)  # [B, 1]

    def as_module(self) -> nn.Sequential:
        """A copy as ``Linear-ReLU-Linear-ReLU-Linear`` (weights transposed to nn.Linear's layout)."""
        net = nn.Sequential(
            nn.Linear(self.in_dim, self.hidden), nn.ReLU(), nn.Linear(self.hidden, self.hidden), nn.ReLU(),
            nn.Linear(self.hidden, 1),
        )
        w1, b1, w2, b2, w3, b3 = self._views(self.params)
        with torch.no_grad():
            for layer, w, b in zip(net[::2], (w1, w2, w3), (b1, b2, b3)):
                layer.weight.copy_(w.T)
                layer.bias.copy_(b)
        return net

    @torch.no_grad()
    def fit(
        self,
        sa: torch.Tensor,
        v_next: torch.Tensor,
        rho: float,
        steps: int,
        lr: float,
        eps: float,
        betas: tuple[float, float] = (0.9, 0.999),
    ) -> None:
        """``steps`` Adam steps maximizing ``mean_b tv_dual_objective(v_next_b, eta(sa_b), rho)``.

        sa ``[B, S+A]``, v_next ``[B, 1]`` (computed once by the caller).

        The loss -mean(objective) has d loss / d eta_b = (1[eta_b >= v_b] - (1 - rho)) / B (the
        subgradient autograd takes for ``clamp(min=0)``); the rest is the chain rule through the two
        ReLU layers, then Adam with bias correction exactly as ``torch.optim.Adam`` (single-tensor path).
        """
        if sa.dim() != 2 or v_next.shape != (sa.shape[0], 1):
            raise ValueError(f"expected sa [B, in] and v_next [B, 1], got {tuple(sa.shape)} and {tuple(v_next.shape)}")
        b, hid = sa.shape[0], self.hidden
        w1, b1, w2, b2, w3, b3 = self._views(self.params)
        grad = torch.empty_like(self.params)
        dw1, db1, dw2, db2, dw3, db3 = self._views(grad)
        m, v = self.exp_avg, self.exp_avg_sq
        denom = torch.empty_like(self.params)
        # every intermediate preallocated: fresh 256 KB tensors per op cost more than the op itself here
        h1, h2, g1, g2, tmp = (sa.new_empty(b, hid) for _ in range(5))
        eta, g_eta = sa.new_empty(b, 1), sa.new_empty(b, 1)
        above_v = torch.empty(b, 1, dtype=torch.bool, device=sa.device)
        sa_t = sa.T.contiguous()
        v_next = v_next.contiguous()
        above, below = _dual_grads(b, rho, sa.dtype, sa.device)
        beta1, beta2 = betas
        relu_backward = torch.ops.aten.threshold_backward.grad_input  # grad where h > 0, else 0
        t = int(self.adam_step)
        for _ in range(steps):
            torch.addmm(b1, sa, w1, out=h1).relu_()
            torch.addmm(b2, h1, w2, out=h2).relu_()
            torch.addmm(b3, h2, w3, out=eta)
            torch.where(torch.ge(eta, v_next, out=above_v), above, below, out=g_eta)  # [B, 1]
            torch.mm(h2.T, g_eta, out=dw3)
            torch.sum(g_eta, 0, out=db3)
            relu_backward(torch.mul(g_eta, w3.T, out=tmp), h2, 0, grad_input=g2)  # [B, H]
            torch.mm(h1.T, g2, out=dw2)
            torch.sum(g2, 0, out=db2)
            relu_backward(torch.mm(g2, w2.T, out=tmp), h1, 0, grad_input=g1)
            torch.mm(sa_t, g1, out=dw1)
            torch.sum(g1, 0, out=db1)
            t += 1
            m.lerp_(grad, 1.0 - beta1)
            v.mul_(beta2).addcmul_(grad, grad, value=1.0 - beta2)
            torch.sqrt(v, out=denom).div_(math.sqrt(1.0 - beta2**t)).add_(eps)
            self.params.addcdiv_(m, denom, value=-lr / (1.0 - beta1**t))
        self.adam_step.fill_(t)


@dataclass(frozen=True)
class RFQIConfig(FQIConfig):
    rho: float = 0.5  # TV radius; the paper sets it to the env's delta
    dual_steps: int = 1000  # Adam steps of eta per update (Table 6: 5, 10, 100, 1000)
    dual_lr: float = 3e-4
    dual_eps: float = 1e-6
    dual_hidden: int = 64  # eta network: two hidden layers of this width
    reset_dual: bool = True  # rebuild eta (and its Adam) at every update, as the public code; False: warm start

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.state_filter:
            raise ValueError("state_filter is FQI's (PQL-BCQ's) next-state filter: RFQI's target has none")
        if not 0.0 < self.rho <= 1.0:
            raise ValueError(f"rho must be in (0, 1], got {self.rho}")
        if self.dual_steps < 0 or self.dual_hidden < 1:
            raise ValueError("dual_steps must be >= 0 and dual_hidden >= 1")
        if not (self.dual_lr > 0 and self.dual_eps > 0):
            raise ValueError("dual_lr and dual_eps must be > 0")

    @property
    def eta_max(self) -> float:
        """1 / (rho (1 - gamma)), the public code's upper clip of eta."""
        return 1.0 / (self.rho * (1.0 - self.gamma))


class RFQI(FQI):
    """FQI with the TV-robust target; per update: VAE step, V(s') once, eta fit, critic and actor steps."""

    name = "rfqi"
    config: RFQIConfig

    def _build_extra(self) -> None:
        self.eta_net = EtaNetwork(self.obs_dim + self.act_dim, self.config.dual_hidden)

    def fit_eta(self, observations: torch.Tensor, actions: torch.Tensor, v_next: torch.Tensor) -> torch.Tensor:
        """Fit eta(s, a) to the batch (fresh or warm) and return it, not yet clipped: ``[B, 1]``."""
        c = self.config
        if c.reset_dual:
            self.eta_net.reset(self.generator)
        sa = torch.cat([observations, actions], -1)
        self.eta_net.fit(sa, v_next, c.rho, c.dual_steps, c.dual_lr, c.dual_eps)
        with torch.no_grad():
            return self.eta_net(sa)

    def q_target(self, batch: Batch) -> tuple[torch.Tensor, dict[str, float]]:
        """y = r + gamma (1 - terminated) (-(eta(s,a) - V(s'))_+ + (1 - rho) eta(s,a)), all ``[B, 1]``."""
        c = self.config
        v_next = self.next_state_value(batch.next_observations)  # [B, 1]
        eta_raw = self.fit_eta(batch.observations, batch.actions, v_next)  # [B, 1]
        with torch.no_grad():
            eta = eta_raw.clamp(0.0, c.eta_max)
            robust = tv_dual_objective(v_next, eta, c.rho)
            assert robust.shape == v_next.shape == batch.rewards.shape, "eta, V(s') and r must all be [B, 1]"
            target = batch.rewards + c.gamma * (1.0 - batch.terminals) * robust
            dual_loss = -tv_dual_objective(v_next, eta_raw, c.rho).mean()
        return target, {
            "train/nominal_value": v_next.mean().item(),
            "train/dual_value": robust.mean().item(),
            "train/dual_loss": dual_loss.item(),
            "train/eta_mean": eta.mean().item(),
        }

    def _networks(self) -> list[nn.Module]:
        return [*super()._networks(), self.eta_net]

    def _modules(self):
        return {**super()._modules(), "eta_net": self.eta_net}
