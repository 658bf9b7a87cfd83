"""gen-data resumes an interrupted generation and writes the dataset an uninterrupted one writes."""

import os
import pickle
import random
import signal
import subprocess
import sys
import threading

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from robustbench_rl import envs
from robustbench_rl import store
from robustbench_rl.cli import app
from robustbench_rl.datasets import ARRAYS, load_dataset
from robustbench_rl.progress import Progress
from robustbench_rl.resume import Replayable

runner = CliRunner()
TINY = ["--behavior-steps", "300", "--samples", "800", "--preset", "quick", "--no-progress"]


def _name(behavior: str, protocol: str) -> str:
    return store.DatasetSpec(env="pendulum", behavior=behavior, behavior_steps=300, epsilon=0.5, samples=800, seed=0, protocol=protocol).name


def gen_data(data_dir, *extra):
    return runner.invoke(app, ["gen-data", "pendulum", *TINY, "--data-dir", str(data_dir), *extra])


def dataset(data_dir, behavior="td3", protocol="project") -> tuple[dict, dict]:
    ds = load_dataset(store.dataset_dir(data_dir, "pendulum", _name(behavior, protocol)))
    return ds.manifest["sha256"], {k: getattr(ds, k) for k in ARRAYS}


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """The reference generations, uninterrupted, by (behavior, protocol)."""
    out = {}
    for behavior, protocol in (("td3", "project"), ("sac", "project"), ("sac", "authors")):
        root = tmp_path_factory.mktemp(f"{behavior}_{protocol}")
        r = gen_data(root, "--behavior", behavior, "--protocol", protocol)
        assert r.exit_code == 0, r.output
        out[behavior, protocol] = dataset(root, behavior, protocol)
    return out


def interrupt_at(monkeypatch, label: str, done: int) -> None:
    """Ctrl-C when the progress of ``label`` (a stage's progress line) reaches ``done``."""
    update = Progress.update

    def update_or_interrupt(self, n, *args, **kwargs):
        if self.label.startswith(label) and n >= done:
            raise KeyboardInterrupt
        return update(self, n, *args, **kwargs)

    monkeypatch.setattr(Progress, "update", update_or_interrupt)


@pytest.mark.slow
@pytest.mark.parametrize("behavior,protocol", [("td3", "project"), ("sac", "project"), ("sac", "authors")])
@pytest.mark.parametrize("stage,at,resumed,planned", [
    ("behavior", 290, "behavior training from step 280", "resumes at 280 behavior steps"),
    ("collect", 500, "collection from 480 transitions", "resumes at 480 transitions")])
def test_interrupted_then_rerun_gives_the_uninterrupted_dataset(uninterrupted, behavior, protocol, stage, at,
                                                                resumed, planned, tmp_path, monkeypatch):
    args = ("--behavior", behavior, "--protocol", protocol, "--checkpoint-every", "40")
    with monkeypatch.context() as m:
        interrupt_at(m, stage, at)
        r = gen_data(tmp_path, *args)
    assert r.exit_code == 130 and "rerun the same command" in r.output
    resume_dir = store.dataset_resume_dir(tmp_path, "pendulum", _name(behavior, protocol))
    assert resume_dir.is_dir()
    if stage == "behavior":  # the actions the env was given, not the replay buffer
        (ckpt,) = resume_dir.glob("behavior-*.pt")
        state = store.load_tensors(ckpt.read_bytes(), str(ckpt))
        assert "transitions" not in state and "env" not in state
        assert len(state["history"]["actions"]) == state["step"] == 280 and len(state["buffer_sha256"]) == 64
    r = gen_data(tmp_path, *args)
    assert r.exit_code == 0, r.output
    assert [ln for ln in r.output.splitlines() if ln.startswith("resume:")] == [f"resume: {resumed}"]
    (plan,) = [ln for ln in r.output.splitlines() if ln.startswith("plan:")]
    assert f"; {planned});" in plan, plan  # its estimate leaves out what is done
    assert sorted(p.name for p in (tmp_path / "pendulum").iterdir()) == [_name(behavior, protocol)]
    hashes, arrays = dataset(tmp_path, behavior, protocol)
    ref_hashes, ref_arrays = uninterrupted[behavior, protocol]
    assert hashes == ref_hashes  # every array and the behavior policy's file
    assert all(np.array_equal(arrays[k], ref_arrays[k]) for k in ARRAYS)


@pytest.mark.slow
def test_a_corrupt_or_foreign_checkpoint_is_ignored_with_one_warning(uninterrupted, tmp_path, monkeypatch):
    with monkeypatch.context() as m:
        interrupt_at(m, "behavior", 290)
        assert gen_data(tmp_path, "--checkpoint-every", "40").exit_code == 130
    resume = store.dataset_resume_dir(tmp_path, "pendulum", _name("td3", "project"))
    (pkl,) = resume.glob("behavior-*.pt")
    raw = bytearray(pkl.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    pkl.write_bytes(bytes(raw))
    with monkeypatch.context() as m:
        interrupt_at(m, "collect", 300)
        r = gen_data(tmp_path, "--checkpoint-every", "40")
    assert r.exit_code == 130
    warnings = [ln for ln in r.output.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 1 and "checksum mismatch" in warnings[0] and "starts over" in warnings[0]
    assert not any(ln.startswith("resume:") for ln in r.output.splitlines())
    meta = resume / "collect.json"
    data = store.read_json(meta)
    data["settings"]["determinism"]["torch_threads"] += 1  # as if made with another thread count
    store.atomic_write_json(meta, data)
    r = gen_data(tmp_path, "--checkpoint-every", "40")
    assert r.exit_code == 0, r.output
    warnings = [ln for ln in r.output.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 1 and "other settings (determinism)" in warnings[0]
    assert dataset(tmp_path)[0] == uninterrupted["td3", "project"][0]


def _run_killed(data_dir, at: tuple[str, int, float]) -> bool:
    """gen-data in a forked child (the imports done) that, at ``(label, done, delay)``, sends itself
    SIGKILL ``delay`` seconds after the progress of ``label`` reaches ``done``: an instant anywhere in
    the work that follows, a checkpoint's writing included. Returns whether it was killed (else it
    finished first)."""
    pid = os.fork()
    if pid == 0:
        code = 1
        try:
            label, done, delay = at
            update = Progress.update

            def update_or_kill(self, n, *args, **kwargs):
                if self.label.startswith(label) and n >= done:
                    threading.Timer(delay, os.kill, (os.getpid(), signal.SIGKILL)).start()
                    Progress.update = update
                return update(self, n, *args, **kwargs)

            Progress.update = update_or_kill
            code = gen_data(data_dir, "--checkpoint-every", "40").exit_code
        finally:
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    code = os.waitstatus_to_exitcode(status)
    assert code in (0, -signal.SIGKILL)
    return code != 0


@pytest.mark.slow
def test_sigkill_at_ten_random_points_then_rerun_gives_the_uninterrupted_dataset(uninterrupted, tmp_path):
    rng = random.Random(0)
    # 6 points along behavior training (300 steps, its updates from step 257 on), then 4 along collection
    points = [(stage, done, rng.uniform(0.0, 0.1)) for stage, total, k in (("behavior", 300, 6), ("collect", 800, 4))
              for done in sorted(rng.sample(range(1, total), k))]
    killed = [_run_killed(tmp_path, at) for at in points]
    assert sum(killed) >= 5  # a point near the end may come after the child finished
    # the rest in a fresh interpreter, from the checkpoints the killed processes left
    cmd = [sys.executable, "-m", "robustbench_rl.cli", "gen-data", "pendulum", *TINY, "--data-dir", str(tmp_path),
           "--checkpoint-every", "40"]
    env = {**os.environ, "OMP_NUM_THREADS": str(torch.get_num_threads()), "PYTHONPATH": os.pathsep.join(sys.path)}
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    assert "resume: collection from" in out or "skip (exists, verified)" in out
    assert dataset(tmp_path)[0] == uninterrupted["td3", "project"][0]


@pytest.mark.slow
def test_status_shows_a_resumable_dataset_and_the_command_that_resumes_it(uninterrupted, tmp_path, monkeypatch):
    import shlex

    data, results = tmp_path / "d", tmp_path / "r"
    with monkeypatch.context() as m:
        interrupt_at(m, "behavior", 290)
        assert gen_data(data, "--checkpoint-every", "40").exit_code == 130
    final = store.dataset_dir(data, "pendulum", _name("td3", "project"))
    with store.locked(final, data, "dataset"):  # as a gen-data at work holds it: no command to resume it
        out = runner.invoke(app, ["status", "--data-dir", str(data), "--results-dir", str(results)]).stdout
    assert (f"pendulum  {_name('td3', 'project')}  generating now (process {os.getpid()}), its last checkpoint at "
            f"behavior training at step 280 of 300") in out
    assert out.split("next:\n", 1)[1].strip() == "nothing until the work under way above ends"
    out = runner.invoke(app, ["status", "--data-dir", str(data), "--results-dir", str(results)]).stdout
    assert (f"pendulum  {_name('td3', 'project')}  resumable: behavior training at step 280 of 300 (its gen-data "
            f"resumes it); left: estimate ") in out
    (command,) = [ln.split("    #")[0].strip() for ln in out.split("next:\n", 1)[1].splitlines() if "gen-data" in ln]
    r = runner.invoke(app, shlex.split(command)[1:] + ["--no-progress"])
    assert r.exit_code == 0 and "resume: behavior training from step 280" in r.output, r.output
    assert dataset(data)[0] == uninterrupted["td3", "project"][0]
    out = runner.invoke(app, ["status", "--data-dir", str(data), "--results-dir", str(results)]).stdout
    assert "resumable:" not in out and "gen-data" not in out.split("next:", 1)[1]


@pytest.mark.parametrize("env_key", sorted(envs.ENVS))
def test_a_replayed_env_goes_on_as_the_original(env_key):
    """A snapshot taken mid-episode (in the first episode, from a seeded reset, and in a later one, from
    the generator's state) brings a fresh env to the state of the original: the same next steps."""
    def make():
        env = Replayable(envs.make(env_key, seed=3))
        env.action_space.seed(3)
        return env

    original = make()
    original.reset(seed=3)
    limit = envs.get_spec(env_key).max_episode_steps
    for n in (5, limit + 7):  # the second snapshot lies in the second episode (or a later one)
        for _ in range(n):
            if any(original.step(original.action_space.sample())[2:4]):
                original.reset()
        snapshot = pickle.loads(pickle.dumps(original.snapshot()))
        copy = make()
        copy.restore(snapshot)
        actions = [original.action_space.sample() for _ in range(5)]
        for a in actions:
            mine, theirs = original.step(a), copy.step(a)
            assert np.array_equal(mine[0], theirs[0]) and mine[1:4] == theirs[1:4]
            if any(mine[2:4]):
                assert np.array_equal(original.reset()[0], copy.reset()[0])
