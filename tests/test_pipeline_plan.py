"""The planning layer on its own: run specs, job grouping, the sweep grid and reproduce's stages,
planned on empty directories (dry runs, which need no dataset) without the command line."""

from __future__ import annotations

import contextlib
import dataclasses
from pathlib import Path

import pytest

from robustbench_rl import pipeline, store
from robustbench_rl.presets import get_preset


def request(tmp_path: Path, algo: str, **changes) -> pipeline.TrainRequest:
    values = dict(algo=algo, env="pendulum", deltas=None, steps=None, seeds=(0,), dataset=None, dataset_seed=None,
                  overrides={}, force=False, eval_episodes=None, eval_every=None, timeouts_as_terminals=None,
                  executor="local", workers=None, address=None, dry_run=True, checkpoint_every=1000, preset="quick",
                  data_dir=tmp_path / "d", results_dir=tmp_path / "r", progress=False)
    return pipeline.TrainRequest(**{**values, **changes})


def rerun(**changes) -> str:
    return "robustbench again " + " ".join(f"--{k}={v}" for k, v in changes.items())


def plan(tmp_path: Path, algo: str, **changes) -> tuple[pipeline.TrainGrid, list[str]]:
    said = []
    grid = pipeline.plan_train(request(tmp_path, algo, **changes), rerun, lambda line, err=False: said.append(line))
    return grid, said


@pytest.mark.parametrize("vectorized, expected", [(True, [[0, 1, 2]]), (False, [[0], [1], [2]])])
def test_group_jobs(vectorized, expected):
    assert pipeline.group_jobs(vectorized, [0, 1, 2]) == expected
    assert pipeline.group_jobs(vectorized, []) == []


def test_a_vectorized_algorithm_trains_the_seeds_of_each_delta_as_one_job(tmp_path):
    grid, said = plan(tmp_path, "drsac", deltas=(0.1, 0.5), seeds=(0, 1), steps=50,
                      overrides={"latent_dim": 4}, timeouts_as_terminals=False)
    p = get_preset("quick", "pendulum")
    assert [[(run.delta, run.seed) for run in job] for job in grid.jobs] == [[(0.1, 0), (0.1, 1)], [(0.5, 0), (0.5, 1)]]
    run = grid.jobs[1][1]
    assert run.path == store.run_dir(tmp_path / "r", "pendulum", "drsac", 0.5, 1, run.options)
    # the option departing from the preset's time-out convention names the run; the config takes the overrides
    assert run.options == ({"latent_dim": 4} if not p.timeouts_as_terminals
                           else {"latent_dim": 4, "timeouts_as_terminals": False})
    assert run.config.delta == 0.5 and run.config.latent_dim == 4 and run.timeouts_as_terminals is False
    assert run.steps == 50 and run.gradient_steps == 50 + grid.pretrain_steps and run.eval_episodes == p.episodes
    assert run.run_config() == {"env": "pendulum", "algo": "drsac", "delta": 0.5, "seed": 1, "preset": "quick",
                                "options": run.options, "eval_every": None}
    assert run.planned_config()["algo_config"]["latent_dim"] == 4
    with pytest.raises(dataclasses.FrozenInstanceError):
        run.seed = 3
    assert "(not there yet: robustbench gen-data pendulum --preset quick --data-dir" in grid.dataset_text
    assert "plan: train drsac on pendulum, preset quick: 2 jobs (drsac, 2 seeds x 2 deltas" in grid.headline()
    assert grid.describe()[-1].startswith("job 2/2: drsac pendulum delta 0.5 seeds 0,1 (one vectorized model)")
    assert said == [] and not (tmp_path / "r").exists()


def test_an_algorithm_without_a_seed_axis_trains_each_seed_alone_and_ignores_delta(tmp_path):
    grid, _ = plan(tmp_path, "fqi", deltas=(0.1,), seeds=(0, 1, 2))
    assert [[run.seed for run in job] for job in grid.jobs] == [[0], [1], [2]]
    assert grid.deltas == (None,) and {run.delta for job in grid.jobs for run in job} == {None}
    assert grid.steps == get_preset("quick", "pendulum").steps_for("fqi")


def test_the_device_names_no_run_and_a_gpu_plan_says_its_estimate_is_at_cpu_rates(tmp_path):
    grid, _ = plan(tmp_path, "fqi", overrides={"device": "cpu", "phi": 0.2})
    (run,) = grid.jobs[0]
    assert run.options == {"phi": 0.2} and run.config.device == "cpu"
    assert run.path == store.run_dir(tmp_path / "r", "pendulum", "fqi", None, 0, {"phi": 0.2})
    assert "CPU rates" not in grid.headline()
    # as planned on a machine with a GPU (the config's check of the device passed there)
    gpu = dataclasses.replace(grid, request=dataclasses.replace(grid.request, overrides={"device": "cuda:0"}))
    assert ", on cuda:0); estimate " in gpu.headline() and "; CPU rates: on cuda:0 it takes far less)" in gpu.headline()


def test_a_plan_with_options_is_timed_by_a_run_with_the_same_options(tmp_path, monkeypatch):
    from robustbench_rl import costs

    monkeypatch.setenv("ROBUSTBENCH_RATES", str(tmp_path / "rates.json"))
    key = costs.train_key("pendulum", "fqi", "quick") + "/s1"
    costs.record(key, 10.0)
    costs.record(key + costs.options_key({"phi": 0.2}), 2.0)
    costs.record(key + costs.options_key({"device": "cuda:0"}), 1000.0)
    costs.record(costs.eval_key("pendulum"), 1e9)
    grid, _ = plan(tmp_path, "fqi")
    steps = grid.steps + grid.pretrain_steps
    assert grid.estimate().seconds == pytest.approx(steps / 10.0, rel=1e-3) and not grid.estimate().caveat
    phi = dataclasses.replace(grid, request=dataclasses.replace(grid.request, overrides={"phi": 0.2}))
    assert phi.estimate().seconds == pytest.approx(steps / 2.0, rel=1e-3) and not phi.estimate().caveat
    other = dataclasses.replace(grid, request=dataclasses.replace(grid.request, overrides={"phi": 0.3}))
    assert other.estimate().seconds == pytest.approx(steps / 10.0, rel=1e-3)
    assert "; timed without its options)" in other.headline()
    # --device cpu is the default's rate; a device's own measured rate drops the CPU-rates caveat
    cpu = dataclasses.replace(grid, request=dataclasses.replace(grid.request, overrides={"device": "cpu"}))
    assert cpu.estimate().seconds == pytest.approx(steps / 10.0, rel=1e-3) and not cpu.estimate().caveat
    gpu = dataclasses.replace(grid, request=dataclasses.replace(grid.request, overrides={"device": "cuda:0"}))
    assert gpu.estimate().seconds == pytest.approx(steps / 1000.0, rel=1e-2) and "CPU rates" not in gpu.headline()
    # a rate with options is no rate of another seed count: two seeds in one model scale a 3-seed rate
    sac = costs.train_key("pendulum", "sac", "quick")
    costs.record(sac + "/s1" + costs.options_key({"lr": 1e-3}), 0.5)
    costs.record(sac + "/s3", 30.0)
    two, _ = plan(tmp_path, "sac", seeds=(0, 1))
    assert len(two.jobs) == 1
    assert two.estimate().seconds == pytest.approx(2 / 3 * (two.steps + two.pretrain_steps) / 30.0, rel=1e-3)


def test_planning_is_deterministic(tmp_path):
    assert plan(tmp_path, "sac", seeds=(0, 1))[0] == plan(tmp_path, "sac", seeds=(0, 1))[0]


def test_bad_input_while_planning_is_one_line(tmp_path):
    with pytest.raises(pipeline.BadInput, match="unknown option 'no_such' for sac; valid: "):
        plan(tmp_path, "sac", overrides={"no_such": 1})
    with pytest.raises(pipeline.BadInput, match="^no dataset for pendulum under .*; run: robustbench gen-data "
                                               "pendulum --preset quick .*&& robustbench again $"):
        plan(tmp_path, "sac", dry_run=False)
    (tmp_path / "d" / "pendulum").mkdir(parents=True)
    with pytest.raises(pipeline.BadInput, match="^no dataset at 'missing' \\(datasets of pendulum under .*: none\\)$"):
        plan(tmp_path, "sac", dataset="missing")


def test_claim_locks_every_run_and_drops_one_completed_meanwhile(tmp_path):
    grid, _ = plan(tmp_path, "fqi", seeds=(0, 1))
    first = grid.jobs[0][0].path
    held, said = [], []
    with contextlib.ExitStack() as stack:
        def hold(lock) -> None:
            if not held:  # another process completes the first run while this one waits for its lock
                first.mkdir(parents=True)
                (first / store.COMPLETE).write_text("{}")
            held.append(stack.enter_context(lock))

        kept = pipeline.claim(grid, hold, lambda line, err=False: said.append(line))
        assert len(held) == 2 and all(store.lock_path(run.path, tmp_path / "r").is_file() for (run,) in grid.jobs)
    assert [[run.seed for run in job] for job in kept.jobs] == [[1]]
    assert said == [f"skip (completed meanwhile by another process): {first}"]
    assert len(grid.jobs) == 2  # the planned grid itself is unchanged


def test_a_sweep_with_no_runs_says_how_to_make_one(tmp_path):
    q = pipeline.SweepRequest("length", None, "1.0,1.2", None, None, "local", 1, None, "quick", tmp_path / "d",
                              tmp_path / "r", False)
    with pytest.raises(pipeline.BadInput, match="^parameter 'length' exists in several envs; choose one with --env: "
                                               "cartpole, pendulum; e.g. robustbench again --env=cartpole$"):
        pipeline.plan_sweep(q, rerun)
    q = dataclasses.replace(q, env="pendulum")
    with pytest.raises(pipeline.BadInput) as e:
        pipeline.plan_sweep(q, rerun)
    assert str(e.value).startswith(f"no trained runs for pendulum under {tmp_path / 'r' / 'runs' / 'pendulum'}; run: "
                                   "robustbench gen-data pendulum --preset quick")
    assert str(e.value).endswith("&& robustbench again ")
    with pytest.raises(pipeline.BadInput, match="bad level -1 for length"):
        pipeline.plan_sweep(dataclasses.replace(q, levels="-1"), rerun)


def test_reproduce_plans_the_dataset_every_algorithm_and_every_figure_sweep(tmp_path):
    p = get_preset("quick", "pendulum")
    plan = pipeline.plan_reproduce("pendulum", "quick", [0, 1], tmp_path / "d", tmp_path / "r")
    jobs = {stage.title: stage.jobs for stage in plan.stages}
    n_runs = 2 * len(p.algorithms)
    expected = {"gen-data pendulum": 1, "train sac on pendulum": 1, "train drsac on pendulum": 1,
                "train fqi on pendulum": 2, "train ddpg on pendulum": 2}
    expected.update({f"sweep pendulum {param}": n_runs * len(p.sweep_levels[param]) for param in p.figure_params})
    assert p.algorithms == ("sac", "drsac", "fqi", "ddpg") and jobs == expected
    assert plan.dataset == pipeline.preset_dataset(tmp_path / "d", "pendulum", p)
    assert plan.headline().startswith(f"plan: reproduce pendulum, preset quick: {sum(expected.values())} jobs")
    assert not tmp_path.joinpath("r").exists() and not tmp_path.joinpath("d").exists()


def test_a_config_field_added_after_a_run_is_that_run_at_its_default(tmp_path):
    """A run whose config.json predates a field (no ``max_action``) is the same run where the field
    is at its default; at another value it differs, and a changed old field still shows."""
    import json

    from robustbench_rl.algorithms.sac import SACConfig

    config = SACConfig(backend="reference")
    recorded = json.loads(json.dumps(dataclasses.asdict(config)))
    for new_field in ("max_action", "critic_loss_scale"):
        recorded.pop(new_field)
    run = tmp_path / "run"
    run.mkdir()
    manifest = {"sha256": {"observations.npy": "x"}}
    (run / "config.json").write_text(json.dumps({"steps": 100, "algo_config": recorded, "dataset": {"sha256": manifest["sha256"]}}))
    assert pipeline.run_differences(run, 100, manifest, "ds", config) == []
    changed = pipeline.run_differences(run, 100, manifest, "ds", dataclasses.replace(config, max_action=2.0))
    assert changed == ["max_action None -> 2.0"]
    assert pipeline.run_differences(run, 100, manifest, "ds", dataclasses.replace(config, lr=1e-3)) == ["lr 0.0005 -> 0.001"]


def test_a_dataset_is_its_arrays_whatever_its_behavior_policy_file(tmp_path):
    """A run trained on a dataset whose behavior policy was d3rlpy's pickled ``.d3`` is the same run on
    the dataset made again, its arrays byte for byte and its policy in ``behavior_policy.pt``; another
    array's hash is another dataset."""
    import json

    from robustbench_rl.algorithms.sac import SACConfig

    config = SACConfig(backend="reference")
    arrays = {"observations.npy": "a", "actions.npy": "b", "rewards.npy": "c"}
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({
        "steps": 100, "algo_config": json.loads(json.dumps(dataclasses.asdict(config))),
        "dataset": {"name": "ds", "sha256": {**arrays, "behavior_policy.d3": "old"}}}))
    again = {"sha256": {**arrays, "behavior_policy.pt": "new"}}
    assert pipeline.run_differences(run, 100, again, "ds", config) == []
    other = {"sha256": {**arrays, "rewards.npy": "d", "behavior_policy.pt": "new"}}
    assert pipeline.run_differences(run, 100, other, "ds", config) == ["dataset ds -> ds (another sha256)"]
