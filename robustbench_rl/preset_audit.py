"""The paper preset against the DR-SAC authors' config files and the paper, number by number.

``tests/data/preset_audit.json`` holds the values of the authors' files (written by
``tools/authors_parity/preset_audit.py`` from their checkout, each with its file and key). Here are the
paper's values (:data:`PAPER`), the places where the preset runs something else than the code
(:data:`DEPARTURES`, each with its reason), the suite's own value of each field (:func:`suite_value`),
the check (:func:`audit`) and the tables of ``docs/presets.md`` (:func:`render`).

The rule: the preset runs what the authors' code runs, and records the paper's value beside it
(``EnvPreset.paper_values``) where the two differ.
"""

from __future__ import annotations

import json
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
AUDIT_PATH = ROOT / "tests" / "data" / "preset_audit.json"
DOC_PATH = ROOT / "docs" / "presets.md"
ENVS = ("pendulum", "cartpole", "lunarlander", "reacher", "halfcheetah")

# Table 2 (lambda_psi, lambda_eta, critics, latent), C.1 (shared settings, network sizes, VAE lr),
# Table 3 (behavior policy), Table 5 (Pendulum's policy steps); None where the paper says nothing
_TABLE2 = {"pendulum": (5e-4, 5e-5, 2, 5), "cartpole": (3e-4, 5e-4, 2, 5), "lunarlander": (5e-4, 5e-4, 2, 10),
           "halfcheetah": (3e-4, 5e-5, 5, 32), "reacher": (3e-4, 5e-5, 5, 10)}
_DELTA = {"pendulum": 0.5, "cartpole": 0.75, "lunarlander": 0.25, "halfcheetah": 0.2, "reacher": 0.2}  # C.2
_TABLE3 = {"pendulum": (50_000, 0.5), "cartpole": (500_000, 0.5), "lunarlander": (300_000, 0.5),
           "halfcheetah": (1_000_000, 0.3), "reacher": (1_000_000, 0.3)}


def _paper(env: str) -> dict[tuple[str, str], object]:
    lr, dual_lr, critics, latent = _TABLE2[env]
    steps, epsilon = _TABLE3[env]
    deep = env in ("halfcheetah", "reacher")  # "two hidden layers in the actor and critic networks"
    out = {("drsac", "lr"): lr, ("drsac", "critic_lr"): lr, ("drsac", "dual_lr"): dual_lr,
           ("drsac", "n_critics"): critics, ("drsac", "latent_dim"): latent,
           ("drsac", "vae_lr"): 5e-5 if env == "pendulum" else 5e-4, ("drsac", "batch_size"): 256,
           ("drsac", "gamma"): 0.99, ("drsac", "tau"): 0.005, ("drsac", "init_alpha"): 0.12,
           ("drsac", "hidden"): 256, ("drsac", "hidden_layers"): 4 if deep else 2, ("drsac", "vae_hidden_layers"): 2,
           ("behavior", "behavior_steps"): steps, ("behavior", "epsilon"): epsilon, ("rfqi", "rho"): _DELTA[env]}
    if env == "pendulum":  # Table 5: 10k steps of each
        out |= {("sac", "steps"): 10_000, ("drsac", "steps"): 10_000}
    return out


PAPER = {env: _paper(env) for env in ENVS}

_BEHAVIOR_DEFAULTS = ("d3rl_config.yaml's max_train_steps and epsilon are the defaults of both of train_d3rl.py's "
                      "modes, continual training and generation, and generation collects max_train_steps "
                      "transitions (10^6 in the paper): every run set them on the command line, so the files do "
                      "not say what ran. Table 3 is the only statement of them")
DEPARTURES: dict[tuple[str, str, str], tuple[str, str]] = {
    **{(env, "behavior", field): ("paper", _BEHAVIOR_DEFAULTS) for env in ENVS for field in ("behavior_steps", "epsilon")},
    **{(env, "rfqi", "rho"): ("paper", "no file sets a per-env radius (fqi_config.yaml's default 0.5 is the "
                                       "command line's to change); the paper runs RFQI at the env's delta")
       for env in ENVS},
    ("halfcheetah", "behavior", "actor_learning_rate"): (
        "suite", "not yet applied: gen-data passes no learning rate to d3rlpy, so TD3 trains at its default 3e-4 "
                 "where config/env/d3rl/halfcheetah.yaml sets 1e-3; HalfCheetah has not been generated at paper "
                 "scale, and its dataset must be made after this is applied"),
    ("halfcheetah", "behavior", "critic_learning_rate"): (
        "suite", "as the actor's: d3rlpy's default 3e-4, where the file sets 1e-3"),
}


def suite_value(env: str, algo: str, field: str):
    """What the suite runs for ``field`` of ``algo`` on ``env`` under the paper preset."""
    import dataclasses

    from robustbench_rl.algorithms import ALGORITHMS
    from robustbench_rl.datasets import import_d3rlpy
    from robustbench_rl.presets import get_preset
    from robustbench_rl.training import build_config

    preset = get_preset("paper", env)
    if algo == "behavior":
        if field in ("behavior_steps", "epsilon"):
            return getattr(preset, field)
        d3rlpy = import_d3rlpy()
        config = (d3rlpy.algos.TD3Config if preset.behavior == "td3" else d3rlpy.algos.SACConfig)(batch_size=256)
        return getattr(config, field)
    if field == "steps":
        return preset.steps_for(algo)
    if field == "reward_transform":
        return preset.reward_transform
    spec = ALGORITHMS[algo]
    config = build_config(spec, preset, preset.delta if spec.robust else None)
    if field == "critic_lr" and algo in ("sac", "drsac"):  # one lambda_psi for every network
        return config.lr
    if field == "rho":
        return config.rho
    return dataclasses.asdict(config)[field]


def _same(a, b) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        return abs(float(a) - float(b)) <= 1e-12 * max(1.0, abs(float(b)))
    return a == b


def audit(data: dict) -> list[dict]:
    """Every row of ``data`` with the preset's value, the paper's, which one the preset runs and why,
    and whether it holds: the preset equals the code, or the value its recorded departure names; and
    where the paper differs from a value the preset runs from the code, the preset records it."""
    from robustbench_rl.presets import get_preset

    out = []
    for r in data["rows"]:
        env, algo, field = r["env"], r["algo"], r["field"]
        preset_value = suite_value(env, algo, field)
        paper = PAPER[env].get((algo if algo != "sac" or field == "steps" else "drsac", field))
        runs, why = DEPARTURES.get((env, algo, field), ("code", ""))
        if runs == "code":
            holds = _same(preset_value, r["code"])
            if paper is not None and not _same(paper, r["code"]):
                recorded = get_preset("paper", env).paper_values.get(field)
                holds = holds and recorded is not None and _same(recorded, paper)
                why = why or "the code's value; the paper's is recorded in the preset's paper_values"
        elif runs == "paper":
            holds = paper is not None and _same(preset_value, paper)
        else:
            holds = not _same(preset_value, r["code"])  # a departure that is still a departure
        out.append({**r, "preset": preset_value, "paper": paper, "runs": runs, "why": why, "holds": holds})
    return out


def _fmt(x) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:g}"
    if isinstance(x, int) and not isinstance(x, bool):
        return f"{x:,}"
    return str(x)


def render(data: dict) -> str:
    """docs/presets.md: one table per env."""
    rows = audit(data)
    lines = [
        "# The paper preset against the authors' files and the paper",
        "",
        "Generated by `tools/authors_parity/preset_audit.py` from the DR-SAC authors' config files (branch "
        f"`{data['branch']}`, commit `{(data['authors_commit'] or 'unknown')[:12]}`); "
        "`tests/robustbench_rl/test_preset_audit.py` holds every row. The rule: the preset runs what the "
        "code runs and records the paper's value beside it (`EnvPreset.paper_values`); the rows marked "
        "*paper* or *suite* say why they do not.",
        "",
        "Code facts outside the config files (the losses, action units, VAE, the clamp of g, 200 prior "
        "samples, 5 dual steps, AdamW, the initialisation) are held by the step-parity harness "
        "(docs/fidelity-step-parity.md).",
        "",
    ]
    for env in ENVS:
        lines += [f"## {env}", "", "| algo | field | preset | code | file: key | paper | runs | why |",
                  "|---|---|---|---|---|---|---|---|"]
        for r in rows:
            if r["env"] == env:
                lines.append(f"| {r['algo']} | {r['field']} | {_fmt(r['preset'])} | {_fmt(r['code'])} | "
                             f"`{r['file']}`: `{r['key']}` | {_fmt(r['paper'])} | {r['runs']} | {r['why']} |")
        lines.append("")
    return "\n".join(lines)


def load() -> dict:
    return json.loads(AUDIT_PATH.read_text())
