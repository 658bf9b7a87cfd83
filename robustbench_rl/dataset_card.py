"""A dataset's card, ``DATASET.md``: what a person reads about a dataset, beside the manifest (the
machine's record).

Every fact on it comes from the manifest, the env registry, the arrays or a measurement, none is
written by hand: the env and its nominal parameters; the behavior policy (algorithm, steps, d3rlpy
settings, ``fit_online`` schedule, engine) and its return; the collection; the distribution of the
dataset's own episode returns; the reference scores of the normalized return, measured as the report
measures them (:func:`robustbench_rl.references.measure`); what the data does not cover (the part of
the action box and the state ranges present, the nominal dynamics only); the SHA-256 of each file the
manifest hashes; the suite's commit and the commands that make the dataset again.

The card is a function of the dataset, the number of reference episodes and the suite's revision: no
time, duration or path is on it, so the same dataset made again (or rebuilt from its recipe) gets the
same bytes. It is not in the manifest's SHA-256 map: the manifest and the arrays are left as they
are, and ``robustbench card`` writes it again at any time.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from robustbench_rl import behavior_policy as policy_file
from robustbench_rl import envs
from robustbench_rl import store
from robustbench_rl.datasets import Dataset, load_dataset

FILE = store.CARD_FILE
SPARSE_SHARE = 0.01  # a tenth of an action's range holding less than this share of the actions is named


def episode_ends(ds: Dataset) -> np.ndarray:
    """The last transition of each episode, in order: an episode ends at a transition that is
    terminated or truncated (the last transition always ends one)."""
    ends = np.flatnonzero(ds.terminated | ds.truncated)
    return ends if len(ends) and ends[-1] == len(ds) - 1 else np.r_[ends, len(ds) - 1]


def episode_returns(ds: Dataset) -> np.ndarray:
    """Undiscounted raw return of each episode of the arrays (:func:`episode_ends`), in order."""
    return np.diff(np.r_[0.0, np.cumsum(ds.rewards.astype(np.float64))[episode_ends(ds)]])


def _distribution(ds: Dataset, max_steps: int) -> dict:
    returns, ends = episode_returns(ds), episode_ends(ds)
    lengths = np.diff(np.r_[-1, ends])
    q25, q50, q75 = np.percentile(returns, [25, 50, 75])
    return {"episodes": int(returns.size), "mean": float(returns.mean()), "std": float(returns.std()),
            "min": float(returns.min()), "q25": float(q25), "median": float(q50), "q75": float(q75),
            "max": float(returns.max()), "shortest": int(lengths.min()), "longest": int(lengths.max()),
            "cut_short": int(np.sum(~ds.terminated[ends] & (lengths < max_steps)))}


def _sparse_parts(values: np.ndarray, low: float, high: float) -> list[list[float]]:
    """The tenths of [low, high] holding under SPARSE_SHARE of ``values``, adjacent ones merged."""
    counts, edges = np.histogram(values, bins=10, range=(low, high))
    parts: list[list[float]] = []
    for k in np.flatnonzero(counts < SPARSE_SHARE * len(values)):
        if parts and parts[-1][1] == float(edges[k]):
            parts[-1][1] = float(edges[k + 1])
        else:
            parts.append([float(edges[k]), float(edges[k + 1])])
    return parts


def _coverage(ds: Dataset) -> dict:
    """Per action and observation dimension: the env's range and the one the data holds."""
    low, high = (np.asarray(ds.manifest[k], dtype=np.float64) for k in ("action_low", "action_high"))
    actions = []
    for d in range(ds.actions.shape[1]):
        a = ds.actions[:, d].astype(np.float64)
        lo, hi = float(a.min()), float(a.max())
        bounded = math.isfinite(low[d]) and math.isfinite(high[d]) and high[d] > low[d]
        actions.append({"low": float(low[d]), "high": float(high[d]), "min": lo, "max": hi,
                        "share": (hi - lo) / (high[d] - low[d]) if bounded else None,
                        "sparse": _sparse_parts(a, low[d], high[d]) if bounded else None})
    space = envs.make(ds.manifest["env"]).observation_space
    states = [{"low": float(space.low[d]), "high": float(space.high[d]),
               "min": float(ds.observations[:, d].min()), "max": float(ds.observations[:, d].max())}
              for d in range(ds.observations.shape[1])]
    out = {"actions": actions, "states": states}
    if ds.manifest["behavior"].get("action_space") == "raw env" and (np.any(low < -1) or np.any(high > 1)):
        # a tanh policy on the raw env with no action scaler acts in [-1, 1] of each dimension
        outside = np.any(np.abs(ds.actions) > 1.0, axis=1)
        out["outside_unit_box"] = float(outside.mean())
    return out


def _d3rlpy_settings(manifest: dict) -> dict:
    """The behavior algorithm's scalar d3rlpy settings and its optimizers, from the manifest's config."""
    params = (((manifest.get("behavior_policy") or {}).get("d3rlpy_config") or {}).get("config") or {}).get("params")
    if not isinstance(params, dict):
        return {}
    out = {k: v for k, v in sorted(params.items())
           if isinstance(v, (bool, int, float, str)) and k != "compile_graph"}
    for k, v in sorted(params.items()):
        if k.endswith("_optim_factory") and isinstance(v, dict):
            out[k[: -len("_factory")]] = v.get("type")
    return out


def facts(ds: Dataset, references: dict | None, revision: dict, references_note: str | None = None) -> dict:
    """Every fact of the card, as plain data (what an export's metadata carries too). ``references``:
    robustbench_rl.references' record (measured or the preset's), or None with ``references_note``
    saying why there is none; ``revision``: robustbench_rl.doctor.suite_revision()."""
    m = ds.manifest
    spec = envs.get_spec(m["env"])
    return {
        "dataset": f"{m['env']}/{ds.path.name}",
        "env": {"key": m["env"], "gym_id": m["gym_id"],
                "parameters": {p.name: {"nominal": p.nominal, "description": p.description} for p in spec.params},
                "observation_dim": m["observation_dim"], "action_dim": m["action_dim"],
                "max_episode_steps": spec.max_episode_steps},
        "behavior": {**{k: v for k, v in m["behavior"].items() if not k.endswith("_seconds")},
                     "d3rlpy": m.get("versions", {}).get("d3rlpy"), "settings": _d3rlpy_settings(m)},
        "epsilon": m["epsilon"], "seed": m["seed"], "counts": m["counts"],
        "episode_returns": _distribution(ds, spec.max_episode_steps),
        "references": references, "references_note": references_note,
        "coverage": _coverage(ds),
        "sha256": dict(sorted(m["sha256"].items())),
        "determinism": m.get("determinism"), "rebuilt": m.get("rebuilt"),
        "suite": revision,
        "commands": {"regenerate": policy_file.regenerate_command(m, None),
                     "rebuild": policy_file.rebuild_command(m, None)},
    }


def _r(x: float) -> str:
    """A return, as the card writes it."""
    return f"{x:.2f}"


def _v(x: float) -> str:
    """An action or state value, as the card writes it."""
    return f"{x:.3f}"


def _range(low: float, high: float) -> str:
    """An env's range (or a part of it)."""
    return f"[{low:.4g}, {high:.4g}]" if math.isfinite(low) and math.isfinite(high) else "unbounded"


def permalink(revision: dict) -> str:
    """The code that wrote it: the suite at its commit, else its version."""
    if revision.get("commit"):
        dirty = " (with uncommitted changes)" if revision.get("uncommitted_changes") else ""
        return f"robustbench-rl commit {revision['commit']}{dirty}"
    return f"robustbench-rl {revision['version']}"


def _references_table(f: dict) -> list[str]:
    refs = f["references"]
    if refs is None:
        return [f"Not measured: {f['references_note']}."]
    rows = ["| normalized | policy | mean return | std | episodes |", "|---|---|---|---|---|"]
    for key, score, what in (("random", 0, "uniformly random actions over the action box"),
                             ("behavior", 100, "the behavior policy, epsilon 0 (its deterministic action)")):
        r = refs[key]
        std = _r(r["return_std"]) if "return_std" in r else ""
        rows.append(f"| {score} | {what} | {_r(r['return_mean'])} | {std} | {r.get('episodes', '')} |")
    if refs.get("source") == "measured":
        n = refs["behavior"]["episodes"]
        rows += ["", f"Measured on the nominal env, episode i reset with seed {refs['eval_seed']} + i "
                     f"(i < {n}): the numbers `robustbench report` normalizes with when its sweeps have {n} "
                     f"episodes a level."]
    else:
        rows += ["", "Fixed by the preset (`EnvPreset.references`), not measured."]
    return rows


def _coverage_lines(f: dict) -> list[str]:
    env, cov = f["env"], f["coverage"]
    params = ", ".join(f"{k} {v['nominal']:g}" for k, v in env["parameters"].items())
    lines = [f"- **Dynamics**: every transition is of the nominal env ({params}): no perturbed parameter, no "
             f"observation noise, no random-action perturbation. Every sweep level but the nominal one lies "
             f"outside the data.", "- **Actions** actually present, per dimension, against the env's action box:",
             "", "| action dim | env range | observed min | observed max | share of the range | "
             f"tenths of the range with < {SPARSE_SHARE:.0%} of the actions |", "|---|---|---|---|---|---|"]
    for d, a in enumerate(cov["actions"]):
        share = f"{a['share']:.0%}" if a["share"] is not None else ""
        sparse = ("none" if not a["sparse"] else ", ".join(_range(lo, hi) for lo, hi in a["sparse"])) \
            if a["sparse"] is not None else ""
        lines.append(f"| {d} | {_range(a['low'], a['high'])} | {_v(a['min'])} | {_v(a['max'])} | {share} | {sparse} |")
    if "outside_unit_box" in cov:
        lines += ["", f"  The behavior policy acts in [-1, 1] of each dimension (d3rlpy's tanh policy on the raw "
                      f"env, no action scaler: the {f['behavior'].get('protocol')} protocol), so only the "
                      f"epsilon-random actions reach the rest of the box: {cov['outside_unit_box']:.1%} of the "
                      f"actions lie outside [-1, 1]."]
    lines += ["", "- **States** visited, per observation dimension:", "",
              "| observation dim | env range | observed min | observed max |", "|---|---|---|---|"]
    lines += [f"| {d} | {_range(s['low'], s['high'])} | {_v(s['min'])} | {_v(s['max'])} |"
              for d, s in enumerate(cov["states"])]
    return lines


def render(f: dict) -> str:
    """The card's Markdown."""
    env, b, c, e = f["env"], f["behavior"], f["counts"], f["episode_returns"]
    algorithm = str(b.get("algorithm", "")).upper()
    lines = [
        f"# Dataset {f['dataset']}", "",
        f"An offline dataset of robustbench-rl: {c['transitions']:,} transitions of `{env['key']}` "
        f"({env['gym_id']}) at its nominal parameters, each action uniformly random with probability "
        f"{f['epsilon']:g}, else the action of a {algorithm} behavior policy trained online for "
        f"{b.get('steps', 0):,} steps ({b.get('protocol')} protocol). `manifest.json` is the machine's "
        f"record; this card is written from it, the env registry and the arrays (`robustbench card DIR` "
        f"writes it again).", "",
        "## Environment", "",
        "| parameter | nominal value | what it is |", "|---|---|---|",
        *(f"| {k} | {v['nominal']:g} | {v['description']} |" for k, v in env["parameters"].items()),
        "", f"Observations {env['observation_dim']}-dimensional, actions {env['action_dim']}-dimensional, "
            f"episodes of at most {env['max_episode_steps']} steps.", "",
        "## Behavior policy", "",
        "| | |", "|---|---|",
        f"| algorithm | {algorithm}, d3rlpy {b.get('d3rlpy')}, {b.get('engine')} engine |",
        f"| online steps | {b.get('steps', 0):,} |",
        "| fit_online schedule | " + ", ".join(f"{k} {v:,}" for k, v in (b.get("fit_online") or {}).items()) + " |",
        f"| actions while training | {b.get('action_space')}; exploration {b.get('exploration')} |",
        "| d3rlpy settings | " + (", ".join(f"{k} {v:g}" if isinstance(v, float) else f"{k} {v}"
                                        for k, v in b["settings"].items()) or "not recorded") + " |",
    ]
    refs = f["references"]
    if refs is not None and "return_std" in refs["behavior"]:
        r = refs["behavior"]
        lines.append(f"| final return | {_r(r['return_mean'])} ± {_r(r['return_std'])} (mean ± std over "
                     f"{r['episodes']} episodes on the nominal env, epsilon 0) |")
    lines += [
        "", "## Collection", "",
        "| | |", "|---|---|",
        f"| protocol | {b.get('protocol')}: {b.get('collection')} |",
        f"| epsilon | {f['epsilon']:g} |", f"| seed | {f['seed']} |",
        f"| transitions | {c['transitions']:,} |", f"| terminated | {c['terminated']:,} |",
        f"| truncated | {c['truncated']:,} |",
        "", "## Episode returns in the dataset", "",
        "Undiscounted sums of the env's raw reward, an episode ending at a terminated or truncated "
        "transition (one the collection cut short counts as one).", "",
        "| episodes | mean | std | min | 25% | median | 75% | max |", "|---|---|---|---|---|---|---|---|",
        f"| {e['episodes']:,} | " + " | ".join(_r(e[k]) for k in ("mean", "std", "min", "q25", "median", "q75", "max"))
        + " |",
        "", f"Episodes of {e['shortest']:,}" + (f" to {e['longest']:,}" if e["longest"] != e["shortest"] else "")
            + f" steps (the env's limit: {env['max_episode_steps']:,}); "
            f"{e['cut_short']:,} of them end before it without terminating, cut short by the collection.",
        "", "## Reference scores", "", *_references_table(f),
        "", "## What the dataset does not cover", "", *_coverage_lines(f),
        "", "## Files", "",
        "| file | SHA-256 |", "|---|---|", *(f"| {k} | `{v}` |" for k, v in f["sha256"].items()),
    ]
    if f["rebuilt"]:
        rb = f["rebuilt"]
        lines += ["", f"Rebuilt from its recipe on another machine ({(rb.get('determinism') or {}).get('cpu')}): "
                      f"{', '.join(rb.get('differ') or [])} differ from the recipe's, whose SHA-256s "
                      f"`manifest.json` keeps under `rebuilt`."]
    det = f["determinism"] or {}
    lines += [
        "", "## Provenance", "",
        f"Written by {permalink(f['suite'])}. The arrays' bits depend on the CPU ({det.get('cpu')}), "
        f"{det.get('torch_threads')} torch thread(s), torch {det.get('torch')}, d3rlpy {det.get('d3rlpy')} and "
        f"numpy {det.get('numpy')}.", "",
        "Made again (behavior training included), under `--data-dir DIR` (default `datasets`):", "",
        f"```\n{f['commands']['regenerate']}\n```", "",
        "Its arrays written again from its recipe (`manifest.json` and the behavior policy's file):", "",
        f"```\n{f['commands']['rebuild']}\n```", "",
    ]
    return "\n".join(lines)


def measured_references(path: Path, episodes: int) -> tuple[dict | None, str | None]:
    """Both reference returns of the dataset at ``path``, measured on ``episodes`` episodes each, or
    None and the reason (a behavior policy that cannot be loaded)."""
    from robustbench_rl import references

    manifest = store.read_json(Path(path) / store.MANIFEST_FILE)
    try:
        return references.measure(manifest["env"], path, episodes), None
    except store.StoreError as e:
        return None, str(e)


def write(path: Path, episodes: int) -> Path:
    """Write the card of the dataset at ``path`` (verified: store.StoreError where it is not a
    complete dataset), its references measured on ``episodes`` episodes; returns the card's path."""
    from robustbench_rl.doctor import suite_revision

    ds = load_dataset(path)
    refs, note = measured_references(ds.path, episodes)
    text = render(facts(ds, refs, suite_revision(), note))
    card = Path(path) / FILE
    store.atomic_write_text(card, text)
    return card
