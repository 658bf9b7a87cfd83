"""Checkpoint selection: ``train --keep-checkpoints`` keeps the model at each evaluation point without
changing a number, and ``sweep --select best-nominal:K`` evaluates the one with the best mean over K
online episodes on the nominal env, its rows labelled and carrying the episodes spent."""

import json

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from robustbench_rl import store
from robustbench_rl.cli import app
from robustbench_rl.evaluation import evaluate
from robustbench_rl.policy import Policy
from robustbench_rl.selection import SELECT_SEED, Selection, parse_selection

runner = CliRunner()
COMMON = ["--preset", "quick", "--no-progress"]


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def kept(tmp_path_factory):
    """SAC with two seeds trained twice, with and without kept models; DR-SAC with kept models."""
    root = tmp_path_factory.mktemp("selection")
    d = root / "d"
    out = invoke("gen-data", "pendulum", "--behavior-steps", 200, "--samples", 800, "--data-dir", d, *COMMON)
    assert out.exit_code == 0, out.output
    for results, extra in (("r", ["--keep-checkpoints"]), ("plain", [])):
        out = invoke("train", "sac", "--steps", 30, "--seeds", "0,1", "--eval-every", 10, "--eval-episodes", 2,
                     "--data-dir", d, "--results-dir", root / results, *extra, *COMMON)
        assert out.exit_code == 0, out.output
    out = invoke("train", "drsac", "--steps", 20, "--seed", 3, "--eval-every", 7, "--eval-episodes", 2,
                 "--option", "n_next_samples=8", "--option", "vae_pretrain_steps=4", "--keep-checkpoints",
                 "--data-dir", d, "--results-dir", root / "r", *COMMON)
    assert out.exit_code == 0, out.output
    return root


def sweep(root, *extra, results="r"):
    return invoke("sweep", "--env", "pendulum", "--param", "length", "--levels", "1.0,1.5", "--episodes", 2,
                  "--results-dir", root / results, "--workers", 1, *extra, *COMMON)


@pytest.mark.slow
def test_kept_models_are_the_runs_at_its_evaluation_points_and_change_nothing(kept):
    for seed in (0, 1):
        run, plain = kept / "r" / "runs" / "pendulum" / f"sac_seed{seed}", kept / "plain" / "runs" / "pendulum" / f"sac_seed{seed}"
        marker = json.loads((run / store.COMPLETE).read_text())
        assert sorted(store.kept_checkpoints(run)) == [10, 20, 30]
        assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["step_10.pt", "step_20.pt", "step_30.pt"]
        assert marker["kept_checkpoints"]["30"] == marker["checkpoint_sha256"]  # the last point is the final model
        # the same numbers as a run that kept nothing: metrics (but the wall time) and the final model
        a, b = pd.read_csv(run / "metrics.csv"), pd.read_csv(plain / "metrics.csv")
        pd.testing.assert_frame_equal(a.drop(columns="wall_time"), b.drop(columns="wall_time"))
        assert marker["checkpoint_sha256"] == json.loads((plain / store.COMPLETE).read_text())["checkpoint_sha256"]
        assert json.loads((run / "config.json").read_text())["keep_checkpoints"] is True
        env = json.loads((run / "config.json").read_text())["environment"]  # the machine, as doctor reports it
        assert env["cpu"]["model"] and "precision_auto" in env and "threads" in env
        assert "keep_checkpoints" not in json.loads((plain / "config.json").read_text())
    # the kept model at step 10 acts otherwise than the final one
    run = kept / "r" / "runs" / "pendulum" / "sac_seed0"
    obs = np.random.default_rng(0).normal(size=(16, 3)).astype(np.float32)
    assert not np.allclose(Policy(run, 10)(obs), Policy(run)(obs))
    assert np.array_equal(Policy(run, 30)(obs), Policy(run)(obs))
    # a single-seed DR-SAC, its VAE pre-training counted in its steps, keeps its points too
    drsac, = (kept / "r" / "runs" / "pendulum").glob("drsac_*_seed3")
    assert sorted(store.kept_checkpoints(drsac)) == [7, 14, 21, 24]


@pytest.mark.slow
def test_best_nominal_picks_the_best_kept_model_on_fresh_episodes(kept):
    out = sweep(kept, "--select", "best-nominal:3", "--algos", "sac")
    assert out.exit_code == 0, out.output
    rows = pd.read_csv(kept / "r" / "sweeps" / "pendulum" / "length.csv")
    assert set(rows["algo"]) == {"sac@best-nominal:3"} and set(rows["selection"]) == {"best-nominal:3"}
    assert set(rows["selection_episodes"]) == {3 * 3}  # K episodes for each of the three kept models
    for seed in (0, 1):
        run = kept / "r" / "runs" / "pendulum" / f"sac_seed{seed}"
        means = {step: evaluate(Policy(run, step), "pendulum", None, 3, seed=SELECT_SEED).mean() for step in (10, 20, 30)}
        best = max(means, key=lambda s: (means[s], s))
        assert set(rows[rows["seed"] == seed]["selected_step"]) == {best}
        # and the rows are that model's returns on the sweep's own episodes
        nominal = rows[(rows["seed"] == seed) & (rows["level"] == 1.0)].iloc[0]
        assert nominal["return_mean"] == pytest.approx(evaluate(Policy(run, best), "pendulum", None, 2).mean())
    # the final models' sweep keeps the selected rows beside its own, and a rerun evaluates nothing again
    out = sweep(kept, "--algos", "sac")
    assert out.exit_code == 0, out.output
    rows = pd.read_csv(kept / "r" / "sweeps" / "pendulum" / "length.csv")
    assert set(rows["algo"]) == {"sac", "sac@best-nominal:3"}
    assert set(rows[rows["algo"] == "sac"]["selection_episodes"]) == {0}
    out = sweep(kept, "--select", "best-nominal:3", "--algos", "sac", "--dry-run")
    assert out.exit_code == 0 and "4 done before" in out.output and "online episodes" not in out.output.split(";")[-1]
    out = invoke("report", "--results-dir", kept / "r")
    assert out.exit_code == 0, out.output
    table = pd.read_csv(kept / "r" / "tables" / "selection.csv")
    assert list(table["selection"]) == ["best-nominal:3"] and list(table["online episodes per run"]) == [9]
    assert "best-nominal:3" in (kept / "r" / "index.html").read_text()


@pytest.mark.slow
def test_a_tampered_kept_model_is_refused_and_bad_selections_get_one_line(kept, tmp_path):
    import shutil

    copy = tmp_path / "r"
    shutil.copytree(kept / "r", copy)
    ckpt = copy / "runs" / "pendulum" / "sac_seed1" / "checkpoints" / "step_20.pt"
    data = ckpt.read_bytes()
    ckpt.write_bytes(data[:100] + bytes([data[100] ^ 1]) + data[101:])
    (copy / "selection").exists() and shutil.rmtree(copy / "selection")
    out = invoke("sweep", "--env", "pendulum", "--param", "length", "--levels", "1.0", "--episodes", 2,
                 "--select", "best-nominal:2", "--algos", "sac", "--results-dir", copy, "--workers", 1, *COMMON)
    assert out.exit_code == 2 and "step_20.pt: checksum mismatch" in out.output and "Traceback" not in out.output
    for bad in ("best", "best-nominal:0", "best-nominal:x", "worst-nominal:3", "best-nominal:-1"):
        out = sweep(kept, "--select", bad, "--algos", "sac", "--dry-run")
        assert out.exit_code == 2 and "valid: final, best-nominal:K" in out.output, (bad, out.output)
    out = sweep(kept, "--select", "best-nominal:2", results="plain")
    assert out.exit_code == 2 and "kept none" in out.output and "--keep-checkpoints" in out.output
    out = invoke("train", "sac", "--keep-checkpoints", "--data-dir", kept / "d", "--results-dir", tmp_path / "x",
                 *COMMON)
    assert out.exit_code == 2 and "--eval-every" in out.output
    # a complete run trained without kept models is not silently taken for one with them
    out = invoke("train", "sac", "--steps", 30, "--seed", 0, "--eval-every", 10, "--eval-episodes", 2,
                 "--keep-checkpoints", "--data-dir", kept / "d", "--results-dir", kept / "plain", *COMMON)
    assert out.exit_code == 2 and "keep_checkpoints False -> True" in out.output


def test_selection_names_parse_and_round_trip():
    assert str(parse_selection("final")) == "final" and parse_selection("final").tag == ""
    s = parse_selection("best-nominal:50")
    assert (s.kind, s.k, str(s), s.tag, s.label_suffix) == ("best-nominal", 50, "best-nominal:50",
                                                          "@best-nominal-50", "@best-nominal:50")
    assert s.online and s.episodes(3) == 150
    s = parse_selection("fqe")
    assert (s.kind, s.k, str(s), s.tag, s.label_suffix, s.online, s.episodes(3)) == (
        "fqe", 10_000, "fqe:10000", "@fqe-10000", "@fqe:10000", False, 0)
    assert parse_selection("fqe:500") == Selection("fqe", 500)
    for bad in ("", "best-nominal:", "best-nominal:0", "best-nominal:10001", "best-nominal:1.5", "fqe:", "fqe:99",
                "fqe:1000001", "fqe:1e4"):
        with pytest.raises(ValueError, match="valid: final, best-nominal:K"):
            parse_selection(bad)


@pytest.mark.slow
def test_an_experiment_file_keeps_models_and_sweeps_a_selection(kept, tmp_path):
    exp = tmp_path / "chosen.yaml"
    exp.write_text(
        "preset: quick\nenvs: [pendulum]\nalgorithms: [sac]\nseeds: [5]\n"
        "train: {steps: 20, eval_every: 10, eval_episodes: 1, keep_checkpoints: true}\n"
        "sweeps: [{param: length, levels: [1.0], episodes: 2, select: 'best-nominal:2'}]\n"
        "report: {enabled: false}\n")
    dirs = ["--data-dir", kept / "d", "--results-dir", tmp_path / "r"]
    out = invoke("run", exp, *dirs, "--no-progress")
    assert out.exit_code == 0, out.output
    assert "--keep-checkpoints" in out.output and "--select best-nominal:2" in out.output
    rows = pd.read_csv(tmp_path / "r" / "sweeps" / "pendulum" / "length.csv")
    assert list(rows["algo"]) == ["sac@best-nominal:2"] and list(rows["selection_episodes"]) == [4]
    again = invoke("run", exp, *dirs, "--dry-run")
    assert again.exit_code == 0 and "1 of 1 jobs done before" in again.output, again.output
    for bad, says in (("sweeps.0.select=best-nominal:0", "sweeps.0.select: unknown selection"),
                      ("train.eval_every=null", "train.keep_checkpoints: keeps the model")):
        out = invoke("run", exp, bad, *dirs, "--dry-run")
        assert out.exit_code == 2 and says in out.output, (bad, out.output)


@pytest.mark.slow
def test_fqe_picks_the_kept_model_of_highest_estimate_offline(kept, tmp_path):
    from robustbench_rl import fqe
    from robustbench_rl.datasets import load_dataset

    out = sweep(kept, "--select", "fqe:150", "--algos", "sac", "--data-dir", kept / "d", "--dry-run")
    assert out.exit_code == 0 and "offline: at most 6 FQE fits of 150 steps" in out.output, out.output
    out = sweep(kept, "--select", "fqe:150", "--algos", "sac", "--data-dir", kept / "d")
    assert out.exit_code == 0, out.output
    rows = pd.read_csv(kept / "r" / "sweeps" / "pendulum" / "length.csv")
    mine = rows[rows["selection"] == "fqe:150"]
    assert set(mine["algo"]) == {"sac@fqe:150"} and set(mine["selection_episodes"]) == {0}  # no online episode
    data = load_dataset(next((kept / "d" / "pendulum").iterdir()))
    for seed in (0, 1):
        run = kept / "r" / "runs" / "pendulum" / f"sac_seed{seed}"
        values = {step: fqe.initial_state_value(Policy(run, step).algo.act, data, steps=150, seed=SELECT_SEED).value
                  for step in (10, 20, 30)}
        best = max(values, key=lambda s: (values[s], s))
        assert set(mine[mine["seed"] == seed]["selected_step"]) == {best}
        choice = json.loads((kept / "r" / "selection" / "pendulum" / f"sac_seed{seed}@fqe-150.json").read_text())
        assert {int(s): v for s, v in choice["scores"].items()} == values  # the same fit, to the bit
        assert choice["fits"] == 3 and choice["episodes"] == 0 and choice["fqe_seconds"] > 0
        nominal = mine[(mine["seed"] == seed) & (mine["level"] == 1.0)].iloc[0]
        assert nominal["return_mean"] == pytest.approx(evaluate(Policy(run, best), "pendulum", None, 2).mean())
    # chosen once: a rerun fits nothing again; the report states the offline cost
    out = sweep(kept, "--select", "fqe:150", "--algos", "sac", "--data-dir", kept / "d", "--dry-run")
    assert out.exit_code == 0 and "4 done before" in out.output and "FQE fits" not in out.output, out.output
    out = invoke("report", "--results-dir", kept / "r")
    assert out.exit_code == 0, out.output
    table = pd.read_csv(kept / "r" / "tables" / "selection.csv")
    row = table[table["selection"] == "fqe:150"].iloc[0]
    assert row["online episodes per run"] == 0 and row["FQE fits per run"] == 3
    page = (kept / "r" / "index.html").read_text()  # the commands that made the rows, each selection's among them
    assert "--select fqe:150 --data-dir" in page and "--select best-nominal:3" in page
    # models that act alike share one fit: DR-SAC's inside its VAE pre-training
    out = invoke("train", "drsac", "--steps", 8, "--seed", 4, "--eval-every", 4, "--eval-episodes", 1,
                 "--option", "n_next_samples=8", "--option", "vae_pretrain_steps=8", "--keep-checkpoints",
                 "--data-dir", kept / "d", "--results-dir", tmp_path / "dr", *COMMON)
    assert out.exit_code == 0, out.output
    out = invoke("sweep", "--env", "pendulum", "--param", "length", "--levels", "1.0", "--episodes", 1,
                 "--select", "fqe:100", "--data-dir", kept / "d", "--results-dir", tmp_path / "dr", "--workers", 1,
                 *COMMON)
    assert out.exit_code == 0, out.output
    choice = json.loads(next((tmp_path / "dr" / "selection" / "pendulum").glob("*.json")).read_text())
    assert len(choice["kept"]) == 4 and choice["fits"] == 3, choice  # 4 and 8 inside, 12 and 16 after
    assert choice["scores"]["4"] == choice["scores"]["8"] != choice["scores"]["12"]


@pytest.mark.slow
def test_fqe_without_the_runs_dataset_or_with_bad_steps_is_one_line(kept, tmp_path):
    out = sweep(kept, "--select", "fqe:20", "--algos", "sac", "--data-dir", kept / "d", "--dry-run")
    assert out.exit_code == 2 and "fqe or fqe:N (N FQE gradient steps per model, 100 to" in out.output, out.output
    import shutil

    copy = tmp_path / "r"
    shutil.copytree(kept / "r", copy)
    (copy / "selection").exists() and shutil.rmtree(copy / "selection")
    out = invoke("sweep", "--env", "pendulum", "--param", "length", "--levels", "1.0", "--episodes", 1,
                 "--select", "fqe:100", "--algos", "sac", "--data-dir", tmp_path / "nowhere", "--results-dir", copy,
                 "--workers", 1, *COMMON)
    assert out.exit_code == 2 and "fqe fits on the run's own dataset" in out.output, out.output
    assert "robustbench gen-data pendulum" in out.output and "Traceback" not in out.output
