"""Training resumes from its checkpoint bit for bit after a kill, and stops on divergence."""

import csv
import io
import json
import multiprocessing
import os
import random
import re
import signal
import subprocess
import sys
import time

import pytest
import torch
from typer.testing import CliRunner

from robustbench_rl.algorithms.d3rlpy_algos import D3RLPyAlgorithm
from robustbench_rl.algorithms.dr_sac import DRSAC
from robustbench_rl.algorithms.fqi import FQI
from robustbench_rl.algorithms.sac import SAC
from robustbench_rl import store
from robustbench_rl.cli import app

runner = CliRunner()
TINY = ["--option", "hidden=32", "--option", "batch_size=32"]
TINY_DR = [*TINY, "--option", "vae_hidden=32", "--option", "n_next_samples=8"]
# (algo, its arguments, the steps after which a run is interrupted, one interruption per run)
CASES = {
    "sac": (["sac", "--seeds", "0,1", "--steps", "100", *TINY], [33, 71]),
    # the models at the evaluation points (25, 50, 75, 100) kept across the kills, the same files
    "sac-kept": (["sac", "--seeds", "0,1", "--steps", "100", *TINY, "--keep-checkpoints"], [33, 71]),
    # a kill inside the VAE pre-training (30 steps), another after it; diagnostics draw from generators of their own
    "drsac": (["drsac", "--seeds", "0,1", "--steps", "50", *TINY_DR, "--option", "vae_pretrain_steps=30",
               "--option", "diagnose_every=20"], [17, 45]),
    "ddpg": (["ddpg", "--steps", "100", *TINY], [45]),
    # the paper's FQI (PQL-BCQ, the quick preset's): a kill in its state-VAE phase (20 steps), another after it
    "fqi": (["fqi", "--steps", "40", *[a for w in ("actor_hidden", "critic_hidden", "vae_hidden", "state_vae_hidden")
                                       for a in ("--option", f"{w}=16,16")],
             "--option", "batch_size=32", "--option", "n_target_actions=4", "--option", "n_act_samples=4",
             "--option", "state_vae_steps=20"], [13, 31]),
    # kills in and after the MMD-only warm-up; its evaluations (--eval-every) act with sampled actions
    "d3rlpy-bear": (["d3rlpy-bear", "--steps", "60", *TINY, "--option", "warmup_steps=20",
                     "--option", "n_action_samples=10"], [17, 45]),
}
UPDATE = {"sac": SAC, "sac-kept": SAC, "drsac": DRSAC, "ddpg": D3RLPyAlgorithm, "d3rlpy-bear": D3RLPyAlgorithm, "fqi": FQI}  # whose update a kill interrupts


def train_args(data, results, args, checkpoint_every=10):
    return ["train", *args, "--eval-episodes", "1", "--eval-every", "25", "--checkpoint-every", str(checkpoint_every),
            "--data-dir", str(data), "--results-dir", str(results), "--preset", "quick", "--no-progress"]


def train(data, results, args, **kw):
    return runner.invoke(app, train_args(data, results, args, **kw))


@pytest.fixture(scope="module")
def reference(data, tmp_path_factory):
    """Each case trained once, uninterrupted."""
    done = {}

    def get(name):
        if name not in done:
            results = tmp_path_factory.mktemp(f"reference-{name}")
            r = train(data, results, CASES[name][0])
            assert r.exit_code == 0, r.output
            done[name] = results
        return done[name]

    return get


def interrupted_after(monkeypatch, cls, step):
    """``cls.update`` raising KeyboardInterrupt (a Ctrl-C) once the model has taken ``step`` steps."""
    original = cls.update

    def update(self, batch):
        if self.step == step:
            raise KeyboardInterrupt
        return original(self, batch)

    monkeypatch.setattr(cls, "update", update)


def assert_same_runs(a, b):
    """The same run directories: every file equal, metrics.csv but its wall_time, provenance.json but its
    time and command, training_time.json aside."""
    runs_a, runs_b = store.runs_dir(a, "pendulum"), store.runs_dir(b, "pendulum")
    names = sorted(p.name for p in runs_a.iterdir())
    assert names == sorted(p.name for p in runs_b.iterdir())  # no resume checkpoint left behind either
    for name in names:
        files = sorted(p.name for p in (runs_a / name).iterdir())
        assert files == sorted(p.name for p in (runs_b / name).iterdir())
        for f in files:
            if f == "metrics.csv":
                rows = [[{k: v for k, v in row.items() if k != "wall_time"}
                         for row in csv.DictReader(open(run / name / f, newline=""))] for run in (runs_a, runs_b)]
                assert rows[0] == rows[1], name
            elif (runs_a / name / f).is_dir():  # checkpoints/: the kept models
                kept = sorted(p.name for p in (runs_a / name / f).iterdir())
                assert kept and kept == sorted(p.name for p in (runs_b / name / f).iterdir())
                for k in kept:
                    assert (runs_a / name / f / k).read_bytes() == (runs_b / name / f / k).read_bytes(), f"{name}/{f}/{k}"
            elif f == "provenance.json":  # the commit; when and how it was typed aside (in-process: no command)
                prov = [json.loads((run / name / f).read_text()) for run in (runs_a, runs_b)]
                assert [{k: v for k, v in x.items() if k not in ("written", "command")} for x in prov] == [
                    {k: v for k, v in prov[0].items() if k not in ("written", "command")}] * 2, name
            elif f != "training_time.json":  # checkpoint.pt too: the same bytes
                assert (runs_a / name / f).read_bytes() == (runs_b / name / f).read_bytes(), f"{name}/{f}"


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(CASES))
def test_interrupted_training_resumes_to_the_uninterrupted_files(name, data, reference, tmp_path, monkeypatch):
    args, kills = CASES[name]
    results = tmp_path / "results"
    for step in kills:
        with monkeypatch.context() as m:
            interrupted_after(m, UPDATE[name], step)
            r = train(data, results, args)
        assert r.exit_code == 130, r.output
        assert list(store.runs_dir(results, "pendulum").glob(".resume-*.pt"))
    r = train(data, results, args)
    assert r.exit_code == 0, r.output
    last = kills[-1] - kills[-1] % 10  # the last checkpoint before the last kill
    assert f"from step {last} of" in r.stderr
    assert_same_runs(reference(name), results)


def test_a_resumed_plan_times_the_steps_left(data, tmp_path, monkeypatch):
    """A rerun's plan says where the job resumes and times only the steps after its checkpoint, and
    the evaluations of the learning curve after it; a plan of other settings does not count it."""
    from robustbench_rl import costs

    args = CASES["sac"][0]
    results = tmp_path / "results"
    with monkeypatch.context() as m:
        interrupted_after(m, SAC, 45)  # its last checkpoint: step 40 of 100
        assert train(data, results, args).exit_code == 130
    timed = []
    original = costs.train_estimate

    def recording(env, algo, preset, steps, seeds, eval_episodes, curve_points=0, options=""):
        timed.append((steps, seeds, curve_points))
        return original(env, algo, preset, steps, seeds, eval_episodes, curve_points, options)

    monkeypatch.setattr(costs, "train_estimate", recording)

    def plan(*extra, results_dir=results):
        r = runner.invoke(app, [*train_args(data, results_dir, [*args, *extra]), "--dry-run"])
        assert r.exit_code == 0, r.output
        return [x for x in r.stdout.splitlines() if x.startswith(("plan:", "job "))]

    job, line = plan()
    assert job.endswith("100 gradient steps, resumes at step 40") and "; resumes at step 40)" in line
    assert timed == [(60, 2, 3)]  # the curve's points at steps 50, 75 and 100
    timed.clear()
    assert "resumes" not in " ".join(plan(results_dir=tmp_path / "fresh")) and timed == [(100, 2, 4)]
    timed.clear()
    # the same runs with more steps: the checkpoint is of other settings, and training starts again
    assert "resumes" not in " ".join(plan("--steps", "120")) and timed == [(120, 2, 5)]
    r = train(data, results, args)  # the rerun resumes where its plan said
    assert r.exit_code == 0 and "from step 40 of 100" in r.stderr, r.output


def test_status_shows_a_training_under_way_and_the_command_that_resumes_it(data, tmp_path, monkeypatch):
    """A training job's checkpoint is listed with its step: 'training now' with the PID while a
    process holds its runs' lock, else interrupted, with the train command (all its seeds, its
    options, steps, evaluations and dataset) that resumes it; once it completes, it is gone."""
    import shlex

    args = ["sac", "--seeds", "0,1", "--steps", "100", *TINY, "--option", "lr=0.001"]
    results = tmp_path / "results"
    with monkeypatch.context() as m:
        interrupted_after(m, SAC, 45)  # its last checkpoint: step 40 of 100
        assert train(data, results, args).exit_code == 130

    def status():
        r = runner.invoke(app, ["status", "--data-dir", str(data), "--results-dir", str(results)])
        assert r.exit_code == 0, r.output
        return r.stdout.splitlines()

    first = "sac_batch_size=32,hidden=32,lr=0.001_seed0"
    with store.locked(store.runs_dir(results, "pendulum") / first, results, "run"):  # as a train command holds it
        lines = status()
    names = f"{first} (seeds 0,1 in one model)"
    assert any(re.match(rf"  pendulum  {re.escape(names)}  training now \(process {os.getpid()}\), its last "
                        r"checkpoint at step 40 of 100; nominal return -?\d+, -?\d+ at step 25; left: estimate ", x)
               for x in lines), lines
    # meanwhile neither a resume command nor another training of SAC: the preset's other algorithms
    suggested = lines[lines.index("next:") + 1:]
    assert suggested and not any("resume the interrupted" in x or "train sac " in x for x in suggested), suggested
    assert any("no drsac run of the quick preset's comparison" in x for x in suggested)
    lines = status()
    (line,) = [x for x in lines if x.startswith(f"  pendulum  {names}  interrupted")]
    # the learning curve's last point (--eval-every 25), each seed's; the 60 steps left and the evaluations
    assert re.match(rf"  pendulum  {re.escape(names)}  interrupted at step 40 of 100; its train command \(next:\) "
                    r"resumes it; nominal return -?\d+, -?\d+ at step 25; left: estimate ", line), line
    (command,) = [x.split("    # ")[0].strip() for x in lines if "# resume the interrupted training" in x]
    words = shlex.split(command)
    assert words[:6] == ["robustbench", "train", "sac", "--env", "pendulum", "--seeds"] and words[6] == "0,1"
    assert "--dataset" in words and "--eval-episodes" in words and "--eval-every" in words
    dry = runner.invoke(app, [*words[1:], "--dry-run"])
    (plan,) = [x for x in dry.stdout.splitlines() if x.startswith("plan:")]
    assert plan.split("; estimate ", 1)[1] == line.split("; left: estimate ", 1)[1]  # the same time left
    r = runner.invoke(app, [*words[1:], "--no-progress"])
    assert r.exit_code == 0 and "from step 40 of 100" in r.stderr, r.output
    assert not any("trainings under way" in x for x in status())


def cli_in_child(argv, stderr_path):
    """The CLI in a forked process (this one's imports already made), stderr to a file."""
    fd = os.open(stderr_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    os.dup2(fd, 2)
    sys.stderr = open(2, "w", buffering=1, closefd=False)
    code = 1
    try:
        app(argv, prog_name="robustbench")
    except SystemExit as e:
        code = e.code or 0
    os._exit(code)


def checkpoint_files(runs) -> list[tuple[int, int]]:
    """(inode, modification time) of the resume checkpoints under ``runs``: a new one replaces the file."""
    found = []
    for path in runs.glob(".resume-*.pt"):
        try:
            st = path.stat()
        except FileNotFoundError:  # deleted at the end
            continue
        found.append((st.st_ino, st.st_mtime_ns))
    return found


def checkpoint_step(runs) -> int | None:
    """The step of the resume checkpoint under ``runs`` (None: none, or it went while being read)."""
    for path in runs.glob(".resume-*.pt"):
        try:
            return torch.load(io.BytesIO(store.read_checked(path)), weights_only=False)["step"]
        except store.StoreError:
            return None
    return None


@pytest.mark.slow
def test_sigkill_at_random_points_then_rerun_gives_the_uninterrupted_files(data, tmp_path):
    """``robustbench train`` killed with SIGKILL at 10 random points, rerun after each: each kill a
    random delay after the checkpoint of a random step (the last after the last step, in the final
    evaluation and writing). The killed processes are forks of this one, its imports made; the
    last run, which completes, is a fresh ``python -m robustbench_rl.cli``. The final evaluation's 40
    episodes a seed keep the last kill inside it on a loaded machine too, where this process polls late."""
    args = ["sac", "--seeds", "0,1", "--steps", "300", "--eval-episodes", "40", *TINY]
    reference = tmp_path / "reference"
    assert train(data, reference, args).exit_code == 0
    results = tmp_path / "results"
    runs = store.runs_dir(results, "pendulum")
    argv = train_args(data, results, args)
    rng = random.Random(0)
    targets = sorted(rng.sample(range(10, 300, 10), 9)) + [300]
    fork = multiprocessing.get_context("fork")
    kills = resumed = 0
    for attempt, target in enumerate(targets):
        err = tmp_path / f"stderr{attempt}"
        signature = checkpoint_files(runs)
        proc = fork.Process(target=cli_in_child, args=(argv, err))
        proc.start()
        deadline = time.time() + 60
        while proc.is_alive() and time.time() < deadline:  # a checkpoint of this process's, at the target or later
            if checkpoint_files(runs) != signature:
                signature = checkpoint_files(runs)
                if (checkpoint_step(runs) or 0) >= target:
                    break
            time.sleep(0.002)
        time.sleep(rng.uniform(0.0, 0.02 if target == 300 else 0.05))
        os.kill(proc.pid, signal.SIGKILL)
        proc.join()
        resumed += "resume:" in err.read_text()
        kills += proc.exitcode == -signal.SIGKILL
    final = subprocess.run([sys.executable, "-m", "robustbench_rl.cli", *argv], capture_output=True, text=True,
                           env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert final.returncode == 0, final.stderr
    assert kills == 10 and resumed == 9 and "from step 300 of 300" in final.stderr, (kills, resumed, final.stderr)
    assert_same_runs(reference, results)


@pytest.mark.slow
def test_a_corrupt_or_foreign_resume_checkpoint_is_not_used(data, reference, tmp_path, monkeypatch):
    args = CASES["ddpg"][0]
    results = tmp_path / "results"
    with monkeypatch.context() as m:
        interrupted_after(m, D3RLPyAlgorithm, 45)
        assert train(data, results, args).exit_code == 130
    (ckpt,) = store.runs_dir(results, "pendulum").glob(".resume-*.pt")
    intact = ckpt.read_bytes()
    ckpt.write_bytes(intact[: len(intact) // 2])  # truncated
    r = train(data, results, args)
    assert r.exit_code == 0 and "resume:" not in r.stderr
    assert r.stderr.count("warning:") == 1 and "checksum mismatch" in r.stderr and "from step 0" in r.stderr
    assert_same_runs(reference("ddpg"), results)
    # the same job with other settings (here more steps) does not take it up: it starts again and replaces it
    ckpt.write_bytes(intact)
    r = train(data, results, ["ddpg", "--steps", "120", "--force", *TINY], checkpoint_every=10_000)
    assert r.exit_code == 0 and "resume:" not in r.stderr and "of other settings" in r.stderr
    assert not ckpt.exists()
    metrics = list(csv.DictReader(open(store.runs_dir(results, "pendulum") / "ddpg_batch_size=32,hidden=32_seed0"
                                       / "metrics.csv")))
    assert metrics[-1]["step"] == "120"


def test_divergence_stops_the_run_with_a_marker_and_no_complete_run(data, tmp_path):
    # a dual learning rate of 1e30 overflows the dual objective at the first policy step (a KL radius
    # of 1e308 did the same; it is out of --delta's bounds now)
    args = ["drsac", "--option", "dual_lr=1e30", "--steps", "20", *TINY_DR, "--option", "vae_pretrain_steps=5"]
    results = tmp_path / "results"
    r = train(data, results, args)
    assert r.exit_code == 2
    (run,) = [p for p in store.runs_dir(results, "pendulum").iterdir()]
    line = r.stderr.strip().splitlines()[-1]
    assert line.startswith(f"Error: {run} diverged at step 6 (") and "train/q_loss=nan" in line
    marker = json.loads((run / store.DIVERGED).read_text())
    assert marker["step"] == 6 and marker["values"]["train/q_loss"] == "nan"
    assert sorted(p.name for p in run.iterdir()) == ["DIVERGED", "config.json", "metrics.csv"]
    metrics = list(csv.DictReader(open(run / "metrics.csv")))
    assert metrics[-1]["step"] == "6" and metrics[-1]["train/q_loss"] == "nan"
    # the status names it diverged; a sweep has no complete run to evaluate; a rerun trains it again, and says so
    r = runner.invoke(app, ["status", "--data-dir", str(data), "--results-dir", str(results)])
    assert r.exit_code == 0 and f"{run.name}  diverged at step 6" in r.output
    r = runner.invoke(app, ["sweep", "--env", "pendulum", "--param", "length", "--levels", "1.0", "--episodes", "1",
                            "--results-dir", str(results), "--preset", "quick", "--no-progress"])
    assert r.exit_code == 2 and "no trained runs" in r.stderr
    r = train(data, results, args)
    assert r.exit_code == 2 and f"note: {run} diverged at step 6 when last trained; training it again" in r.stderr


@pytest.mark.slow
def test_a_checkpoint_after_checkpoint_seconds_whatever_the_steps(data, tmp_path, monkeypatch, capsys):
    from robustbench_rl.training import TrainJob, run_train_job

    (dataset,) = (data / "pendulum").iterdir()
    run = store.run_dir(tmp_path, "pendulum", "ddpg", None, 0)
    config = {"env": "pendulum", "algo": "ddpg", "delta": None, "seed": 0, "preset": "quick", "options": {},
              "eval_every": None}
    job = TrainJob(((str(run), config),), str(dataset), "quick", 60, {"hidden": 32, "batch_size": 32}, 0, None,
                   False, checkpoint_every=10_000, checkpoint_seconds=1e-9)  # in effect after every step
    with monkeypatch.context() as m:
        interrupted_after(m, D3RLPyAlgorithm, 37)
        with pytest.raises(KeyboardInterrupt):
            run_train_job(job)
    capsys.readouterr()
    assert run_train_job(job) == [str(run)] and store.is_complete(run)
    assert "resume: ddpg_seed0 from step 37 of 60" in capsys.readouterr().err


def test_checkpoint_every_must_be_positive(data, tmp_path):
    r = train(data, tmp_path, ["sac", "--steps", "10"], checkpoint_every=0)
    assert r.exit_code == 2 and "--checkpoint-every must be in [1, 100,000,000], got 0" in r.stderr


@pytest.mark.slow
@pytest.mark.parametrize("where", ["loss", "parameter"])
def test_one_diverged_seed_of_a_vectorized_model_stops_the_job(where, data, tmp_path, monkeypatch):
    """Seed 1 of two: a NaN loss at step 7, or a NaN parameter after step 100 (a logging step, where
    parameters are checked); only its run directory is written, with the marker."""
    original = SAC.update

    def update(self, batch):
        metrics = original(self, batch)
        if where == "loss" and self.step == 7:
            metrics[1]["train/q_loss"] = float("nan")
        if where == "parameter" and self.step == 100:
            self.log_alpha.data[1] = float("nan")
        return metrics

    monkeypatch.setattr(SAC, "update", update)
    r = train(data, tmp_path, CASES["sac"][0])
    runs = store.runs_dir(tmp_path, "pendulum")
    (run,) = runs.iterdir()
    assert run.name == "sac_batch_size=32,hidden=32_seed1" and r.exit_code == 2
    step, values = (7, {"train/q_loss": "nan"}) if where == "loss" else (100, {"log_alpha": "non-finite"})
    assert json.loads((run / store.DIVERGED).read_text()) == {"step": step, "values": values}
    what = "train/q_loss=nan" if where == "loss" else "log_alpha non-finite"
    assert r.stderr.strip().splitlines()[-1].startswith(f"Error: {run} diverged at step {step} ({what});")
