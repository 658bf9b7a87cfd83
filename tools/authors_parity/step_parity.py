"""The DR-SAC authors' ``SAC_continuous`` against the suite's SAC and DR-SAC, step for step.

    python tools/authors_parity/step_parity.py AUTHORS_DIR --env pendulum --algo drsac \
        [--policy-steps 200] [--vae-steps N] [--record] [--option FIELD=VALUE ...]

AUTHORS_DIR is a checkout of the authors' repository (branch ``submission``) outside this project;
the Python running this needs the suite and hydra-core (their ``sac.py`` imports it). Where the
checkout is a ``git archive`` (no .git), AUTHORS_COMMIT names its commit for the record. Nothing of
their code is copied: their module is imported from the checkout and their classes run unmodified.

What the harness does:

- it builds the authors' agent from their own config files (``config/sac_config.yaml`` with
  ``config/env/sac/<env>.yaml``) and the suite's model from the paper preset on the reference backend
  in fp32 (:func:`robustbench_rl.parity.parity_config`);
- it copies the suite's initial weights into the authors' networks;
- it writes the committed dataset (``tests/data/parity/<env>_data.npz``) in their buffer format and
  loads it with their ``ReplayBuffer.load`` (their reward transform and time-outs as done);
- at every step both take the same rows: the authors' ``torch.randint`` returns the suite's
  schedule (:func:`robustbench_rl.parity.minibatch_indices`);
- both take the same random draws: the suite's step runs first and its draws are recorded; in the
  authors' step ``torch.randn_like`` (the VAE's reparameterisation), ``torch.randn`` (the prior
  samples) and ``Normal.rsample`` (the actor) return them;
- after each of the VAE's pre-training steps and of the policy steps it compares every parameter
  (full vectors, in the suite's layout) and every loss, and prints the largest relative errors and
  the first step where one exceeds the tolerance.

``--record`` writes the authors' side (losses and fingerprints per step) to
``tests/data/parity/<env>_<algo>_authors.json``, which the suite's tests replay without their code.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
import yaml

from robustbench_rl import parity

ENV_INDEX = {"pendulum": 0, "cartpole": 1, "lunarlander": 2, "halfcheetah": 3, "reacher": 4}


def authors_config(authors: Path, env: str, algo: str) -> dict:
    """Their sac_config.yaml with their env file on top, as Hydra composes it for ``robust=...``."""
    cfg = yaml.safe_load((authors / "config" / "sac_config.yaml").read_text())
    cfg.update(yaml.safe_load((authors / "config" / "env" / "sac" / f"{env}.yaml").read_text()))
    for key in ("defaults", "hydra"):
        cfg.pop(key, None)
    from robustbench_rl.presets import get_preset

    cfg["robust"] = algo != "sac"
    if cfg["robust"]:
        cfg["delta"] = get_preset("paper", env).delta  # their runs pass delta on the command line
    return cfg


def build_agent(authors: Path, env: str, algo: str, data: parity.ParityData, dtype: torch.dtype = torch.float32):
    sys.path.insert(0, str(authors))
    import sac as authors_sac  # noqa: PLC0415 (their module, from their checkout)

    cfg = authors_config(authors, env, algo)
    obs_dim, act_dim = data.observations.shape[1], data.actions.shape[1]
    cfg.update(state_dim=obs_dim, action_dim=act_dim, max_action=data.action_high.tolist(),
               min_action=data.action_low.tolist(), max_state=[math.inf] * obs_dim, device="cpu",
               data_size=len(data.observations))
    agent = authors_sac.SAC_continuous(**cfg)
    with tempfile.TemporaryDirectory() as tmp:  # their buffer format, loaded by their loader
        d = Path(tmp) / "dataset"
        d.mkdir()
        np.save(d / "size.npy", np.array([len(data.observations)]))
        np.save(d / "s.npy", data.observations.astype(np.float32))
        np.save(d / "a.npy", data.actions.astype(np.float32))
        np.save(d / "r.npy", data.rewards.astype(np.float32).reshape(-1, 1))
        np.save(d / "s_next.npy", data.next_observations.astype(np.float32))
        np.save(d / "dw.npy", (data.terminated | data.truncated).reshape(-1, 1))  # their data: done = either
        agent.replay_buffer.load(tmp, cfg["reward_adapt"], cfg["reward_normalize"], cfg["env_index"])
    if dtype != torch.float32:
        for name in ("actor", "q_critic", "q_critic_target", "v_critic", "v_critic_target", "g", "transition"):
            if hasattr(agent, name):
                getattr(agent, name).to(dtype)
        buf = agent.replay_buffer
        for name in ("s", "s_norm", "a", "r", "s_next", "s_next_norm"):
            setattr(buf, name, getattr(buf, name).to(dtype))
    return agent, cfg


# -- the two layouts: (suite network, authors' modules) ----------------------------------------------

def _linears(seq) -> list:
    return [m for m in seq if isinstance(m, torch.nn.Linear)]


def pairs(model, agent) -> list[tuple[str, torch.Tensor, torch.Tensor, str]]:
    """(suite network name, suite tensor, authors' tensor, layout) for every parameter, where layout
    is ``t`` (the suite's ``[1, in, out]`` against an ``nn.Linear``'s ``[out, in]``), ``b`` (a bias
    ``[1, 1, out]`` against ``[out]``) or ``=`` (the same shape)."""
    out = []

    def mlp(name, suite_net, torch_linears):
        for layer, lin in zip(suite_net.layers, torch_linears):
            out.extend([(name, layer.weight, lin.weight, "t"), (name, layer.bias, lin.bias, "b")])

    a = model.actor.trunk.layers
    for layer, lin in zip(a[:-1], _linears(agent.actor.a_net)):
        out.extend([("actor", layer.weight, lin.weight, "t"), ("actor", layer.bias, lin.bias, "b")])
    out.extend([("actor", a[-1].weight, (agent.actor.mu_layer.weight, agent.actor.log_std_layer.weight), "t2"),
                ("actor", a[-1].bias, (agent.actor.mu_layer.bias, agent.actor.log_std_layer.bias), "b2")])
    for name, net, theirs in (("critic", model.critic, agent.q_critic), ("critic_target", model.critic_target,
                                                                        agent.q_critic_target)):
        vl = [m for m in theirs.critic if not isinstance(m, torch.nn.ReLU)]
        for layer, lin in zip(net.net.layers, vl):
            out.extend([(name, layer.weight, lin.weight, "="), (name, layer.bias, lin.bias, "=")])
    if model.value is not None:
        mlp("value", model.value, _linears(agent.v_critic.V))
        mlp("value_target", model.value_target, _linears(agent.v_critic_target.V))
    if hasattr(model, "dual_net"):
        mlp("dual_net", model.dual_net, _linears(agent.g.G))
        vae, tr = model.vae[0], agent.transition
        enc = _linears(vae.encoder)
        for lin, theirs in zip(enc[:-1], _linears(tr.encoder)):
            out.extend([("vae", lin.weight, theirs.weight, "="), ("vae", lin.bias, theirs.bias, "=")])
        out.extend([("vae", enc[-1].weight, (tr.e_mu.weight, tr.e_logvar.weight), "rows"),
                    ("vae", enc[-1].bias, (tr.e_mu.bias, tr.e_logvar.bias), "rows")])
        for lin, theirs in zip(_linears(vae.decoder), _linears(tr.decoder)):
            out.extend([("vae", lin.weight, theirs.weight, "="), ("vae", lin.bias, theirs.bias, "=")])
    return out


def as_suite(theirs, layout: str) -> torch.Tensor:
    """An authors' tensor (or pair) in the suite's layout."""
    if layout == "t":
        return theirs.detach().T.unsqueeze(0)
    if layout == "b":
        return theirs.detach().reshape(1, 1, -1)
    if layout == "t2":
        return torch.cat([t.detach().T for t in theirs], -1).unsqueeze(0)
    if layout == "b2":
        return torch.cat([t.detach() for t in theirs]).reshape(1, 1, -1)
    if layout == "rows":
        return torch.cat([t.detach() for t in theirs])
    return theirs.detach()


@torch.no_grad()
def copy_weights(model, agent) -> None:
    """The suite's initial weights into the authors' networks."""
    for _, mine, theirs, layout in pairs(model, agent):
        if layout == "t":
            theirs.copy_(mine[0].T)
        elif layout == "b":
            theirs.copy_(mine.reshape(-1))
        elif layout == "t2":
            k = theirs[0].shape[0]
            theirs[0].copy_(mine[0][:, :k].T)
            theirs[1].copy_(mine[0][:, k:].T)
        elif layout == "b2":
            k = theirs[0].shape[0]
            theirs[0].copy_(mine.reshape(-1)[:k])
            theirs[1].copy_(mine.reshape(-1)[k:])
        elif layout == "rows":
            k = theirs[0].shape[0]
            theirs[0].copy_(mine[:k])
            theirs[1].copy_(mine[k:])
        else:
            theirs.copy_(mine)
    agent.log_alpha.data.fill_(float(model.log_alpha[0]))
    agent.alpha = float(model.log_alpha.exp()[0])  # their first step reads alpha as set from the config (0.12)


def authors_vectors(model, agent) -> dict[str, torch.Tensor]:
    """The authors' networks flattened in float64 in the suite's layout (:func:`parity.network_vectors`)."""
    parts: dict[str, list[torch.Tensor]] = {}
    for name, _, theirs, layout in pairs(model, agent):
        parts.setdefault(name, []).append(as_suite(theirs, layout).double().reshape(-1))
    out = {k: torch.cat(v) for k, v in parts.items()}
    out["log_alpha"] = agent.log_alpha.detach().double().reshape(-1)
    return out


# -- the authors' step with the suite's rows and draws -------------------------------------------------

@contextlib.contextmanager
def injected(indices: torch.Tensor, draws: dict[str, torch.Tensor], losses: list):
    """While open: their ``torch.randint`` returns ``indices``, ``torch.randn_like`` the VAE's noise,
    ``torch.randn`` the prior samples, ``Normal.rsample`` loc + the actor's noise * scale; the value of
    every scalar ``backward`` is called on goes to ``losses``."""
    saved = (torch.randint, torch.randn_like, torch.randn, torch.distributions.Normal.rsample, torch.Tensor.backward)

    def take(role, shape):
        x = draws.pop(role)
        if tuple(x.shape) != tuple(shape):
            raise RuntimeError(f"{role}: the authors' code draws {tuple(shape)}, the suite drew {tuple(x.shape)}")
        return x.clone()

    def randint(*args, size=None, **kwargs):
        if tuple(size) != tuple(indices.shape):
            raise RuntimeError(f"randint of size {size}, expected {tuple(indices.shape)}")
        return indices.clone()

    def randn(*shape, **kwargs):
        return take("prior", shape[0] if len(shape) == 1 and isinstance(shape[0], (tuple, list)) else shape)

    def rsample(self, sample_shape=torch.Size()):
        return self.loc + take("actor_eps", self.loc.shape) * self.scale

    def backward(self, *args, **kwargs):
        if self.numel() == 1:
            losses.append(float(self.detach()))
        return saved[4](self, *args, **kwargs)

    torch.randint, torch.randn = randint, randn
    torch.randn_like = lambda x, **kw: take("vae_eps", x.shape)
    torch.distributions.Normal.rsample, torch.Tensor.backward = rsample, backward
    try:
        yield
    finally:
        (torch.randint, torch.randn_like, torch.randn, torch.distributions.Normal.rsample,
         torch.Tensor.backward) = saved
    if draws:
        raise RuntimeError(f"the authors' step did not take the draws {sorted(draws)}")


def authors_loss_names(algo: str, phase: str) -> list[str]:
    """Their losses in the order their step takes gradients (V, VAE, the 5 dual steps, Q, actor, alpha)."""
    if phase == "vae":
        return ["vae"]
    if algo == "sac":
        return ["v", "q", "actor", "alpha"]
    return ["v", "vae"] + [f"dual{i}" for i in range(5)] + ["q", "actor", "alpha"]


def run(authors: Path, env: str, algo: str, policy_steps: int, vae_steps: int | None, overrides: dict,
        record: bool, verbose: int = 0, dtype: torch.dtype = torch.float32) -> int:
    torch.set_num_threads(1)
    data = parity.load_data(env)
    model = parity.make_model(env, algo, overrides, dtype=dtype)
    agent, cfg = build_agent(authors, env, algo, data, dtype)
    copy_weights(model, agent)
    tensors = parity.suite_tensors(env, data, dtype)
    pretrain = 0 if algo == "sac" else model.config.vae_pretrain_steps
    if vae_steps is not None and vae_steps != pretrain:
        raise SystemExit(f"the preset pre-trains the VAE for {pretrain} steps; --option vae_pretrain_steps=N changes it")
    total = pretrain + policy_steps
    indices = parity.minibatch_indices(len(data.observations), model.config.batch_size, total)
    worst: dict[str, float] = {}
    first = None
    steps = []
    for t, idx in enumerate(indices, start=1):
        phase = "vae" if t <= pretrain else "policy"
        draws, suite_losses = parity.suite_step(model, type(tensors)(*(x[idx] for x in tensors)))
        theirs: list[float] = []
        with injected(idx, dict(draws), theirs):
            if phase == "vae":
                agent.vae_train(False, None, t, iterations=1)
            else:
                agent.train(None, t)
        their_losses = dict(zip(authors_loss_names(algo, phase), theirs))
        mine, ref = parity.network_vectors(model), authors_vectors(model, agent)
        changed = ["vae"] if phase == "vae" else list(ref)
        errors = {f"loss/{k}": parity.loss_error(suite_losses[k], v, k) for k, v in their_losses.items()}
        errors |= {f"net/{k}": float((mine[k] - ref[k]).norm() / ref[k].norm().clamp_min(1e-300)) for k in changed}
        for k, e in errors.items():
            worst[k] = max(worst.get(k, 0.0), e)
        if first is None and max(errors.values()) > parity.TOLERANCE:
            first = (t, phase, max(errors, key=errors.get), max(errors.values()))
        steps.append({"phase": phase, "losses": their_losses,
                      "fingerprints": {k: parity.fingerprint(k, ref[k]).tolist() for k in changed}})
        if t <= verbose or t - pretrain in range(1, verbose + 1):
            print(f"step {t:5d} ({phase}): " + ", ".join(f"{k} {v:.1e}" for k, v in sorted(errors.items())), flush=True)
        if t == pretrain or t == total or t % 50 == 0 and phase == "policy":
            print(f"step {t:5d} ({phase}): worst so far " + ", ".join(f"{k} {v:.1e}" for k, v in sorted(worst.items())),
                  flush=True)
    print(f"\n{env} {algo} ({str(dtype).split('.')[-1]}): {pretrain} VAE pre-training steps, {policy_steps} policy steps, tolerance {parity.TOLERANCE:g}")
    for k, v in sorted(worst.items()):
        print(f"  {k:22s} {v:.2e} {'PASS' if v <= parity.TOLERANCE else 'FAIL'}")
    print("first step over tolerance: " + ("none" if first is None else f"{first[0]} ({first[1]}), {first[2]} {first[3]:.2e}"))
    if record:
        commit = os.environ.get("AUTHORS_COMMIT") or subprocess.run(
            ["git", "-C", str(authors), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
        meta = {"env": env, "algo": algo, "model_seed": parity.PARITY_SEED, "batch_seed": parity.BATCH_SEED,
                "vae_pretrain_steps": pretrain, "policy_steps": policy_steps, "authors_commit": commit or None,
                "authors_config": {k: v for k, v in cfg.items() if isinstance(v, (int, float, str, bool))},
                "torch": torch.__version__, "dtype": str(dtype).split(".")[-1], "passed": first is None}
        path = parity.trajectory_path(env, algo)
        parity.Trajectory(meta, steps).save(path)
        print(f"wrote {path}")
    return 0 if first is None else 1


def make_data(env: str, rows: int = 2_000, seed: int = 0) -> Path:
    """``tests/data/parity/<env>_data.npz``: ``rows`` transitions of the suite's env under uniformly
    random actions (the update's arithmetic, not a policy's quality, is what the harness compares)."""
    from robustbench_rl.envs.registry import make

    e = make(env, seed=seed)
    rng = np.random.default_rng(seed)
    low, high = e.action_space.low, e.action_space.high
    cols: dict[str, list] = {k: [] for k in ("observations", "actions", "rewards", "next_observations",
                                             "terminated", "truncated")}
    obs, _ = e.reset(seed=seed)
    while len(cols["actions"]) < rows:
        act = rng.uniform(low, high).astype(np.float32)
        nxt, r, term, trunc, _ = e.step(act)
        for k, v in zip(cols, (obs, act, r, nxt, term, trunc)):
            cols[k].append(v)
        obs = e.reset()[0] if term or trunc else nxt
    data = parity.ParityData(
        observations=np.asarray(cols["observations"], np.float32), actions=np.asarray(cols["actions"], np.float32),
        rewards=np.asarray(cols["rewards"], np.float32), next_observations=np.asarray(cols["next_observations"], np.float32),
        terminated=np.asarray(cols["terminated"], bool), truncated=np.asarray(cols["truncated"], bool),
        action_low=low.astype(np.float32), action_high=high.astype(np.float32))
    parity.DATA_DIR.mkdir(parents=True, exist_ok=True)
    path = parity.DATA_DIR / f"{env}_data.npz"
    data.save(path)
    return path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("authors", type=Path)
    ap.add_argument("--env", default="pendulum", choices=sorted(ENV_INDEX))
    ap.add_argument("--algo", default="drsac", choices=["sac", "drsac"])
    ap.add_argument("--policy-steps", type=int, default=200)
    ap.add_argument("--vae-steps", type=int, default=None)
    ap.add_argument("--option", action="append", default=[], help="FIELD=VALUE on the suite's config")
    ap.add_argument("--record", action="store_true")
    ap.add_argument("--verbose", type=int, default=0, help="print every error of the first N steps of each phase")
    ap.add_argument("--float64", action="store_true", help="both sides in double precision")
    ap.add_argument("--make-data", action="store_true", help="write the env's parity dataset and exit")
    args = ap.parse_args()
    if args.make_data:
        print(f"wrote {make_data(args.env)}")
        return 0
    overrides = {k: yaml.safe_load(v) for k, v in (o.split("=", 1) for o in args.option)}
    return run(args.authors.resolve(), args.env, args.algo, args.policy_steps, args.vae_steps, overrides, args.record,
               args.verbose, torch.float64 if args.float64 else torch.float32)


if __name__ == "__main__":
    sys.exit(main())
