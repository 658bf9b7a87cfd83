"""The project's algorithms and one registry of every algorithm the suite can train.

An algorithm is a class ``(obs_dim, act_dim, config, seed)`` that satisfies the contract of
:mod:`algorithms.protocol` (``update``, ``act``, ``state_dict`` / ``load_state_dict``, ``step`` and
the optional capabilities). Its config is a frozen dataclass; the suite fills the fields it has from
the env's preset and the user's flags.
"""

from __future__ import annotations

from dataclasses import dataclass

from algorithms.d3rlpy_algos import CQL, DDPG, CQLConfig, DDPGConfig
from algorithms.dr_sac import DRSAC, DRSACConfig
from algorithms.fqi import FQI, FQIConfig
from algorithms.rfqi import RFQI, RFQIConfig
from algorithms.sac import SAC, SACConfig


@dataclass(frozen=True)
class AlgoSpec:
    name: str
    cls: type
    config_cls: type
    robust: bool  # takes an uncertainty radius (delta)
    description: str
    fixed: tuple[tuple[str, object], ...] = ()  # config fields this entry pins (e.g. accurate=True)
    preset_fields: tuple[str, ...] = ()  # config fields the suite fills from the env's preset
    seed_vectorized: bool = False  # cls(..., seed=[s0, s1, ...]) trains the seeds as one model (member(i))


SAC_FIELDS = ("hidden_layers", "lr", "n_critics", "batch_size", "compile_step", "weight_decay", "init", "log_std_min")
DRSAC_FIELDS = SAC_FIELDS + ("dual_lr", "latent_dim", "vae_lr", "vae_pretrain_steps", "n_next_samples")


ALGORITHMS: dict[str, AlgoSpec] = {}


def register(spec: AlgoSpec) -> AlgoSpec:
    if spec.name in ALGORITHMS:
        raise ValueError(f"algorithm '{spec.name}' is already registered")
    ALGORITHMS[spec.name] = spec
    return spec


register(AlgoSpec("sac", SAC, SACConfig, False, "SAC-N with a V network (SAC-v1), the non-robust baseline",
                  preset_fields=SAC_FIELDS, seed_vectorized=True))
register(AlgoSpec("drsac", DRSAC, DRSACConfig, True, "DR-SAC (Algorithm 1): KL-robust target, VAE, dual network g",
                  preset_fields=DRSAC_FIELDS, seed_vectorized=True))
register(
    AlgoSpec(
        "drsac-accurate", DRSAC, DRSACConfig, True,
        "DR-SAC-Accurate (C.3.1): the KL dual solved per (s, a), no dual network",
        fixed=(("accurate", True),), preset_fields=DRSAC_FIELDS, seed_vectorized=True,
    )
)
register(AlgoSpec("cql", CQL, CQLConfig, False, "CQL from d3rlpy (Kumar et al. 2020)",
                  preset_fields=("hidden_layers", "batch_size")))
register(AlgoSpec("ddpg", DDPG, DDPGConfig, False, "DDPG from d3rlpy, trained offline",
                  preset_fields=("hidden_layers", "batch_size")))
register(AlgoSpec("fqi", FQI, FQIConfig, False, "FQI (BCQ-based, Panaganti et al. 2022), RFQI without the dual"))
register(AlgoSpec("rfqi", RFQI, RFQIConfig, True, "RFQI: TV-robust FQI, eta network fitted per (s, a); radius rho = delta"))
