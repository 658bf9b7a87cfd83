"""The suite's SAC and DR-SAC replayed against the DR-SAC authors' code, step for step.

``tests/data/parity/<env>_<algo>_authors.json`` is the authors' side of a parity run
(``tools/authors_parity/step_parity.py --record``): their ``SAC_continuous`` from the same initial
weights, minibatches and random draws as the suite, in float64, its losses and its networks'
fingerprints after every step. The replay runs the suite alone and needs none of their code.
"""

import numpy as np
import pytest
import torch

from robustbench_rl import parity

CASES = [("pendulum", "sac"), ("cartpole", "sac"), ("pendulum", "drsac"), ("cartpole", "drsac")]


def _recorded(env, algo):
    path = parity.trajectory_path(env, algo)
    if not path.is_file():
        pytest.fail(f"{path} is missing: tools/authors_parity/step_parity.py --record writes it")
    return parity.Trajectory.load(path)


# DR-SAC's step costs about a second in float64 (B x m = 51,200 decoded samples): CI replays the VAE's
# pre-training and the first 50 of the 200 recorded policy steps; the harness compares all of them
REPLAYED = {"sac": None, "drsac": 50}


@pytest.mark.slow
@pytest.mark.parametrize(("env", "algo"), CASES, ids=[f"{e}-{a}" for e, a in CASES])
def test_the_suite_replays_the_authors_trajectory(env, algo):
    """Every loss and every network within 1e-6 (float64) of the authors' code after each step:
    the VAE's pre-training steps and the policy steps."""
    traj = _recorded(env, algo)
    assert traj.meta["passed"] and traj.meta["dtype"] == "float64"
    assert sum(s["phase"] == "policy" for s in traj.steps) == 200
    assert sum(s["phase"] == "vae" for s in traj.steps) == parity.parity_config(env, algo).__dict__.get(
        "vae_pretrain_steps", 0)
    out = parity.replay(env, algo, policy_steps=REPLAYED[algo])
    assert out["first_failure"] is None, out
    losses = {"v", "q", "actor", "alpha"} | ({"vae", "dual0", "dual4"} if algo == "drsac" else set())
    assert {f"loss/{k}" for k in losses} <= set(out["worst"])
    assert max(out["worst"].values()) <= parity.TOLERANCE_FLOAT64


@pytest.mark.slow
@pytest.mark.parametrize("planted", [{"weight_decay": 0.02}, {"tau": 0.006}, {"lr": 5.05e-4},
                                     {"critic_loss_scale": 0.5}, {"max_action": 1.0}, {"init_alpha": 0.121}],
                         ids=lambda d: "-".join(f"{k}={v}" for k, v in d.items()))
def test_a_planted_change_breaks_the_replay(planted):
    """One setting off by a little (AdamW's decay 0.02 for 0.01, tau 0.006 for 0.005, ...) and the
    replay fails within the run."""
    out = parity.replay("pendulum", "sac", overrides=planted, stop_at_failure=True)
    assert out["first_failure"] is not None, out["worst"]


@pytest.mark.slow
def test_a_planted_change_in_the_robust_step_breaks_the_replay():
    """DR-SAC's dual learning rate off by 1%: the replay fails at the dual's losses or later."""
    out = parity.replay("cartpole", "drsac", overrides={"dual_lr": 5.05e-4}, policy_steps=20, stop_at_failure=True)
    assert out["first_failure"] is not None, out["worst"]


def test_the_fingerprint_measures_a_relative_distance():
    """relative_error estimates ||v - w|| / ||w||: 0 for the same vector, the right order for a known one."""
    g = torch.Generator().manual_seed(3)
    w = torch.randn(50_000, generator=g, dtype=torch.float64)
    assert parity.relative_error(parity.fingerprint("x", w), parity.fingerprint("x", w)) == 0.0
    for rel in (1e-7, 1e-4, 1e-2):
        d = torch.randn(50_000, generator=g, dtype=torch.float64)
        v = w + d / d.norm() * w.norm() * rel
        est = parity.relative_error(parity.fingerprint("x", v), parity.fingerprint("x", w))
        assert rel / 5 <= est <= rel * 5, (rel, est)
    # a change confined to one element is seen as well
    v = w.clone()
    v[123] += 1e-3 * float(w.norm())
    assert parity.relative_error(parity.fingerprint("x", v), parity.fingerprint("x", w)) > 1e-4


def test_the_minibatch_schedule_and_data_are_fixed():
    """The schedule is the same on every machine (torch's CPU generator), and the committed datasets
    are what the trajectories were recorded on."""
    a = parity.minibatch_indices(2000, 256, 3)
    b = parity.minibatch_indices(2000, 256, 3)
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    assert a[0][:5].tolist() == parity.minibatch_indices(2000, 256, 1)[0][:5].tolist()
    for env in ("pendulum", "cartpole"):
        data = parity.load_data(env)
        assert data.observations.shape[0] == 2000
        assert np.isfinite(data.observations).all() and (np.abs(data.actions) <= data.action_high).all()


def test_the_paper_preset_runs_the_authors_units_and_losses():
    """The differences the step harness found are removed from the paper preset: the critics see
    Pendulum's torque in [-2, 2], the V and Q losses are mean squared errors, DR-SAC's VAE is the
    authors' (the paper's values recorded beside them)."""
    from robustbench_rl.presets import get_preset

    pend = parity.parity_config("pendulum", "drsac")
    assert (pend.max_action, pend.critic_loss_scale, pend.generative_model) == (2.0, 1.0, "vae_means")
    assert parity.parity_config("cartpole", "sac").max_action == 1.0
    assert get_preset("paper", "pendulum").paper_values["critic_loss_scale"] == 0.5
    quick = get_preset("quick", "pendulum")
    assert (quick.max_action, quick.critic_loss_scale, quick.generative_model) == (1.0, 0.5, "vae")
