"""The whole Pendulum journey through the CLI, in process, on a tiny preset: files and exit codes."""

import json

import pandas as pd
import pytest
from typer.testing import CliRunner

from robustbench_rl.cli import app

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    """gen-data, train sac and drsac, sweep, report: a tiny but real pipeline, run once for the module."""
    root = tmp_path_factory.mktemp("pipeline")
    data, results = root / "datasets", root / "results"
    common = ["--preset", "quick", "--no-progress"]
    r = invoke("gen-data", "pendulum", "--behavior-steps", 300, "--samples", 1200, "--data-dir", data, *common)
    assert r.exit_code == 0, r.output
    r = invoke("train", "sac", "--steps", 60, "--data-dir", data, "--results-dir", results, *common)
    assert r.exit_code == 0, r.output
    r = invoke("train", "drsac", "--delta", 0.5, "--steps", 40, "--data-dir", data, "--results-dir", results, *common)
    assert r.exit_code == 0, r.output
    r = invoke("sweep", "--env", "pendulum", "--param", "length", "--levels", "1.0,1.2,1.4", "--episodes", 3,
               "--results-dir", results, *common)
    assert r.exit_code == 0, r.output
    r = invoke("report", "--results-dir", results)
    assert r.exit_code == 0, r.output
    return root


@pytest.mark.slow
def test_dataset_directory_and_manifest(workdir):
    (ds,) = list((workdir / "datasets" / "pendulum").iterdir())
    manifest = json.loads((ds / "manifest.json").read_text())
    behavior = manifest["behavior"]
    assert manifest["env"] == "pendulum" and {k: behavior[k] for k in ("algorithm", "steps", "library", "protocol")} == {
        "algorithm": "td3", "steps": 300, "library": "d3rlpy", "protocol": "project"}  # the quick preset's
    assert behavior["fit_online"]["update_interval"] == 1 and behavior["exploration"] == "NormalNoise(0.1)"
    assert manifest["epsilon"] == 0.5 and manifest["counts"]["transitions"] == 1200
    assert set(manifest["sha256"]) == {"behavior_policy.pt"} | {f"{k}.npy" for k in (
        "observations", "actions", "rewards", "next_observations", "terminated", "truncated")}
    assert (ds / "behavior_policy.pt").stat().st_size > 1000
    # Pendulum never terminates; its 200-step time-outs are truncations, stored apart
    assert manifest["counts"]["terminated"] == 0 and manifest["counts"]["truncated"] >= 1200 // 200
    assert {"gymnasium", "d3rlpy", "torch", "numpy"} <= set(manifest["versions"])


@pytest.mark.slow
def test_train_records_the_time_out_convention_and_names_a_departure_apart(workdir, tmp_path):
    data = workdir / "datasets"
    args = ["train", "sac", "--steps", 20, "--data-dir", data, "--results-dir", tmp_path, "--preset", "quick",
            "--no-progress", "--eval-episodes", 0]
    # the quick preset bootstraps through time-outs; marking them done, as the paper preset does, is the departure
    assert invoke(*args).exit_code == 0
    assert invoke(*args, "--timeouts-as-terminals").exit_code == 0
    runs = tmp_path / "runs" / "pendulum"
    assert sorted(p.name for p in runs.iterdir()) == ["sac_seed0", "sac_timeouts_as_terminals=True_seed0"]
    apart = json.loads((runs / "sac_seed0" / "config.json").read_text())
    as_done = json.loads((runs / "sac_timeouts_as_terminals=True_seed0" / "config.json").read_text())
    assert as_done["timeouts_as_terminals"] is True and apart["timeouts_as_terminals"] is False
    assert as_done["options"] == {"timeouts_as_terminals": True} and apart["options"] == {}
    again = invoke(*args, "--timeouts-as-terminals")
    assert again.exit_code == 0 and "skip (complete)" in again.output


@pytest.mark.slow
def test_run_directories(workdir):
    runs = workdir / "results" / "runs" / "pendulum"
    assert sorted(p.name for p in runs.iterdir()) == ["drsac_delta0.5_seed0", "sac_seed0"]
    for run in runs.iterdir():
        assert {"config.json", "metrics.csv", "checkpoint.pt", "training_time.json", "COMPLETE"} <= {
            p.name for p in run.iterdir()}
        metrics = pd.read_csv(run / "metrics.csv")
        assert {"step", "wall_time", "train/q_loss"} <= set(metrics.columns)
        assert metrics["step"].iloc[-1] == json.loads((run / "config.json").read_text())["gradient_steps"]
    cfg = json.loads((runs / "drsac_delta0.5_seed0" / "config.json").read_text())
    assert cfg["algo_config"]["delta"] == 0.5 and cfg["algo_config"]["n_next_samples"] == 32  # quick preset
    assert cfg["reward_transform"] == "pendulum" and cfg["preset"] == "quick"


@pytest.mark.slow
def test_sweep_csv_and_report(workdir):
    results = workdir / "results"
    df = pd.read_csv(results / "sweeps" / "pendulum" / "length.csv")
    assert list(df.columns) == ["env", "algo", "seed", "param", "level", "return_mean", "return_std", "episodes"]
    assert len(df) == 2 * 3 and set(df["algo"]) == {"sac", "drsac"} and set(df["level"]) == {1.0, 1.2, 1.4}
    assert (df["episodes"] == 3).all() and (df["return_mean"] < 0).all()  # Pendulum returns are negative
    episodes = pd.read_csv(results / "sweeps" / "pendulum" / "length_episodes.csv")
    assert len(episodes) == 2 * 3 * 3
    back = episodes.groupby(["algo", "level"])["return"].mean()
    for _, row in df.iterrows():
        assert back[(row["algo"], row["level"])] == pytest.approx(row["return_mean"])
    png = results / "figures" / "pendulum_length.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = pd.read_csv(results / "tables" / "training_time.csv", index_col=0)
    assert {"sac", "drsac"} <= set(table.columns) and table.loc["pendulum", "sac"] > 0
    assert "| pendulum |" in (results / "tables" / "training_time.md").read_text()


@pytest.mark.slow
def test_same_seed_twice_gives_identical_metrics(workdir, tmp_path):
    data = workdir / "datasets"
    frames = []
    for i in range(2):
        out = tmp_path / f"r{i}"
        r = invoke("train", "sac", "--steps", 30, "--seed", 4, "--data-dir", data, "--results-dir", out,
                   "--preset", "quick", "--no-progress")
        assert r.exit_code == 0, r.output
        frames.append(pd.read_csv(out / "runs" / "pendulum" / "sac_seed4" / "metrics.csv").drop(columns="wall_time"))
    pd.testing.assert_frame_equal(frames[0], frames[1])


@pytest.mark.slow
def test_eval_is_deterministic_and_same_initial_states_for_every_algorithm(workdir, tmp_path):
    import shutil

    results = tmp_path / "results"
    shutil.copytree(workdir / "results" / "runs", results / "runs")
    r = invoke("sweep", "--env", "pendulum", "--param", "length", "--levels", "1.0,1.2,1.4", "--episodes", 3,
               "--results-dir", results, "--no-progress", "--preset", "quick")
    assert r.exit_code == 0
    pd.testing.assert_frame_equal(pd.read_csv(results / "sweeps" / "pendulum" / "length.csv"),
                                  pd.read_csv(workdir / "results" / "sweeps" / "pendulum" / "length.csv"))


@pytest.mark.slow
def test_ablation_options_get_their_own_run_and_label(workdir, tmp_path):
    import shutil

    results = tmp_path / "results"
    shutil.copytree(workdir / "results" / "runs", results / "runs")
    r = invoke("train", "sac", "--steps", 20, "--option", "use_v_network=false", "--data-dir", workdir / "datasets",
               "--results-dir", results, "--preset", "quick", "--no-progress")
    assert r.exit_code == 0, r.output
    run = results / "runs" / "pendulum" / "sac_use_v_network=False_seed0"
    assert json.loads((run / "config.json").read_text())["algo_config"]["use_v_network"] is False
    assert (results / "runs" / "pendulum" / "sac_seed0" / "COMPLETE").is_file()  # the base run is untouched
    r = invoke("sweep", "--env", "pendulum", "--param", "mass", "--levels", "1.0,1.5", "--episodes", 2,
               "--results-dir", results, "--no-progress", "--preset", "quick")
    assert r.exit_code == 0
    algos = set(pd.read_csv(results / "sweeps" / "pendulum" / "mass.csv")["algo"])
    assert algos == {"sac", "drsac", "sac[use_v_network=False]"}
    r = invoke("report", "--results-dir", results)
    table = pd.read_csv(results / "tables" / "training_time.csv", index_col=0)
    assert "sac[use_v_network=False]" in table.columns
    runs = pd.read_csv(results / "tables" / "training_runs.csv")
    assert runs["return_mean"].notna().all()  # every run evaluated on the nominal env after training
    # two option sets of one algorithm, compared by their labels
    r = invoke("compare", "sac", "sac[use_v_network=False]", "--results-dir", results, "--preset", "quick")
    assert r.exit_code == 0 and "B = SAC (use_v_network=False) (sac[use_v_network=False])" in r.output
    assert "| pendulum | mass |" in r.output


@pytest.mark.slow
def test_d3rlpy_baselines_train_sweep_and_report_like_any_algorithm(workdir, tmp_path):
    results, data = tmp_path / "results", workdir / "datasets"
    common = ["--preset", "quick", "--no-progress"]
    for algo in ("d3rlpy-iql", "d3rlpy-td3plusbc"):
        r = invoke("train", algo, "--steps", 20, "--eval-episodes", 2, "--data-dir", data, "--results-dir", results,
                   *common)
        assert r.exit_code == 0, r.output
        run = results / "runs" / "pendulum" / f"{algo}_seed0"
        cfg = json.loads((run / "config.json").read_text())
        assert cfg["gradient_steps"] == 20 and cfg["reward_transform"] == "pendulum"
        assert {k: cfg["algo_config"][k] for k in ("hidden", "hidden_layers", "batch_size")} == {
            "hidden": 256, "hidden_layers": 2, "batch_size": 256}  # the preset's width and batch size
        metrics = pd.read_csv(run / "metrics.csv")
        assert metrics["step"].iloc[-1] == 20 and "train/critic_loss" in metrics.columns
    r = invoke("sweep", "--env", "pendulum", "--param", "length", "--levels", "1.0,1.2", "--episodes", 2,
               "--workers", 1, "--results-dir", results, *common)
    assert r.exit_code == 0, r.output
    df = pd.read_csv(results / "sweeps" / "pendulum" / "length.csv")
    assert sorted(df["algo"]) == ["d3rlpy-iql", "d3rlpy-iql", "d3rlpy-td3plusbc", "d3rlpy-td3plusbc"]
    assert (df["episodes"] == 2).all() and (df["return_mean"] < 0).all()
    r = invoke("report", "--results-dir", results)
    assert r.exit_code == 0, r.output
    table = pd.read_csv(results / "tables" / "training_time.csv", index_col=0)
    assert {"d3rlpy-iql", "d3rlpy-td3plusbc"} <= set(table.columns) and (table.loc["pendulum"] > 0).all()
    assert "| env | IQL | TD3+BC |" in (results / "tables" / "training_time.md").read_text()
    runs = pd.read_csv(results / "tables" / "training_runs.csv")
    assert set(runs["algo"]) == {"d3rlpy-iql", "d3rlpy-td3plusbc"} and runs["return_mean"].notna().all()
    curve = pd.read_csv(results / "tables" / "pendulum_length_curve.csv")
    assert sorted(zip(curve["algo"], curve["level"])) == [("d3rlpy-iql", 1.0), ("d3rlpy-iql", 1.2),
                                                         ("d3rlpy-td3plusbc", 1.0), ("d3rlpy-td3plusbc", 1.2)]
    board = pd.read_csv(results / "tables" / "leaderboard.csv")
    assert dict(zip(board["label"], board["algorithm"])) == {"d3rlpy-iql": "IQL", "d3rlpy-td3plusbc": "TD3+BC"}


@pytest.mark.slow
def test_a_run_inside_its_warm_up_is_named_so(workdir, tmp_path):
    args = ["train", "d3rlpy-plas", "--dry-run", "--preset", "quick", "--data-dir", workdir / "datasets",
            "--results-dir", tmp_path]
    r = invoke(*args, "--steps", 100)
    assert r.exit_code == 0 and "warmup_steps=3000" in r.output  # half of the quick preset's 6,000 steps
    assert "note: d3rlpy-plas spends its first 3,000 gradient steps in its warm-up phase" in r.stderr
    assert "note:" not in invoke(*args).stderr


@pytest.mark.slow
def test_existing_dataset_is_verified_and_skipped(workdir):
    r = invoke("gen-data", "pendulum", "--behavior-steps", 300, "--samples", 1200, "--data-dir",
               workdir / "datasets", "--preset", "quick", "--no-progress")
    assert r.exit_code == 0 and "skip (exists, verified)" in r.output


@pytest.mark.slow
def test_complete_run_is_skipped_on_rerun(workdir):
    r = invoke("train", "sac", "--steps", 60, "--data-dir", workdir / "datasets", "--results-dir",
               workdir / "results", "--preset", "quick", "--no-progress")
    assert r.exit_code == 0 and "skip (complete)" in r.output


def _snapshot(root):
    return sorted((str(p.relative_to(root)), p.stat().st_mtime_ns) for p in root.rglob("*"))


@pytest.mark.slow
@pytest.mark.parametrize(
    "args, needle",
    [
        (["train", "sac", "--env", "pendulm"], "did you mean 'pendulum'"),
        (["train", "sacc"], "valid:"),
        (["train", "drsac", "--delta", "-0.5"], "--delta must be in (0, 100]"),
        (["train", "drsac", "--delta", "abc"], "malformed --delta"),
        (["train", "sac", "--steps", "0"], "--steps must be in [1, "),
        (["train", "sac", "--seeds", "0,x"], "malformed --seeds"),
        (["train", "sac", "--option", "nope=1"], "unknown option 'nope'"),
        (["train", "d3rlpy-crr", "--option", "weight_type=linear"], "weight_type takes one of exp, binary"),
        (["train", "d3rlpy-calql", "--option", "soft_q_backup=1", "--option", "max_q_backup=1"], "exclude each other"),
        (["gen-data", "pendulum", "--epsilon", "1.5"], "--epsilon must be in [0, 1]"),
        (["gen-data", "hopper"], "unknown env 'hopper'"),
        (["gen-data", "pendulum", "--samples", "0"], "--samples must be in [1, "),
        (["gen-data", "pendulum", "--behavior", "ppo"], "valid: sac, td3"),
        (["sweep", "--env", "pendulum", "--param", "lenght"], "did you mean 'length'"),
        (["sweep", "--env", "pendulum", "--param", "length", "--levels", "1.0,,x"], "malformed --levels"),
        (["sweep", "--env", "pendulum", "--param", "length", "--levels", "1.0,-1"], "bad level"),
        (["sweep", "--env", "pendulum", "--param", "length", "--episodes", "0"], "--episodes must be in [1, "),
        (["sweep", "--param", "length"], "choose one with --env"),
        (["sweep", "--env", "pendulum", "--param", "length", "--preset", "fast"], "valid: paper, quick"),
    ],
)
def test_bad_input_is_one_line_exit_2_and_touches_nothing(workdir, args, needle):
    before = _snapshot(workdir)
    r = runner.invoke(app, args + ["--data-dir", str(workdir / "datasets"), "--results-dir", str(workdir / "results")]
                      if args[0] != "gen-data" else args + ["--data-dir", str(workdir / "datasets")])
    assert r.exit_code == 2, r.output
    assert r.exception is None or isinstance(r.exception, SystemExit)
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("Error:") and needle in lines[0], r.stderr
    assert "Traceback" not in r.output
    assert _snapshot(workdir) == before


@pytest.mark.parametrize(
    "args, needle",
    [
        (["train", "sac"], "robustbench gen-data pendulum"),
        (["sweep", "--env", "pendulum", "--param", "length"], "robustbench train"),
        (["report"], "nothing to report"),
    ],
)
def test_missing_inputs_name_the_command_to_run(tmp_path, args, needle):
    r = runner.invoke(app, args + ["--results-dir", str(tmp_path / "results")]
                      + (["--data-dir", str(tmp_path / "datasets")] if args[0] == "train" else []))
    assert r.exit_code == 2 and needle in r.stderr
    assert not (tmp_path / "results").exists() and not (tmp_path / "datasets").exists()


@pytest.mark.slow
def test_corrupt_dataset_is_refused_with_checksum(workdir, tmp_path):
    import shutil

    data = tmp_path / "datasets"
    shutil.copytree(workdir / "datasets", data)
    (ds,) = list((data / "pendulum").iterdir())
    f = ds / "rewards.npy"
    raw = bytearray(f.read_bytes())
    raw[-1] ^= 0x01
    f.write_bytes(bytes(raw))
    r = runner.invoke(app, ["train", "sac", "--steps", "5", "--data-dir", str(data), "--results-dir",
                            str(tmp_path / "results"), "--preset", "quick"])
    assert r.exit_code == 2 and "checksum" in r.stderr and "rewards.npy" in r.stderr
    assert not (tmp_path / "results").exists()


def test_envs_and_algos_listings():
    r = invoke("envs")
    assert r.exit_code == 0 and "pendulum" in r.output and "length" in r.output and "nominal 10" in r.output
    r = invoke("algos")
    assert r.exit_code == 0 and "drsac" in r.output and "delta=0.5" in r.output
    # every d3rlpy baseline on a line of its own with its description, then its resolved config
    for name, paper in (("d3rlpy-iql", "Kostrikov et al. 2021"), ("d3rlpy-calql", "Nakamoto et al. 2023"),
                        ("d3rlpy-plas", "Zhou et al. 2020")):
        line, config = r.output.split(f"\n{name} ", 1)[1].splitlines()[:2]
        assert paper in line and "from d3rlpy" in line and config.startswith("    steps=10000, hidden=256,")


def test_sweep_infers_the_env_from_a_parameter_only_one_env_has(tmp_path):
    r = runner.invoke(app, ["sweep", "--param", "back_damping", "--results-dir", str(tmp_path)])
    assert r.exit_code == 2 and "no trained runs for halfcheetah" in r.stderr
    r = runner.invoke(app, ["sweep", "--param", "engine_power", "--results-dir", str(tmp_path)])
    assert r.exit_code == 2 and "no trained runs for lunarlander" in r.stderr
    r = runner.invoke(app, ["sweep", "--param", "obs_noise", "--results-dir", str(tmp_path)])
    assert r.exit_code == 2 and "choose one with --env" in r.stderr and "reacher" in r.stderr


def test_every_figure_param_of_every_env_has_default_levels():
    from robustbench_rl import envs
    from robustbench_rl.presets import PRESETS

    for preset in PRESETS.values():
        for key, p in preset.items():
            spec = envs.get_spec(key)
            assert p.figure_params, key
            for param in p.figure_params:
                levels = p.sweep_levels[param]
                assert len(levels) >= 5, (key, param)
                for level in levels:
                    spec.validate(envs.Perturbation.single(param, level))


@pytest.mark.slow
def test_seeds_trained_as_one_model_match_each_seed_trained_alone(workdir, tmp_path):
    """`train drsac --seeds 1,2` (one vectorized model) writes, for seed 2, what `--seed 2` alone writes."""
    common = ["--steps", 30, "--eval-episodes", 2, "--data-dir", workdir / "datasets", "--preset", "quick",
              "--no-progress", "--option", "n_next_samples=8", "--option", "vae_pretrain_steps=5"]
    r = invoke("train", "drsac", "--seeds", "1,2", "--results-dir", tmp_path / "together", *common)
    assert r.exit_code == 0, r.output
    r = invoke("train", "drsac", "--seed", 2, "--results-dir", tmp_path / "alone", *common)
    assert r.exit_code == 0, r.output
    name = "drsac_delta0.5_n_next_samples=8,vae_pretrain_steps=5_seed2"
    together, alone = (tmp_path / k / "runs" / "pendulum" / name for k in ("together", "alone"))
    m_together, m_alone = (pd.read_csv(p / "metrics.csv").drop(columns="wall_time") for p in (together, alone))
    pd.testing.assert_frame_equal(m_together, m_alone)
    for f in ("evaluation.json",):
        assert json.loads((together / f).read_text()) == json.loads((alone / f).read_text())
    assert json.loads((together / "training_time.json").read_text())["seeds_in_model"] == 2
    # a rerun skips both complete seeds
    r = invoke("train", "drsac", "--seeds", "1,2", "--results-dir", tmp_path / "together", *common)
    assert r.exit_code == 0 and r.output.count("skip (complete)") == 2, r.output


@pytest.mark.slow
def test_corrupt_checkpoint_stops_a_sweep_with_checksum_and_writes_nothing(workdir, tmp_path):
    import shutil

    results = tmp_path / "results"
    shutil.copytree(workdir / "results" / "runs", results / "runs")
    ckpt = results / "runs" / "pendulum" / "sac_seed0" / "checkpoint.pt"
    raw = bytearray(ckpt.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    ckpt.write_bytes(bytes(raw))
    r = runner.invoke(app, ["sweep", "--env", "pendulum", "--param", "length", "--levels", "1.0", "--episodes", "2",
                            "--results-dir", str(results), "--preset", "quick"])
    assert r.exit_code == 2 and r.stderr.count("\n") == 1 and "checksum" in r.stderr and str(ckpt) in r.stderr
    assert not (results / "sweeps").exists()


@pytest.mark.slow
def test_report_measures_the_references_once_per_dataset_on_the_sweeps_episodes(workdir):
    results = workdir / "results"
    (ds,) = list((workdir / "datasets" / "pendulum").iterdir())
    path = results / "references" / "pendulum" / f"{ds.name}.json"
    ref = json.loads(path.read_text())
    manifest = json.loads((ds / "manifest.json").read_text())
    assert ref["source"] == "measured" and ref["behavior_sha256"] == manifest["sha256"]["behavior_policy.pt"]
    assert ref["random"]["episodes"] == ref["behavior"]["episodes"] == 3  # the sweep's episodes
    assert ref["random"]["return_mean"] < 0 and ref["behavior"]["return_mean"] < 0  # Pendulum's returns
    before = path.stat().st_mtime_ns
    r = invoke("report", "--results-dir", results, "--data-dir", workdir / "datasets", "--preset", "quick")
    assert r.exit_code == 0 and path.stat().st_mtime_ns == before  # kept, not measured again
    sweep = pd.read_csv(results / "sweeps" / "pendulum" / "length.csv")
    scores = pd.read_csv(results / "tables" / "scores.csv")
    nominal = sweep[(sweep["algo"] == "sac") & (sweep["level"] == 1.0)]["return_mean"].item()
    normalized = 100 * (nominal - ref["random"]["return_mean"]) / (ref["behavior"]["return_mean"] - ref["random"]["return_mean"])
    sac = scores[scores["algo"] == "sac"].iloc[0]
    assert sac["drop"] == pytest.approx(normalized - sac["worst"])
    board = pd.read_csv(results / "tables" / "leaderboard.csv")
    assert list(board["label"]) == ["drsac", "sac"] and list(board["algorithm"]) == ["DR-SAC", "SAC"]
    assert (results / "index.html").is_file() and (results / "figures" / "pendulum_length_normalized.pdf").is_file()
    assert not (results / "tables" / "functional_vs_accurate.csv").exists()  # no DR-SAC-Accurate run
    assert not (results / "tables" / "rfqi_dual_steps.csv").exists()


@pytest.mark.slow
def test_report_with_runs_but_no_sweep_says_why_there_are_no_figures(workdir, tmp_path):
    import shutil

    results = tmp_path / "results"
    shutil.copytree(workdir / "results" / "runs", results / "runs")
    r = invoke("report", "--results-dir", results, "--preset", "quick")
    assert r.exit_code == 0
    notes = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(notes) == 1 and "no sweeps" in notes[0] and "robustbench sweep --env pendulum --param length" in notes[0]
    assert not (results / "figures").exists() and (results / "tables" / "training_time.tex").is_file()
    assert (results / "index.html").is_file()
