"""Offline datasets: a behavior policy trained online with d3rlpy, then epsilon-greedy collection.

A dataset is a directory of ``.npy`` arrays and a ``manifest.json`` holding the env, the behavior
algorithm and its steps, epsilon, seed, counts, library versions, what its bits depend on
(:func:`determinism`) and the SHA-256 of every array file; :func:`load_dataset` verifies every hash.
The same settings and seed give the same bits on the same machine and thread count. Actions are stored in the env's own action space;
``terminated`` and ``truncated`` are kept apart (a time-out is not a terminal state).
"""

from __future__ import annotations

import platform
import time
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

import envs
from algorithms.d3rlpy_algos import import_d3rlpy
from robustbench_rl import store
from robustbench_rl.progress import Progress

ARRAYS = ("observations", "actions", "rewards", "next_observations", "terminated", "truncated")
BEHAVIORS = ("td3", "sac")
# how the behavior policy is trained and the data collected:
# - "authors": as the DR-SAC authors' data script does: d3rlpy on the raw env with no action scaler
#   (so a tanh policy acts in [-1, 1] of the env's range), no exploration noise, 50 updates every 50
#   env steps from step 10,000 on; then episode by episode (episode k reset with seed + k), with
#   probability epsilon ``action_space.sample()``, else the policy's deterministic action
# - "project": d3rlpy on the env rescaled to [-1, 1] (the full range), Gaussian exploration noise 0.1
#   (TD3), one update per step after a short warm-up; 16 env streams collected in lockstep
PROTOCOLS = ("authors", "project")
AUTHORS_FIT_ONLINE = {"update_interval": 50, "n_updates": 50, "update_start_step": 10_000, "random_steps": 0}

# reward transforms of the authors' code, applied when training reads the data (SPEC section 3)
REWARD_TRANSFORMS = {
    "pendulum": lambda r: (r + 8.0) / 8.0,
    "lunarlander": lambda r: np.where(r <= -100.0, -10.0, r),
}


@dataclass(frozen=True)
class Dataset:
    path: Path
    manifest: dict
    observations: np.ndarray  # [N, S] float32
    actions: np.ndarray  # [N, A] float32, env action space
    rewards: np.ndarray  # [N] float32, raw env reward
    next_observations: np.ndarray  # [N, S]
    terminated: np.ndarray  # [N] bool
    truncated: np.ndarray  # [N] bool

    def __len__(self) -> int:
        return len(self.rewards)


def library_versions() -> dict[str, str]:
    import torch

    d3rlpy = import_d3rlpy()

    return {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "gymnasium": gym.__version__,
        "torch": torch.__version__,
        "d3rlpy": d3rlpy.__version__,
    }


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text(encoding="utf-8").splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def determinism() -> dict:
    """What a generation's bits depend on besides its settings and seed: the same settings and seed
    give identical arrays on the same CPU, thread count and library versions. The float sums of
    torch's CPU kernels are split across its threads, so another thread count gives other weights."""
    import torch

    d3rlpy = import_d3rlpy()
    return {
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "d3rlpy": d3rlpy.__version__,
        "numpy": np.__version__,
        "cpu": _cpu_name(),
        "deterministic_algorithms": torch.are_deterministic_algorithms_enabled(),
    }


def _normalized_env(env: gym.Env) -> gym.Env:
    """The env with actions rescaled to [-1, 1], the space d3rlpy's tanh policies act in."""
    shape = env.action_space.shape
    return gym.wrappers.RescaleAction(env, np.full(shape, -1.0, np.float32), np.full(shape, 1.0, np.float32))


def _check_protocol(protocol: str) -> None:
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown data protocol '{protocol}'; valid: {', '.join(PROTOCOLS)}")


def fit_online_settings(protocol: str, steps: int) -> dict:
    """d3rlpy ``fit_online``'s update schedule for a data protocol (see PROTOCOLS)."""
    _check_protocol(protocol)
    if protocol == "authors":
        return dict(AUTHORS_FIT_ONLINE)
    warmup = min(1_000, max(steps // 5, 1))
    return {"update_interval": 1, "n_updates": 1, "update_start_step": warmup, "random_steps": warmup}


def train_behavior_policy(
    env_key: str, behavior: str, steps: int, seed: int, progress: bool = True, protocol: str = "project"
):
    """Train TD3 or SAC online with d3rlpy on the nominal env; returns the d3rlpy algorithm."""
    d3rlpy = import_d3rlpy()

    schedule = fit_online_settings(protocol, steps)
    d3rlpy.seed(seed)
    env = envs.make(env_key, seed=seed)
    if protocol == "project":
        env = _normalized_env(env)
        env.action_space.seed(seed)  # the rescaled space is a new one, with a generator of its own
    env.reset(seed=seed)
    if behavior == "td3":
        algo = d3rlpy.algos.TD3Config(batch_size=256).create(device="cpu:0")
        explorer = d3rlpy.algos.NormalNoise(std=0.1) if protocol == "project" else None
    elif behavior == "sac":
        algo = d3rlpy.algos.SACConfig(batch_size=256).create(device="cpu:0")
        explorer = None
    else:
        raise ValueError(f"unknown behavior algorithm '{behavior}'; valid: {', '.join(BEHAVIORS)}")
    # the rate leaves out the steps before the first update, which cost a fraction of one after it
    bar = Progress(steps, f"behavior {behavior}", enabled=progress, warmup=schedule["update_start_step"])

    def callback(algo, epoch, total_step):
        bar.update(total_step)

    buffer = d3rlpy.dataset.create_fifo_replay_buffer(limit=max(steps, 1_000), env=env)
    algo.fit_online(
        env, buffer, explorer, n_steps=steps, n_steps_per_epoch=max(steps, 1), **schedule,
        logger_adapter=d3rlpy.logging.NoopAdapterFactory(), show_progress=False, callback=callback,
        save_interval=10**9,
    )
    bar.close()
    return algo


def collect_episodes(
    env_key: str, policy, samples: int, epsilon: float, seed: int, progress: bool = True
) -> dict[str, np.ndarray]:
    """The authors' epsilon-greedy collection: one env, episode k reset with seed ``seed + k``; with
    probability epsilon (numpy's legacy generator seeded with ``seed``) ``action_space.sample()``
    (the space seeded with ``seed``), else ``policy(obs [1, S])[0]``, passed to the env as it is.
    Stops after ``samples`` transitions; a last episode cut short is marked truncated.
    """
    rng = np.random.RandomState(seed)
    env = envs.make(env_key)
    env.action_space.seed(seed)
    buf = {k: [] for k in ARRAYS}
    bar = Progress(samples, "collect", enabled=progress)
    episode = 0
    while len(buf["rewards"]) < samples:
        obs, _ = env.reset(seed=seed + episode)
        episode += 1
        done = False
        while not done and len(buf["rewards"]) < samples:
            if rng.random() < epsilon:
                action = env.action_space.sample()
            else:
                action = np.asarray(policy(obs[np.newaxis].astype(np.float32))[0], dtype=env.action_space.dtype)
            nxt, r, term, trunc, _ = env.step(action)
            for k, v in zip(ARRAYS, (obs, action, r, nxt, term, trunc)):
                buf[k].append(v)
            obs, done = nxt, term or trunc
            if len(buf["rewards"]) % 10_000 == 0:
                bar.update(len(buf["rewards"]))
    bar.close()
    if not (buf["terminated"][-1] or buf["truncated"][-1]):
        buf["truncated"][-1] = True
    dtypes = {"terminated": bool, "truncated": bool}
    return {k: np.ascontiguousarray(np.asarray(v), dtype=dtypes.get(k, np.float32)) for k, v in buf.items()}


def collect(
    env_key: str, policy, samples: int, epsilon: float, seed: int, n_envs: int = 16, progress: bool = True
) -> dict[str, np.ndarray]:
    """Epsilon-greedy collection: with probability epsilon a uniformly random action, else the
    behavior policy's. ``policy(obs_batch) -> actions in [-1, 1]``. n_envs streams are stepped in
    lockstep with one batched policy call; each stream's transitions stay contiguous (episodes in
    order, as d3rlpy's MDPDataset wants) and the last one of a stream cut short is marked truncated.
    """
    rng = np.random.default_rng(seed)
    streams = [envs.make(env_key, seed=seed + 1000 + i) for i in range(n_envs)]
    space = streams[0].action_space
    low, high = space.low.astype(np.float64), space.high.astype(np.float64)
    per_stream = -(-samples // n_envs)
    obs = np.stack([e.reset(seed=seed + 1000 + i)[0] for i, e in enumerate(streams)])
    buf = {k: [[] for _ in range(n_envs)] for k in ARRAYS}
    bar = Progress(per_stream * n_envs, "collect", enabled=progress)
    for t in range(per_stream):
        act_norm = np.asarray(policy(obs.astype(np.float32)), dtype=np.float64).reshape(n_envs, -1)
        random_mask = rng.random(n_envs) < epsilon
        act_norm[random_mask] = rng.uniform(-1.0, 1.0, size=(int(random_mask.sum()), act_norm.shape[1]))
        actions = low + (np.clip(act_norm, -1.0, 1.0) + 1.0) * 0.5 * (high - low)
        for i, e in enumerate(streams):
            nxt, r, term, trunc, _ = e.step(actions[i].astype(space.dtype))
            for k, v in zip(ARRAYS, (obs[i].copy(), actions[i].copy(), r, nxt, term, trunc)):
                buf[k][i].append(v)
            obs[i] = e.reset()[0] if (term or trunc) else nxt
        bar.update((t + 1) * n_envs)
    bar.close()
    for i in range(n_envs):
        if not (buf["terminated"][i][-1] or buf["truncated"][i][-1]):
            buf["truncated"][i][-1] = True
    out = {k: np.concatenate([np.asarray(s) for s in buf[k]])[:samples] for k in ARRAYS}
    if not (out["terminated"][-1] or out["truncated"][-1]):
        out["truncated"][-1] = True
    dtypes = {"terminated": bool, "truncated": bool}
    return {k: np.ascontiguousarray(v, dtype=dtypes.get(k, np.float32)) for k, v in out.items()}


def generate_dataset(
    data_dir: Path, env_key: str, behavior: str, behavior_steps: int, samples: int, epsilon: float, seed: int,
    progress: bool = True, protocol: str = "project",
) -> Path:
    """Train the behavior policy, collect, and write the dataset directory atomically."""
    _check_protocol(protocol)
    t0 = time.perf_counter()
    algo = train_behavior_policy(env_key, behavior, behavior_steps, seed, progress, protocol)
    t_behavior = time.perf_counter() - t0
    if protocol == "authors":
        arrays = collect_episodes(env_key, algo.predict, samples, epsilon, seed, progress=progress)
    else:
        arrays = collect(env_key, algo.predict, samples, epsilon, seed, progress=progress)
    name = store.dataset_name(behavior, behavior_steps, epsilon, samples, seed, protocol)
    final = store.dataset_dir(data_dir, env_key, name)
    behavior_info = {"algorithm": behavior, "steps": behavior_steps, "library": "d3rlpy",
                     "train_seconds": round(t_behavior, 2), "protocol": protocol,
                     "fit_online": fit_online_settings(protocol, behavior_steps),
                     "action_space": "raw env" if protocol == "authors" else "rescaled to [-1, 1]",
                     "exploration": "none" if protocol == "authors" or behavior == "sac" else "NormalNoise(0.1)",
                     "collection": "episodes, deterministic action" if protocol == "authors"
                     else "16 streams in lockstep"}
    return write_dataset(final, env_key, arrays, behavior_info, epsilon, seed,
                         behavior_model=lambda path: algo.save(str(path)))


def write_dataset(final: Path, env_key: str, arrays: dict[str, np.ndarray], behavior: dict, epsilon: float,
                  seed: int, behavior_model=None) -> Path:
    """Write the arrays and their manifest in a staging directory, then rename it to ``final``.

    ``behavior_model(path)``, if given, saves the behavior policy (d3rlpy's ``.d3`` file) beside them.
    """
    spec = envs.get_spec(env_key)
    space = envs.make(env_key).action_space
    with store.staging_dir(final) as tmp:
        hashes = {}
        for k in ARRAYS:
            np.save(tmp / f"{k}.npy", arrays[k])
            hashes[f"{k}.npy"] = store.sha256_file(tmp / f"{k}.npy")
        if behavior_model is not None:
            behavior_model(tmp / "behavior_policy.d3")
            hashes["behavior_policy.d3"] = store.sha256_file(tmp / "behavior_policy.d3")
        manifest = {
            "format_version": store.DATASET_FORMAT_VERSION,
            "kind": "robustbench-dataset",
            "env": env_key,
            "gym_id": spec.gym_id,
            "parameters": {p.name: p.nominal for p in spec.params},
            "behavior": behavior,
            "epsilon": epsilon,
            "seed": seed,
            "counts": {
                "transitions": int(len(arrays["rewards"])),
                "terminated": int(arrays["terminated"].sum()),
                "truncated": int(arrays["truncated"].sum()),
            },
            "observation_dim": int(arrays["observations"].shape[1]),
            "action_dim": int(arrays["actions"].shape[1]),
            "action_low": space.low.tolist(),
            "action_high": space.high.tolist(),
            "mean_reward": float(arrays["rewards"].mean()),
            "versions": library_versions(),
            "determinism": determinism(),
            "sha256": hashes,
        }
        store.atomic_write_json(tmp / "manifest.json", manifest)
    return final


def load_dataset(path: Path) -> Dataset:
    """Read a dataset directory, verifying its format version and the SHA-256 of every array."""
    path = Path(path)
    manifest_path = path / "manifest.json"
    manifest = store.read_json(manifest_path)
    if manifest.get("kind") != "robustbench-dataset" or manifest.get("format_version") != store.DATASET_FORMAT_VERSION:
        raise store.StoreError(
            f"{manifest_path}: not a robustbench dataset of format version {store.DATASET_FORMAT_VERSION} "
            f"(found kind={manifest.get('kind')!r}, format_version={manifest.get('format_version')!r})"
        )
    arrays = {}
    for k in ARRAYS:
        f = path / f"{k}.npy"
        if not f.is_file():
            raise store.StoreError(f"{f}: missing")
        digest = store.sha256_file(f)
        if digest != manifest["sha256"].get(f"{k}.npy"):
            raise store.StoreError(f"{f}: checksum mismatch (SHA-256 {digest[:12]}... differs from the manifest)")
        try:
            arrays[k] = np.load(f, allow_pickle=False)
        except ValueError as e:
            raise store.StoreError(f"{f}: unreadable ({e})") from None
    return Dataset(path=path, manifest=manifest, **arrays)


def find_datasets(data_dir: Path, env_key: str) -> list[Path]:
    base = Path(data_dir) / env_key
    if not base.is_dir():
        return []
    return sorted(p for p in base.iterdir() if p.is_dir() and not p.name.startswith(".") and (p / "manifest.json").is_file())


def to_mdp_dataset(ds: Dataset, reward_transform: str | None = None, timeouts_as_terminals: bool = False):
    """The dataset as a d3rlpy ``MDPDataset`` (actions in [-1, 1]; terminals and time-outs kept apart,
    unless ``timeouts_as_terminals`` marks a time-out as terminal too)."""
    d3rlpy = import_d3rlpy()

    low = np.asarray(ds.manifest["action_low"], dtype=np.float32)
    high = np.asarray(ds.manifest["action_high"], dtype=np.float32)
    rewards = ds.rewards if reward_transform is None else REWARD_TRANSFORMS[reward_transform](ds.rewards)
    terminals = ds.terminated | ds.truncated if timeouts_as_terminals else ds.terminated
    return d3rlpy.dataset.MDPDataset(
        observations=ds.observations,
        actions=2.0 * (ds.actions - low) / (high - low) - 1.0,
        rewards=np.asarray(rewards, dtype=np.float32).reshape(-1, 1),
        terminals=terminals.astype(np.float32),
        timeouts=(ds.truncated & ~terminals).astype(np.float32),  # d3rlpy: never both on one row
    )
