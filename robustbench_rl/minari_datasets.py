"""Minari datasets, both ways: a suite dataset written as a Minari dataset, and a Minari dataset
found locally read as a suite :class:`~robustbench_rl.datasets.Dataset`.

Minari keeps its datasets under ``$MINARI_DATASETS_PATH`` (else ``~/.minari/datasets``), one
directory per id ``namespace/name-vN``. A Minari episode holds T + 1 observations (the last one the
state after the last step) and T actions, rewards, terminations and truncations; the suite's
transitions are the same episodes laid end to end, each transition with its next observation.
Actions stay in the env's own action space both ways (training scales them to [-1, 1] from the
action box), so that an export read back gives the suite's arrays bit for bit.

Minari is the optional extra ``robustbench-rl[minari]``, imported only when one of these functions
runs. The episodes are written through ``minari.create_dataset_from_buffers``, which needs no jax.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import warnings
from pathlib import Path

import numpy as np

from robustbench_rl import envs
from robustbench_rl import store
from robustbench_rl.datasets import Dataset, load_dataset

PREFIX = "minari:"  # ``--dataset minari:ID``
INSTALL = 'pip install "robustbench-rl[minari]"'
EXAMPLE_ID = "robustbench/pendulum-mine-v0"


class MinariError(store.StoreError):
    """A Minari dataset that is missing, already there, or one the suite cannot read; the message
    names it and the reason."""


def datasets_root() -> Path:
    """Minari's local datasets path, as Minari finds it: ``$MINARI_DATASETS_PATH``, else
    ``~/.minari/datasets``."""
    return Path(os.environ.get("MINARI_DATASETS_PATH") or Path.home() / ".minari" / "datasets")


def dataset_path(dataset_id: str) -> Path:
    return datasets_root() / dataset_id


def check_id(dataset_id: str) -> str:
    """``dataset_id`` if it is a Minari id with a version (``namespace/name-vN``, the namespace
    optional); MinariError otherwise."""
    from minari.dataset.minari_dataset import DATASET_ID_RE

    match = DATASET_ID_RE.fullmatch(dataset_id)
    if match is None or match.group("version") is None:
        raise MinariError(f"'{dataset_id}' is not a Minari dataset id: namespace/name-vN with letters, digits, "
                          f"'-' and '_', e.g. {EXAMPLE_ID}")
    return dataset_id


def default_id(ds: Dataset) -> str:
    """The id of a suite dataset's export: ``robustbench/<env>-<dataset name>-v0``, each character
    Minari's names do not take (the '.' of 'eps0.5') as '_'."""
    return f"robustbench/{ds.manifest['env']}-{re.sub(r'[^-_A-Za-z0-9]', '_', ds.path.name)}-v0"


def files_sha256(path: Path) -> tuple[str, dict[str, str]]:
    """The checksum of a Minari dataset's directory and the SHA-256 of each of its files (by path
    under it). The checksum is the SHA-256 of the lines ``<sha256>  <path>``, one per file sorted by
    path: what ``find . -type f -printf '%P\\n' | LC_ALL=C sort | xargs sha256sum | sha256sum`` prints
    in the directory."""
    files = {f.relative_to(path).as_posix(): store.sha256_file(f) for f in path.rglob("*") if f.is_file()}
    listing = "".join(f"{files[name]}  {name}\n" for name in sorted(files))
    return hashlib.sha256(listing.encode("utf-8")).hexdigest(), files


def episode_bounds(ds: Dataset) -> list[tuple[int, int]]:
    """(first, last) transition of each episode, in order: an episode ends at a termination or a
    time-out. MinariError where a transition's next observation is not the following one's
    observation inside an episode (Minari's episodes cannot hold that)."""
    ends = np.flatnonzero(ds.terminated | ds.truncated)
    if len(ends) == 0 or ends[-1] != len(ds) - 1:
        raise MinariError(f"{ds.path}: its last transition ends no episode (neither terminated nor truncated)")
    bounds = list(zip(np.r_[0, ends[:-1] + 1].tolist(), ends.tolist()))
    for first, last in bounds:
        if not np.array_equal(ds.next_observations[first:last], ds.observations[first + 1:last + 1]):
            raise MinariError(f"{ds.path}: transitions {first}..{last} are no episode (a next observation differs "
                              f"from the following observation), which a Minari dataset cannot hold")
    return bounds


def _episode_buffers(ds: Dataset, observation_dtype, action_dtype) -> list:
    from minari.data_collector.episode_buffer import EpisodeBuffer

    return [EpisodeBuffer(
        id=k,
        observations=np.concatenate([ds.observations[first:last + 1], ds.next_observations[last:last + 1]]
                                    ).astype(observation_dtype),
        actions=ds.actions[first:last + 1].astype(action_dtype),
        rewards=ds.rewards[first:last + 1],
        terminations=ds.terminated[first:last + 1],
        truncations=ds.truncated[first:last + 1],
    ) for k, (first, last) in enumerate(episode_bounds(ds))]


def export(ds: Dataset, dataset_id: str, references: dict, force: bool = False) -> Path:
    """Write suite dataset ``ds`` as Minari dataset ``dataset_id`` in Minari's local datasets path:
    its episodes, the env's spec (``envs.make``'s, which rebuilds the nominal env) as the spec of its
    collection and of its evaluation, and the facts of its card (robustbench_rl.dataset_card) in
    Minari's own fields: the reference scores (``references``: ``ref_min_score`` the random policy's
    mean return, ``ref_max_score`` the behavior policy's), ``algorithm_name``, ``code_permalink``
    (the suite's commit, else its version) and the card's text as ``description``; the card's facts,
    the suite's manifest and the references under ``robustbench``. Minari's author fields are left
    out (the suite does not know who made the data). With ``force`` an export already there is
    replaced once the new one is written (and kept where writing fails); otherwise MinariError.
    Returns the dataset's directory."""
    import minari

    from robustbench_rl import dataset_card
    from robustbench_rl.doctor import suite_revision

    check_id(dataset_id)
    final = dataset_path(dataset_id)
    if final.exists() and not force:
        raise MinariError(f"Minari dataset {dataset_id} exists at {final}")
    env = envs.make(ds.manifest["env"])
    buffers = _episode_buffers(ds, env.observation_space.dtype, env.action_space.dtype)
    revision = suite_revision()
    card = dataset_card.facts(ds, references, revision)
    behavior = ds.manifest["behavior"]
    old = final.with_name(f".{final.name}.old")  # hidden: Minari lists no hidden directory
    if final.exists():
        shutil.rmtree(old, ignore_errors=True)
        os.replace(final, old)
    try:
        with warnings.catch_warnings():  # the metadata the suite has no value for (author, author_email)
            warnings.simplefilter("ignore", UserWarning)
            created = minari.create_dataset_from_buffers(
                dataset_id, buffers, env=env.spec, eval_env=env.spec,
                algorithm_name=f"{str(behavior['algorithm']).upper()} (d3rlpy, {behavior['steps']:,} online steps), "
                               f"epsilon-greedy at epsilon {ds.manifest['epsilon']:g}",
                code_permalink=dataset_card.permalink(revision),
                description=dataset_card.render(card), requirements=["robustbench-rl"],
                ref_min_score=float(references["random"]["return_mean"]),
                ref_max_score=float(references["behavior"]["return_mean"]),
                num_episodes_average_score=int(references["behavior"].get("episodes", 0)),  # 0: fixed numbers
                jpeg_encoding=False)
            # keys sorted, so that the same dataset and references give the same file
            created.storage.update_metadata({"robustbench": json.loads(json.dumps(
                {"dataset": ds.path.name, "manifest": ds.manifest, "references": references, "card": card},
                sort_keys=True))})
    except BaseException:
        shutil.rmtree(final, ignore_errors=True)
        if old.exists():
            os.replace(old, final)
        raise
    shutil.rmtree(old, ignore_errors=True)
    return final


def local_ids() -> list[str]:
    """The ids of the Minari datasets in Minari's local datasets path."""
    import minari

    if not datasets_root().is_dir():
        return []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return sorted(minari.list_local_datasets())


def _env_key(dataset_id: str, env_spec, given: str | None) -> str:
    """The suite's env of a Minari dataset: the one its env spec names (the suite's own id or the
    env's Gymnasium id), or ``given``, which must agree with it."""
    found = envs.key_of_gym_id(env_spec.id) if env_spec is not None else None
    if given is not None:
        if found is not None and found != given:
            raise MinariError(f"Minari dataset {dataset_id} is of env '{found}' ({env_spec.id}), not '{given}'")
        return given
    if found is None:
        named = f"env '{env_spec.id}'" if env_spec is not None else "no env spec"
        known = ", ".join(f"{k} ({envs.gym_spec_id(k)}, {s.gym_id})" for k, s in envs.ENVS.items())
        raise MinariError(f"Minari dataset {dataset_id} has {named}, none of the suite's: {known}; "
                          f"give the env with --env")
    return found


def _box(space, what: str, dataset_id: str, dim: int, env_key: str):
    import gymnasium as gym

    if not isinstance(space, gym.spaces.Box) or space.shape != (dim,):
        raise MinariError(f"Minari dataset {dataset_id}: its {what} space {space} is not the {dim}-dimensional "
                          f"box of {env_key}")
    return space


def load(dataset_id: str, env_key: str | None = None) -> Dataset:
    """Minari dataset ``dataset_id`` found locally (never downloaded) as a suite Dataset, of env
    ``env_key`` or the one its env spec names. Its manifest records the Minari id and path, the
    checksum of its files (:func:`files_sha256`) and each file's SHA-256. An episode that ends
    neither terminated nor truncated is marked truncated at its last step, as the suite's own
    collection marks an episode cut short. MinariError where it is missing, of an env the suite
    does not know, or of other shapes or action bounds than that env's."""
    import minari

    check_id(dataset_id)
    path = dataset_path(dataset_id)
    if not (path / "data" / "metadata.json").is_file():
        here = ", ".join(local_ids()) or "none"
        raise MinariError(f"no Minari dataset {dataset_id} in {datasets_root()} (MINARI_DATASETS_PATH; there: {here})")
    checksum, files = files_sha256(path)
    try:
        data = minari.load_dataset(dataset_id, download=False)
    except (ValueError, KeyError, OSError, AssertionError) as e:
        raise MinariError(f"Minari dataset {dataset_id} at {path}: unreadable ({e})") from None
    env_key = _env_key(dataset_id, data.env_spec, env_key)
    spec = envs.get_spec(env_key)
    _box(data.observation_space, "observation", dataset_id, spec.obs_dim, env_key)
    space = _box(data.action_space, "action", dataset_id, spec.act_dim, env_key)
    env_space = envs.make(env_key).action_space
    if not (np.array_equal(space.low, env_space.low) and np.array_equal(space.high, env_space.high)):
        raise MinariError(f"Minari dataset {dataset_id}: its actions span [{space.low.tolist()}, {space.high.tolist()}], "
                          f"the env {env_key}'s [{env_space.low.tolist()}, {env_space.high.tolist()}]")
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("observations", "next_observations", "actions", "rewards",
                                                          "terminated", "truncated")}
    for episode in data.iterate_episodes():
        observations = np.asarray(episode.observations, dtype=np.float32)
        truncated = np.asarray(episode.truncations, dtype=bool).copy()
        terminated = np.asarray(episode.terminations, dtype=bool)
        truncated[-1] |= not terminated[-1]
        for k, v in zip(parts, (observations[:-1], observations[1:], np.asarray(episode.actions, dtype=np.float32),
                                np.asarray(episode.rewards, dtype=np.float32), terminated, truncated)):
            parts[k].append(v)
    if not parts["rewards"]:
        raise MinariError(f"Minari dataset {dataset_id} at {path}: no episodes")
    arrays = {k: np.concatenate(v) for k, v in parts.items()}
    metadata = data.storage.metadata
    manifest = {
        "kind": "minari",
        "env": env_key,
        "gym_id": data.env_spec.id if data.env_spec is not None else None,
        "minari": {"id": dataset_id, "path": str(path), "sha256": checksum,
                   "minari_version": metadata.get("minari_version"),
                   "ref_min_score": metadata.get("ref_min_score"), "ref_max_score": metadata.get("ref_max_score")},
        "counts": {"transitions": int(len(arrays["rewards"])), "episodes": int(data.total_episodes),
                   "terminated": int(arrays["terminated"].sum()), "truncated": int(arrays["truncated"].sum())},
        "observation_dim": spec.obs_dim,
        "action_dim": spec.act_dim,
        "action_low": space.low.tolist(),
        "action_high": space.high.tolist(),
        "sha256": files,
    }
    return Dataset(path=path, manifest=manifest, **arrays)


def open_dataset(ref: str, env_key: str | None = None) -> Dataset:
    """A dataset directory (``datasets.load_dataset``), or ``minari:ID``: a Minari dataset found
    locally, read as env ``env_key`` (default: the env its spec names; needs the ``minari`` extra)."""
    if ref.startswith(PREFIX):
        return load(ref[len(PREFIX):], env_key)
    return load_dataset(Path(ref))
