"""Learning curves (--eval-every), the bootstrap CI across seeds, the best delta of a grid, and
foreign or old results refused with one line and nothing written."""

import json
import shutil

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from robustbench_rl.cli import app
from robustbench_rl import scores
from robustbench_rl.report import bootstrap_ci

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    """A delta grid of DR-SAC with two seeds and learning curves, SAC with two seeds, a sweep, a report."""
    root = tmp_path_factory.mktemp("curves")
    d, r = root / "d", root / "r"
    common = ["--preset", "quick", "--no-progress"]
    out = invoke("gen-data", "pendulum", "--behavior-steps", 200, "--samples", 800, "--data-dir", d, *common)
    assert out.exit_code == 0, out.output
    train = ["--eval-every", 10, "--eval-episodes", 2, "--data-dir", d, "--results-dir", r, *common]
    out = invoke("train", "sac", "--steps", 30, "--seeds", "0,1", *train)
    assert out.exit_code == 0, out.output
    out = invoke("train", "drsac", "--delta", "0.1,0.5", "--seeds", "0,1", "--steps", 20,
                 "--option", "n_next_samples=8", "--option", "vae_pretrain_steps=0", *train)
    assert out.exit_code == 0, out.output
    out = invoke("sweep", "--env", "pendulum", "--param", "length", "--levels", "1.0,1.3", "--episodes", 2,
                 "--algos", "sac", "--results-dir", r, "--workers", 1, *common)
    assert out.exit_code == 0, out.output
    out = invoke("report", "--results-dir", r)
    assert out.exit_code == 0, out.output
    return root, out.output


@pytest.mark.slow
def test_eval_every_writes_learning_curve_points(grid):
    root, _ = grid
    m = pd.read_csv(root / "r" / "runs" / "pendulum" / "sac_seed1" / "metrics.csv")
    points = m.dropna(subset=["eval/return_mean"])
    assert list(points["step"]) == [10, 20, 30]
    assert np.all(np.diff(points["wall_time"]) > 0) and np.isfinite(points["eval/return_mean"]).all()
    cfg = json.loads((root / "r" / "runs" / "pendulum" / "sac_seed1" / "config.json").read_text())
    assert cfg["eval_every"] == 10


@pytest.mark.slow
def test_report_draws_learning_curves_and_lists_their_points(grid):
    root, _ = grid
    figures = root / "r" / "figures"
    for name in ("pendulum_learning_steps.png", "pendulum_learning_wallclock.png"):
        assert (figures / name).stat().st_size > 5000
    curves = pd.read_csv(root / "r" / "tables" / "learning_curves.csv")
    opts = "[n_next_samples=8,vae_pretrain_steps=0]"
    assert set(curves["label"]) == {"sac", f"drsac-delta0.1{opts}", f"drsac-delta0.5{opts}"}
    assert len(curves[curves["label"] == "sac"]) == 2 * 3  # two seeds, three points each


@pytest.mark.slow
def test_best_point_of_training_is_reported_apart_from_the_final_policy(grid):
    root, _ = grid
    best = pd.read_csv(root / "r" / "tables" / "learning_best.csv")
    curves = pd.read_csv(root / "r" / "tables" / "learning_curves.csv")
    ref = pd.read_csv(root / "r" / "tables" / "references.csv").iloc[0]
    assert set(best["label"]) == set(curves["label"]) and set(best["seeds"]) == {2}
    for row in best.itertuples():
        g = curves[curves["label"] == row.label].sort_values("step").groupby("seed")["return_mean"]
        norm = lambda r: 100 * (r - ref["random"]) / (ref["behavior"] - ref["random"])  # noqa: E731
        assert row.final == pytest.approx(norm(g.last()).mean()) and row.best == pytest.approx(norm(g.max()).mean())
        assert row.best >= row.final
    md = (root / "r" / "tables" / "learning_best.md").read_text()
    assert "best point (hindsight; not the headline)" in md and "The headline is the final policy" in md
    assert "DR-SAC (δ=0.1; n_next_samples=8, vae_pretrain_steps=0)" in md


@pytest.mark.slow
def test_best_delta_is_the_grid_point_with_the_best_final_return(grid):
    root, output = grid
    table = pd.read_csv(root / "r" / "tables" / "best_delta.csv")
    assert sorted(table["delta"]) == [0.1, 0.5] and set(table["seeds"]) == {2}
    curves = pd.read_csv(root / "r" / "tables" / "learning_curves.csv")
    final = curves[curves["algo"] == "drsac"].sort_values("step").groupby(["delta", "seed"]).tail(1)
    scores = final.groupby("delta")["return_mean"].mean()
    np.testing.assert_allclose(table.set_index("delta")["score"].loc[scores.index], scores.to_numpy(), atol=1e-3)
    assert table.loc[table["best"], "delta"].item() == scores.idxmax()
    assert "Best delta" in output


@pytest.mark.slow
def test_sweep_statistics_carry_a_bootstrap_ci_across_seeds(grid):
    root, _ = grid
    table = pd.read_csv(root / "r" / "tables" / "pendulum_length_curve.csv")
    sweep = pd.read_csv(root / "r" / "sweeps" / "pendulum" / "length.csv")
    assert set(table["seeds"]) == {2} and set(table["ci_level"]) == {0.95}
    for row in table.itertuples():
        seeds = sweep[(sweep["algo"] == row.algo) & (sweep["level"] == row.level)]["return_mean"]
        assert row.seed_mean == pytest.approx(seeds.mean())
        assert (row.ci_low, row.ci_high) == pytest.approx(scores.mean_ci(seeds)[1:])  # 2 seeds: a t interval


def test_bootstrap_ci_closed_forms():
    # two values: the resampled mean is a, (a+b)/2 or b with probabilities 1/4, 1/2, 1/4, so the
    # 2.5% and 97.5% quantiles are a and b
    assert bootstrap_ci([3.0, 7.0]) == (3.0, 7.0)
    assert bootstrap_ci([5.0, 5.0, 5.0]) == (5.0, 5.0)
    assert bootstrap_ci([2.5]) == (2.5, 2.5)
    x = np.random.default_rng(1).normal(10.0, 2.0, size=40)
    lo, hi = bootstrap_ci(x)
    assert bootstrap_ci(x) == (lo, hi)  # a fixed random state
    # the percentile interval of the mean approaches mean +- 1.96 s / sqrt(n)
    half = 1.96 * x.std() / np.sqrt(x.size)
    assert lo == pytest.approx(x.mean() - half, abs=0.1 * half) and hi == pytest.approx(x.mean() + half, abs=0.1 * half)
    with pytest.raises(ValueError):
        bootstrap_ci([])


def test_bootstrap_ci_covers_the_true_mean_about_as_often_as_stated():
    # the percentile bootstrap of a mean of 30 normals covers about 93.5% (it under-covers a little
    # at small n); 1000 trials put the observed rate within +-2.5% of that at over 3 sigma
    rng = np.random.default_rng(7)
    covered = sum(lo <= 0.0 <= hi for lo, hi in (bootstrap_ci(rng.normal(0, 1, 30), resamples=2000) for _ in range(1000)))
    assert 0.91 <= covered / 1000 <= 0.965


def snapshot(root):
    return {p: p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()}


@pytest.mark.slow
def test_a_run_of_another_env_is_refused_and_nothing_is_written(grid, tmp_path):
    root, _ = grid
    results = tmp_path / "r"
    shutil.copytree(root / "r" / "runs" / "pendulum" / "sac_seed0", results / "runs" / "cartpole" / "sac_seed0")
    before = snapshot(results)
    out = invoke("sweep", "--env", "cartpole", "--param", "length", "--levels", "1.0", "--results-dir", results)
    assert out.exit_code == 2 and out.output.count("\n") == 1, out.output
    assert "config.json" in out.output and "env 'pendulum'" in out.output and "another env" in out.output
    out = invoke("report", "--results-dir", results)
    assert out.exit_code == 2 and "another env" in out.output
    assert snapshot(results) == before and not (results / "sweeps").exists()


@pytest.mark.slow
def test_a_run_of_another_format_version_is_refused_not_overwritten(grid, tmp_path):
    root, _ = grid
    results = tmp_path / "r"
    shutil.copytree(root / "r" / "runs", results / "runs")
    cfg_path = results / "runs" / "pendulum" / "sac_seed0" / "config.json"
    cfg = json.loads(cfg_path.read_text())
    cfg["format_version"] = 1
    cfg_path.write_text(json.dumps(cfg))
    before = snapshot(results)
    out = invoke("train", "sac", "--steps", 30, "--seed", 0, "--data-dir", root / "d", "--results-dir", results,
                 "--preset", "quick", "--no-progress")
    assert out.exit_code == 2 and "format version 1" in out.output and str(cfg_path) in out.output
    out = invoke("sweep", "--env", "pendulum", "--param", "length", "--levels", "1.0", "--results-dir", results)
    assert out.exit_code == 2 and "format version 1" in out.output
    assert snapshot(results) == before


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["ddpg", "cql"])
def test_d3rlpy_runs_train_from_the_mdp_dataset_deterministically_per_seed(grid, tmp_path, algo):
    root, _ = grid
    runs = []
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        out = invoke("train", algo, "--steps", 15, "--seed", seed, "--eval-episodes", 2, "--data-dir", root / "d",
                     "--results-dir", tmp_path / name, "--preset", "quick", "--no-progress")
        assert out.exit_code == 0, out.output
        run = tmp_path / name / "runs" / "pendulum" / f"{algo}_seed{seed}"
        runs.append((pd.read_csv(run / "metrics.csv").drop(columns="wall_time"),
                     json.loads((run / "evaluation.json").read_text())))
    (m_a, e_a), (m_b, e_b), (m_c, _) = runs
    pd.testing.assert_frame_equal(m_a, m_b)
    assert e_a == e_b
    assert not m_a.equals(m_c)  # the seed matters


@pytest.mark.slow
@pytest.mark.ray
def test_training_grid_gives_the_same_runs_in_process_in_a_pool_and_on_ray(grid, tmp_path):
    """DDPG seeds 0,1 are two jobs, SAC seeds 0,1 one (one vectorized model): the same files either way."""
    root, _ = grid
    outputs = {}
    executors = {"serial": [], "pool": ["--workers", 2]}
    try:
        import ray  # noqa: F401

        executors["ray"] = ["--executor", "ray", "--workers", 2]
    except ImportError:
        pass
    for name, extra in executors.items():
        results = tmp_path / name
        for algo in ("ddpg", "sac"):
            out = invoke("train", algo, "--seeds", "0,1", "--steps", 12, "--eval-episodes", 2, "--data-dir", root / "d",
                         "--results-dir", results, "--preset", "quick", "--no-progress", *extra)
            assert out.exit_code == 0, out.output
            assert out.output.count("run: ") == 2
        runs = sorted((results / "runs" / "pendulum").iterdir())
        outputs[name] = {r.name: (pd.read_csv(r / "metrics.csv").drop(columns="wall_time").to_dict("list"),
                                  json.loads((r / "evaluation.json").read_text())) for r in runs}
    assert sorted(outputs["serial"]) == ["ddpg_seed0", "ddpg_seed1", "sac_seed0", "sac_seed1"]
    for name, got in outputs.items():
        assert got == outputs["serial"], name


@pytest.mark.slow
def test_train_refuses_to_overwrite_a_corrupt_checkpoint(grid, tmp_path):
    root, _ = grid
    results = tmp_path / "r"
    shutil.copytree(root / "r" / "runs", results / "runs")
    ckpt = results / "runs" / "pendulum" / "sac_seed0" / "checkpoint.pt"
    raw = bytearray(ckpt.read_bytes())
    raw[100] ^= 0x01
    ckpt.write_bytes(bytes(raw))
    before = snapshot(results)
    out = invoke("train", "sac", "--steps", 30, "--seeds", "0,1", "--eval-every", 10, "--eval-episodes", 2,
                 "--data-dir", root / "d", "--results-dir", results, "--preset", "quick", "--no-progress")
    assert out.exit_code == 2 and "checksum" in out.output and str(ckpt) in out.output
    assert snapshot(results) == before
