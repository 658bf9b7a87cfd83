"""Step-for-step parity of the suite's SAC and DR-SAC with another implementation of the same update.

Both implementations start from the same weights, take the same minibatches and the same random
draws (the actor's reparameterisation noise, the VAE's latents, the m prior samples), and after each
step every loss and every parameter is compared. Any difference in the update shows in the first
steps; float reassociation alone stays near 1e-6 relative.

This module is the suite's side, and needs nothing but the suite:

- :func:`parity_config`: the paper preset's config of an env and algorithm on the reference backend
  in fp32, the B x m prior samples drawn in one piece;
- :func:`load_data` and :func:`minibatch_indices`: a small committed dataset and a seeded schedule of
  minibatch rows;
- :func:`suite_step`: one update of the suite's model, with the random draws it made and the losses
  it took gradients of, in order;
- :func:`network_vectors`, :func:`fingerprint`, :func:`relative_error`: every network flattened in the
  suite's layout, a compact fingerprint of it and the distance between two fingerprints;
- :func:`replay`: the suite run against a recorded trajectory of the other implementation.

``tools/authors_parity/step_parity.py`` runs the DR-SAC authors' classes against it and records their
side of the trajectory; ``tests/data/parity/`` holds what it recorded.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import zlib
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

PARITY_SEED = 0  # the model's seed: its initial weights and its random draws
BATCH_SEED = 12_345  # the minibatch schedule's generator
TOLERANCE = 1e-4  # float reassociation passes, any difference in the update does not
# in float64 rounding is about 1e-16 and stays below 1e-7 over a run's first few hundred steps; in
# fp32 it is about 1e-7 and, through Adam's normalized steps on near-zero gradients and ReLU units at
# their threshold, can grow past 1e-4 within 200 steps (docs/fidelity-step-parity.md)
TOLERANCE_FLOAT64 = 1e-6
DTYPES = {"float32": torch.float32, "float64": torch.float64}
N_PROJECTIONS = 4
# each network's loss as the authors' code writes it, over the suite's: mean squared errors, where
# the paper's V (eq. 24) and Q losses carry a factor 1/2 (the same step under Adam up to its eps)
LOSS_FACTORS: dict[str, float] = {}
DATA_DIR = Path(__file__).resolve().parent.parent / "tests" / "data" / "parity"


def parity_config(env: str, algo: str, overrides: dict | None = None):
    """The paper preset's config of ``algo`` on ``env``, on the reference backend in fp32 (``overrides``
    on top): the step the fast backends are held equal to by their own tests."""
    from robustbench_rl.algorithms import ALGORITHMS
    from robustbench_rl.presets import get_preset
    from robustbench_rl.training import build_config

    spec, preset = ALGORITHMS[algo], get_preset("paper", env)
    fixed = {"backend": "reference", "train_precision": "float32"}
    if spec.robust:  # the prior samples in one draw, as the authors' code draws them
        fixed |= {"sample_precision": "float32", "sample_chunk": preset.batch_size * preset.n_next_samples}
    return build_config(spec, preset, preset.delta if spec.robust else None, {**fixed, **(overrides or {})})


def make_model(env: str, algo: str, overrides: dict | None = None, seed: int = PARITY_SEED,
               dtype: torch.dtype = torch.float32):
    """The suite's model for a parity run; ``dtype`` float64 runs its networks and optimizers in
    double precision (the reference step is dtype-generic), where float noise is about 1e-16 and
    cannot grow to a visible error within a few hundred steps: what is left is a difference in the update."""
    from robustbench_rl.algorithms import ALGORITHMS

    data = load_data(env)
    config = parity_config(env, algo, overrides)
    if dtype == torch.float64:
        # the authors' Q target multiplies a bool tensor by gamma, which makes gamma an fp32 0.99
        # (0.99000001) in a float64 run; the suite takes it so in float64 too (fp32 runs are the same)
        config = dataclasses.replace(config, gamma=float(np.float32(config.gamma)))
    model = ALGORITHMS[algo].cls(data.observations.shape[1], data.actions.shape[1], config, seed)
    if dtype != torch.float32:
        for name in ("actor", "critic", "critic_target", "value", "value_target", "dual_net", "vae"):
            if getattr(model, name, None) is not None:
                getattr(model, name).to(dtype)
        model.log_alpha.data = model.log_alpha.data.to(dtype)
        model.dtype = dtype
    return model


@dataclass(frozen=True)
class ParityData:
    """Transitions in the env's units: actions as the env takes them, raw rewards."""

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    action_low: np.ndarray
    action_high: np.ndarray

    def save(self, path: Path) -> None:
        np.savez_compressed(path, **{k: getattr(self, k) for k in self.__dataclass_fields__})


def load_data(env: str, directory: Path = DATA_DIR) -> ParityData:
    with np.load(Path(directory) / f"{env}_data.npz", allow_pickle=False) as f:
        return ParityData(**{k: f[k] for k in ParityData.__dataclass_fields__})


def suite_tensors(env: str, data: ParityData, dtype: torch.dtype = torch.float32):
    """The dataset as the suite's training reads it (:func:`robustbench_rl.training.tensors_from_dataset`):
    actions normalized to [-1, 1], the preset's reward transform and time-out setting."""
    from robustbench_rl.presets import get_preset
    from robustbench_rl.training import tensors_from_dataset

    preset = get_preset("paper", env)
    ds = SimpleNamespace(observations=data.observations, actions=data.actions, rewards=data.rewards,
                         next_observations=data.next_observations, terminated=data.terminated,
                         truncated=data.truncated,
                         manifest={"action_low": data.action_low.tolist(), "action_high": data.action_high.tolist()})
    batch = tensors_from_dataset(ds, preset.reward_transform, preset.timeouts_as_terminals)
    batch = type(batch)(*(x.to(dtype) for x in batch))
    if dtype == torch.float64:
        # the normalization in float64, where it is exact for these bounds: the networks then see
        # the very actions of the data (fp32 normalization rounds a + 1 and a + 2, about 6e-8)
        low, high = (torch.as_tensor(x, dtype=torch.float64) for x in (data.action_low, data.action_high))
        raw = torch.as_tensor(data.actions, dtype=torch.float64)
        batch = batch._replace(actions=(2.0 * (raw - low) / (high - low) - 1.0).clamp(-1.0, 1.0))
    return batch


def minibatch_indices(n_rows: int, batch_size: int, steps: int, seed: int = BATCH_SEED) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [torch.randint(0, n_rows, (batch_size,), generator=g) for _ in range(steps)]


@contextlib.contextmanager
def recorded(draws: list, losses: list):
    """Record, while it is open, every ``torch.randn`` drawn from a generator (``draws``) and the
    value of every scalar that ``backward`` is called on (``losses``)."""
    randn, backward = torch.randn, torch.Tensor.backward

    def recording_randn(*args, **kwargs):
        out = randn(*args, **kwargs)
        if kwargs.get("generator") is not None:
            draws.append(out.clone())
        return out

    def recording_backward(self, *args, **kwargs):
        if self.numel() == 1:
            losses.append(float(self.detach()))
        return backward(self, *args, **kwargs)

    torch.randn, torch.Tensor.backward = recording_randn, recording_backward
    try:
        yield
    finally:
        torch.randn, torch.Tensor.backward = randn, backward


def loss_names(algo: str, phase: str, dual_steps: int = 5) -> list[str]:
    """The losses of one suite step in the order it takes their gradients."""
    if phase == "vae":
        return ["vae"]
    policy = ["v", "q", "actor", "alpha"]
    return ["vae"] + [f"dual{i}" for i in range(dual_steps)] + policy if algo != "sac" else policy


def suite_step(model, batch) -> tuple[dict[str, torch.Tensor], dict[str, float]]:
    """One ``model.update(batch)``: the random draws it made, by role, and its losses by name.

    Roles: ``vae_eps`` (the VAE loss's reparameterisation noise ``[B, L]``), ``prior`` (the m latent
    draws per row ``[B, m, L]``) and ``actor_eps`` (the policy's noise ``[B, A]``).
    """
    draws, losses = [], []
    pretraining = getattr(model, "vae_steps", None) is not None and model.vae_steps < model.config.vae_pretrain_steps
    with recorded(draws, losses):
        model.update(batch)
    roles = {}
    if model.name == "sac":
        roles["actor_eps"] = draws[0]
    elif pretraining:
        roles["vae_eps"] = draws[0]
    else:
        roles["vae_eps"], roles["actor_eps"] = draws[0], draws[-1]
        roles["prior"] = torch.cat(draws[1:-1])
    names = loss_names(model.name, "vae" if pretraining else "policy", getattr(model.config, "dual_steps", 0))
    if len(names) != len(losses):
        raise RuntimeError(f"expected the losses {names}, the step took {len(losses)}")
    return roles, dict(zip(names, losses))


def network_vectors(model) -> dict[str, torch.Tensor]:
    """Every trained network and target of one seed's model, flattened in float64."""
    flat = lambda mod: torch.cat([p.detach().double().reshape(-1) for p in mod.parameters()])  # noqa: E731
    out = {"actor": flat(model.actor), "critic": flat(model.critic), "critic_target": flat(model.critic_target)}
    if model.value is not None:
        out |= {"value": flat(model.value), "value_target": flat(model.value_target)}
    if hasattr(model, "dual_net"):
        out |= {"dual_net": flat(model.dual_net), "vae": flat(model.vae[0])}
    out["log_alpha"] = model.log_alpha.detach().double().reshape(-1)
    return out


_PROJECTIONS: dict[tuple[str, int], torch.Tensor] = {}


def _projections(name: str, n: int) -> torch.Tensor:
    """N_PROJECTIONS random-sign vectors of length n, the same on every machine: ``[K, n]``."""
    key = (name, n)
    if key not in _PROJECTIONS:
        g = torch.Generator().manual_seed(zlib.crc32(name.encode()))
        _PROJECTIONS[key] = torch.randint(0, 2, (N_PROJECTIONS, n), generator=g).double() * 2 - 1
    return _PROJECTIONS[key]


def fingerprint(name: str, vector: torch.Tensor) -> np.ndarray:
    """``[sum of squares, r_1 . v, ..., r_K . v]`` for random-sign vectors r_k (float64)."""
    return torch.cat([vector.pow(2).sum().reshape(1), _projections(name, vector.numel()) @ vector]).numpy()


def relative_error(fp: np.ndarray, reference: np.ndarray) -> float:
    """An estimate of ``||v - v_ref|| / ||v_ref||`` from two fingerprints.

    A random-sign projection of the difference has the difference's norm as its standard deviation,
    and the sum of squares moves by about twice the norm's projection on v_ref.
    """
    norm = float(np.sqrt(max(reference[0], 1e-300)))
    return float(max(abs(fp[0] - reference[0]) / (2 * norm * norm), np.max(np.abs(fp[1:] - reference[1:])) / norm))


def loss_error(suite: float, reference: float, name: str) -> float:
    """Relative error of one loss, the suite's scaled as the reference writes it (:data:`LOSS_FACTORS`);
    losses near zero are measured against 1e-3."""
    scaled = suite * LOSS_FACTORS.get(name, 1.0)
    return abs(scaled - reference) / max(abs(reference), 1e-3)


@dataclass
class Trajectory:
    """One implementation's side of a parity run: per step its losses and its networks' fingerprints."""

    meta: dict
    steps: list[dict]  # {"phase": "vae"|"policy", "losses": {name: value}, "fingerprints": {net: [..]}}

    def save(self, path: Path) -> None:
        Path(path).write_text(json.dumps({"meta": self.meta, "steps": self.steps}, separators=(",", ":")) + "\n")

    @classmethod
    def load(cls, path: Path) -> Trajectory:
        raw = json.loads(Path(path).read_text())
        return cls(raw["meta"], raw["steps"])


def trajectory_path(env: str, algo: str, directory: Path = DATA_DIR) -> Path:
    return Path(directory) / f"{env}_{algo}_authors.json"


def replay(env: str, algo: str, overrides: dict | None = None, directory: Path = DATA_DIR,
           policy_steps: int | None = None, dtype: torch.dtype | None = None, stop_at_failure: bool = False) -> dict:
    """The suite against a recorded trajectory: the largest relative error of every network and loss,
    and the first step (1-based, pre-training steps first) where anything exceeded the tolerance of
    the trajectory's precision. ``dtype`` runs the suite in another precision than the recording's
    (fp32 against a float64 recording measures what fp32 rounding alone does over the run).
    ``policy_steps`` replays the pre-training and that many policy steps; ``stop_at_failure`` stops
    at the first step over the tolerance."""
    traj = Trajectory.load(trajectory_path(env, algo, directory))
    steps = traj.steps
    if policy_steps is not None:
        keep = [i for i, s in enumerate(steps) if s["phase"] == "vae"][-1:] or [-1]
        steps = steps[: keep[0] + 1 + policy_steps]
    recorded = DTYPES[traj.meta["dtype"]]
    dtype = dtype or recorded
    tolerance = TOLERANCE if dtype == torch.float32 else TOLERANCE_FLOAT64
    model = make_model(env, algo, overrides, traj.meta["model_seed"], dtype)
    if dtype != recorded:  # the actor's noise drawn as the recording drew it, then rounded (SAC only:
        if algo != "sac":  # the VAE's draws follow the model's dtype)
            raise ValueError("a replay in another precision than the recording's is for SAC")
        draw, model.dtype = model.noise, recorded
        model.noise = lambda *a, **k: draw(*a, **k).to(dtype)
    tensors = suite_tensors(env, load_data(env, directory), dtype)
    indices = minibatch_indices(tensors.observations.shape[0], model.config.batch_size, len(steps),
                                traj.meta["batch_seed"])
    worst: dict[str, float] = {}
    first = None
    curve = []
    for t, (row, idx) in enumerate(zip(steps, indices), start=1):
        _, losses = suite_step(model, type(tensors)(*(x[idx] for x in tensors)))
        errors = {f"loss/{k}": loss_error(losses[k], v, k) for k, v in row["losses"].items()}
        vectors = network_vectors(model)
        errors |= {f"net/{k}": relative_error(fingerprint(k, vectors[k]), np.asarray(v))
                   for k, v in row["fingerprints"].items()}
        for k, e in errors.items():
            worst[k] = max(worst.get(k, 0.0), e)
        curve.append(max(errors.values()))
        if first is None and curve[-1] > tolerance:
            first = (t, max(errors, key=errors.get))
            if stop_at_failure:
                break
    return {"worst": worst, "first_failure": first, "steps": len(steps), "tolerance": tolerance,
            "largest_error_by_step": curve}
