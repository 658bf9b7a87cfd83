"""Several seeds trained as one model: the seed axis of SAC and DR-SAC, in one place.

Every vectorized network carries a leading seed axis S (an ensemble of S members, or S x n for the
critics, seed-major), each seed with its own initialization, random generator and optimizer state;
the losses are per seed, ``[S]``, and summed before a backward pass, so that no gradient crosses
seeds. Training seeds 0..4 together gives, seed by seed, exactly the numbers of training each alone;
``member(i)`` takes one seed out as a single-seed model. Networks that gain nothing from stacking
(DR-SAC's generative model) are kept one module per seed and looped over.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import asdict

import numpy as np
import torch
from torch import nn

from robustbench_rl.algorithms.common import Batch
from robustbench_rl.algorithms.protocol import AlgorithmDefaults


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


class SeedStack(AlgorithmDefaults):
    """An algorithm for one seed or several at once, its networks stacked along a leading seed axis.

    A subclass builds its networks in :meth:`_networks` (vectorized, for ``n`` seeds) and
    :meth:`_per_seed_networks` (one module per seed), names its target networks, stacked tensors
    and optimizers in ``_targets``, ``_stacked_tensors`` and ``self.optimizers``, and counts
    ``self.step``; this class gives it the seed axis: initialization, noise, batches, metrics,
    ``member`` and checkpoints.
    """

    _targets: tuple[str, ...] = ()  # vectorized copies of vectorized networks (target networks)
    _stacked_tensors: tuple[str, ...] = ()  # parameters with a leading seed axis, outside any module
    dtype: torch.dtype = torch.float32  # of the noise drawn (float64 where a model runs in double precision)
    optimizers: dict[str, torch.optim.Optimizer]
    step: int

    def __init__(self, seed: int | Sequence[int]) -> None:
        self.seeds = (int(seed),) if isinstance(seed, (int, np.integer)) else tuple(int(s) for s in seed)
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must be distinct and at least one, got {self.seeds}")
        self.seed = self.seeds[0]
        self.generators = [torch.Generator().manual_seed(s) for s in self.seeds]

    @property
    def n_seeds(self) -> int:
        return len(self.seeds)

    def _networks(self, n_seeds: int) -> dict[str, nn.Module | None]:
        raise NotImplementedError

    def _per_seed_networks(self) -> dict[str, nn.Module]:
        return {}

    def _stack_networks(self) -> None:
        """Build every network: each seed's exactly as if it were trained alone, then stacked."""
        members = []
        with torch.random.fork_rng(devices=[]):
            for s in self.seeds:
                torch.manual_seed(s)
                members.append((self._networks(1), self._per_seed_networks()))
            nets = members[0][0] if self.n_seeds == 1 else self._networks(self.n_seeds)
        for name, net in nets.items():
            if self.n_seeds > 1 and net is not None:
                with torch.no_grad():
                    for pname, p in net.named_parameters():
                        p.copy_(torch.cat([m[0][name].get_parameter(pname) for m in members]))
            setattr(self, name, net)
        self._vectorized = tuple(nets)
        self._per_seed = tuple(members[0][1])
        for name in self._per_seed:
            setattr(self, name, nn.ModuleList(m[1][name] for m in members))

    def noise(self, shape: tuple[int, ...], seed: int | None = None) -> torch.Tensor:
        """Standard-normal noise ``[S, *shape]``, each seed's from its own generator (or ``[1, *shape]``)."""
        gens = self.generators if seed is None else [self.generators[seed]]
        return torch.stack([torch.randn(shape, generator=g, dtype=self.dtype) for g in gens])

    def seed_batch(self, batch: Batch) -> Batch:
        """A batch with its seed axis: ``[B, .]`` (one seed) becomes ``[1, B, .]``; ``[S, B, .]`` stays."""
        if batch.observations.dim() == 2:
            if self.n_seeds != 1:
                raise ValueError(f"a model of {self.n_seeds} seeds takes batches [S, B, .], one per seed")
            return Batch(*(x.unsqueeze(0) for x in batch))
        return batch

    def report(self, metrics: dict[str, torch.Tensor]) -> dict[str, float] | list[dict[str, float]]:
        """Per-seed metrics ``[S]`` as floats: one dict for one seed, a list of dicts for several."""
        values = torch.stack([v.detach().reshape(self.n_seeds).float() for v in metrics.values()]).T.tolist()
        per_seed = [dict(zip(metrics, row)) for row in values]
        return per_seed[0] if self.n_seeds == 1 else per_seed

    # -- one seed out of several --------------------------------------------------------------------
    def member(self, i: int) -> SeedStack:
        """Seed ``seeds[i]`` as a single-seed model: its slices of every network and optimizer state."""
        single = type(self)(self.obs_dim, self.act_dim, self.config, seed=self.seeds[i])
        n = self.n_seeds
        pairs: list[tuple[torch.Tensor, torch.Tensor, bool]] = []  # (ours, its, sliced)
        with torch.no_grad():
            for name in (*self._vectorized, *self._targets):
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
            for name in self._stacked_tensors:
                ours, its = getattr(self, name), getattr(single, name)
                its.copy_(ours[i : i + 1])
                pairs.append((ours, its, True))
        by_param = {id(p): (q, sliced) for p, q, sliced in pairs}
        for name, opt in self.optimizers.items():
            its_opt = single.optimizers[name]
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

    def _copy_counters(self, single: SeedStack) -> None:
        single.step = self.step

    # -- checkpoints --------------------------------------------------------------------------------
    def _modules(self) -> dict[str, nn.Module | torch.optim.Optimizer | None]:
        return {**{name: getattr(self, name) for name in (*self._vectorized, *self._per_seed, *self._targets)},
                **self.optimizers}

    def state_dict(self) -> dict:
        state = {k: m.state_dict() for k, m in self._modules().items() if m is not None}
        state.update({name: getattr(self, name).detach().clone() for name in self._stacked_tensors})
        state["step"] = self.step
        state["seeds"] = list(self.seeds)
        state["generators"] = [g.get_state() for g in self.generators]
        state["config"] = asdict(self.config)
        return state

    def policy_state_dict(self) -> dict:
        """The state without the optimizers and the target networks, which ``act`` never uses."""
        state = self.state_dict()
        for name in (*self.optimizers, *self._targets):
            state.pop(name, None)
        return state

    def load_policy_state_dict(self, state: dict) -> None:
        self._load(state, skip=(*self.optimizers, *self._targets))

    def load_state_dict(self, state: dict) -> None:
        self._load(state)

    def _load(self, state: dict, skip: tuple[str, ...] = ()) -> None:
        """Restore ``state`` (``state_dict``'s, less the modules in ``skip``)."""
        if len(state["seeds"]) != self.n_seeds:
            raise ValueError(f"checkpoint holds {len(state['seeds'])} seeds, this model {self.n_seeds}")
        state = copy.deepcopy(state)  # optimizers keep the loaded tensors: never alias the caller's
        for k, m in self._modules().items():
            if m is not None and k not in skip:
                m.load_state_dict(state[k])
        with torch.no_grad():
            for name in self._stacked_tensors:
                getattr(self, name).copy_(state[name])
        self.step = int(state["step"])
        for g, s in zip(self.generators, state["generators"]):
            g.set_state(s)
