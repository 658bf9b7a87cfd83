"""Checkpoint selection: which of a run's models a sweep evaluates.

- ``final``: the model at the end of training (the run's checkpoint.pt). No online episode is spent.
- ``best-nominal:K``: of the models the run kept at its evaluation points (``train
  --keep-checkpoints``), the one with the best mean return over K episodes on the nominal env; of
  two equal means, the later one. Choosing costs K episodes per kept model. Those episodes are
  online interaction with the env, so a selected result is not an offline one: its rows carry the
  episodes spent, and the report shows them.

The selection episodes start from the reset seeds ``SELECT_SEED + i``, apart from the sweep's and
the learning curve's (``evaluation.EVAL_SEED + i``): choosing never sees the episodes it is scored on.
A choice is kept in ``<results>/selection/<env>/<run><tag>.json`` with the hashes of the models it
chose among; it is made again when they change (a retrained run).
"""

from __future__ import annotations

import glob
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from robustbench_rl import store

SELECT_SEED = 200_000
KINDS = ("final", "best-nominal:K")
MAX_K = 10_000


@dataclass(frozen=True)
class Selection:
    kind: str  # "final" | "best-nominal"
    k: int = 0  # episodes per kept model (best-nominal)

    @property
    def is_final(self) -> bool:
        return self.kind == "final"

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
    """``final`` or ``best-nominal:K`` (K a whole number of episodes, 1 to MAX_K); ValueError naming them."""
    text = str(text).strip()
    if text == "final":
        return FINAL
    m = re.fullmatch(r"best-nominal:(\d+)", text)
    if m and 1 <= int(m.group(1)) <= MAX_K:
        return Selection("best-nominal", int(m.group(1)))
    raise ValueError(f"unknown selection '{text}'; valid: final, best-nominal:K (K episodes, 1 to {MAX_K:,})")


@dataclass(frozen=True)
class Choice:
    """A run's model as a selection chose it."""

    step: int | None  # its gradient step; None: the final model
    checkpoint_sha256: str
    episodes: int  # online episodes spent choosing it
    scores: dict  # gradient step -> mean selection return, of every model chosen among


def choice_path(results_dir: Path, env: str, run: Path, selection: Selection) -> Path:
    return Path(results_dir) / "selection" / env / f"{Path(run).name}{selection.tag}.json"


def cached_choice(results_dir: Path, env: str, run: Path, selection: Selection) -> Choice | None:
    """The choice made before for ``run``, if it chose among the models the run keeps now; else None."""
    if selection.is_final:
        return final_choice(run)
    try:
        saved = store.read_json(choice_path(results_dir, env, run, selection))
        kept = {str(s): h for s, h in store.kept_checkpoints(run).items()}
        if saved.get("kept") != kept or saved.get("episodes_each") != selection.k or str(saved["step"]) not in kept:
            return None
        return Choice(int(saved["step"]), kept[str(saved["step"])], int(saved["episodes"]),
                      {int(s): float(v) for s, v in saved["scores"].items()})
    except (store.StoreError, KeyError, TypeError, ValueError):
        return None


def final_choice(run: Path) -> Choice:
    sha = store.read_json(Path(run) / store.COMPLETE).get("checkpoint_sha256", "")
    return Choice(None, sha, 0, {})


def choose(results_dir: Path, env: str, run: Path, selection: Selection, log=None) -> Choice:
    """The model of ``run`` that ``selection`` picks, evaluated (and kept) where it was not before.
    A run that kept no models cannot be chosen among: StoreError naming the command that keeps them."""
    from robustbench_rl.evaluation import evaluate
    from robustbench_rl.policy import Policy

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
    scores = {}
    for step in kept:
        returns = evaluate(Policy(run, step), env, None, selection.k, seed=SELECT_SEED)
        if not np.all(np.isfinite(returns)):
            raise store.StoreError(f"{run}: the model kept at step {step} returned {returns[~np.isfinite(returns)][0]} "
                                   f"on the nominal env")
        scores[step] = float(returns.mean())
    best = max(scores, key=lambda s: (scores[s], s))
    choice = Choice(best, kept[best], selection.k * len(kept), scores)
    store.atomic_write_json(choice_path(results_dir, env, run, selection), {
        "run": Path(run).name, "selection": str(selection), "episodes_each": selection.k, "seed": SELECT_SEED,
        "step": best, "episodes": choice.episodes, "scores": {str(s): v for s, v in scores.items()},
        "kept": {str(s): h for s, h in kept.items()}})
    if log is not None:
        log(f"select {Path(run).name} ({selection}): step {best:,} of {len(kept)} kept models, "
            f"{choice.episodes:,} online episodes")
    return choice


def saved_selections(results_dir: Path, env: str, run: Path) -> list[Selection]:
    """The selections kept on disk for ``run`` (every K chosen before), whichever are still valid or not."""
    folder = Path(results_dir) / "selection" / env
    out = []
    for path in sorted(folder.glob(f"{glob.escape(Path(run).name)}@*.json")) if folder.is_dir() else []:
        tail = path.name[len(Path(run).name) + 1 : -len(".json")]
        kind, _, k = tail.rpartition("-")
        try:
            out.append(parse_selection(f"{kind}:{k}"))
        except ValueError:
            continue
    return out

