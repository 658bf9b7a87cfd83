"""Every paper-preset number against the DR-SAC authors' config files and the paper.

    python tools/authors_parity/preset_audit.py AUTHORS_DIR [COMMIT]

COMMIT names the checkout's commit where AUTHORS_DIR is not a git work tree (a ``git archive``).

Reads their files from a checkout outside the project (branch ``submission``):
``config/sac_config.yaml`` with ``config/env/sac/<env>.yaml``, ``config/fqi_config.yaml`` with
``config/env/fqi/<env>.yaml`` and ``config/d3rl_config.yaml`` with ``config/env/d3rl/<env>.yaml``, as
Hydra composes them (the env file over the defaults). Writes the values with the file and key each
came from to ``tests/data/preset_audit.json`` (the facts the suite's tests hold the presets to), and
renders ``docs/presets.md`` from it (:mod:`robustbench_rl.preset_audit`).
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import yaml

from robustbench_rl import preset_audit

ENVS = ("pendulum", "cartpole", "lunarlander", "reacher", "halfcheetah")
REWARD = {"pendulum": "pendulum", "lunarlander": "lunarlander"}  # their Reward_adapter's env indices 0 and 2


def composed(authors: Path, base: str, env_dir: str, env: str) -> tuple[dict, dict]:
    """(the composed config, key -> the file that set it)."""
    defaults = yaml.safe_load((authors / "config" / base).read_text())
    env_file = authors / "config" / "env" / env_dir / f"{env}.yaml"
    own = yaml.safe_load(env_file.read_text())
    cfg = {**defaults, **own}
    source = {k: f"config/env/{env_dir}/{env}.yaml" if k in own else f"config/{base}" for k in cfg}
    return cfg, source


def robust_steps(authors: Path, env: str, cfg: dict) -> tuple[int, str]:
    """DR-SAC's max_train_steps: the env file's comment where it names one for robust runs
    ("10k for non-robust, 15k for robust"), else the file's value."""
    text = (authors / "config" / "env" / "sac" / f"{env}.yaml").read_text()
    m = re.search(r"max_train_steps:.*?(\d+)k for robust", text)
    if m:
        return int(m.group(1)) * 1000, "max_train_steps (its comment, for robust runs)"
    return int(cfg["max_train_steps"]), "max_train_steps"


def rows_for(authors: Path, env: str) -> list[dict]:
    sac, sac_src = composed(authors, "sac_config.yaml", "sac", env)
    fqi, fqi_src = composed(authors, "fqi_config.yaml", "fqi", env)
    d3, d3_src = composed(authors, "d3rl_config.yaml", "d3rl", env)
    rows = []

    def row(algo, field, key, value, src):
        rows.append({"env": env, "algo": algo, "field": field, "file": src, "key": key, "code": value})

    for field, key, f in (("lr", "a_lr", float), ("dual_lr", "g_lr", float), ("vae_lr", "r_lr", float),
                          ("n_critics", "n_critic", int), ("latent_dim", "vae_latent_dim", int),
                          ("batch_size", "batch_size", int), ("gamma", "gamma", float), ("tau", "tau", float),
                          ("init_alpha", "alpha", float), ("vae_pretrain_steps", "gen_steps", int)):
        row("drsac", field, key, f(sac[key]), sac_src[key])
    row("drsac", "critic_lr", "c_lr", float(sac["c_lr"]), sac_src["c_lr"])
    row("drsac", "hidden", "hid_dim", int(sac["hid_dim"][0]), sac_src["hid_dim"])
    for field in ("hidden_layers", "vae_hidden_layers"):
        row("drsac", field, "net_layer", 2 * int(sac["net_layer"]), sac_src["net_layer"])
    row("sac", "steps", "max_train_steps", int(sac["max_train_steps"]), sac_src["max_train_steps"])
    steps, key = robust_steps(authors, env, sac)
    row("drsac", "steps", key, steps - int(sac["gen_steps"]), f"config/env/sac/{env}.yaml")
    row("drsac", "reward_transform", "reward_adapt", REWARD[env] if sac["reward_adapt"] else None,
        sac_src["reward_adapt"])
    for field, key, f in (("batch_size", "batch_size", int), ("phi", "phi", float), ("lmbda", "lmbda", float),
                          ("actor_lr", "actor_lr", float), ("critic_lr", "critic_lr", float),
                          ("n_target_actions", "n_action", int), ("n_act_samples", "n_action_execute", int),
                          ("ql_noise", "ql_noise", float), ("filter_beta", "beta", float), ("vmin", "vmin", float),
                          ("gamma", "gamma", float), ("tau", "tau", float),
                          ("state_vae_steps", "max_vae_trn_step", int)):
        row("fqi", field, key, f(fqi[key]), fqi_src[key])
    row("fqi", "backup", "backup", str(fqi["backup"]).lower(), fqi_src["backup"])
    row("fqi", "steps", "max_trn_steps - max_vae_trn_step", int(float(fqi["max_trn_steps"])) - int(float(fqi["max_vae_trn_step"])),
        fqi_src["max_trn_steps"])
    for field, key, f in (("batch_size", "batch_size", int), ("phi", "phi", float), ("lmbda", "lmbda", float),
                          ("actor_lr", "actor_lr", float), ("critic_lr", "critic_lr", float),
                          ("dual_lr", "adam_lr", float), ("dual_eps", "adam_eps", float), ("dual_steps", "max_iter", int),
                          ("rho", "rho", float)):
        row("rfqi", field, key, f(fqi[key]), fqi_src[key])
    row("rfqi", "steps", "max_trn_steps", int(float(fqi["max_trn_steps"])), fqi_src["max_trn_steps"])
    row("behavior", "behavior_steps", "max_train_steps", int(d3["max_train_steps"]), d3_src["max_train_steps"])
    row("behavior", "epsilon", "epsilon", float(d3["epsilon"]), d3_src["epsilon"])
    for field, key in (("actor_learning_rate", "a_lr"), ("critic_learning_rate", "c_lr")):
        row("behavior", field, key, float(d3[key]), d3_src[key])
    row("behavior", "batch_size", "batch_size", int(d3["batch_size"]), d3_src["batch_size"])
    return rows


def main() -> int:
    authors = Path(sys.argv[1]).resolve()
    rows = [r for env in ENVS for r in rows_for(authors, env)]
    commit = sys.argv[2] if len(sys.argv) > 2 else subprocess.run(
        ["git", "-C", str(authors), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    data = {"authors_commit": commit or None, "branch": "submission", "rows": rows}
    preset_audit.AUDIT_PATH.write_text(json.dumps(data, indent=1) + "\n")
    preset_audit.DOC_PATH.write_text(preset_audit.render(data))
    mismatches = [r for r in preset_audit.audit(data) if not r["holds"]]
    print(f"wrote {preset_audit.AUDIT_PATH} ({len(rows)} values) and {preset_audit.DOC_PATH}; "
          f"{len(mismatches)} without an explanation")
    for r in mismatches:
        print(f"  {r['env']} {r['algo']} {r['field']}: preset {r['preset']!r}, code {r['code']!r}")
    return 1 if mismatches else 0


if __name__ == "__main__":
    sys.exit(main())
