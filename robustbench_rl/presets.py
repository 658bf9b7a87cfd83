"""Presets: the paper's numbers (Tables 2 and 3, sections C.1 and C.2) and a quick variant, as data.

``paper`` is the settings of the paper; ``quick`` runs the same code paths in minutes on a 2-core
CPU (fewer behavior steps, samples, gradient steps, next-state samples and episodes), and still
learns: on Pendulum its TD3 behavior policy swings the pendulum up and its SAC scores about -220
at the nominal length (a uniform random policy: about -1300; docs/2026-12-16-first-hour.md). Its
Q target bootstraps through time-outs, where the paper preset follows the authors (see ``_quick``).
Nothing else in the project branches on an env's name: every per-env number lives in these tables.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from types import MappingProxyType

PRESET_NAMES = ("quick", "paper")


def _levels(start: float, stop: float, step: float) -> tuple[float, ...]:
    n = int(round((stop - start) / step))
    return tuple(round(start + i * step, 6) for i in range(n + 1))


@dataclass(frozen=True)
class EnvPreset:
    # dataset generation (Table 3)
    behavior: str
    behavior_steps: int
    epsilon: float
    samples: int
    # training (Table 2, section C.1)
    lr: float  # lambda_psi
    dual_lr: float  # lambda_eta
    n_critics: int
    latent_dim: int
    delta: float  # best KL radius of section C.2
    hidden_layers: int  # hidden layers of 256 in actor and critics
    vae_lr: float
    vae_pretrain_steps: int
    n_next_samples: int  # m
    train_steps: MappingProxyType  # algo -> gradient steps
    reward_transform: str | None  # see robustbench_rl.datasets.REWARD_TRANSFORMS
    # evaluation
    episodes: int
    sweep_levels: MappingProxyType  # param -> levels
    batch_size: int = 256
    # the DR-SAC authors' code (config/env/sac/<env>.yaml): its ``max_train_steps`` for a robust run
    # counts the VAE pre-training steps, so DR-SAC's policy steps are this minus vae_pretrain_steps
    robust_max_train_steps: int = 0
    # how gen-data trains the behavior policy and collects (robustbench_rl.datasets.PROTOCOLS)
    data_protocol: str = "authors"
    # the authors' data marks a time-out as done: the Q target then bootstraps from no time-out
    timeouts_as_terminals: bool = True
    # the authors' optimizer, one torch.optim.AdamW per network at PyTorch's default weight decay
    weight_decay: float = 0.01
    # the authors' initialisation (EDAC style, algorithms.common.init_edac) and log-std clamp
    init: str = "edac"
    log_std_min: float = -20.0
    # the V and Q losses' factor on the squared error: the authors' mean squared errors (1); the
    # paper's eqs. 19 and 24 write 1/2 (recorded in paper_values)
    critic_loss_scale: float = 1.0
    # the bound M of the actions the critics, the VAE and g see, [-M, M]: the authors' code works in the
    # env's units (their train_sac.py passes action_space.high)
    max_action: float = 1.0
    # DR-SAC's transition model (algorithms.generative.GENERATIVE_MODELS): "vae_means" is the authors'
    # VAE (mean squared error plus mean KL, no ReLU before the heads, no log-variance clamp); "vae" is
    # eq. 28's sums
    generative_model: str = "vae_means"
    # DR-SAC's g = exp(u): u unclamped as in the authors' code (None), or clamped to [-b, b]
    dual_log_bound: float | None = None
    # hidden layers of 256 in DR-SAC's VAE: the authors' net_layer builds it as the actor and critics
    vae_hidden_layers: int = 2
    # where this preset runs the authors' code's value and the paper states another: field -> the
    # paper's value (the preset's own field holds the code's)
    paper_values: MappingProxyType = field(default_factory=lambda: MappingProxyType({}))
    # SAC's and DR-SAC's implementation of the step (algorithms.sac.SACConfig.backend), the fastest
    # that the equivalence tests pass: "fast-compiled" (one torch.compile graph, a compilation of
    # 10-30 s per process that pays over the paper's 10k+ steps) or "fast" (the quick preset's 1-2k)
    backend: str = "fast-compiled"
    # algorithms of the paper's comparison for this env, the perturbations of its figures, and
    # config options per algorithm (e.g. fewer RFQI dual steps in the quick preset)
    algorithms: tuple[str, ...] = ("sac", "drsac", "fqi", "rfqi", "cql", "ddpg")
    figure_params: tuple[str, ...] = ()
    algo_options: MappingProxyType = field(default_factory=lambda: MappingProxyType({}))
    # the normalized score's references (robustbench_rl.references), {"random": R, "behavior": R} on the
    # nominal env; None: measured by the suite on the dataset's behavior policy and a random policy
    references: MappingProxyType | None = None

    def steps_for(self, algo: str) -> int:
        """Gradient steps of ``algo`` after any pre-training (DR-SAC's VAE steps come on top)."""
        if algo == "drsac" and self.robust_max_train_steps:
            return self.robust_max_train_steps - self.vae_pretrain_steps
        return self.train_steps.get(algo, self.train_steps["default"])


def _m(**kw) -> MappingProxyType:
    return MappingProxyType(dict(kw))


# the paper's V and Q losses (eqs. 19, 24) and VAE loss (eq. 28), where every preset runs the code's
PAPER_LOSSES = {"critic_loss_scale": 0.5, "generative_model": "vae"}  # the paper states no clamp of g

_NOISE_LEVELS = {
    "obs_noise": _levels(0.0, 0.5, 0.05),
    "obs_cauchy": _levels(0.0, 0.5, 0.05),
    "random_action": _levels(0.0, 1.0, 0.1),
}

PAPER = MappingProxyType(
    {
        "pendulum": EnvPreset(
            behavior="td3", behavior_steps=50_000, epsilon=0.5, samples=1_000_000,
            # g's lr: the Pendulum config sets b_lr (read only by the unused per-sample beta optimizer),
            # so g trains at g_lr's default 5e-4; Table 2 says 5e-5
            lr=5e-4, dual_lr=5e-4, n_critics=2, latent_dim=5, delta=0.5, hidden_layers=2,
            vae_lr=5e-5, vae_pretrain_steps=5_000, n_next_samples=200, robust_max_train_steps=15_000,
            max_action=2.0, paper_values=_m(dual_lr=5e-5, **PAPER_LOSSES),
            train_steps=_m(default=10_000, sac=10_000, **{"drsac-accurate": 8_000}),
            reward_transform="pendulum", episodes=50,
            sweep_levels=_m(length=_levels(1.0, 1.6, 0.1), mass=_levels(1.0, 2.4, 0.2),
                            gravity=_levels(1.0, 1.6, 0.1), **_NOISE_LEVELS),
            algorithms=("sac", "drsac", "fqi", "ddpg"),  # RFQI omitted in the paper (C.2)
            figure_params=("length", "mass", "gravity", "obs_cauchy"),
        ),
        "cartpole": EnvPreset(
            behavior="sac", behavior_steps=500_000, epsilon=0.5, samples=1_000_000,
            lr=3e-4, dual_lr=5e-4, n_critics=2, latent_dim=5, delta=0.75, hidden_layers=2,
            vae_lr=5e-4, vae_pretrain_steps=0, n_next_samples=200, robust_max_train_steps=8_000,
            train_steps=_m(default=8_000), reward_transform=None, episodes=50, paper_values=_m(**PAPER_LOSSES),
            figure_params=("random_action", "obs_noise", "force_mag"),
            sweep_levels=_m(force_mag=_levels(0.2, 1.0, 0.1), length=_levels(1.0, 2.0, 0.2),
                            masspole=_levels(1.0, 3.0, 0.4), masscart=_levels(1.0, 3.0, 0.4),
                            gravity=_levels(1.0, 2.0, 0.2), **_NOISE_LEVELS),
        ),
        "lunarlander": EnvPreset(
            behavior="td3", behavior_steps=300_000, epsilon=0.5, samples=1_000_000,
            lr=5e-4, dual_lr=5e-4, n_critics=2, latent_dim=10, delta=0.25, hidden_layers=2,
            vae_lr=5e-4, vae_pretrain_steps=10_000, n_next_samples=200, robust_max_train_steps=50_000,
            train_steps=_m(default=50_000), reward_transform="lunarlander", episodes=50, paper_values=_m(**PAPER_LOSSES),
            figure_params=("engine_power", "wind_power"),
            sweep_levels=_m(engine_power=_levels(0.7, 1.3, 0.1), main_engine_power=_levels(0.7, 1.3, 0.1),
                            side_engine_power=_levels(0.7, 1.3, 0.1), wind_power=_levels(0.0, 20.0, 5.0),
                            gravity=_levels(0.6, 1.2, 0.1), **_NOISE_LEVELS),
        ),
        "reacher": EnvPreset(
            behavior="td3", behavior_steps=1_000_000, epsilon=0.3, samples=1_000_000,
            # config/env/sac/reacher.yaml leaves net_layer at 1: two hidden layers; C.1 says four
            lr=3e-4, dual_lr=5e-5, n_critics=5, latent_dim=10, delta=0.2, hidden_layers=2,
            vae_lr=5e-4, vae_pretrain_steps=5_000, n_next_samples=200, robust_max_train_steps=50_000,
            train_steps=_m(default=50_000), reward_transform=None, episodes=50,
            paper_values=_m(hidden_layers=4, **PAPER_LOSSES),
            figure_params=("obs_noise", "joint_damping"),
            sweep_levels=_m(joint_damping=_levels(1.0, 7.0, 1.0), **_NOISE_LEVELS),
        ),
        "halfcheetah": EnvPreset(
            behavior="td3", behavior_steps=1_000_000, epsilon=0.3, samples=1_000_000,
            # net_layer 2 builds every network with four hidden layers, the VAE too; C.1 gives the VAE two
            lr=3e-4, dual_lr=5e-5, n_critics=5, latent_dim=32, delta=0.2, hidden_layers=4, vae_hidden_layers=4,
            vae_lr=5e-4, vae_pretrain_steps=100_000, n_next_samples=200, robust_max_train_steps=600_000,
            train_steps=_m(default=500_000), reward_transform=None, episodes=50,
            paper_values=_m(vae_hidden_layers=2, **PAPER_LOSSES),
            figure_params=("back_damping", "front_stiff", "front_damping", "back_stiff"),
            sweep_levels=_m(back_stiff=_levels(1.0, 1.8, 0.1), back_damping=_levels(1.0, 1.8, 0.1),
                            front_stiff=_levels(1.0, 1.8, 0.1), front_damping=_levels(1.0, 1.8, 0.1),
                            **_NOISE_LEVELS),
        ),
    }
)


# d3rlpy's warm-up phases count within a run's gradient steps (algorithms.d3rlpy_algos), and its
# defaults are for D4RL-length runs of 1M steps: PLAS trains only its VAE for the first 500k, BEAR
# only its actor's MMD constraint for the first 40k. Each preset gives them the same share of its
# own, shorter run: half of PLAS's steps, 4% of BEAR's
D3RLPY_WARMUP_SHARES = {"d3rlpy-plas": 0.5, "d3rlpy-bear": 0.04}


def _with_warmups(p: EnvPreset) -> EnvPreset:
    warmups = {algo: {"warmup_steps": int(p.steps_for(algo) * share)} for algo, share in D3RLPY_WARMUP_SHARES.items()}
    return replace(p, algo_options=MappingProxyType({**warmups, **p.algo_options}))


# The DR-SAC authors' FQI and RFQI baselines (their train_fqi.py with config/fqi_config.yaml and
# config/env/fqi/<env>.yaml). Their FQI is the public RFQI code's PQL-BCQ (algorithms.fqi: the "ql"
# backup and the state filter); their RFQI that code's RFQI. max_trn_steps counts FQI's state-VAE
# steps (max_vae_trn_step), as DR-SAC's max_train_steps counts its VAE's: FQI's critic steps are the
# difference. RFQI trains no state VAE: its steps are max_trn_steps
AUTHORS_FQI_STEPS = {  # env: (max_trn_steps, max_vae_trn_step)
    "pendulum": (10_000, 1_000), "cartpole": (4_000, 500), "lunarlander": (10_000, 1_000),
    "reacher": (10_000, 3_000), "halfcheetah": (50_000, 5_000),
}
AUTHORS_FQI = {  # fqi_config.yaml, as PQL-BCQ reads it (n_action, n_action_execute, backup, ...)
    "phi": 0.1, "actor_lr": 1e-3, "critic_lr": 1e-3, "lmbda": 0.75, "batch_size": 1000,
    "n_target_actions": 100, "n_act_samples": 100, "backup": "ql", "ql_noise": 0.15,
    "state_filter": True, "filter_beta": -0.4, "vmin": 0.0, "adam_eps": 1e-8,  # PQL-BCQ's Adam: PyTorch's eps
}
AUTHORS_RFQI = {  # fqi_config.yaml, as RFQI reads it (adam_lr is eta's; 10 target actions are its code's)
    "phi": 0.1, "actor_lr": 1e-3, "critic_lr": 1e-3, "lmbda": 0.75, "batch_size": 1000,
    "dual_lr": 1e-3, "dual_eps": 1e-6, "adam_eps": 1e-6, "dual_steps": 1000,
}
# train_fqi.py sets max_action to the env's action_space.high[0] and the RFQI code works in the env's
# units: Pendulum's torque is in [-2, 2], the other envs' actions in [-1, 1] (algorithms.fqi, units)
AUTHORS_FQI_MAX_ACTION = {"pendulum": 2.0, "cartpole": 1.0, "lunarlander": 1.0, "reacher": 1.0, "halfcheetah": 1.0}
AUTHORS_FQI_ENV = {  # config/env/fqi/<env>.yaml's own values
    "halfcheetah": ({"actor_lr": 6e-4, "critic_lr": 6e-4, "vmin": -500.0}, {"actor_lr": 6e-4, "critic_lr": 6e-4, "dual_lr": 3e-4}),
}


def _with_authors_fqi(env: str, p: EnvPreset) -> EnvPreset:
    total, vae = AUTHORS_FQI_STEPS[env]
    fqi_env, rfqi_env = AUTHORS_FQI_ENV.get(env, ({}, {}))
    units = {"max_action": AUTHORS_FQI_MAX_ACTION[env]}
    options = {**p.algo_options, "fqi": {**AUTHORS_FQI, **fqi_env, **units, "state_vae_steps": vae},
               "rfqi": {**AUTHORS_RFQI, **rfqi_env, **units}}
    steps = {**p.train_steps, "fqi": total - vae, "rfqi": total}
    return replace(p, algo_options=MappingProxyType(options), train_steps=MappingProxyType(steps))


PAPER = MappingProxyType({k: _with_warmups(_with_authors_fqi(k, v)) for k, v in PAPER.items()})

# SAC's and DR-SAC's policy steps in the quick preset: on Pendulum's quick data (time-outs apart)
# SAC's return is still below a random policy's at 3k steps, -440 to -720 at 4k, -220 at 6k, -200 to
# -210 at 7k (seeds 0, 3, 7; docs/2026-12-16-first-hour.md)
QUICK_POLICY_STEPS = 6_000


def _quick(p: EnvPreset) -> EnvPreset:
    return replace(
        p,
        # 10k TD3 steps swing Pendulum up: its epsilon-0.5 data averages about -490 per episode
        behavior_steps=min(p.behavior_steps, 10_000),
        samples=min(p.samples, 50_000),
        vae_pretrain_steps=min(p.vae_pretrain_steps, 300),
        n_next_samples=32,
        backend="fast",
        # the suite's earlier losses, action units and clamp of g, which the quick preset's timings and
        # returns (README) were measured with: the paper's 1/2, eq. 28's VAE, actions in [-1, 1]
        critic_loss_scale=0.5, generative_model="vae", max_action=1.0, dual_log_bound=12.0,
        robust_max_train_steps=QUICK_POLICY_STEPS + min(p.vae_pretrain_steps, 300),
        # the quick behavior policy trains for too few steps to learn on the authors' schedule
        # (no update before step 10k; 20k steps of it gave data of about -970 per episode)
        data_protocol="project",
        # time-outs bootstrapped, where the paper preset marks them done as the authors' data does:
        # with time-outs as done, SAC on the quick data
        # peaked at 4k steps (-410 to -480) and fell to -640..-1070 by 8k (seeds 0, 3, 7), the
        # instability the paper preset's SAC shows on `project` data (README, Fidelity); bootstrapped
        # through time-outs it rises steadily
        timeouts_as_terminals=False,
        # d3rlpy's BCQ and Cal-QL, like CQL, take 2-8 steps/s on a loaded 2-core CPU (100 and 10 sampled
        # actions per state), where IQL takes 12-30 and TD3+BC 38-48
        train_steps=_m(default=QUICK_POLICY_STEPS, fqi=500, rfqi=300, cql=500, ddpg=2_000,
                       **{"drsac-accurate": 500, "d3rlpy-bcq": 500, "d3rlpy-calql": 500}),
        episodes=10,
        # FQI: the paper's PQL-BCQ with 10 candidate actions, not 100, and 100 state-VAE steps
        algo_options=_m(fqi={**p.algo_options["fqi"], "batch_size": 256, "n_target_actions": 10, "state_vae_steps": 100},
                        rfqi={**p.algo_options["rfqi"], "batch_size": 256, "dual_steps": 100}),
        sweep_levels=MappingProxyType({k: v[:: max(1, len(v) // 5)] for k, v in p.sweep_levels.items()}),
    )


PRESETS = MappingProxyType({"paper": PAPER, "quick": MappingProxyType({k: _with_warmups(_quick(v)) for k, v in PAPER.items()})})


def get_preset(preset: str, env: str) -> EnvPreset:
    if preset not in PRESETS:
        raise ValueError(f"unknown preset '{preset}'; valid: {', '.join(PRESET_NAMES)}")
    table = PRESETS[preset]
    if env not in table:
        raise ValueError(f"no preset for env '{env}'; valid: {', '.join(sorted(table))}")
    return table[env]
