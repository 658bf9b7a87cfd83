"""Offline datasets: a behavior policy trained online (d3rlpy's TD3 or SAC), then epsilon-greedy collection.

A dataset is a directory of ``.npy`` arrays and a ``manifest.json`` holding the env, the behavior
algorithm and its steps, epsilon, seed, counts, library versions, what its bits depend on
(:func:`determinism`) and the SHA-256 of every array file; :func:`load_dataset` verifies every hash.
Beside them, the behavior policy's parameters (robustbench_rl.behavior_policy), hashed likewise. Actions are stored in the env's own action space; ``terminated`` and ``truncated`` are kept apart (a
time-out is not a terminal state).

The same settings and seed give the same bits on the same machine and thread count, and so does a
generation interrupted (Ctrl-C, SIGKILL, a crash) and resumed by the same command: both stages
checkpoint their whole state (robustbench_rl.resume).
"""

from __future__ import annotations

import hashlib
import io
import platform
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

from robustbench_rl import behavior_policy as policy_file
from robustbench_rl import envs
from robustbench_rl.algorithms.d3rlpy_algos import import_d3rlpy
from robustbench_rl import store
from robustbench_rl.progress import Progress
from robustbench_rl.resume import (
    CHECKPOINT_STEPS,
    Checkpoints,
    Replayable,
    Stage,
    global_rng_state,
    set_global_rng_state,
    set_space_state,
    space_state,
)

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

# reward transforms of the authors' code, applied when training reads the data (docs/design.md, Reward
# transforms)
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

    versions = library_versions()
    return {
        "torch_threads": torch.get_num_threads(),
        **{k: versions[k] for k in ("torch", "d3rlpy", "numpy")},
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


EXPLORATION_STD = 0.1  # the project protocol's TD3 exploration: d3rlpy's NormalNoise(std=0.1)
# who runs the behavior training: the suite's lean step on d3rlpy's networks (robustbench_rl.behavior_engine),
# or d3rlpy's own fit_online step; the same weights bit for bit, so the same dataset
ENGINES = ("suite", "d3rlpy")


def _behavior_algo(behavior: str, protocol: str):
    """The d3rlpy algorithm of a behavior policy and its explorer (None: the policy's own sampling)."""
    d3rlpy = import_d3rlpy()

    if behavior == "td3":
        algo = d3rlpy.algos.TD3Config(batch_size=256).create(device="cpu:0")
        return algo, d3rlpy.algos.NormalNoise(std=EXPLORATION_STD) if protocol == "project" else None
    if behavior == "sac":
        return d3rlpy.algos.SACConfig(batch_size=256).create(device="cpu:0"), None
    raise ValueError(f"unknown behavior algorithm '{behavior}'; valid: {', '.join(BEHAVIORS)}")


def _model_bytes(algo) -> bytes:
    """The algorithm's networks and optimizer states, as d3rlpy's ``save_model`` writes them."""
    f = io.BytesIO()
    algo.impl.save_model(f)
    return f.getvalue()


class _D3rlpyStep:
    """d3rlpy's own step: its replay buffer, ``sample_action`` or explorer, and ``update``."""

    def __init__(self, algo, explorer, buffer) -> None:
        self.algo, self.explorer, self.buffer = algo, explorer, buffer

    def act(self, observation: np.ndarray, step: int) -> np.ndarray:
        if self.explorer is not None:
            return self.explorer.sample(self.algo, observation[np.newaxis], step)[0]
        return self.algo.sample_action(observation[np.newaxis])[0]

    def store(self, observation, action, reward, next_observation, terminated: bool, truncated: bool) -> None:
        self.buffer.append(observation, action, float(reward))
        if terminated or truncated:
            self.buffer.clip_episode(terminated)

    @property
    def transition_count(self) -> int:
        return self.buffer.transition_count

    def update(self) -> None:
        self.algo.update(self.buffer.sample_transition_batch(self.algo.batch_size))

    def finish(self) -> None:
        self.buffer.clip_episode(False)

    def state(self) -> dict:
        """As the suite's step saves it: d3rlpy's buffer as the suite's arrays (plain data, the same transitions)."""
        from robustbench_rl.behavior_engine import TransitionBuffer

        dims = self.algo.impl.observation_shape[0], self.algo.impl.action_size
        transitions = TransitionBuffer.from_d3rlpy(self.buffer, max(self.buffer.transition_count, 1), *dims)
        return {"grad_step": self.algo.grad_step, "transitions": transitions.state()}


class _SuiteStep:
    """The suite's step (robustbench_rl.behavior_engine): the same draws, transitions and updates."""

    def __init__(self, algo, explorer, buffer) -> None:
        from robustbench_rl.behavior_engine import Learner

        self.algo, self.noise, self.buffer = algo, explorer is not None, buffer
        self.learner = Learner(algo, algo.batch_size)

    def act(self, observation: np.ndarray, step: int) -> np.ndarray:
        if self.noise:  # d3rlpy's NormalNoise: the greedy action plus N(0, std), clipped to [-1, 1]
            action = self.learner.act(observation, sample=False)
            return np.clip(action + np.random.normal(0.0, EXPLORATION_STD, size=action.shape), -1.0, 1.0)
        return self.learner.act(observation, sample=True)

    def store(self, observation, action, reward, next_observation, terminated: bool, truncated: bool) -> None:
        self.buffer.store(observation, action, float(reward), next_observation, terminated, truncated)

    @property
    def transition_count(self) -> int:
        return self.buffer.count

    def update(self) -> None:
        self.learner.update(self.buffer.sample(self.algo.batch_size))

    def finish(self) -> None:
        self.algo._grad_step = self.learner.grad_step

    def state(self) -> dict:
        return {"grad_step": self.learner.grad_step, "transitions": self.buffer.state()}


def _check_engine(engine: str) -> None:
    if engine not in ENGINES:
        raise ValueError(f"unknown behavior engine '{engine}'; valid: {', '.join(ENGINES)}")


class ActionHistory:
    """Every action behavior training gave the env, in order, as given (its dtype kept: an env computes
    with a float32 action otherwise than with the same number in float64). A checkpoint holds it in
    place of the replay buffer, which the env replayed from its first reset writes again: a few bytes
    an env step, where the buffer takes two observations."""

    def __init__(self, steps: int, act_dim: int) -> None:
        self.actions = np.zeros((steps, act_dim), np.float64)
        self.float32 = np.zeros(steps, bool)
        self.count = 0

    def add(self, action) -> None:
        action = np.asarray(action)
        self.actions[self.count], self.float32[self.count] = action, action.dtype == np.float32
        self.count += 1

    def __getitem__(self, k: int) -> np.ndarray:
        return self.actions[k].astype(np.float32) if self.float32[k] else self.actions[k].copy()

    def state(self) -> dict:
        return {"actions": self.actions[: self.count].copy(), "float32": self.float32[: self.count].copy()}

    def load(self, state: dict) -> None:
        n = len(state["float32"])
        self.actions[:n], self.float32[:n], self.count = state["actions"], state["float32"], n


def _buffer_digest(transitions: dict) -> str:
    """The SHA-256 of a replay buffer's state (TransitionBuffer.state): its arrays, episode and pending step."""
    h = hashlib.sha256()
    for k in sorted(transitions["arrays"]):
        v = np.ascontiguousarray(transitions["arrays"][k])
        h.update(f"{k}{v.dtype}{v.shape}".encode())
        h.update(v.tobytes())
    h.update(repr(transitions["episode"]).encode())
    pending = transitions["pending"]
    # the step still to be stored, as the buffer will store it (float32): either engine's form of it
    h.update(b"none" if pending is None else b"".join(np.asarray(x, np.float32).tobytes() for x in pending))
    return h.hexdigest()


def _replay_history(env: gym.Env, run, history: ActionHistory, observation: np.ndarray) -> np.ndarray:
    """Give the env (reset as training starts) the history's actions, storing each step in ``run``'s
    buffer as training did; returns the observation training goes on from."""
    for k in range(history.count):
        action = history[k]
        next_observation, reward, terminated, truncated, _ = env.step(action)
        run.store(observation, action, reward, next_observation, terminated, truncated)
        observation = env.reset()[0] if terminated or truncated else next_observation
    return observation


def _resumed_buffer(saved: dict, engine: str, env: gym.Env, limit: int):
    """The replay buffer of a checkpoint (both engines save the suite's arrays), in the engine's form:
    either engine resumes the other's."""
    from robustbench_rl.behavior_engine import TransitionBuffer

    buffer = TransitionBuffer.from_state(saved["transitions"], limit)
    return buffer.to_d3rlpy(env, limit) if engine == "d3rlpy" else buffer


def train_behavior_policy(
    env_key: str, behavior: str, steps: int, seed: int, progress: bool = True, protocol: str = "project",
    checkpoint: Stage | None = None, engine: str = "suite",
):
    """Train TD3 or SAC online with d3rlpy's algorithm on the nominal env; returns the d3rlpy algorithm.

    The loop is d3rlpy's ``fit_online`` step for step (the same draws from the same generators, the
    same updates), written out so that it can stop and go on: with ``checkpoint`` it saves its state
    (networks, optimizers, update count, replay buffer, env, every generator) when due, and the
    trained policy at the end, and starts from the last one saved, which gives the weights an
    uninterrupted run gives. ``engine`` (ENGINES) runs each step: "d3rlpy", d3rlpy's own buffer,
    acting and update; "suite", the same on flat arrays (robustbench_rl.behavior_engine), with the
    same weights bit for bit. Either resumes the other's checkpoints.
    """
    d3rlpy = import_d3rlpy()
    from d3rlpy.algos.utility import assert_action_space_with_env, build_scalers_with_env

    _check_engine(engine)
    schedule = fit_online_settings(protocol, steps)
    d3rlpy.seed(seed)
    env = envs.make(env_key, seed=seed)
    if protocol == "project":
        env = _normalized_env(env)
        env.action_space.seed(seed)  # the rescaled space is a new one, with a generator of its own
    env = Replayable(env)
    env.reset(seed=seed)
    algo, explorer = _behavior_algo(behavior, protocol)
    saved = checkpoint.load() if checkpoint is not None else None
    if saved is not None and saved["step"] == steps:
        algo.build_with_env(env)
        policy_file.load_model_state(algo, saved["model"], str(checkpoint.saved_in))
        return algo
    limit = max(steps, 1_000)
    # made by both engines: its signatures draw from numpy's generator
    buffer = d3rlpy.dataset.create_fifo_replay_buffer(limit=limit, env=env)
    assert_action_space_with_env(algo, env)
    build_scalers_with_env(algo, env)
    algo.build_with_env(env)
    observation, _ = env.reset()
    first = 1
    history = ActionHistory(steps, env.action_space.shape[0])
    if saved is not None and "transitions" in saved:  # a checkpoint that holds the buffer itself
        observation = checkpoint.replay(env, saved["env"])
        buffer = _resumed_buffer(saved, engine, env, limit)
    elif engine == "suite":
        from robustbench_rl.behavior_engine import TransitionBuffer

        buffer = TransitionBuffer(limit, env.observation_space.shape[0], env.action_space.shape[0])
    run = (_SuiteStep if engine == "suite" else _D3rlpyStep)(algo, explorer, buffer)
    if saved is not None:
        if "history" in saved:  # the buffer written again by the env, replayed
            history.load(saved["history"])
            observation = _replay_history(env, run, history, observation)
            if _buffer_digest(run.state()["transitions"]) != saved["buffer_sha256"]:
                raise store.StoreError(f"{checkpoint.path}: the env, replayed, wrote another replay buffer than "
                                       f"the one recorded; an env that does not replay cannot resume, delete the "
                                       f"directory to start over")
        policy_file.load_model_state(algo, saved["model"], str(checkpoint.saved_in))
        algo._grad_step = saved["grad_step"]  # TD3 updates its actor every other update: counted from here
        if engine == "suite":  # its Learner was made before the count was known
            run.learner.grad_step = saved["grad_step"]
        set_space_state(env.action_space, saved["action_space"])
        set_global_rng_state(saved["rng"])
        first = saved["step"] + 1
        print(f"resume: behavior training from step {saved['step']}", flush=True)
    # the rate leaves out the steps before the first update, which cost a fraction of one after it
    bar = Progress(steps, f"behavior {behavior}", enabled=progress, warmup=schedule["update_start_step"])
    for step in range(first, steps + 1):
        if step < schedule["random_steps"]:
            action = env.action_space.sample()
        else:
            action = run.act(observation, step)
        history.add(action)
        next_observation, reward, terminated, truncated, _ = env.step(action)
        run.store(observation, action, reward, next_observation, terminated, truncated)
        if terminated or truncated:
            observation, _ = env.reset()
        else:
            observation = next_observation
        if step > schedule["update_start_step"] and run.transition_count > algo.batch_size:
            if step % schedule["update_interval"] == 0:
                for _ in range(schedule["n_updates"]):
                    run.update()
        bar.update(step)
        if checkpoint is not None and step < steps and checkpoint.due(step):
            state = run.state()
            checkpoint.save(step, {"step": step, "model": policy_file.model_state(algo), "grad_step": state["grad_step"],
                                   "history": history.state(), "buffer_sha256": _buffer_digest(state["transitions"]),
                                   "rng": global_rng_state(), "action_space": space_state(env.action_space)})
    run.finish()
    bar.close()
    if checkpoint is not None:
        checkpoint.save(steps, {"step": steps, "model": policy_file.model_state(algo)})
    return algo


def _arrays(env: gym.Env, n: int, *lead: int) -> dict[str, np.ndarray]:
    """Empty arrays for ``n`` transitions of ``env`` (each shaped ``[*lead, n, ...]``), in their stored dtypes."""
    obs, act = env.observation_space.shape, env.action_space.shape
    shapes = {"observations": obs, "actions": act, "rewards": (), "next_observations": obs,
              "terminated": (), "truncated": ()}
    return {k: np.zeros((*lead, n, *shapes[k]), dtype=bool if k in ("terminated", "truncated") else np.float32)
            for k in ARRAYS}


def collect_episodes(
    env_key: str, policy, samples: int, epsilon: float, seed: int, progress: bool = True,
    checkpoint: Stage | None = None,
) -> dict[str, np.ndarray]:
    """The authors' epsilon-greedy collection: one env, episode k reset with seed ``seed + k``; with
    probability epsilon (numpy's legacy generator seeded with ``seed``) ``action_space.sample()``
    (the space seeded with ``seed``), else ``policy(obs [1, S])[0]``, passed to the env as it is.
    Stops after ``samples`` transitions; a last episode cut short is marked truncated. With
    ``checkpoint`` it saves its state when due and starts from the last one saved.
    """
    rng = np.random.RandomState(seed)
    env = Replayable(envs.make(env_key))
    env.action_space.seed(seed)
    out = _arrays(env, samples)
    n, episode, done, obs = 0, 0, True, None
    saved = checkpoint.load() if checkpoint is not None else None
    if saved is not None:
        n, episode, done = saved["n"], saved["episode"], saved["done"]
        for k in ARRAYS:
            out[k][:n] = saved["arrays"][k]
        if not done:
            obs = checkpoint.replay(env, saved["env"])
        rng.set_state(saved["rng"])
        set_space_state(env.action_space, saved["action_space"])
    if saved is not None or (checkpoint is not None and checkpoint.resuming):
        print(f"resume: collection from {n} transitions", flush=True)
    bar = Progress(samples, "collect", enabled=progress)
    while n < samples:
        if done:
            obs, _ = env.reset(seed=seed + episode)
            episode += 1
        if rng.random() < epsilon:
            action = env.action_space.sample()
        else:
            action = np.asarray(policy(obs[np.newaxis].astype(np.float32))[0], dtype=env.action_space.dtype)
        nxt, r, term, trunc, _ = env.step(action)
        for k, v in zip(ARRAYS, (obs, action, r, nxt, term, trunc)):
            out[k][n] = v
        n += 1
        obs, done = nxt, term or trunc
        bar.update(n)
        if checkpoint is not None and n < samples and checkpoint.due(n):
            checkpoint.save(n, {"n": n, "episode": episode, "done": done, "arrays": {k: out[k][:n] for k in ARRAYS},
                           "env": env.snapshot(), "rng": rng.get_state(),
                           "action_space": space_state(env.action_space)})
    bar.close()
    if not (out["terminated"][-1] or out["truncated"][-1]):
        out["truncated"][-1] = True
    return out


def collect(
    env_key: str, policy, samples: int, epsilon: float, seed: int, n_envs: int = 16, progress: bool = True,
    checkpoint: Stage | None = None,
) -> dict[str, np.ndarray]:
    """Epsilon-greedy collection: with probability epsilon a uniformly random action, else the
    behavior policy's. ``policy(obs_batch) -> actions in [-1, 1]``. n_envs streams are stepped in
    lockstep with one batched policy call; each stream's transitions stay contiguous (episodes in
    order, as d3rlpy's MDPDataset wants) and the last one of a stream cut short is marked truncated.
    With ``checkpoint`` it saves its state when due and starts from the last one saved.
    """
    rng = np.random.default_rng(seed)
    streams = [Replayable(envs.make(env_key, seed=seed + 1000 + i)) for i in range(n_envs)]
    space = streams[0].action_space
    low, high = space.low.astype(np.float64), space.high.astype(np.float64)
    per_stream = -(-samples // n_envs)
    buf = _arrays(streams[0], per_stream, n_envs)  # [n_envs, per_stream, ...]
    first = 0
    saved = checkpoint.load() if checkpoint is not None else None
    if saved is None:
        obs = np.stack([e.reset(seed=seed + 1000 + i)[0] for i, e in enumerate(streams)])
    else:
        first = saved["t"]
        for k in ARRAYS:
            buf[k][:, :first] = saved["arrays"][k]
        obs = np.stack([checkpoint.replay(e, s) for e, s in zip(streams, saved["envs"])])
        rng.bit_generator.state = saved["rng"]
    if saved is not None or (checkpoint is not None and checkpoint.resuming):
        print(f"resume: collection from {first * n_envs} transitions", flush=True)
    bar = Progress(per_stream * n_envs, "collect", enabled=progress)
    for t in range(first, per_stream):
        act_norm = np.asarray(policy(obs.astype(np.float32)), dtype=np.float64).reshape(n_envs, -1)
        random_mask = rng.random(n_envs) < epsilon
        act_norm[random_mask] = rng.uniform(-1.0, 1.0, size=(int(random_mask.sum()), act_norm.shape[1]))
        actions = low + (np.clip(act_norm, -1.0, 1.0) + 1.0) * 0.5 * (high - low)
        for i, e in enumerate(streams):
            nxt, r, term, trunc, _ = e.step(actions[i].astype(space.dtype))
            for k, v in zip(ARRAYS, (obs[i], actions[i], r, nxt, term, trunc)):
                buf[k][i, t] = v
            obs[i] = e.reset()[0] if (term or trunc) else nxt
        bar.update((t + 1) * n_envs)
        if checkpoint is not None and t + 1 < per_stream and checkpoint.due((t + 1) * n_envs):
            checkpoint.save((t + 1) * n_envs, {"t": t + 1, "arrays": {k: buf[k][:, : t + 1] for k in ARRAYS},
                                          "envs": [e.snapshot() for e in streams], "rng": rng.bit_generator.state})
    bar.close()
    ends = buf["terminated"][:, -1] | buf["truncated"][:, -1]
    buf["truncated"][~ends, -1] = True
    out = {k: np.ascontiguousarray(v.reshape(n_envs * per_stream, *v.shape[2:])[:samples]) for k, v in buf.items()}
    if not (out["terminated"][-1] or out["truncated"][-1]):
        out["truncated"][-1] = True
    return out


def generation_settings(spec: store.DatasetSpec) -> dict:
    """Every input a generation's bits depend on: its settings and :func:`determinism`."""
    return {"env": spec.env, "behavior": spec.behavior, "behavior_steps": spec.behavior_steps,
            "samples": spec.samples, "epsilon": spec.epsilon, "seed": spec.seed, "protocol": spec.protocol,
            "determinism": determinism()}


def saved_progress(data_dir: Path, spec: store.DatasetSpec) -> tuple[int, int]:
    """The behavior steps and the transitions a rerun of this generation resumes from, as its
    checkpoints' metadata say (0, 0: none): what the plan's estimate leaves out."""
    checkpoints = Checkpoints(spec.resume_dir(data_dir), generation_settings(spec))
    trained = checkpoints.stage("behavior", "behavior training").saved_progress()
    if trained < spec.behavior_steps:
        return trained, 0
    # the collection's checkpoints name the policy they collect with, which the trained one is
    return trained, checkpoints.stage("collect", "collection").saved_progress(ignore=("policy",))


def generate_dataset(data_dir: Path, spec: store.DatasetSpec, progress: bool = True, checkpoint_every: int | None = None,
                     engine: str = "suite") -> Path:
    """Train the behavior policy, collect, and write the dataset ``spec`` names under ``data_dir`` atomically.

    Both stages checkpoint every ``checkpoint_every`` env steps or transitions (default
    CHECKPOINT_STEPS) and every CHECKPOINT_SECONDS, in ``store.dataset_resume_dir``; a rerun with the
    same settings resumes from there and writes the dataset an uninterrupted run writes (the same
    arrays and policy file, so the same SHA-256s; only ``train_seconds`` and ``collect_seconds``,
    which measure time, differ). The directory is removed once the dataset is written. ``engine``
    (ENGINES) runs the behavior training; it changes no bit of the dataset, and a rerun with the
    other engine resumes the same checkpoints.
    """
    _check_protocol(spec.protocol)
    _check_engine(engine)
    env_key, behavior, behavior_steps, samples, epsilon, seed, protocol = (
        spec.env, spec.behavior, spec.behavior_steps, spec.samples, spec.epsilon, spec.seed, spec.protocol)
    final = spec.path(data_dir)
    checkpoints = Checkpoints(spec.resume_dir(data_dir), generation_settings(spec),
                              every=checkpoint_every or CHECKPOINT_STEPS)
    training = checkpoints.stage("behavior", "behavior training")
    algo = train_behavior_policy(env_key, behavior, behavior_steps, seed, progress, protocol, training, engine)
    train_seconds = training.seconds()
    arrays, collection = _collect_with(algo, checkpoints, env_key, samples, epsilon, seed, protocol, progress,
                                       resuming=training.resumed == behavior_steps)
    behavior_info = {"algorithm": behavior, "steps": behavior_steps, "library": "d3rlpy", "engine": engine,
                     "train_seconds": round(train_seconds, 2), "protocol": protocol,
                     "collect_seconds": round(collection.seconds(), 2),
                     "fit_online": fit_online_settings(protocol, behavior_steps),
                     "action_space": "raw env" if protocol == "authors" else "rescaled to [-1, 1]",
                     "exploration": "none" if protocol == "authors" or behavior == "sac" else "NormalNoise(0.1)",
                     "collection": "episodes, deterministic action" if protocol == "authors"
                     else "16 streams in lockstep"}
    try:
        path = write_dataset(final, env_key, arrays, behavior_info, epsilon, seed, behavior_policy=algo)
    except OSError as e:  # a full disk or a lost permission after the checks: the training is kept
        where = f" ({e.filename})" if e.filename else ""
        raise store.StoreError(
            f"could not write the dataset {final}: {e.strerror or e}{where}; the trained behavior policy is "
            f"saved in {training.saved_in}: make room (or fix the permission) and rerun the same command, which "
            f"finishes from it") from None
    checkpoints.remove()
    return path


def _collect_with(algo, checkpoints: Checkpoints, env_key: str, samples: int, epsilon: float, seed: int,
                  protocol: str, progress: bool, resuming: bool) -> tuple[dict[str, np.ndarray], Stage]:
    """The protocol's collection with the behavior policy ``algo``, checkpointed in ``checkpoints``'
    collection stage (which holds for this policy only); ``resuming``: the policy was trained by an
    earlier run."""
    collection = checkpoints.stage("collect", "collection", policy=hashlib.sha256(_model_bytes(algo)).hexdigest())
    collection.resuming = resuming
    if protocol == "authors":
        arrays = collect_episodes(env_key, algo.predict, samples, epsilon, seed, progress, collection)
    else:
        arrays = collect(env_key, algo.predict, samples, epsilon, seed, progress=progress, checkpoint=collection)
    return arrays, collection


def is_recipe(path: Path) -> bool:
    """Whether ``path`` holds a dataset's recipe only: its manifest and behavior policy, none of its arrays
    (a dataset kept where arrays are not, a repository: :func:`rebuild_dataset` writes them again)."""
    path = Path(path)
    return ((path / store.MANIFEST_FILE).is_file() and not any((path / f"{k}.npy").exists() for k in ARRAYS)
            and any((path / name).is_file() for name in (policy_file.FILE, policy_file.LEGACY_FILE)))


def rebuild_dataset(path: Path, progress: bool = True, checkpoint_every: int | None = None) -> tuple[Path, list[str]]:
    """Write the arrays of a dataset kept as its recipe (:func:`is_recipe`) again: the manifest's
    collection with the manifest's behavior policy (no behavior training), on the thread count the
    manifest records. Returns the path and the arrays whose bytes differ from the manifest's SHA-256
    (none: the dataset is the one the manifest names, bit for bit). Where some differ (another CPU kind
    or library version), the arrays written are this machine's and the manifest records it: its
    SHA-256s become theirs, and ``rebuilt`` keeps the recipe's, with this machine's determinism facts,
    so that no run trained on one is taken for a run on the other."""
    import torch

    path = Path(path)
    manifest = _check_manifest(path / store.MANIFEST_FILE, store.read_json(path / store.MANIFEST_FILE))
    algo = policy_file.load(path, manifest)
    env_key, epsilon, seed = str(manifest["env"]), float(manifest["epsilon"]), int(manifest["seed"])
    behavior = manifest["behavior"]
    samples, protocol = int(manifest["counts"]["transitions"]), str(behavior.get("protocol", "project"))
    settings = generation_settings(store.DatasetSpec(
        env=env_key, behavior=str(behavior["algorithm"]), behavior_steps=int(behavior["steps"]), epsilon=epsilon,
        samples=samples, seed=seed, protocol=protocol))
    checkpoints = Checkpoints(store.dataset_resume_dir(path.parent.parent, env_key, path.name), settings,
                              every=checkpoint_every or CHECKPOINT_STEPS)
    threads = torch.get_num_threads()
    torch.set_num_threads(int(manifest.get("determinism", {}).get("torch_threads", threads)))
    try:
        arrays, _ = _collect_with(algo, checkpoints, env_key, samples, epsilon, seed, protocol, progress, False)
    finally:
        torch.set_num_threads(threads)
    raw = {}
    for k in ARRAYS:
        buf = io.BytesIO()
        np.save(buf, arrays[k])
        raw[f"{k}.npy"] = buf.getvalue()
    hashes = {name: hashlib.sha256(data).hexdigest() for name, data in raw.items()}
    differ = [name for name in raw if hashes[name] != manifest["sha256"].get(name)]
    for name, data in raw.items():
        store.atomic_write(path / name, lambda p, data=data: p.write_bytes(data))
    if differ:
        recipe = {name: manifest["sha256"].get(name) for name in raw}
        manifest["rebuilt"] = {"from": policy_file.policy_file(manifest), "recipe_sha256": recipe,
                               "determinism": determinism(), "versions": library_versions(), "differ": differ}
        manifest["sha256"].update(hashes)
        store.atomic_write_json(path / store.MANIFEST_FILE, store.sealed(manifest))
    checkpoints.remove()
    return path, differ


def write_dataset(final: Path, env_key: str, arrays: dict[str, np.ndarray], behavior: dict, epsilon: float,
                  seed: int, behavior_policy=None) -> Path:
    """Write the arrays and their manifest in a staging directory, then rename it to ``final``.

    ``behavior_policy`` (a d3rlpy algorithm), if given, is saved beside them as its parameters and its
    config (robustbench_rl.behavior_policy).
    """
    spec = envs.get_spec(env_key)
    space = envs.make(env_key).action_space
    with store.staging_dir(final) as tmp:
        hashes = {}
        for k in ARRAYS:
            np.save(tmp / f"{k}.npy", arrays[k])
            hashes[f"{k}.npy"] = store.sha256_file(tmp / f"{k}.npy")
        if behavior_policy is not None:
            (tmp / policy_file.FILE).write_bytes(_model_bytes(behavior_policy))
            hashes[policy_file.FILE] = store.sha256_file(tmp / policy_file.FILE)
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
        if behavior_policy is not None:
            manifest["behavior_policy"] = policy_file.manifest_entry(behavior_policy)
        store.atomic_write_json(tmp / store.MANIFEST_FILE, store.sealed(manifest))
    return final


def _check_manifest(manifest_path: Path, manifest: dict) -> dict:
    if manifest.get("kind") != "robustbench-dataset" or manifest.get("format_version") != store.DATASET_FORMAT_VERSION:
        raise store.StoreError(
            f"{manifest_path}: not a robustbench dataset of format version {store.DATASET_FORMAT_VERSION} "
            f"(found kind={manifest.get('kind')!r}, format_version={manifest.get('format_version')!r})"
        )
    store.check_seal(manifest, manifest_path)
    return manifest


def seal_manifest(path: Path) -> bool:
    """Seal the manifest of a dataset written before manifests were sealed (its arrays verified by the
    caller), so that an edit of it is seen from now on; whether it wrote one. Its arrays, hashes and
    so its runs' identity are unchanged."""
    manifest_path = Path(path) / store.MANIFEST_FILE
    manifest = store.read_json(manifest_path)
    if store.check_seal(manifest, manifest_path):
        return False
    store.atomic_write_json(manifest_path, store.sealed(manifest))
    return True


def load_dataset(path: Path) -> Dataset:
    """Read a dataset directory, verifying its format version and the SHA-256 of every array."""
    path = Path(path)
    manifest_path = path / store.MANIFEST_FILE
    manifest = _check_manifest(manifest_path, store.read_json(manifest_path))
    arrays = {}
    for k in ARRAYS:
        f = path / f"{k}.npy"
        if not f.is_file():
            if is_recipe(path):
                raise store.StoreError(f"{path}: its arrays are not here, only its recipe; "
                                       f"{policy_file.rebuild_command(manifest, path)} writes them again")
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
    return sorted(p for p in base.iterdir() if p.is_dir() and not p.name.startswith(".") and (p / store.MANIFEST_FILE).is_file())


def unit_actions(ds: Dataset) -> np.ndarray:
    """The dataset's actions mapped from the env's box to [-1, 1], the algorithms' action units."""
    low = np.asarray(ds.manifest["action_low"], dtype=np.float32)
    high = np.asarray(ds.manifest["action_high"], dtype=np.float32)
    return 2.0 * (ds.actions - low) / (high - low) - 1.0


def to_mdp_dataset(ds: Dataset, reward_transform: str | None = None, timeouts_as_terminals: bool = False):
    """The dataset as a d3rlpy ``MDPDataset`` (actions in [-1, 1]; terminals and time-outs kept apart,
    unless ``timeouts_as_terminals`` marks a time-out as terminal too)."""
    d3rlpy = import_d3rlpy()

    rewards = ds.rewards if reward_transform is None else REWARD_TRANSFORMS[reward_transform](ds.rewards)
    terminals = ds.terminated | ds.truncated if timeouts_as_terminals else ds.terminated
    return d3rlpy.dataset.MDPDataset(
        observations=ds.observations,
        actions=unit_actions(ds),
        rewards=np.asarray(rewards, dtype=np.float32).reshape(-1, 1),
        terminals=terminals.astype(np.float32),
        timeouts=(ds.truncated & ~terminals).astype(np.float32),  # d3rlpy: never both on one row
    )
