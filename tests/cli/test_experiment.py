"""Experiment files through the CLI, in process: a tiny study run end to end and again (everything
skipped), runs shared with `robustbench train` both ways, overrides, bad input, and every file
under configs/."""

import re
from pathlib import Path

import pandas as pd
import pytest
import yaml
from typer.testing import CliRunner

from robustbench_rl.cli import app

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[2]
CONFIGS = sorted((ROOT / "configs").rglob("*.yaml"))

DRSAC_OPTIONS = {"vae_pretrain_steps": 5, "n_next_samples": 4}
TINY = {
    "name": "tiny",
    "preset": "quick",
    "envs": ["pendulum"],
    "algorithms": ["sac", {"name": "drsac", "options": DRSAC_OPTIONS, "steps": 20}],
    "dataset": {"behavior_steps": 300, "samples": 1200},
    "train": {"steps": 40, "eval_episodes": 1},
    "sweeps": [{"param": "length", "levels": [1.0, 1.3]}],
    "episodes": 2,
    "executor": {"workers": 1},
}
GEN_DATA = ["gen-data", "pendulum", "--behavior-steps", 300, "--samples", 1200, "--preset", "quick", "--no-progress"]
TRAIN_SAC = ["train", "sac", "--steps", 40, "--eval-episodes", 1, "--preset", "quick", "--no-progress"]
TRAIN_DRSAC = ["train", "drsac", "--steps", 20, *(w for k, v in DRSAC_OPTIONS.items() for w in ("--option", f"{k}={v}")),
               "--eval-episodes", 1, "--preset", "quick", "--no-progress"]


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def write_experiment(folder: Path, doc: dict, name: str = "tiny.yaml") -> Path:
    path = folder / name
    path.write_text(yaml.safe_dump(doc), encoding="utf-8")
    return path


def files_with_mtimes(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """The dataset and SAC's run made by gen-data and train; then the experiment run, and run again."""
    root = tmp_path_factory.mktemp("experiment")
    data, results, out = root / "datasets", root / "results", root / "out"
    dirs = ["--data-dir", data, "--results-dir", results]
    exp = write_experiment(root, {**TINY, "report": {"output": str(out)}})
    for words in (GEN_DATA + ["--data-dir", data], TRAIN_SAC + dirs):
        made = invoke(*words)
        assert made.exit_code == 0, made.output
    sac_checkpoint = (results / "runs" / "pendulum" / "sac_seed0" / "checkpoint.pt").read_bytes()
    first = invoke("run", exp, *dirs, "--no-progress")
    assert first.exit_code == 0, first.output
    before = files_with_mtimes(root)
    second = invoke("run", exp, *dirs, "--no-progress")
    return {"root": root, "data": data, "results": results, "out": out, "exp": exp, "dirs": dirs, "first": first,
            "second": second, "before": before, "sac_checkpoint": sac_checkpoint}


@pytest.mark.slow
def test_run_trains_sweeps_reports_and_saves_the_resolved_experiment(study):
    results, first = study["results"], study["first"]
    lines = first.stdout.splitlines()
    # the dataset and SAC's run were there: DR-SAC's job and the four sweep jobs are left
    assert lines[0].startswith("plan: run tiny, preset quick: 5 jobs (gen-data: 0, train: 1, sweep: 4; 2 done before)")
    runs = results / "runs" / "pendulum"
    drsac = runs / "drsac_delta0.5_n_next_samples=4,vae_pretrain_steps=5_seed0"
    assert sorted(p.name for p in runs.iterdir() if p.is_dir()) == sorted(["sac_seed0", drsac.name])
    assert (drsac / "COMPLETE").is_file() and (drsac / "evaluation.json").is_file()
    summary = pd.read_csv(results / "sweeps" / "pendulum" / "length.csv")
    drsac_label = "drsac[n_next_samples=4,vae_pretrain_steps=5]"
    assert sorted(zip(summary["algo"], summary["level"])) == [(drsac_label, 1.0), (drsac_label, 1.3), ("sac", 1.0),
                                                               ("sac", 1.3)]
    assert set(summary["episodes"]) == {2}
    assert len(list((results / "sweeps" / "pendulum" / ".jobs" / "length").glob("*__ep2.json"))) == 4
    for name in ("figures/pendulum_length.png", "tables/leaderboard.md", "tables/training_time.csv", "index.html"):
        assert (results / name).is_file(), name
    # the experiment's figures and tables, copied to report.output
    assert {str(p.relative_to(study["out"])) for p in study["out"].rglob("*") if p.is_file()} == {
        "figures/pendulum_length.png", "figures/pendulum_length.pdf",
        *(f"tables/{t}.{ext}" for t in ("leaderboard", "training_time") for ext in ("csv", "md", "tex"))}
    saved = yaml.safe_load((results / "experiments" / "tiny.yaml").read_text())
    assert saved["train"] == {"steps": 40, "eval_every": None, "eval_episodes": 1, "timeouts_as_terminals": None,
                              "checkpoint_every": 1000, "keep_checkpoints": False, "logger": ["csv"]}
    resolved = saved["resolved"]["pendulum"]
    assert resolved["dataset"]["path"] == str(study["data"] / "pendulum" / "td3300_eps0.5_n1200_seed0")
    assert [(r["algo"], r["delta"], r["steps"], r["gradient_steps"], r["path"]) for r in resolved["runs"]] == [
        ("sac", None, 40, 40, str(runs / "sac_seed0")), ("drsac", 0.5, 20, 25, str(drsac))]
    assert resolved["sweeps"] == [{"param": "length", "levels": [1.0, 1.3], "episodes": 2}]


@pytest.mark.slow
def test_runs_of_robustbench_train_are_complete_for_run_and_the_other_way_round(study):
    first, results = study["first"], study["results"]
    sac = results / "runs" / "pendulum" / "sac_seed0"
    assert "train sac on pendulum: 1 seed, 40 gradient steps each: 1 of 1 runs complete before" in first.stdout
    assert f"skip (complete): {sac}" in first.stdout
    assert (sac / "checkpoint.pt").read_bytes() == study["sac_checkpoint"]
    # DR-SAC's run, made by run, is the run train makes with the same settings
    again = invoke(*TRAIN_DRSAC, *study["dirs"])
    assert again.exit_code == 0, again.output
    assert "skip (complete): " in again.stdout and "plan: train" not in again.stdout


@pytest.mark.slow
def test_a_rerun_skips_everything_complete(study):
    second = study["second"]
    assert second.exit_code == 0, second.output
    out = second.stdout
    assert out.splitlines()[0].startswith("plan: run tiny, preset quick: 0 jobs (gen-data: 0, train: 0, sweep: 0; "
                                          "7 done before)")
    assert "skip (exists, verified)" in out and out.count("skip (complete)") == 2
    assert "plan: sweep pendulum length, preset quick: 0 jobs" in out
    after = files_with_mtimes(study["root"])
    kept = [name for name in study["before"] if name.startswith(("datasets/pendulum/", "results/runs/",
                                                                 "results/sweeps/pendulum/.jobs/"))]
    assert len(kept) > 10 and all(after[name] == study["before"][name] for name in kept)  # not one written again


@pytest.mark.slow
def test_the_saved_experiment_runs_again_with_nothing_left(study):
    dry = invoke("run", study["results"] / "experiments" / "tiny.yaml", "--dry-run")  # its dirs are in the file
    assert dry.exit_code == 0, dry.output
    assert dry.stdout.startswith("plan: run tiny, preset quick: 0 jobs")


@pytest.mark.slow
def test_a_complete_run_of_other_settings_stops_run_before_any_work(study):
    before = files_with_mtimes(study["root"])
    refused = invoke("run", study["exp"], "train.steps=41", *study["dirs"], "--no-progress")
    assert refused.exit_code == 2
    (line,) = refused.stderr.strip().splitlines()
    assert "sac_seed0 (steps 40 -> 41)" in line and "--force" in line and "Traceback" not in refused.output
    assert files_with_mtimes(study["root"]) == before


def test_overrides_change_the_plan_and_a_dry_run_writes_nothing(tmp_path):
    exp = write_experiment(tmp_path, TINY)
    dirs = ["--data-dir", tmp_path / "d", "--results-dir", tmp_path / "r"]
    base = invoke("run", exp, *dirs, "--dry-run")
    assert base.exit_code == 0, base.output
    assert base.stdout.startswith("plan: run tiny, preset quick: 7 jobs (gen-data: 1, train: 2, sweep: 4; 0 done before)")
    changed = invoke("run", exp, "seeds=0,1", "train.steps=50", "sweeps.length.levels=1.0,1.1,1.2",
                     "options.drsac.latent_dim=20", "dataset.samples=1000", *dirs, "--dry-run")
    assert changed.exit_code == 0, changed.output
    out = changed.stdout
    assert out.startswith("plan: run tiny, preset quick: 15 jobs (gen-data: 1, train: 2, sweep: 12; 0 done before)")
    assert "robustbench train sac --env pendulum --steps 50 --seeds 0,1 --dataset td3300_eps0.5_n1000_seed0" in out
    assert "--levels 1.0,1.1,1.2" in out and "1,000 transitions" in out
    assert "drsac_delta0.5_latent_dim=20,n_next_samples=4,vae_pretrain_steps=5_seed1" in out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tiny.yaml"]


def test_status_shows_an_experiments_plan_with_what_it_has_left(tmp_path):
    doc = {**TINY, "data_dir": str(tmp_path / "d"), "results_dir": str(tmp_path / "r")}
    exp = write_experiment(tmp_path, doc)
    out = invoke("status", "--experiment", exp)
    assert out.exit_code == 0, out.output
    lines = out.stdout.splitlines()
    assert lines[0] == f"datasets under {tmp_path / 'd'}:"  # the experiment's own directories
    head = lines.index("experiment tiny:")
    assert lines[head + 1].startswith("  plan: run tiny, preset quick: 7 jobs (gen-data: 1, train: 2, sweep: 4; "
                                      "0 done before)")
    assert any("robustbench train sac --env pendulum" in ln for ln in lines[head:])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tiny.yaml"]  # read only
    bad = invoke("status", "--experiment", tmp_path / "none.yaml")
    assert bad.exit_code == 2 and "no experiment file at" in bad.stderr


def test_an_entry_trains_its_own_seeds(tmp_path):
    doc = {**TINY, "seeds": [0, 1], "algorithms": [{"name": "sac", "seeds": [0, 1, 2, 3, 4]},
                                                     {"name": "drsac", "options": DRSAC_OPTIONS, "steps": 20}]}
    exp = write_experiment(tmp_path, doc)
    out = invoke("run", exp, "--data-dir", tmp_path / "d", "--results-dir", tmp_path / "r", "--dry-run")
    assert out.exit_code == 0, out.output
    assert "train sac on pendulum: 5 seeds, 40 gradient steps each: 0 of 5 runs complete before" in out.stdout
    assert "--seeds 0,1,2,3,4 --dataset" in out.stdout
    assert "train drsac[" in out.stdout and "2 seeds x 1 delta" in out.stdout
    assert "sac_seed4" in out.stdout and "_seed2" not in out.stdout.split("train drsac")[1]
    bad = invoke("run", exp, "algorithms.0.seeds=0,0", "--data-dir", tmp_path / "d", "--dry-run")
    assert bad.exit_code == 2 and "algorithms.0.seeds: 0 is given twice" in bad.stderr


@pytest.mark.parametrize("doc, overrides, message", [
    (TINY, ["train.stepz=5"], "train.stepz: unknown key (did you mean 'steps'?); valid: steps, eval_every"),
    (TINY, ["train.steps=abc"], "train.steps: takes an integer in [1, 100,000,000] or null, got 'abc' (command line)"),
    ({**TINY, "seeds": [0, "x"]}, [], "seeds.1: takes an integer in [0, 2,147,483,647], got 'x'"),
    ({**TINY, "traing": {}}, [], "traing: unknown key (did you mean 'train'?); valid: name, preset, envs"),
    ({**TINY, "train": [40]}, [], "train: takes a mapping with keys steps, eval_every"),
    (TINY, ["envs=pendulm"], "envs.0: unknown env 'pendulm' (did you mean 'pendulum'?); valid: cartpole"),
    (TINY, ["algorithms=sac,sack"], "algorithms.1.name: unknown algorithm 'sack' (did you mean 'sac'?); valid: cql"),
    (TINY, ["options.drsac.latent_dim=2.5"], "options.drsac.latent_dim: latent_dim takes an integer"),
    (TINY, ["options.sac.lr_q=0.1"], "options.sac.lr_q: unknown key (did you mean 'lr'?); valid: backend, batch_size"),
    (TINY, ["dataset.epsilon=1.5"], "dataset.epsilon: takes a number in [0, 1] or null, got '1.5' (command line)"),
    (TINY, ["sweeps.0.levels=1.0,-1"], "sweeps.0.levels: length: factor must be > 0"),
    (TINY, ["sweeps.mass.levels=1.0"], "no entry 'mass' in sweeps; entries: length"),
    (TINY, ["seeds=0,0"], "seeds: 0 is given twice"),
    (TINY, ["report.figures=pendulum_mass"], "report.figures.0: unknown figure 'pendulum_mass'"),
    ({k: v for k, v in TINY.items() if k != "envs"}, [], "envs: missing; it takes a list, each an env name"),
])
def test_bad_keys_and_types_are_one_line_exit_2_and_nothing_written(tmp_path, doc, overrides, message):
    exp = write_experiment(tmp_path, doc)
    res = invoke("run", exp, *overrides, "--data-dir", tmp_path / "d", "--results-dir", tmp_path / "r", "--no-progress")
    assert res.exit_code == 2
    (line,) = res.stderr.strip().splitlines()
    assert line.startswith(f"Error: {exp}: ") and message in line, line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tiny.yaml"]


@pytest.mark.parametrize("text, message", [
    ("a: &a [x, x, x, x, x, x, x, x, x]\nb: &b [*a, *a, *a, *a, *a, *a, *a, *a, *a]\nc: [*b, *b, *b, *b, *b]\n"
     "envs: [pendulum]\nalgorithms: [sac]\n", "line 2: a YAML alias (*a); experiment files take none"),
    ("envs: [pendulum]\nalgorithms: [{name: sac, options: " + "{a: " * 20 + "1" + "}" * 20 + "}]\n",
     "nested deeper than 12 levels"),
    ("envs: [pendulum]\nalgorithms: [sac]\n# " + "x" * 300_000 + "\n", "bytes; an experiment file takes at most 262,144"),
], ids=["aliases", "depth", "size"])
def test_an_oversized_experiment_file_is_refused_before_it_is_expanded(tmp_path, text, message):
    exp = tmp_path / "bomb.yaml"
    exp.write_text(text, encoding="utf-8")
    res = invoke("run", exp, "--data-dir", tmp_path / "d", "--results-dir", tmp_path / "r", "--dry-run")
    assert res.exit_code == 2
    (line,) = res.stderr.strip().splitlines()
    assert line.startswith(f"Error: {exp}: ") and message in line, line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bomb.yaml"]


def test_configs_hold_the_quick_pipeline_and_a_file_per_figure_and_table():
    names = {str(p.relative_to(ROOT / "configs")) for p in CONFIGS}
    assert "quick/pendulum.yaml" in names
    for figure in ("figure1a_pendulum_length", "figure1b_cartpole_random_action", "figure1c_lunarlander_engine_power",
                   "figure1d_reacher_obs_noise", "figure1e_reacher_joint_damping", "table1_training_time"):
        assert f"paper/{figure}.yaml" in names


def test_the_pendulum_paper_file_plans_the_jobs_and_time_of_reproduce(tmp_path):
    dirs = ["--data-dir", tmp_path / "d", "--results-dir", tmp_path / "r", "--dry-run"]
    planned = [invoke(*words, *dirs) for words in (["run", ROOT / "configs" / "paper" / "pendulum.yaml"],
                                                   ["reproduce", "pendulum", "--seeds", "0,1,2"])]
    assert all(res.exit_code == 0 for res in planned), [res.output for res in planned]
    jobs_and_time = [re.search(r"preset paper: (\d+) jobs .*; estimate ([^(]+) \(", res.stdout.splitlines()[0]).groups()
                     for res in planned]
    assert jobs_and_time[0] == jobs_and_time[1] and int(jobs_and_time[0][0]) > 100


@pytest.mark.parametrize("config", CONFIGS, ids=[str(p.relative_to(ROOT / "configs")) for p in CONFIGS])
def test_every_config_parses_and_plans_without_errors(config, tmp_path):
    dry = invoke("run", config, "--data-dir", tmp_path / "d", "--results-dir", tmp_path / "r", "--dry-run")
    assert dry.exit_code == 0, dry.output
    doc = yaml.safe_load(config.read_text())
    assert dry.stdout.startswith(f"plan: run {config.stem}, preset {doc['preset']}: ")
    for env in doc["envs"]:
        assert f"  gen-data {env}: " in dry.stdout
    assert list(tmp_path.iterdir()) == []
    if config.relative_to(ROOT / "configs") == Path("quick/pendulum.yaml"):  # the README's quick pipeline
        out = dry.stdout
        assert "/pendulum/td310000_eps0.5_n50000_seed0: td3" in out
        assert ": sac_seed0\n" in out and ": drsac_delta0.5_seed0\n" in out
        assert "robustbench sweep --param length --env pendulum" in out
