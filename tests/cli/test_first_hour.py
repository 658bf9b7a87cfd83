"""A new user's first hour: costs announced before work, dry runs, status, fast help, and every
command an error suggests working as printed."""

import json
import os
import re
import resource
import shlex
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from types import MappingProxyType

import numpy as np
import pytest
from typer.testing import CliRunner

from robustbench_rl import presets, store
from robustbench_rl.datasets import ARRAYS
from robustbench_rl.cli import app

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[2]


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture
def tiny_quick(monkeypatch):
    """The quick preset of Pendulum shrunk to seconds: every suggested command can then be run as printed."""
    q = presets.PRESETS["quick"]["pendulum"]
    tiny = replace(q, behavior_steps=300, samples=1200, vae_pretrain_steps=5, n_next_samples=4,
                   robust_max_train_steps=25, episodes=2,
                   train_steps=MappingProxyType({"default": 20}),
                   sweep_levels=MappingProxyType({**q.sweep_levels, "length": (1.0, 1.3)}))
    table = MappingProxyType({**presets.PRESETS, "quick": MappingProxyType({**presets.PRESETS["quick"], "pendulum": tiny})})
    monkeypatch.setattr(presets, "PRESETS", table)
    return tiny


def _snapshot(root: Path):
    return sorted(str(p.relative_to(root)) for p in root.rglob("*")) if root.exists() else []


def _suggested(stderr: str) -> list[list[str]]:
    """The commands after 'run: ' (or 'retrain it: ', 'e.g. ') in a one-line error, split at '&&'."""
    line = stderr.strip().splitlines()[-1]
    for marker in ("run: ", "retrain it: ", "e.g. "):
        if marker in line:
            text = line.split(marker, 1)[1]
            return [shlex.split(part) for part in text.split("&&")]
    raise AssertionError(f"no command in: {line}")


def _run_suggested(commands: list[list[str]]):
    results = []
    for words in commands:
        assert words[0] == "robustbench", words
        r = runner.invoke(app, words[1:] + (["--no-progress"] if words[1] in ("gen-data", "train", "sweep") else []))
        results.append(r)
    return results


# -- the cost line -------------------------------------------------------------------------------
@pytest.mark.slow
def test_every_stage_announces_preset_jobs_and_estimate_before_its_work(tiny_quick, tmp_path):
    d, r = tmp_path / "d", tmp_path / "r"
    out = invoke("gen-data", "pendulum", "--preset", "quick", "--data-dir", d, "--no-progress")
    assert out.exit_code == 0, out.output
    first, *_ = out.stdout.splitlines()
    assert first.startswith("plan: gen-data pendulum, preset quick: 1 job") and "estimate" in first
    assert out.stdout.index("plan:") < out.stdout.index("dataset:")
    rates = json.loads(Path(os.environ["ROBUSTBENCH_RATES"]).read_text())
    assert rates["behavior/pendulum/td3/project/suite"]["rate"] > 0 and rates["collect/pendulum/project"]["rate"] > 0
    # a second dataset's estimate now comes from this machine's rates
    again = invoke("gen-data", "pendulum", "--preset", "quick", "--samples", 800, "--data-dir", d, "--dry-run")
    assert "this machine's measured rates" in again.stdout and not (d / "pendulum" / "td3300_eps0.5_n800_seed0").exists()

    out = invoke("train", "sac", "--seeds", "0,1", "--preset", "quick", "--data-dir", d, "--results-dir", r,
                 "--no-progress")
    assert out.exit_code == 0, out.output
    assert out.stdout.splitlines()[0].startswith("plan: train sac on pendulum, preset quick: 1 job (sac, 2 seeds")
    assert out.stdout.index("plan:") < out.stdout.index("run:")
    assert json.loads(Path(os.environ["ROBUSTBENCH_RATES"]).read_text())["train/pendulum/sac/quick/s2"]["rate"] > 0

    out = invoke("sweep", "--env", "pendulum", "--param", "length", "--preset", "quick", "--results-dir", r,
                 "--workers", 1, "--no-progress")
    assert out.exit_code == 0, out.output
    line = out.stdout.splitlines()[0]
    assert line.startswith("plan: sweep pendulum length, preset quick: 4 jobs (2 runs x 2 levels of length")
    # the paper preset, the default, says how to get a run of minutes instead
    paper = invoke("train", "sac", "--dry-run", "--data-dir", d, "--results-dir", r)
    assert paper.exit_code == 0, paper.output
    plan = [x for x in paper.stdout.splitlines() if x.startswith("plan:")]
    assert len(plan) == 1 and "preset paper" in plan[0] and "--preset quick" in plan[0]


def test_a_resumed_generations_estimate_leaves_out_what_is_done(monkeypatch):
    from robustbench_rl import costs

    monkeypatch.setattr(costs, "load_rates", lambda: {})  # the reference rates
    behavior = costs._reference(costs.behavior_key("cartpole", "sac", "authors"))
    collect = costs._reference(costs.collect_key("cartpole", "authors"))
    # the authors' schedule: no update before env step 10,000, then one per step
    full = costs.gen_data_estimate("cartpole", "sac", 500_000, 1_000_000, "authors")
    assert full.seconds == pytest.approx(490_000 / behavior + 1_000_000 / collect)
    trained = costs.gen_data_estimate("cartpole", "sac", 500_000, 1_000_000, "authors", done=(200_000, 0))
    assert trained.seconds == pytest.approx(300_000 / behavior + 1_000_000 / collect)
    collecting = costs.gen_data_estimate("cartpole", "sac", 500_000, 1_000_000, "authors", done=(500_000, 250_000))
    assert collecting.seconds == pytest.approx(750_000 / collect)
    # each engine at its own rate: d3rlpy's online loop is the slower
    d3rlpy = costs.gen_data_estimate("cartpole", "sac", 500_000, 1_000_000, "authors", engine="d3rlpy")
    slow = costs._reference(costs.behavior_key("cartpole", "sac", "authors", "d3rlpy"))
    assert d3rlpy.seconds == pytest.approx(490_000 / slow + 1_000_000 / collect) and slow < behavior


@pytest.mark.parametrize("native_bf16", [True, False])
def test_an_unmeasured_training_is_timed_at_the_reference_rate_of_its_precision(monkeypatch, native_bf16):
    """Where this machine has measured nothing, DR-SAC's plan takes the reference CPU's rate of the
    precision the run computes in: bf16 with "auto" on a CPU with native bf16, else fp32."""
    from robustbench_rl import costs
    from robustbench_rl.algorithms import common

    monkeypatch.setattr(costs, "load_rates", lambda: {})
    monkeypatch.setattr(common, "bf16_is_fast", lambda: native_bf16)
    bf16_rate, fp32_rate = costs.REFERENCE_RATES["train/paper/drsac"], costs.REFERENCE_RATES_FP32["train/paper/drsac"]
    assert fp32_rate < bf16_rate / 3  # the reason for two tables

    def seconds(seeds=1, **options):
        return costs.train_estimate("pendulum", "drsac", "paper", 15_000, seeds, 0,
                                    options=costs.options_key(options)).seconds

    assert seconds() == pytest.approx(15_000 / (bf16_rate if native_bf16 else fp32_rate))
    assert seconds(3) == pytest.approx(3 * seconds())
    assert seconds(sample_precision="float32", train_precision="float32") == pytest.approx(15_000 / fp32_rate)
    assert seconds(backend="reference") == pytest.approx(15_000 / fp32_rate)
    assert seconds(train_precision="bfloat16") == pytest.approx(15_000 / bf16_rate)
    assert seconds(diagnose_every=500) == seconds()  # an option that names no precision: "auto"
    # a key the fp32 table lacks takes the other's
    fqi = costs.train_estimate("pendulum", "fqi", "paper", 100, 1, 0).seconds
    assert fqi == pytest.approx(100 / costs.REFERENCE_RATES["train/paper/fqi"])


def test_the_curve_points_left_are_those_after_the_checkpoint():
    from robustbench_rl.costs import curve_points

    # every 1000 steps and at the last step: 1000, ..., 15000
    assert curve_points(15_000, 1000) == 15
    assert curve_points(15_500, 1000) == 16  # 1000, ..., 15000 and 15500
    assert curve_points(15_000, 1000, start=8000) == 7  # the 8000 point is in the checkpoint
    assert curve_points(15_000, 1000, start=8500) == 7  # 9000, ..., 15000
    assert curve_points(15_000, 1000, start=15_000) == 0
    assert curve_points(15_000, None) == curve_points(15_000, 0) == 0


@pytest.mark.slow
def test_reproduces_plan_leaves_out_what_interrupted_stages_did(tiny_quick, tmp_path, monkeypatch):
    """After a gen-data interrupted in its collection, then a training interrupted after a
    checkpoint, the reproduce plan times what is left of each, as the stage's own command does."""
    from robustbench_rl import costs, pipeline
    from robustbench_rl.algorithms.sac import SAC
    from robustbench_rl.progress import Progress

    monkeypatch.setattr(costs, "load_rates", lambda: {})  # the reference rates, the same in every plan
    d, r = tmp_path / "d", tmp_path / "r"
    fresh = pipeline.plan_reproduce("pendulum", "quick", [0], d, r)
    update = Progress.update

    def interrupted(self, n, *args, **kwargs):
        if self.label.startswith("collect") and n >= 700:
            raise KeyboardInterrupt
        return update(self, n, *args, **kwargs)

    with monkeypatch.context() as m:
        m.setattr(Progress, "update", interrupted)
        stopped = invoke("gen-data", "pendulum", "--preset", "quick", "--checkpoint-every", "100", "--data-dir", d,
                         "--no-progress")
    assert stopped.exit_code == 130, stopped.output
    plan = pipeline.plan_reproduce("pendulum", "quick", [0], d, r)
    rerun = invoke("gen-data", "pendulum", "--preset", "quick", "--data-dir", d, "--no-progress")
    assert rerun.exit_code == 0, rerun.output
    (collected,) = re.findall(r"resume: collection from (\d+) transitions", rerun.output)  # where the rerun went on
    p = tiny_quick
    left = costs.gen_data_estimate("pendulum", p.behavior, p.behavior_steps, p.samples, p.data_protocol,
                                   (p.behavior_steps, int(collected)))
    assert 0 < int(collected) < p.samples
    assert plan.stages[0].title == "gen-data pendulum" and plan.stages[0].estimate.seconds == pytest.approx(left.seconds)
    assert left.seconds < fresh.stages[0].estimate.seconds

    original = SAC.update

    def stop_at_15(self, batch):
        if self.step == 15:
            raise KeyboardInterrupt
        return original(self, batch)

    with monkeypatch.context() as m:
        m.setattr(SAC, "update", stop_at_15)
        stopped = invoke("train", "sac", "--preset", "quick", "--checkpoint-every", "10", "--data-dir", d,
                         "--results-dir", r, "--no-progress")
    assert stopped.exit_code == 130, stopped.output
    stages = {st.title: st for st in pipeline.plan_reproduce("pendulum", "quick", [0], d, r).stages}
    assert "gen-data pendulum" not in stages
    # 10 of its 20 steps left after the checkpoint of step 10, and the evaluation at the end
    left = costs.train_estimate("pendulum", "sac", "quick", 10, 1, p.episodes)
    assert stages["train sac on pendulum"].jobs == 1
    assert stages["train sac on pendulum"].estimate.seconds == pytest.approx(left.seconds)
    whole = {st.title: st for st in fresh.stages}["train sac on pendulum"].estimate.seconds
    assert left.seconds < whole
    rerun = invoke("train", "sac", "--preset", "quick", "--data-dir", d, "--results-dir", r, "--no-progress")
    assert rerun.exit_code == 0 and "from step 10 of 20" in rerun.stderr, rerun.output


def test_progress_eta_leaves_out_the_warmup(monkeypatch, capsys):
    """Fast warm-up steps (VAE pre-training) then slow ones: the ETA is that of the slow steps."""
    from robustbench_rl import progress

    clock = [0.0]
    monkeypatch.setattr(progress.time, "perf_counter", lambda: clock[0])
    bar = progress.Progress(1100, "train", warmup=100, interval=0.0)
    bar._tty = False
    for done in range(0, 101, 10):  # 100 warm-up steps in 1 s
        clock[0] = done * 0.01
        bar.update(done)
    for done in range(110, 601, 10):  # then 10 steps/s
        clock[0] = 1.0 + (done - 100) * 0.1
        bar._last_line = -1e9
        bar.update(done)
    assert abs(bar.rate(600, clock[0]) - 10.0) < 1e-6
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert "10.0 steps/s" in last and last.endswith("ETA 0:50")  # 500 steps left at 10/s


# -- dry runs ------------------------------------------------------------------------------------
@pytest.mark.slow
def test_train_dry_run_prints_the_resolved_config_writes_nothing_and_matches_the_run(tiny_quick, tmp_path):
    d, r = tmp_path / "d", tmp_path / "r"
    assert invoke("gen-data", "pendulum", "--preset", "quick", "--data-dir", d, "--no-progress").exit_code == 0
    before = _snapshot(tmp_path)
    dry = invoke("train", "drsac", "--seeds", "0,2", "--preset", "quick", "--data-dir", d, "--results-dir", r,
                 "--dry-run")
    assert dry.exit_code == 0, dry.output
    assert _snapshot(tmp_path) == before and not r.exists()
    out = dry.stdout
    assert out.count(": would train") == 2 and "job 1/1: drsac pendulum delta 0.5 seeds 0,2 (one vectorized model)" in out
    assert "n_next_samples=4" in out and "vae_pretrain_steps=5" in out and "gradient_steps: 25" in out
    assert out.splitlines()[-1].startswith("plan: train drsac on pendulum, preset quick: 1 job")
    printed = [x.split(": ", 1)[1] for x in out.splitlines() if x.startswith("  algo_config: ")]
    real = invoke("train", "drsac", "--seeds", "0,2", "--preset", "quick", "--data-dir", d, "--results-dir", r,
                  "--no-progress")
    assert real.exit_code == 0, real.output
    cfg = json.loads((r / "runs" / "pendulum" / "drsac_delta0.5_seed0" / "config.json").read_text())
    shown = dict(item.split("=", 1) for item in printed[0].split(", "))
    assert shown == {k: str(tuple(v) if isinstance(v, list) else v) for k, v in cfg["algo_config"].items()}
    assert f"gradient_steps: {cfg['gradient_steps']}" in out and f"steps: {cfg['steps']}" in out


def test_reproduce_dry_run_plans_every_stage_on_empty_dirs_and_writes_nothing(tiny_quick, tmp_path):
    dry = invoke("reproduce", "pendulum", "--seeds", "0,1", "--preset", "quick", "--data-dir", tmp_path / "d",
                 "--results-dir", tmp_path / "r", "--dry-run")
    assert dry.exit_code == 0, dry.output
    assert list(tmp_path.iterdir()) == []
    out = dry.stdout
    first = out.splitlines()[0]
    algos = tiny_quick.algorithms
    assert first.startswith(f"plan: reproduce pendulum, preset quick: ") and "gen-data pendulum: 1" in first
    for algo in algos:
        assert f"plan: train {algo} on pendulum, preset quick" in out
        assert f"/runs/pendulum/{algo}" in out
    # per seed, a run config; SAC and DR-SAC as one vectorized job, the others a job per seed
    assert out.count(": would train") == 2 * len(algos)
    assert "dataset" in out and "would be generated" in out
    for param in tiny_quick.figure_params:
        assert f"sweep pendulum {param}: levels" in out


# -- algos shows what runs -----------------------------------------------------------------------
def test_algos_shows_the_presets_resolved_values():
    quick = invoke("algos", "--env", "pendulum", "--preset", "quick")
    paper = invoke("algos", "--env", "pendulum", "--preset", "paper")
    assert quick.exit_code == paper.exit_code == 0
    q_drsac = quick.stdout.split("\ndrsac ", 1)[1].splitlines()[1]
    p_drsac = paper.stdout.split("\ndrsac ", 1)[1].splitlines()[1]
    qp, pp = presets.get_preset("quick", "pendulum"), presets.get_preset("paper", "pendulum")
    assert f"n_next_samples={qp.n_next_samples}," in q_drsac and "backend=fast," in q_drsac
    assert "n_next_samples=200," in p_drsac and "backend=fast-compiled," in p_drsac and "delta=0.5" in p_drsac
    assert p_drsac.startswith(f"    steps={pp.steps_for('drsac')} (+{pp.vae_pretrain_steps} VAE pre-training)")
    assert invoke("algos", "--env", "hopper").exit_code == 2


# -- status --------------------------------------------------------------------------------------
def _plant_run(runs: Path, name: str, cfg: dict, steps: int, complete: bool = True, loss: str = "0.5",
               staging: str | None = None):
    d = runs / (staging or name)
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps({**cfg, "gradient_steps": 1300, "format_version": 2}))
    (d / "metrics.csv").write_text("step,wall_time,train/q_loss\n" + "".join(
        f"{s},{s / 100},{loss}\n" for s in range(100, steps + 1, 100)))
    if complete:
        (d / "evaluation.json").write_text(json.dumps({"return_mean": -180.0, "episodes": 10}))
        (d / "checkpoint.pt").write_bytes(b"planted")
        (d / "COMPLETE").write_text(json.dumps({"checkpoint_sha256": store.sha256_file(d / "checkpoint.pt")}))


def test_status_lists_datasets_runs_sweep_coverage_and_the_next_commands(tmp_path):
    d, r = tmp_path / "d", tmp_path / "r"
    q = presets.get_preset("quick", "pendulum")
    name = "td3{}_eps0.5_n{}_seed0".format(q.behavior_steps, q.samples)
    (d / "pendulum" / name).mkdir(parents=True)
    hashes = {}
    for k in ARRAYS:  # status verifies what it calls complete
        np.save(d / "pendulum" / name / f"{k}.npy", np.zeros(3, np.float32))
        hashes[f"{k}.npy"] = store.sha256_file(d / "pendulum" / name / f"{k}.npy")
    (d / "pendulum" / name / "manifest.json").write_text(json.dumps({"counts": {"transitions": q.samples},
                                                                     "sha256": hashes}))
    runs = r / "runs" / "pendulum"
    base = {"env": "pendulum", "preset": "quick", "options": {}, "eval_every": None, "dataset": {"path": str(d / "pendulum" / name)}}
    _plant_run(runs, "sac_seed0", {**base, "algo": "sac", "seed": 0, "delta": None}, 1300)
    _plant_run(runs, "fqi_seed0", {**base, "algo": "fqi", "seed": 0, "delta": None}, 1300, loss="nan")
    _plant_run(runs, "drsac_delta0.5_seed0", {**base, "algo": "drsac", "seed": 0, "delta": 0.5}, 400,
               complete=False, staging=".drsac_delta0.5_seed0.k3j2h1ab.tmp")
    jobs = r / "sweeps" / "pendulum" / ".jobs" / "length"
    jobs.mkdir(parents=True)
    levels = q.sweep_levels["length"]
    for lv in levels[:2]:
        (jobs / f"sac_seed0__length={lv:g}__ep{q.episodes}.json").write_text("{}")
    out = invoke("status", "--data-dir", d, "--results-dir", r)
    assert out.exit_code == 0, out.output
    text = out.stdout
    assert f"pendulum  {name}  complete: {q.samples:,} transitions, the quick preset's" in text
    assert "pendulum  sac_seed0  complete (1,300 steps, preset quick, return -180 at nominal)" in text
    assert "pendulum  fqi_seed0  diverged: a non-finite loss or return" in text
    assert "pendulum  drsac_delta0.5_seed0  partial at step 400 of 1,300" in text
    missing = ", ".join(f"{lv:g}" for lv in levels[2:])
    assert f"pendulum  length: 1 of 1 runs x levels" in text and f"missing: sac_seed0 at {missing}" in text
    for param in q.figure_params[1:]:
        assert f"pendulum  {param}: not run" in text
    nxt = text.split("next:\n", 1)[1]
    assert f"robustbench train drsac --env pendulum --seed 0 --delta 0.5 --preset quick --dataset {d / 'pendulum' / name} --results-dir {r} --force" in nxt
    assert "robustbench train fqi --env pendulum --seed 0 --eval-episodes 10 --preset quick" in nxt and "# diverged run fqi_seed0" in nxt
    assert f"robustbench train ddpg --env pendulum --preset quick --data-dir {d} --results-dir {r}" in nxt
    assert f"robustbench sweep --env pendulum --param length --preset quick --results-dir {r}" in nxt
    assert list((r / "runs" / "pendulum").iterdir())  # read only: nothing removed
    empty = invoke("status", "--data-dir", tmp_path / "none", "--results-dir", tmp_path / "none2")
    assert empty.exit_code == 0 and "robustbench gen-data pendulum --preset quick" in empty.stdout
    assert not (tmp_path / "none").exists()


# -- fast help -----------------------------------------------------------------------------------
@pytest.mark.parametrize("args", [["--help"], ["train", "--help"], ["status", "--help"]])
def test_help_answers_fast_without_the_heavy_libraries(args):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    code = ("import sys, runpy; sys.argv = ['robustbench'] + sys.argv[1:]\n"
            "from robustbench_rl import cli\n"
            "try:\n    cli.main()\nexcept SystemExit:\n    pass\n"
            "heavy = [m for m in ('torch', 'd3rlpy', 'ray', 'matplotlib', 'gymnasium') if m in sys.modules]\n"
            "print('HEAVY', heavy)\n")
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    p = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, env=env, timeout=120)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    assert p.returncode == 0, p.stderr
    assert "Usage" in p.stdout and "HEAVY []" in p.stdout
    # CPU seconds, not wall clock: a shared machine's load stretches the one, not the other (importing
    # torch costs about 2 CPU seconds here; the help about 0.2)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    assert cpu < 5.0, cpu


# -- suggested commands work as printed ----------------------------------------------------------
@pytest.mark.slow
def test_train_without_a_dataset_suggests_gen_data_then_the_same_train(tiny_quick, tmp_path):
    d, r = tmp_path / "d", tmp_path / "r"
    first = invoke("train", "sac", "--preset", "quick", "--data-dir", d, "--results-dir", r, "--eval-episodes", 1)
    assert first.exit_code == 2
    cmds = _suggested(first.stderr)
    assert cmds[0][:3] == ["robustbench", "gen-data", "pendulum"] and "--data-dir" in cmds[0] and "quick" in cmds[0]
    assert cmds[1][:3] == ["robustbench", "train", "sac"] and "--eval-episodes" in cmds[1] and str(r) in cmds[1]
    for res in _run_suggested(cmds):
        assert res.exit_code == 0, res.output
    assert (r / "runs" / "pendulum" / "sac_seed0" / "COMPLETE").is_file()


@pytest.mark.slow
@pytest.mark.parametrize("command", ["sweep", "report"])
def test_sweep_and_report_without_runs_suggest_the_whole_chain(tiny_quick, tmp_path, command):
    d, r = tmp_path / "d", tmp_path / "r"
    args = (["sweep", "--env", "pendulum", "--param", "length"] if command == "sweep" else ["report"])
    first = invoke(*args, "--preset", "quick", "--data-dir", d, "--results-dir", r)
    assert first.exit_code == 2 and "Traceback" not in first.output
    cmds = _suggested(first.stderr)
    assert [c[1] for c in cmds][:2] == ["gen-data", "train"] and cmds[-1][1] == command
    for c in cmds:
        assert "--preset" in c and "quick" in c
    for res in _run_suggested(cmds):
        assert res.exit_code == 0, res.output
    assert (r / "sweeps" / "pendulum" / "length.csv").is_file()


def test_halfcheetah_sweep_suggests_its_dataset_first_and_keeps_the_options(tmp_path):
    r = invoke("sweep", "--param", "back_damping", "--preset", "quick", "--data-dir", tmp_path / "d",
               "--results-dir", tmp_path / "r")
    assert r.exit_code == 2
    cmds = _suggested(r.stderr)
    assert cmds[0][:3] == ["robustbench", "gen-data", "halfcheetah"]
    assert cmds[1][:5] == ["robustbench", "train", "sac", "--env", "halfcheetah"]
    assert cmds[2][:4] == ["robustbench", "sweep", "--param", "back_damping"]
    for c in cmds:
        assert c[c.index("--preset") + 1] == "quick"
        assert c[c.index("--data-dir") + 1] == str(tmp_path / "d")


def test_ambiguous_parameter_suggests_a_sweep_with_env(tiny_quick, tmp_path):
    r = invoke("sweep", "--param", "obs_noise", "--preset", "quick", "--results-dir", tmp_path / "r")
    assert r.exit_code == 2
    (cmd,) = _suggested(r.stderr)
    res = runner.invoke(app, cmd[1:])
    assert "choose one with --env" not in res.stderr and "no trained runs for cartpole" in res.stderr


@pytest.mark.slow
def test_corrupt_checkpoint_suggests_the_retrain_that_fixes_it(tiny_quick, tmp_path):
    d, r = tmp_path / "d", tmp_path / "r"
    assert invoke("gen-data", "pendulum", "--preset", "quick", "--data-dir", d, "--no-progress").exit_code == 0
    assert invoke("train", "sac", "--seed", 3, "--preset", "quick", "--data-dir", d, "--results-dir", r,
                  "--no-progress", "--eval-episodes", 0).exit_code == 0
    ckpt = r / "runs" / "pendulum" / "sac_seed3" / "checkpoint.pt"
    raw = bytearray(ckpt.read_bytes())
    raw[-1] ^= 0x01
    ckpt.write_bytes(bytes(raw))
    sweep = ["sweep", "--env", "pendulum", "--param", "length", "--preset", "quick", "--results-dir", r, "--no-progress"]
    first = invoke(*sweep)
    assert first.exit_code == 2 and "checksum mismatch" in first.stderr
    (cmd,) = _suggested(first.stderr)
    assert cmd[:7] == ["robustbench", "train", "sac", "--env", "pendulum", "--seed", "3"] and "--force" in cmd
    for res in _run_suggested([cmd]):
        assert res.exit_code == 0, res.output
    assert invoke(*sweep).exit_code == 0


@pytest.mark.slow
def test_reproduce_announces_the_whole_plan_runs_it_and_then_has_nothing_left(tiny_quick, tmp_path, monkeypatch):
    tiny_quick = replace(tiny_quick, algorithms=("sac", "ddpg"), figure_params=("length",))
    table = presets.PRESETS["quick"]
    monkeypatch.setattr(presets, "PRESETS", MappingProxyType(
        {**presets.PRESETS, "quick": MappingProxyType({**table, "pendulum": tiny_quick})}))
    args = ["reproduce", "pendulum", "--preset", "quick", "--data-dir", tmp_path / "d", "--results-dir", tmp_path / "r",
            "--no-progress"]
    first = invoke(*args)
    assert first.exit_code == 0, first.output
    lines = first.stdout.splitlines()
    assert lines[0].startswith("plan: reproduce pendulum, preset quick: ")
    n_sweep_jobs = len(tiny_quick.algorithms) * sum(len(tiny_quick.sweep_levels[p]) for p in tiny_quick.figure_params)
    assert f"sweep pendulum {tiny_quick.figure_params[0]}: " in lines[0]
    assert lines[0].split(": ", 2)[2].startswith(f"{1 + len(tiny_quick.algorithms) + n_sweep_jobs} jobs")
    for param in tiny_quick.figure_params:
        assert (tmp_path / "r" / "sweeps" / "pendulum" / f"{param}.csv").is_file()
    again = invoke(*args)
    assert again.exit_code == 0, again.output
    assert again.stdout.splitlines()[0].startswith("plan: reproduce pendulum, preset quick: 0 jobs (nothing left to do)")
