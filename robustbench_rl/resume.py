"""Checkpoints of a long stage (behavior training, collection) that a rerun resumes bit for bit.

A stage's checkpoint is two files in the generation's own directory (store.dataset_resume_dir):
``<stage>-<progress>.pt``, the state, and ``<stage>.json``, naming that file with its SHA-256, the
progress and the settings it was made with. Both are written atomically, the JSON last, so a kill at
any point leaves the previous checkpoint readable. A checkpoint is used only when its settings are
the current ones and its file has its recorded hash; otherwise one warning line says why and the
stage starts over.

The state of a stage is plain data only (containers, numbers, strings, bytes, numpy arrays of numbers,
tensors): its own data (networks and optimizers as state_dicts; collected arrays) plus the state of
every random generator it draws from and, for an env mid-episode, a :class:`Replayable` snapshot: how
its episode started and the actions since. Behavior training keeps every action the env was given
instead of its replay buffer: the env replayed from its first reset writes the buffer again, checked
against the buffer's recorded SHA-256 (a checkpoint of an earlier version holds the buffer's arrays,
and resumes as before). It is written by ``torch.save`` and read by
torch's weights-only unpickler (``store.load_tensors``), so loading a checkpoint never runs code. A
checkpoint of format 1 (a pickle, of versions before) is never read: one warning line, and its stage
starts over.
"""

from __future__ import annotations

import hashlib
import io
import random
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from robustbench_rl import store

CHECKPOINT_FORMAT = 2  # 1: pickles (never loaded)
CHECKPOINT_STEPS = 50_000  # env steps of behavior training, or transitions collected, between checkpoints
CHECKPOINT_SECONDS = 300.0  # and at most this long between two


def global_rng_state() -> dict:
    """The states of the process-wide generators d3rlpy draws from: Python's, numpy's legacy, torch's."""
    import torch

    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}


def set_global_rng_state(state: dict) -> None:
    import torch

    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])


class Replayable(gym.Wrapper):
    """An env that remembers how its current episode began (the reset's seed, or the state of the env's
    generator before a reset without one) and the actions taken since, so that a fresh env made the
    same way is brought to the same state by resetting it the same way and replaying the actions
    (an env's step is a function of its state, its generator and the action)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self._start: dict | None = None
        self._actions: list[np.ndarray] = []
        self._observation = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        generator = self.env.unwrapped._np_random  # None until a first reset (``np_random`` would make one)
        self._start = {"seed": seed, "options": options,
                       "generator": None if seed is not None or generator is None else generator.bit_generator.state}
        self._actions = []
        obs, info = self.env.reset(seed=seed, options=options)
        self._observation = obs
        return obs, info

    def step(self, action):
        self._actions.append(np.array(action, copy=True))
        out = self.env.step(action)
        self._observation = out[0]
        return out

    def snapshot(self) -> dict:
        return {"start": self._start, "actions": list(self._actions), "observation": self._observation}

    def restore(self, snapshot: dict) -> np.ndarray:
        """Bring this env (fresh, made as the snapshot's was) to the snapshot's state; returns the
        observation it is at, or raises ValueError if that is not the one the snapshot recorded."""
        start = snapshot["start"]
        if start["seed"] is not None or start["generator"] is None:
            obs, _ = self.env.reset(seed=start["seed"], options=start["options"])
        else:
            self.env.reset()  # a seeded make's first reset takes its seed; the generator is set after it
            self.env.unwrapped.np_random.bit_generator.state = start["generator"]
            obs, _ = self.env.reset(options=start["options"])
        for action in snapshot["actions"]:
            obs = self.env.step(action)[0]
        if not np.array_equal(obs, snapshot["observation"]):
            raise ValueError("the env, replayed, reached another observation than the one recorded")
        self._start, self._actions, self._observation = start, list(snapshot["actions"]), obs
        return obs


def space_state(space: gym.Space) -> dict:
    return space.np_random.bit_generator.state


def set_space_state(space: gym.Space, state: dict) -> None:
    space.np_random.bit_generator.state = state


def plain(state, where: str = "state"):
    """``state`` as the plain data a checkpoint holds (numpy scalars as Python numbers); TypeError naming
    the first value that is not plain data, which a checkpoint could only hold as a pickled object."""
    import torch

    if isinstance(state, dict):
        return {k: plain(v, f"{where}[{k!r}]") for k, v in state.items()}
    if isinstance(state, (list, tuple)):
        return type(state)(plain(v, f"{where}[{i}]") for i, v in enumerate(state))
    if isinstance(state, np.generic) and (np.issubdtype(state.dtype, np.number) or state.dtype == np.bool_):
        return state.item()
    if isinstance(state, np.ndarray) and (np.issubdtype(state.dtype, np.number) or state.dtype == np.bool_):
        return state
    if state is None or isinstance(state, (bool, int, float, str, bytes, torch.Tensor)):
        return state
    raise TypeError(f"a checkpoint holds plain data only; {where} is a {type(state).__name__}")


def _warn(line: str) -> None:
    print(f"warning: {line}", file=sys.stderr, flush=True)


class Stage:
    """One stage's checkpoints: ``load()`` the last one, ``due(progress)`` says when to ``save`` the next."""

    def __init__(self, path: Path, name: str, label: str, settings: dict, every: int, every_seconds: float) -> None:
        self.path, self.name, self.label, self.settings = Path(path), name, label, settings
        # where checkpoints go when the data directory cannot take them (full, or no longer writable)
        self.recovery = store.recovery_path(self.path)
        self.saved_in: Path | None = None  # the directory of the last checkpoint saved or loaded
        self.every, self.every_seconds = every, every_seconds
        self.resumed: int | None = None  # the progress of the checkpoint loaded
        self.resuming = False  # the generation resumes here, checkpoint of this stage or not
        self._mark = (0, time.monotonic())
        self._seconds_before, self._clock = 0.0, time.perf_counter()

    @property
    def meta_path(self) -> Path:
        return self._meta(self.path)

    def _meta(self, folder: Path) -> Path:
        return folder / f"{self.name}.json"

    def load(self) -> dict | None:
        """The state last saved (in the checkpoint directory, else in its recovery location), or None:
        none saved, or one that is unreadable, corrupt or made with other settings (one warning line
        naming it and why)."""
        folder = next((f for f in (self.path, self.recovery) if self._meta(f).exists()), None)
        if folder is None:
            return None
        meta_path = self._meta(folder)
        try:
            meta = store.read_json(meta_path)
            if meta.get("format") == 1 and meta.get("stage") == self.name:
                raise store.StoreError(f"{meta_path}: a checkpoint of an older version (a pickle, which this "
                                       f"suite never loads)")
            if meta.get("format") != CHECKPOINT_FORMAT or meta.get("stage") != self.name:
                raise store.StoreError(f"{meta_path}: not a checkpoint of format {CHECKPOINT_FORMAT}")
            if meta.get("settings") != self.settings:
                theirs = meta.get("settings") or {}
                changed = sorted(k for k in set(theirs) | set(self.settings) if theirs.get(k) != self.settings.get(k))
                raise store.StoreError(f"{meta_path}: made with other settings ({', '.join(changed)})")
            file = folder / str(meta["file"])
            raw = file.read_bytes()
            if hashlib.sha256(raw).hexdigest() != meta.get("sha256"):
                raise store.StoreError(f"{file}: checksum mismatch with {meta_path.name}")
            state = store.load_tensors(raw, str(file))
            progress, seconds = int(meta["progress"]), float(meta.get("seconds", 0.0))
        except Exception as e:  # noqa: BLE001 - any unreadable checkpoint is ignored the same way
            reason = str(e) if isinstance(e, store.StoreError) else f"{meta_path}: unreadable ({type(e).__name__})"
            _warn(f"ignoring the {self.label} checkpoint, {reason}; the {self.label} starts over")
            return None
        self.resumed, self._seconds_before, self.saved_in = progress, seconds, folder
        self._mark = (progress, time.monotonic())
        return state

    def saved_progress(self, ignore: tuple[str, ...] = ()) -> int:
        """The progress of the checkpoint :meth:`load` would resume (0: none), from its metadata alone:
        no state read, nothing verified, no warning; ``ignore``: settings left out of the match. For
        a plan's estimate, before the work."""
        folder = next((f for f in (self.path, self.recovery) if self._meta(f).exists()), None)
        try:
            meta = store.read_json(self._meta(folder)) if folder is not None else {}
        except (store.StoreError, OSError):
            return 0
        mine = {k: v for k, v in self.settings.items() if k not in ignore}
        theirs = {k: v for k, v in (meta.get("settings") or {}).items() if k not in ignore}
        if meta.get("format") != CHECKPOINT_FORMAT or meta.get("stage") != self.name or theirs != mine:
            return 0
        return int(meta.get("progress", 0))

    def replay(self, env: Replayable, snapshot: dict) -> np.ndarray:
        """``env.restore(snapshot)``; an env that does not replay to the state recorded is an error naming
        this directory (such an env cannot resume: delete the directory to start over)."""
        try:
            return env.restore(snapshot)
        except ValueError as e:
            raise store.StoreError(f"{self.path}: {e}; an env that does not replay cannot resume, delete the "
                                   f"directory to start over") from None

    def seconds(self) -> float:
        """The stage's time so far: this process's since the stage was made, plus that of the runs before
        it up to the checkpoint it resumed."""
        return self._seconds_before + time.perf_counter() - self._clock

    def due(self, progress: int) -> bool:
        done, since = self._mark
        return progress - done >= self.every or time.monotonic() - since >= self.every_seconds

    def save(self, progress: int, state: Any) -> None:
        """Save a checkpoint; where the checkpoint directory cannot take it (a full disk, a lost
        permission), in its recovery location (``store.recovery_path``)."""
        import torch

        buf = io.BytesIO()
        torch.save(plain(state), buf)
        raw = buf.getvalue()
        try:
            self._save_in(self.path, progress, raw)
        except OSError:
            self._save_in(self.recovery, progress, raw)
        self._mark = (int(progress), time.monotonic())

    def _save_in(self, folder: Path, progress: int, raw: bytes) -> None:
        file = folder / f"{self.name}-{progress}.pt"
        store.atomic_write(file, lambda p: p.write_bytes(raw))
        store.atomic_write_json(self._meta(folder), {
            "format": CHECKPOINT_FORMAT, "stage": self.name, "progress": int(progress), "file": file.name,
            "sha256": hashlib.sha256(raw).hexdigest(), "settings": self.settings, "seconds": self.seconds(),
        })
        for old in (*folder.glob(f"{self.name}-*.pt"), *folder.glob(f"{self.name}-*.pkl")):  # .pkl: format 1
            if old != file:
                old.unlink(missing_ok=True)
        other = self.recovery if folder == self.path else self.path
        if other.is_dir():  # the newer checkpoint is here
            for stale in (self._meta(other), *other.glob(f"{self.name}-*.pt"), *other.glob(f"{self.name}-*.pkl")):
                stale.unlink(missing_ok=True)
        self.saved_in = folder


class Checkpoints:
    """A generation's checkpoint directory: one :class:`Stage` per stage, all made with ``settings``
    (every input the result depends on, so that another command never resumes them)."""

    def __init__(self, path: Path, settings: dict, every: int = CHECKPOINT_STEPS,
                 every_seconds: float = CHECKPOINT_SECONDS) -> None:
        if every < 1:
            raise ValueError(f"checkpoint interval must be >= 1, got {every}")
        self.path, self.settings, self.every, self.every_seconds = Path(path), settings, every, every_seconds

    def stage(self, name: str, label: str, **depends_on) -> Stage:
        """Stage ``name`` (``label`` in messages), whose checkpoints are also tied to ``depends_on``."""
        return Stage(self.path, name, label, {**self.settings, **depends_on}, self.every,
                     self.every_seconds)

    def remove(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)
        shutil.rmtree(store.recovery_path(self.path), ignore_errors=True)

