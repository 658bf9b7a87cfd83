"""The paper preset against the tables of the paper it cites and the DR-SAC authors' configs."""

import pytest

from robustbench_rl.presets import PAPER, PRESETS

# Table 2 of the paper: (lambda_psi, lambda_eta, critics, latent dim, best delta of C.2, VAE lr)
TABLE_2 = {
    "pendulum": (5e-4, 5e-5, 2, 5, 0.5, 5e-5),
    "cartpole": (3e-4, 5e-4, 2, 5, 0.75, 5e-4),
    "lunarlander": (5e-4, 5e-4, 2, 10, 0.25, 5e-4),
    "halfcheetah": (3e-4, 5e-5, 5, 32, 0.2, 5e-4),
    "reacher": (3e-4, 5e-5, 5, 10, 0.2, 5e-4),
}
# the authors' config/env/sac/<env>.yaml: max_train_steps of a robust run and gen_steps (VAE
# pre-training), and g_lr where it differs from Table 2 (pendulum sets b_lr, so g_lr keeps its
# default 5e-4)
AUTHORS_ROBUST_STEPS = {"pendulum": (15_000, 5_000), "cartpole": (8_000, 0), "lunarlander": (50_000, 10_000),
                        "halfcheetah": (600_000, 100_000), "reacher": (50_000, 5_000)}
AUTHORS_G_LR = {"pendulum": 5e-4}
# Table 3: behavior algorithm, its online steps, epsilon
TABLE_3 = {"pendulum": ("td3", 50_000, 0.5), "cartpole": ("sac", 500_000, 0.5),
           "lunarlander": ("td3", 300_000, 0.5), "halfcheetah": ("td3", 1_000_000, 0.3),
           "reacher": ("td3", 1_000_000, 0.3)}


@pytest.mark.parametrize("env", sorted(TABLE_2))
def test_paper_preset_numbers_equal_the_tables_they_cite(env):
    p = PAPER[env]
    lr, dual_lr, critics, latent, delta, vae_lr = TABLE_2[env]
    assert (p.lr, p.n_critics, p.latent_dim, p.delta, p.vae_lr) == (lr, critics, latent, delta, vae_lr)
    # g's lr: the authors' code where it departs from Table 2, with the paper's value beside it
    assert p.dual_lr == AUTHORS_G_LR.get(env, dual_lr)
    assert p.paper_values.get("dual_lr", p.dual_lr) == dual_lr
    assert (p.behavior, p.behavior_steps, p.epsilon) == TABLE_3[env]
    assert p.samples == 1_000_000 and p.n_next_samples == 200 and p.batch_size == 256
    assert p.vae_pretrain_steps == AUTHORS_ROBUST_STEPS[env][1]
    # the authors' optimizer, initialisation, time-outs and data protocol
    assert (p.weight_decay, p.init, p.log_std_min) == (0.01, "edac", -20.0)
    assert p.timeouts_as_terminals and p.data_protocol == "authors"


@pytest.mark.parametrize("env", sorted(AUTHORS_ROBUST_STEPS))
def test_drsac_policy_steps_are_max_train_steps_minus_gen_steps(env):
    max_train_steps, gen_steps = AUTHORS_ROBUST_STEPS[env]
    assert PAPER[env].steps_for("drsac") == max_train_steps - gen_steps
    quick = PRESETS["quick"][env]
    assert quick.steps_for("drsac") == quick.robust_max_train_steps - quick.vae_pretrain_steps > 0


def test_pendulum_drsac_runs_10k_policy_steps_as_table_5():
    assert PAPER["pendulum"].steps_for("drsac") == 10_000 == PAPER["pendulum"].steps_for("sac")


# the authors' FQI and RFQI (train_fqi.py): config/env/fqi/<env>.yaml's max_trn_steps and
# max_vae_trn_step, then config/fqi_config.yaml's values as PQL-BCQ (FQI) and RFQI read them
AUTHORS_FQI_STEPS = {"pendulum": (10_000, 1_000), "cartpole": (4_000, 500), "lunarlander": (10_000, 1_000),
                     "halfcheetah": (50_000, 5_000), "reacher": (10_000, 3_000)}
PQL_BCQ = {"phi": 0.1, "actor_lr": 1e-3, "critic_lr": 1e-3, "n_target_actions": 100, "n_act_samples": 100,
           "backup": "ql", "ql_noise": 0.15, "filter_beta": -0.4, "vmin": 0.0, "batch_size": 1000, "lmbda": 0.75}
RFQI_CODE = {"phi": 0.1, "actor_lr": 1e-3, "critic_lr": 1e-3, "dual_lr": 1e-3, "dual_eps": 1e-6,
             "batch_size": 1000, "dual_steps": 1000, "n_target_actions": 10}
HALFCHEETAH_FQI = {"actor_lr": 6e-4, "critic_lr": 6e-4, "vmin": -500.0}  # its env file; adam_lr 3e-4 is eta's


def _config(preset, env, algo):
    from robustbench_rl.algorithms import ALGORITHMS
    from robustbench_rl.training import build_config

    p = PRESETS[preset][env]
    return build_config(ALGORITHMS[algo], p, p.delta if algo == "rfqi" else None, {}), p


@pytest.mark.parametrize("env", sorted(AUTHORS_FQI_STEPS))
def test_fqi_is_the_authors_pql_bcq_and_counts_its_state_vae_steps(env):
    from robustbench_rl.algorithms import ALGORITHMS

    config, p = _config("paper", env, "fqi")
    total, vae = AUTHORS_FQI_STEPS[env]
    assert config.state_filter and config.state_vae_steps == vae
    assert p.steps_for("fqi") + ALGORITHMS["fqi"].cls.pretrain_steps(config) == total
    expected = {**PQL_BCQ, **(HALFCHEETAH_FQI if env == "halfcheetah" else {})}
    assert {k: getattr(config, k) for k in expected} == expected
    assert config.adam_eps == 1e-8  # PQL-BCQ's Adam takes PyTorch's default eps


@pytest.mark.parametrize("env", sorted(AUTHORS_FQI_STEPS))
def test_rfqi_runs_the_authors_max_trn_steps_and_their_config(env):
    from robustbench_rl.algorithms import ALGORITHMS

    config, p = _config("paper", env, "rfqi")
    assert p.steps_for("rfqi") == AUTHORS_FQI_STEPS[env][0] and ALGORITHMS["rfqi"].cls.pretrain_steps(config) == 0
    expected = {**RFQI_CODE, **({"actor_lr": 6e-4, "critic_lr": 6e-4, "dual_lr": 3e-4} if env == "halfcheetah" else {})}
    assert {k: getattr(config, k) for k in expected} == expected
    assert config.rho == p.delta and config.backup == "bcq" and not config.state_filter


def test_quick_fqi_runs_the_same_pql_bcq_path_smaller():
    config, p = _config("quick", "pendulum", "fqi")
    assert config.backup == "ql" and config.state_filter and 0 < config.state_vae_steps < 1_000
    assert config.n_target_actions < 100 and config.batch_size < 1000


@pytest.mark.parametrize("algo", ["fqi", "rfqi"])
@pytest.mark.parametrize("env", sorted(AUTHORS_FQI_STEPS))
def test_fqi_and_rfqi_work_in_the_env_action_units_as_train_fqi_sets_max_action(env, algo):
    # train_fqi.py: max_action = env.action_space.high[0]; read here off the env itself
    from robustbench_rl.envs import make

    space = make(env).action_space
    assert (space.high == space.high[0]).all() and (space.low == -space.high).all()
    for preset in ("paper", "quick"):
        assert _config(preset, env, algo)[0].max_action == float(space.high[0])
