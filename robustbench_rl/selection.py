"""Checkpoint selection: which of a run's models a sweep evaluates.

- ``final``: the model at the end of training (the run's checkpoint.pt). No online episode is spent.
- ``best-nominal:K``: of the models the run kept at its evaluation points (``train
  --keep-checkpoints``), the one with the best mean return over K episodes on the nominal env; of
  two equal means, the later one. Choosing costs K episodes per kept model. Those episodes are
  online interaction with the env, so a selected result is not an offline one: its rows carry the
  episodes spent, and the report shows them.
- ``fqe`` or ``fqe:N``: of the kept models, the one with the highest initial-state value by d3rlpy's
  fitted Q evaluation (:mod:`robustbench_rl.fqe`), fitted for N gradient steps (default
  10,000) on the run's own dataset. No online episode is spent: the choice is offline. Its cost is
  N gradient steps per kept model (models with one policy, as inside DR-SAC's VAE pre-training,
  share one fit), recorded with the seconds it took.

The selection episodes start from the reset seeds ``SELECT_SEED + i``, apart from the sweep's and
the learning curve's (``evaluation.EVAL_SEED + i``): choosing never sees the episodes it is scored on.
FQE fits from the seed ``SELECT_SEED``. A choice is kept in ``<results>/selection/<env>/<run><tag>.json`` with the hashes of the models it
chose among; it is made again when they change (a retrained run).
"""

from __future__ import annotations

import glob
import hashlib
import re
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from robustbench_rl import costs, store

SELECT_SEED = 200_000
KINDS = ("final", "best-nominal:K", "fqe[:N]")
MAX_K = 10_000


@dataclass(frozen=True)
class Selection:
    kind: str  # "final" | "best-nominal" | "fqe"
    k: int = 0  # episodes per kept model (best-nominal); FQE gradient steps per kept model (fqe)

    @property
    def is_final(self) -> bool:
        return self.kind == "final"

    @property
    def online(self) -> bool:
        """Whether choosing spends online episodes (best-nominal) or reads only the dataset (final, fqe)."""
        return self.kind == "best-nominal"

    def episodes(self, n_kept: int) -> int:
        """The online episodes choosing among ``n_kept`` models spends."""
        return self.k * n_kept if self.online else 0

    def __str__(self) -> str:
        return "final" if self.is_final else f"{self.kind}:{self.k}"

    @property
    def tag(self) -> str:
        """What a selected run's name gets in file names: '' for the final model."""
        return "" if self.is_final else f"@{self.kind}-{self.k}"

    @property
    def label_suffix(self) -> str:
        """What a selected run's label gets in tables and figures: '' for the final model."""
        return "" if self.is_final else f"@{self}"


FINAL = Selection("final")


def parse_selection(text: str) -> Selection:
    """``final``, ``best-nominal:K`` (K a whole number of episodes, 1 to MAX_K) or ``fqe[:N]`` (N FQE
    gradient steps per model); ValueError naming them."""
    from robustbench_rl import fqe

    text = str(text).strip()
    if text == "final":
        return FINAL
    if text == "fqe":
        return Selection("fqe", fqe.DEFAULT_STEPS)
    m = re.fullmatch(r"best-nominal:(\d+)", text)
    if m and 1 <= int(m.group(1)) <= MAX_K:
        return Selection("best-nominal", int(m.group(1)))
    m = re.fullmatch(r"fqe:(\d+)", text)
    if m and fqe.MIN_STEPS <= int(m.group(1)) <= fqe.MAX_STEPS:
        return Selection("fqe", int(m.group(1)))
    raise ValueError(f"unknown selection '{text}'; valid: final, best-nominal:K (K episodes, 1 to {MAX_K:,}), "
                     f"fqe or fqe:N (N FQE gradient steps per model, {fqe.MIN_STEPS:,} to {fqe.MAX_STEPS:,}; "
                     f"fqe is fqe:{fqe.DEFAULT_STEPS})")


@dataclass(frozen=True)
class Choice:
    """A run's model as a selection chose it."""

    step: int | None  # its gradient step; None: the final model
    checkpoint_sha256: str
    episodes: int  # online episodes spent choosing it
    scores: dict  # gradient step -> its score (mean selection return; FQE's initial-state value), of every model


def choice_path(results_dir: Path, env: str, run: Path, selection: Selection) -> Path:
    return store.selection_path(results_dir, env, f"{Path(run).name}{selection.tag}")


def cached_choice(results_dir: Path, env: str, run: Path, selection: Selection) -> Choice | None:
    """The choice made before for ``run``, if it chose among the models the run keeps now; else None."""
    if selection.is_final:
        return final_choice(run)
    try:
        saved = store.read_json(choice_path(results_dir, env, run, selection))
        kept = {str(s): h for s, h in store.kept_checkpoints(run).items()}
        if saved.get("kept") != kept or saved.get("selection") != str(selection) or str(saved["step"]) not in kept:
            return None
        return Choice(int(saved["step"]), kept[str(saved["step"])], int(saved["episodes"]),
                      {int(s): float(v) for s, v in saved["scores"].items()})
    except (store.StoreError, KeyError, TypeError, ValueError):
        return None


def final_choice(run: Path) -> Choice:
    sha = store.read_json(Path(run) / store.COMPLETE).get("checkpoint_sha256", "")
    return Choice(None, sha, 0, {})


def choose(results_dir: Path, env: str, run: Path, selection: Selection, log=None, data_dir: Path | None = None
           ) -> Choice:
    """The model of ``run`` that ``selection`` picks, evaluated (and kept) where it was not before.
    A run that kept no models cannot be chosen among: StoreError naming the command that keeps them.
    ``fqe`` reads the run's dataset from ``data_dir`` (StoreError where it is not there)."""
    done = cached_choice(results_dir, env, run, selection)
    if done is not None:
        return done
    kept = store.kept_checkpoints(run)
    if not kept:
        retrain = store.retrain_command(run)
        if "--keep-checkpoints" not in retrain:
            retrain = retrain.replace(" --force", " --keep-checkpoints --force")
        if "--eval-every" not in retrain:
            retrain = retrain.replace(" --keep-checkpoints", " --eval-every N --keep-checkpoints")
        raise store.StoreError(f"{run}: kept no models to choose among ({selection} needs them); train it with "
                               f"them: {retrain}")
    t0 = time.perf_counter()
    if selection.kind == "fqe":
        scores, cost = _fqe_scores(run, kept, selection.k, data_dir, log)
    else:
        scores, cost = _online_scores(env, run, kept, selection.k), {"episodes_each": selection.k}
    best = max(scores, key=lambda s: (scores[s], s))
    choice = Choice(best, kept[best], selection.episodes(len(kept)), scores)
    store.atomic_write_json(choice_path(results_dir, env, run, selection), {
        "run": Path(run).name, "selection": str(selection), **cost, "seed": SELECT_SEED,
        "step": best, "episodes": choice.episodes, "seconds": round(time.perf_counter() - t0, 3),
        "scores": {str(s): v for s, v in scores.items()}, "kept": {str(s): h for s, h in kept.items()}})
    if log is not None:
        spent = (f"{choice.episodes:,} online episodes" if selection.online else
                 f"offline, {cost['fits']} FQE fits of {selection.k:,} steps")
        log(f"select {Path(run).name} ({selection}): step {best:,} of {len(kept)} kept models, {spent}, "
            f"{time.perf_counter() - t0:,.0f} s")
    return choice


def _online_scores(env: str, run: Path, kept: dict, k: int) -> dict[int, float]:
    """Kept model's step -> its mean return over k episodes on the nominal env."""
    from robustbench_rl.evaluation import evaluate
    from robustbench_rl.policy import Policy

    scores = {}
    for step in kept:
        returns = evaluate(Policy(run, step), env, None, k, seed=SELECT_SEED)
        if not np.all(np.isfinite(returns)):
            raise store.StoreError(f"{run}: the model kept at step {step} returned {returns[~np.isfinite(returns)][0]} "
                                   f"on the nominal env")
        scores[step] = float(returns.mean())
    return scores


def _fqe_scores(run: Path, kept: dict, steps: int, data_dir: Path | None, log=None) -> tuple[dict, dict]:
    """Kept model's step -> FQE's initial-state value of its policy, fitted on the run's dataset; and
    the cost (fits, steps each, the dataset's hash). Models that act alike (``_actions_digest``) share one fit."""
    from robustbench_rl import fqe
    from robustbench_rl.datasets import load_dataset
    from robustbench_rl.policy import Policy

    cfg = store.read_run_config(run)
    dataset = _run_dataset(run, cfg, data_dir)
    gamma = float(cfg["algo_config"].get("gamma", 0.99))
    scores, fitted, seconds = {}, {}, 0.0
    data = load_dataset(dataset)
    for step in kept:
        policy = Policy(run, step)
        key = _actions_digest(policy.algo.act, data)
        if key not in fitted:
            try:
                est = fqe.initial_state_value(policy.algo.act, data, steps=steps, gamma=gamma, seed=SELECT_SEED)
            except ValueError as e:
                raise store.StoreError(f"{run}: the model kept at step {step}: {e}") from None
            fitted[key] = est.value
            seconds += est.seconds
            if not costs.oversubscribed():
                costs.record(costs.fqe_key(cfg["env"]), est.steps / est.seconds, unit="FQE gradient steps/s")
            if log is not None:
                log(f"  fqe {Path(run).name} step {step:,}: initial-state value {est.value:.3f} ({est.seconds:.0f} s)")
        scores[step] = fitted[key]
    return scores, {"fqe_steps_each": steps, "fits": len(fitted), "fqe_seconds": round(seconds, 3),
                    "gamma": gamma, "dataset_sha256": cfg["dataset"]["sha256"]}


def _run_dataset(run: Path, cfg: dict, data_dir: Path | None) -> Path:
    """The directory of the dataset ``run`` (its config ``cfg``) was trained on: under ``data_dir`` by
    its name, with the hash the run recorded; StoreError naming the gen-data command where it is not there."""
    source = cfg["dataset"]
    path = Path(data_dir) / cfg["env"] / source["name"] if data_dir is not None else Path(source["path"])
    try:
        sha = store.read_json(path / store.MANIFEST_FILE)["sha256"]
    except (store.StoreError, OSError, KeyError):
        sha = None
    if sha != source["sha256"]:
        found = "is not there" if sha is None else "holds other data (another SHA-256)"
        raise store.StoreError(f"{run}: fqe fits on the run's own dataset, and {path} {found}; make it with "
                               f"robustbench gen-data {cfg['env']} (or give --data-dir)")
    return path


PROBE = 8_192  # observations of the dataset two models must act alike on to share an FQE fit


def _actions_digest(act, data) -> str:
    """SHA-256 of a policy's actions at the dataset's initial states and at PROBE of its next
    observations, evenly spaced: two models with one digest act alike to the bit there (DR-SAC's
    models inside its VAE pre-training share one actor), and get one FQE fit."""
    from robustbench_rl import fqe

    rows = np.linspace(0, len(data.next_observations) - 1, min(PROBE, len(data.next_observations))).astype(np.int64)
    h = hashlib.sha256()
    for obs in (data.next_observations[rows], fqe.initial_states(data)):
        h.update(np.ascontiguousarray(act(np.asarray(obs, dtype=np.float32)), dtype=np.float32).tobytes())
    return h.hexdigest()


def saved_selections(results_dir: Path, env: str, run: Path) -> list[Selection]:
    """The selections kept on disk for ``run`` (every K chosen before), whichever are still valid or not."""
    folder = store.selection_dir(results_dir, env)
    out = []
    for path in sorted(folder.glob(f"{glob.escape(Path(run).name)}@*.json")) if folder.is_dir() else []:
        tail = path.name[len(Path(run).name) + 1 : -len(".json")]
        kind, _, k = tail.rpartition("-")
        try:
            out.append(parse_selection(f"{kind}:{k}"))
        except ValueError:
            continue
    return out

