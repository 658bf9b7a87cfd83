"""A run kept with its policy alone (policy.pt, no checkpoint.pt: a repository of results) sweeps to the
rows of the whole run; a policy.pt that is not the one its run recorded is refused."""

import json
import shutil

import pandas as pd
import pytest
from typer.testing import CliRunner

from robustbench_rl import store
from robustbench_rl.cli import app

runner = CliRunner()
COMMON = ["--preset", "quick", "--no-progress"]


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("policy_file")
    d = root / "d"
    out = invoke("gen-data", "pendulum", "--behavior-steps", 200, "--samples", 800, "--data-dir", d, *COMMON)
    assert out.exit_code == 0, out.output
    for algo, extra in (("sac", ["--seeds", "0,1"]), ("drsac", ["--seed", "0", "--option", "n_next_samples=8",
                                                                  "--option", "vae_pretrain_steps=4"]),
                        ("ddpg", ["--seed", "0"])):
        out = invoke("train", algo, "--steps", 20, *extra, "--eval-episodes", 0, "--data-dir", d,
                     "--results-dir", root / "whole", *COMMON)
        assert out.exit_code == 0, out.output
    return root


def sweep(results):
    return invoke("sweep", "--env", "pendulum", "--param", "length", "--levels", "1.0,1.4", "--episodes", 2,
                  "--results-dir", results, "--workers", 1, *COMMON)


def policy_only(trained, name):
    target = trained / name
    shutil.copytree(trained / "whole" / "runs", target / "runs")
    for ckpt in (target / "runs" / "pendulum").glob("*/checkpoint.pt"):
        ckpt.unlink()
    return target


@pytest.mark.slow
def test_the_policy_alone_sweeps_to_the_rows_of_the_whole_run(trained):
    for run in (trained / "whole" / "runs" / "pendulum").iterdir():
        marker = json.loads((run / store.COMPLETE).read_text())
        assert marker["policy_sha256"] == store.sha256_file(run / "policy.pt")
        assert (run / "policy.pt").stat().st_size < 0.75 * (run / "checkpoint.pt").stat().st_size
    assert sweep(trained / "whole").exit_code == 0
    kept = policy_only(trained, "kept")
    out = sweep(kept)
    assert out.exit_code == 0, out.output
    columns = ["algo", "seed", "level", "return_mean", "return_std"]
    for name in ("length.csv", "length_episodes.csv"):
        whole = pd.read_csv(trained / "whole" / "sweeps" / "pendulum" / name)
        alone = pd.read_csv(kept / "sweeps" / "pendulum" / name)
        cols = [c for c in columns if c in whole.columns] + (["return"] if "return" in whole.columns else [])
        pd.testing.assert_frame_equal(whole[cols], alone[cols])
    assert len(pd.read_csv(kept / "sweeps" / "pendulum" / "length.csv")) == 4 * 2


@pytest.mark.slow
def test_a_run_records_its_commit_and_command(trained, monkeypatch):
    import subprocess

    run = trained / "whole" / "runs" / "pendulum" / "sac_seed0"
    prov = json.loads((run / "provenance.json").read_text())
    root = store.__file__.rsplit("/robustbench_rl/", 1)[0]
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True).stdout.strip()
    assert prov["commit"] == head and isinstance(prov["uncommitted_changes"], bool)
    assert prov["written"].endswith("+00:00")
    monkeypatch.setenv("ROBUSTBENCH_COMMAND", "robustbench train ddpg --seed 5")
    out = invoke("train", "ddpg", "--steps", 2, "--seed", 5, "--eval-episodes", 0, "--data-dir", trained / "d",
                 "--results-dir", trained / "whole", *COMMON)
    assert out.exit_code == 0, out.output
    prov = json.loads((trained / "whole" / "runs" / "pendulum" / "ddpg_seed5" / "provenance.json").read_text())
    assert prov["command"] == "robustbench train ddpg --seed 5"


@pytest.mark.slow
def test_a_swapped_policy_file_is_refused(trained):
    kept = policy_only(trained, "swapped")
    runs = kept / "runs" / "pendulum"
    shutil.copyfile(runs / "sac_seed1" / "policy.pt", runs / "sac_seed0" / "policy.pt")
    out = sweep(kept)
    assert out.exit_code == 2
    (line,) = out.output.strip().splitlines()
    assert "sac_seed0/policy.pt: checksum mismatch" in line
    assert not (kept / "sweeps" / "pendulum" / "length.csv").exists()
