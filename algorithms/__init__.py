"""The project's algorithms and one registry of every algorithm the suite can train.

An algorithm is a class ``(obs_dim, act_dim, config, seed)`` that satisfies the contract of
:mod:`algorithms.protocol` (``update``, ``act``, ``state_dict`` / ``load_state_dict``, ``step`` and
the optional capabilities). Its config is a frozen dataclass; the suite fills the fields it has from
the env's preset and the user's flags.

Installed packages add algorithms through the entry-point group ``robustbench_rl.algorithms``
(:class:`Registry`): ``train``, ``sweep``, ``report`` and the run store then treat them as their own.
"""

from __future__ import annotations

import dataclasses
import re
import sys
from collections.abc import Iterator, Mapping
from dataclasses import dataclass

from robustbench_rl.algorithms.d3rlpy_algos import BASELINES, CONFIGS, CQL, DDPG, CQLConfig, D3RLPyAlgorithm, DDPGConfig
from robustbench_rl.algorithms.dr_sac import DRSAC, DRSACConfig
from robustbench_rl.algorithms.fast_dr_sac import FastDRSAC  # noqa: F401  (registers DR-SAC's fast layer)
from robustbench_rl.algorithms.fast_sac import FastSAC  # noqa: F401  (registers SAC's fast layer)
from robustbench_rl.algorithms.fqi import FQI, FQIConfig
from robustbench_rl.algorithms.protocol import missing_members
from robustbench_rl.algorithms.rfqi import RFQI, RFQIConfig
from robustbench_rl.algorithms.sac import SAC, SACConfig


@dataclass(frozen=True)
class AlgoSpec:
    """One registry entry: an algorithm class and its config dataclass, and how the suite builds the
    config (:func:`robustbench_rl.training.build_config`): the config's defaults, the ``preset_fields``
    from the env's preset (names of the preset's fields: ``lr``, ``batch_size``, ``hidden_layers``,
    ...), the radius into the config's ``radius_field`` where ``robust``, the user's
    ``--option`` values, then the ``fixed`` fields."""

    name: str  # lowercase letters, digits and hyphens: it names run directories
    cls: type
    config_cls: type
    robust: bool  # takes an uncertainty radius (delta)
    description: str
    fixed: tuple[tuple[str, object], ...] = ()  # config fields this entry pins (e.g. accurate=True)
    preset_fields: tuple[str, ...] = ()  # config fields the suite fills from the env's preset
    seed_vectorized: bool = False  # cls(..., seed=[s0, s1, ...]) trains the seeds as one model (member(i))
    radius_field: str = "delta"  # the config field that takes the radius where robust (RFQI's TV radius: rho)


SAC_FIELDS = ("hidden_layers", "lr", "n_critics", "batch_size", "backend", "weight_decay", "init", "log_std_min",
              "critic_loss_scale", "max_action")
DRSAC_FIELDS = SAC_FIELDS + ("dual_lr", "latent_dim", "vae_lr", "vae_pretrain_steps", "n_next_samples",
                             "generative_model", "dual_log_bound", "vae_hidden_layers")

PLUGIN_GROUP = "robustbench_rl.algorithms"
NAME = re.compile(r"[a-z][a-z0-9]*(-[a-z0-9]+)*")


class UnknownAlgorithm(KeyError):
    """A name the registry does not hold; the message says why (a plugin left out) or lists the names."""

    def __str__(self) -> str:
        return str(self.args[0])


class Registry(Mapping):
    """Every algorithm by name: the built-in ones (:meth:`register`), then those of installed packages.

    A package declares its algorithms in the entry-point group ``robustbench_rl.algorithms``, each
    entry point named after its algorithm and loading to an :class:`AlgoSpec` or to a function
    returning one. They are loaded on the registry's first use, once per process. An entry point that
    fails to load, breaks the contract (:func:`algorithms.protocol.missing_members`) or takes a name
    already taken is left out with one warning line on stderr naming its package and entry point;
    :attr:`unavailable` keeps that line under the name (unless the name is taken by another algorithm).
    """

    def __init__(self) -> None:
        self._builtin: dict[str, AlgoSpec] = {}
        self._all: dict[str, AlgoSpec] | None = None  # built-in + plugins, once loaded
        self._packages: dict[str, tuple[str, str]] = {}
        self._unavailable: dict[str, str] = {}

    def register(self, spec: AlgoSpec) -> AlgoSpec:
        """Add a built-in algorithm; a duplicate name or a class that breaks the contract is refused."""
        if spec.name in self._builtin:
            raise ValueError(f"algorithm '{spec.name}' is already registered")
        missing = missing_members(spec.cls)
        if missing:
            raise ValueError(f"algorithm '{spec.name}': {spec.cls.__name__} lacks {', '.join(missing)}")
        if spec.robust and spec.radius_field not in {f.name for f in dataclasses.fields(spec.config_cls)}:
            raise ValueError(f"algorithm '{spec.name}' is robust, and {spec.config_cls.__name__} has no field "
                             f"'{spec.radius_field}' for its radius")
        self._builtin[spec.name] = spec
        self.forget_plugins()  # loaded again on next use, this name among the taken ones
        return spec

    def forget_plugins(self) -> None:
        """Load the entry points again on next use (after the installed packages changed)."""
        self._all, self._packages, self._unavailable = None, {}, {}

    @property
    def unavailable(self) -> Mapping[str, str]:
        """The names of plugins left out, each with the one line that says why."""
        self._load()
        return self._unavailable

    def package(self, name: str) -> tuple[str, str] | None:
        """(distribution, version) of the package that added algorithm ``name``; None for a built-in."""
        self._load()
        return self._packages.get(name)

    def __getitem__(self, name: str) -> AlgoSpec:
        algorithms = self._load()
        if name in algorithms:
            return algorithms[name]
        raise UnknownAlgorithm(self._unavailable.get(name)
                               or f"unknown algorithm '{name}'; valid: {', '.join(sorted(algorithms))}")

    def __iter__(self) -> Iterator[str]:
        return iter(self._load())

    def __len__(self) -> int:
        return len(self._load())

    def _load(self) -> dict[str, AlgoSpec]:
        if self._all is not None:
            return self._all
        from importlib.metadata import entry_points

        self._all = dict(self._builtin)  # first: a plugin's import that reads the registry sees the built-ins
        found = entry_points(group=PLUGIN_GROUP)
        for ep in sorted(found, key=lambda e: (e.name, e.dist.name if e.dist else "")):
            dist = (ep.dist.name, ep.dist.version) if ep.dist else ("?", "?")
            try:
                loaded = ep.load()
                spec = loaded if isinstance(loaded, AlgoSpec) else loaded()
                problem = self._problem(ep.name, spec)
            except Exception as e:  # whatever a third-party import raises, the other algorithms stay
                problem = f"failed to load: {type(e).__name__}: {' '.join(str(e).split())}"
            if problem is None:
                self._all[spec.name] = spec
                self._packages[spec.name] = dist
                continue
            line = (f"algorithm plugin '{ep.name}' (entry point '{ep.name} = {ep.value}' in group {PLUGIN_GROUP} of "
                    f"package {dist[0]} {dist[1]}) {problem}; it is left out")
            if ep.name not in self._all:
                self._unavailable.setdefault(ep.name, line)
            sys.stderr.write(f"warning: {line}\n")
            sys.stderr.flush()
        return self._all

    def _problem(self, name: str, spec) -> str | None:
        """Why the entry point ``name`` loading to ``spec`` cannot join the registry; None if it can."""
        if not isinstance(spec, AlgoSpec):
            return f"loads {type(spec).__name__}, not an AlgoSpec (algorithms.AlgoSpec) nor a function returning one"
        if spec.name != name:
            return f"loads algorithm '{spec.name}': an entry point is named after its algorithm"
        if not NAME.fullmatch(name):
            return "has a name other than lowercase letters, digits and single hyphens (it names run directories)"
        if name in self._builtin:
            return f"clashes with the built-in algorithm '{name}': rename it in the package's entry points"
        if name in self._all:
            other = self._packages[name]
            return f"clashes with algorithm '{name}' of package {other[0]} {other[1]}"
        missing = missing_members(spec.cls)
        if missing:
            return (f"has a class {spec.cls.__name__} without the contract's {', '.join(missing)} "
                    f"(algorithms.protocol.Algorithm; AlgorithmDefaults gives the optional ones)")
        if not dataclasses.is_dataclass(spec.config_cls):
            return f"has a config class {spec.config_cls.__name__} that is not a dataclass"
        if spec.robust and spec.radius_field not in {f.name for f in dataclasses.fields(spec.config_cls)}:
            return (f"is robust, and its config class {spec.config_cls.__name__} has no field "
                    f"'{spec.radius_field}' for the radius (AlgoSpec.radius_field names it)")
        return None


ALGORITHMS = Registry()
register = ALGORITHMS.register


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
D3RLPY_FIELDS = ("hidden_layers", "batch_size")
register(AlgoSpec("cql", CQL, CQLConfig, False, "CQL from d3rlpy (Kumar et al. 2020)", preset_fields=D3RLPY_FIELDS))
register(AlgoSpec("ddpg", DDPG, DDPGConfig, False, "DDPG from d3rlpy, trained offline", preset_fields=D3RLPY_FIELDS))
register(AlgoSpec("fqi", FQI, FQIConfig, False, "FQI (BCQ-based, Panaganti et al. 2022); the paper preset runs the authors' PQL-BCQ"))
register(AlgoSpec("rfqi", RFQI, RFQIConfig, True, "RFQI: TV-robust FQI, eta network fitted per (s, a); radius rho = delta",
                  radius_field="rho"))
# the other d3rlpy baselines (algorithms.d3rlpy_algos.BASELINES): d3rlpy's defaults, the preset's width and batch size
for baseline in BASELINES:
    if baseline.name not in ("cql", "ddpg"):
        register(AlgoSpec(baseline.name, D3RLPyAlgorithm, CONFIGS[baseline.name], False,
                          f"{baseline.description}, from d3rlpy", preset_fields=D3RLPY_FIELDS))
