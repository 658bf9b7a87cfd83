"""Every row a report shows is verified: a sweep summary changed since its sweep wrote it is one line
and exit 2; rows of a model its run no longer has (train --force) are left out with a warning, and
status says the sweep needs running again."""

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
def swept(tmp_path_factory):
    root = tmp_path_factory.mktemp("verified")
    d, r = root / "d", root / "r"
    out = invoke("gen-data", "pendulum", "--behavior-steps", 200, "--samples", 800, "--data-dir", d, *COMMON)
    assert out.exit_code == 0, out.output
    out = invoke("train", "sac", "--steps", 10, "--seeds", "0,1", "--eval-episodes", 0, "--data-dir", d,
                 "--results-dir", r, *COMMON)
    assert out.exit_code == 0, out.output
    out = sweep(r)
    assert out.exit_code == 0, out.output
    return root


def sweep(results):
    return invoke("sweep", "--env", "pendulum", "--param", "length", "--levels", "1.0,1.3", "--episodes", 2,
                  "--results-dir", results, "--workers", 1, *COMMON)


def copy(swept, tmp_path):
    shutil.copytree(swept, tmp_path / "t")
    return tmp_path / "t"


@pytest.mark.slow
@pytest.mark.parametrize("name", ["length.csv", "length_episodes.csv"])
def test_an_edited_summary_is_one_line_and_the_sweep_writes_it_again(swept, tmp_path, name):
    root = copy(swept, tmp_path)
    path = root / "r" / "sweeps" / "pendulum" / name
    original = path.read_text()
    path.write_text(original.replace("-", "+", 1) if name == "length.csv" else original.replace(",0,", ",1,", 1))
    out = invoke("report", "--results-dir", root / "r", "--data-dir", root / "d")
    assert out.exit_code == 2
    (line,) = out.output.strip().splitlines()
    assert f"{name}: changed since robustbench sweep wrote it" in line and "robustbench sweep --env pendulum" in line
    out = sweep(root / "r")  # every job is done: the summary is written again from the job files
    assert out.exit_code == 0, out.output
    assert path.read_text() == original
    assert invoke("report", "--results-dir", root / "r", "--data-dir", root / "d").exit_code == 0


@pytest.mark.slow
def test_rows_of_a_retrained_run_are_left_out_until_it_is_swept_again(swept, tmp_path):
    root = copy(swept, tmp_path)
    d, r = root / "d", root / "r"
    out = invoke("train", "sac", "--steps", 12, "--seed", 1, "--eval-episodes", 0, "--force", "--data-dir", d,
                 "--results-dir", r, *COMMON)
    assert out.exit_code == 0, out.output
    out = invoke("status", "--data-dir", d, "--results-dir", r)
    assert out.exit_code == 0
    assert any("sweep pendulum length" in ln and "incomplete" in ln for ln in out.output.splitlines()), out.output
    out = invoke("report", "--results-dir", r, "--data-dir", d)
    assert out.exit_code == 0, out.output
    assert "rows of sac_seed1 left out: not of the model their run has now" in out.output
    curve = pd.read_csv(r / "tables" / "pendulum_length_curve.csv")
    assert set(curve["seeds"]) == {1}  # seed 0 alone
    out = sweep(r)
    assert out.exit_code == 0, out.output
    out = invoke("report", "--results-dir", r, "--data-dir", d)
    assert out.exit_code == 0 and "left out" not in out.output
    assert set(pd.read_csv(r / "tables" / "pendulum_length_curve.csv")["seeds"]) == {2}


@pytest.mark.slow
def test_status_verifies_what_it_calls_complete(swept, tmp_path):
    root = copy(swept, tmp_path)
    d, r = root / "d", root / "r"
    run = r / "runs" / "pendulum" / "sac_seed0"
    data = (run / "checkpoint.pt").read_bytes()
    (run / "checkpoint.pt").write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    (dataset,) = (d / "pendulum").iterdir()
    rewards = dataset / "rewards.npy"
    raw = bytearray(rewards.read_bytes())
    raw[-3] ^= 1
    rewards.write_bytes(bytes(raw))
    out = invoke("status", "--data-dir", d, "--results-dir", r)
    assert out.exit_code == 0, out.output
    lines = out.output.splitlines()
    assert any(f"{dataset.name}  corrupt: rewards.npy: checksum mismatch" in ln for ln in lines), out.output
    assert any("sac_seed0  corrupt:" in ln and "checkpoint.pt: checksum mismatch" in ln for ln in lines), out.output
    assert any("sac_seed1  complete" in ln for ln in lines)
    nxt = lines[lines.index("next:") + 1:]
    assert any("robustbench train sac --env pendulum --seed 0" in ln and "--force" in ln for ln in nxt), nxt
    assert any("robustbench gen-data pendulum" in ln and "--force" in ln and "corrupt dataset" in ln for ln in nxt)


@pytest.mark.slow
def test_an_edited_config_manifest_reference_or_job_file_is_never_used_silently(swept, tmp_path):
    import json

    root = copy(swept, tmp_path)
    d, r = root / "d", root / "r"
    # a job file changed by hand: evaluated again, to the numbers of the model
    (job,) = (r / "sweeps" / "pendulum" / ".jobs" / "length").glob("sac_seed0__length=1.3__*.json")
    honest = json.loads(job.read_text())
    job.write_text(json.dumps({**honest, "returns": [0.0] * len(honest["returns"])}))
    out = sweep(r)
    assert out.exit_code == 0, out.output
    assert json.loads(job.read_text())["returns"] == honest["returns"]
    # the references: measured again, with one warning
    out = invoke("report", "--results-dir", r, "--data-dir", d)
    assert out.exit_code == 0, out.output
    (ref,) = (r / "references" / "pendulum").glob("*.json")
    measured = json.loads(ref.read_text())
    ref.write_text(json.dumps({**measured, "behavior": {**measured["behavior"], "return_mean": 0.0}}))
    out = invoke("report", "--results-dir", r, "--data-dir", d)
    assert out.exit_code == 0 and f"warning: {ref}: changed since it was written" in out.output, out.output
    assert json.loads(ref.read_text()) == measured
    # a run's config.json: one line, exit 2, naming it and the command that makes the run again
    cfg = r / "runs" / "pendulum" / "sac_seed1" / "config.json"
    cfg.write_text(cfg.read_text().replace('"seed": 1', '"seed": 1 '))
    out = sweep(r)
    assert out.exit_code == 2
    (line,) = out.output.strip().splitlines()
    assert f"{cfg}: changed since the run was written" in line and "retrain it: robustbench train sac" in line
    # a dataset's manifest: one line, exit 2
    (dataset,) = (d / "pendulum").iterdir()
    manifest = json.loads((dataset / "manifest.json").read_text())
    (dataset / "manifest.json").write_text(json.dumps({**manifest, "epsilon": 0.1}))
    out = invoke("train", "sac", "--steps", 3, "--seed", 7, "--data-dir", d, "--results-dir", r, *COMMON)
    assert out.exit_code == 2
    (line,) = out.output.strip().splitlines()
    assert "manifest.json: changed since it was written" in line


@pytest.mark.slow
def test_gen_data_seals_a_manifest_written_before_seals(swept, tmp_path):
    import json

    root = copy(swept, tmp_path)
    d = root / "d"
    (dataset,) = (d / "pendulum").iterdir()
    manifest = json.loads((dataset / "manifest.json").read_text())
    manifest.pop(store.SEAL)  # as an earlier version wrote it
    (dataset / "manifest.json").write_text(json.dumps(manifest))
    arrays = {p.name: p.read_bytes() for p in dataset.glob("*.npy")}
    out = invoke("gen-data", "pendulum", "--behavior-steps", 200, "--samples", 800, "--data-dir", d, *COMMON)
    assert out.exit_code == 0, out.output
    assert "sealed:" in out.output
    sealed = json.loads((dataset / "manifest.json").read_text())
    assert store.check_seal(sealed, dataset / "manifest.json") and {k: v for k, v in sealed.items()
                                                                    if k != store.SEAL} == manifest
    assert {p.name: p.read_bytes() for p in dataset.glob("*.npy")} == arrays
    out = invoke("gen-data", "pendulum", "--behavior-steps", 200, "--samples", 800, "--data-dir", d, *COMMON)
    assert out.exit_code == 0 and "sealed:" not in out.output
