"""Nothing a user did is lost: no silent replacement of a complete run, summaries merged and never
narrowed, output checked before work, typed and bounded options, a lock per run, NaN never a result."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from robustbench_rl import store
from robustbench_rl.cli import app

runner = CliRunner()
QUICK = ["--preset", "quick", "--no-progress"]


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("lost")
    d, r = root / "d", root / "r"
    for args in (["gen-data", "pendulum", "--behavior-steps", "200", "--samples", "800", "--data-dir", d],
                 ["train", "sac", "--steps", "20", "--eval-episodes", "0", "--data-dir", d, "--results-dir", r],
                 ["train", "ddpg", "--steps", "20", "--eval-episodes", "0", "--data-dir", d, "--results-dir", r]):
        out = invoke(*args, *QUICK)
        assert out.exit_code == 0, out.output
    return root


def copy_results(trained, tmp_path):
    out = tmp_path / "r"
    shutil.copytree(trained / "r", out)
    return out


def files_of(run):
    return {p.name: p.read_bytes() for p in sorted(run.iterdir())}


def one_error_line(out):
    lines = out.stderr.strip().splitlines()
    assert out.exit_code == 2 and len(lines) == 1 and lines[0].startswith("Error: "), out.output
    assert "Traceback" not in out.output
    return lines[0]


# -- 1. a complete run is never replaced without --force ------------------------------------------------
def test_a_complete_run_is_refused_other_settings_and_kept_until_force(trained, tmp_path):
    d, r = trained / "d", copy_results(trained, tmp_path)
    run = r / "runs" / "pendulum" / "sac_seed0"
    before = files_of(run)
    for other in (["--steps", "50"], ["--steps", "20", "--eval-every", "10"], ["--steps", "20", "--preset", "paper"]):
        args = ["train", "sac", "--eval-episodes", "0", "--data-dir", d, "--results-dir", r, "--no-progress", *other]
        if "--preset" not in other:
            args += ["--preset", "quick"]
        line = one_error_line(invoke(*args))
        assert "complete run with other settings" in line and "--force" in line
        assert files_of(run) == before  # untouched
    # an option is part of the run's name: a run of its own, the first one untouched
    out = invoke("train", "sac", "--steps", "20", "--eval-episodes", "0", "--option", "lr=1e-3", "--data-dir", d,
                 "--results-dir", r, *QUICK)
    assert out.exit_code == 0 and (run.parent / "sac_lr=0.001_seed0").is_dir(), out.output
    assert files_of(run) == before
    # its rate is kept under its options: the next plan with them is timed by it, one with others is not
    again = invoke("train", "sac", "--seeds", "1", "--option", "lr=1e-3", "--eval-episodes", "0",
                   "--dry-run", "--data-dir", d, "--results-dir", r, *QUICK)
    assert "(this machine's measured rates)" in again.stdout, again.output
    other = invoke("train", "sac", "--seeds", "1", "--option", "lr=2e-3", "--eval-episodes", "0",
                   "--dry-run", "--data-dir", d, "--results-dir", r, *QUICK)
    assert "; timed without its options)" in other.stdout, other.output
    # the same settings: skipped, untouched
    out = invoke("train", "sac", "--steps", "20", "--eval-episodes", "0", "--data-dir", d, "--results-dir", r, *QUICK)
    assert out.exit_code == 0 and "skip (complete)" in out.stdout
    assert files_of(run) == before
    # a dry run says it would be refused, and writes nothing
    out = invoke("train", "sac", "--steps", "50", "--dry-run", "--data-dir", d, "--results-dir", r, *QUICK)
    assert out.exit_code == 0 and "refused without --force" in out.stdout
    # --force replaces it
    out = invoke("train", "sac", "--steps", "30", "--eval-episodes", "0", "--force", "--data-dir", d, "--results-dir",
                 r, *QUICK)
    assert out.exit_code == 0, out.output
    assert json.loads((run / "config.json").read_text())["steps"] == 30


def test_force_keeps_the_old_run_until_the_new_one_is_complete(trained, tmp_path, monkeypatch):
    from robustbench_rl import training

    d, r = trained / "d", copy_results(trained, tmp_path)
    run = r / "runs" / "pendulum" / "sac_seed0"
    before = files_of(run)

    def crash(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(training.store, "sha256_file", crash)  # dies while the new run is being assembled
    out = invoke("train", "sac", "--steps", "30", "--eval-episodes", "0", "--force", "--data-dir", d, "--results-dir",
                 r, *QUICK)
    assert out.exit_code == 130
    assert files_of(run) == before


# -- 2. summaries are merged, never narrowed -----------------------------------------------------------
def sweep(r, *extra):
    out = invoke("sweep", "--env", "pendulum", "--param", "mass", "--episodes", "2", "--results-dir", r, *QUICK,
                 "--workers", "1", *extra)
    assert out.exit_code == 0, out.output
    return pd.read_csv(r / "sweeps" / "pendulum" / "mass.csv")


def test_a_partial_sweep_keeps_the_other_algorithms_and_levels(trained, tmp_path):
    r = copy_results(trained, tmp_path)
    full = sweep(r, "--levels", "1.0,1.5")
    assert sorted(set(full["algo"])) == ["ddpg", "sac"] and len(full) == 4
    only_sac = sweep(r, "--levels", "1.0,1.5", "--algos", "sac")
    pd.testing.assert_frame_equal(only_sac, full)  # DDPG's rows are kept
    more = sweep(r, "--levels", "2.0", "--algos", "sac")
    assert len(more) == 5 and set(more["level"]) == {1.0, 1.5, 2.0}
    pd.testing.assert_frame_equal(more[more["level"] != 2.0].reset_index(drop=True), full)
    # other episodes for a (run, level): this sweep's replaces the earlier one, nothing is duplicated
    again = sweep(r, "--levels", "1.0", "--algos", "ddpg", "--episodes", "3")
    assert len(again) == 5
    assert int(again[(again["algo"] == "ddpg") & (again["level"] == 1.0)]["episodes"].iloc[0]) == 3
    episodes = pd.read_csv(r / "sweeps" / "pendulum" / "mass_episodes.csv")
    assert len(episodes.groupby(["algo", "seed", "level"])) == 5


@pytest.mark.slow
def test_a_retrained_run_replaces_only_its_own_rows(trained, tmp_path):
    d, r = trained / "d", copy_results(trained, tmp_path)
    full = sweep(r, "--levels", "1.0,1.5")
    out = invoke("train", "ddpg", "--steps", "25", "--eval-episodes", "0", "--force", "--data-dir", d,
                 "--results-dir", r, *QUICK)
    assert out.exit_code == 0, out.output
    after = sweep(r, "--levels", "1.0,1.5", "--algos", "sac")  # DDPG changed: its old rows are dropped
    pd.testing.assert_frame_equal(after.reset_index(drop=True), full[full["algo"] == "sac"].reset_index(drop=True))
    after = sweep(r, "--levels", "1.0,1.5")
    assert len(after) == 4


def test_a_non_finite_return_is_an_error_and_never_a_row(trained, tmp_path, monkeypatch):
    import numpy as np

    from robustbench_rl import evaluation

    r = copy_results(trained, tmp_path)
    real = evaluation.evaluate

    def broken(policy, env_key, perturbation, episodes, seed=evaluation.EVAL_SEED):
        out = real(policy, env_key, perturbation, episodes, seed)
        return np.full_like(out, np.nan) if "ddpg" in str(getattr(policy, "run_path", "")) else out

    monkeypatch.setattr(evaluation, "evaluate", broken)
    from robustbench_rl import policy as run_policy

    class Named(run_policy.Policy):
        def __init__(self, run_path):
            super().__init__(run_path)
            self.run_path = run_path

    monkeypatch.setattr(run_policy, "Policy", Named)
    out = invoke("sweep", "--env", "pendulum", "--param", "mass", "--levels", "1.0", "--episodes", "2",
                 "--results-dir", r, *QUICK, "--workers", "1")
    line = one_error_line(out)
    assert "non-finite" in line and "ddpg_seed0" in line
    table = pd.read_csv(r / "sweeps" / "pendulum" / "mass.csv")
    assert list(table["algo"]) == ["sac"] and np.isfinite(table["return_mean"]).all()


# -- 3. checks before work -----------------------------------------------------------------------------
def test_output_locations_are_checked_before_any_work(trained, tmp_path):
    d = trained / "d"
    blocker = tmp_path / "a-file"
    blocker.write_text("mine")
    for args, flag in ((["train", "sac", "--steps", "20", "--data-dir", d, "--results-dir", blocker / "r"], "--results-dir"),
                       (["gen-data", "pendulum", "--data-dir", blocker], "--data-dir"),
                       (["report", "--results-dir", blocker], "--results-dir")):
        out = invoke(*args, *(QUICK if args[0] != "report" else []))
        line = one_error_line(out)
        assert flag in line, line
    assert blocker.read_text() == "mine"


def test_not_enough_space_is_refused_before_training(trained, tmp_path, monkeypatch):
    import collections

    d, r = trained / "d", tmp_path / "r"
    usage = collections.namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage(10**9, 10**9 - 1000, 1000))
    t0 = time.perf_counter()
    line = one_error_line(invoke("train", "sac", "--steps", "20", "--data-dir", d, "--results-dir", r, *QUICK))
    assert "MiB free" in line and "--results-dir" in line
    assert time.perf_counter() - t0 < 20
    assert not any(p.is_dir() for p in (r / "runs" / "pendulum").glob("*"))


def test_a_write_that_fails_later_is_one_line_and_keeps_what_was_there(trained, tmp_path, monkeypatch):
    import errno

    r = copy_results(trained, tmp_path)
    sweep(r, "--levels", "1.0")
    before = (r / "sweeps" / "pendulum" / "mass.csv").read_bytes()
    real = store.atomic_write_text

    def full(path, text):
        if str(path).endswith("mass.csv"):
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, text)

    monkeypatch.setattr(store, "atomic_write_text", full)
    line = one_error_line(invoke("sweep", "--env", "pendulum", "--param", "mass", "--levels", "1.5", "--episodes",
                                 "2", "--results-dir", r, *QUICK, "--workers", "1"))
    assert "No space left" in line
    assert (r / "sweeps" / "pendulum" / "mass.csv").read_bytes() == before


@pytest.mark.slow
def test_report_skips_a_csv_it_did_not_write_with_one_warning(trained, tmp_path):
    r = copy_results(trained, tmp_path)
    sweep(r, "--levels", "1.0,1.5")
    (r / "sweeps" / "pendulum" / "gravity.csv").write_text("x,y\n1,2\n")
    out = invoke("report", "--results-dir", r)
    assert out.exit_code == 0, out.output
    warnings = [line for line in out.stderr.splitlines() if line.startswith("warning: skipped")]
    assert len(warnings) == 1 and "gravity.csv" in warnings[0]
    assert (r / "figures" / "pendulum_mass.png").is_file()


# -- 4, 5. typed options and bounds --------------------------------------------------------------------
@pytest.mark.parametrize("algo, args, names", [
    ("sac", ["--option", "n_critics=1.5"], ["n_critics", "1.5", "integer"]),
    ("cql", ["--option", "batch_size=abc"], ["batch_size", "abc", "integer"]),
    ("drsac", ["--option", "n_next_samples=abc"], ["n_next_samples", "abc", "integer"]),
    ("sac", ["--option", "use_v_network=maybe"], ["use_v_network", "maybe", "true or false"]),
    ("drsac", ["--option", "target=best"], ["target", "best", "robust, nominal_vae, oracle"]),
    ("sac", ["--option", "gamma=1.5"], ["gamma", "1.5", "[0, 1)"]),
    ("fqi", ["--option", "actor_hidden=0,3"], ["actor_hidden", "widths"]),
    ("fqi", ["--option", "backup=sarsa"], ["backup", "sarsa", "bcq, ql"]),
    ("fqi", ["--option", "ql_noise=-1"], ["ql_noise", ">= 0"]),
    ("fqi", ["--option", "state_filter=false"], ["state_vae_steps", "needs state_filter"]),
    ("sac", ["--option", "lr=-1"], ["lr", "> 0"]),
    ("sac", ["--option", "nope=1"], ["unknown option 'nope'", "valid:"]),
    ("drsac", ["--delta", "1e308"], ["--delta", "(0, 100]"]),
    ("drsac", ["--delta", "0.1,0.1"], ["--delta", "twice"]),
    ("drsac", ["--delta", "0.1,,0.5"], ["--delta", "empty"]),
    ("sac", ["--seeds", "0,0"], ["--seeds", "twice"]),
    ("sac", ["--seeds", "0,,1"], ["--seeds", "empty"]),
    ("sac", ["--steps", "99999999999999999999"], ["--steps", "100,000,000"]),
    ("sac", ["--eval-episodes", "100000000"], ["--eval-episodes", "100,000"]),
])
def test_bad_values_are_one_line_naming_the_field_and_what_is_valid(trained, tmp_path, algo, args, names):
    r = tmp_path / "r"
    line = one_error_line(invoke("train", algo, *args, "--data-dir", trained / "d", "--results-dir", r, *QUICK))
    for name in names:
        assert name in line, line
    assert not r.exists() or not any((r / "runs").rglob("COMPLETE"))


@pytest.mark.parametrize("args, names", [
    (["--levels", "1.0,,1.2"], ["--levels", "empty"]),
    (["--levels", "1.0,1.0"], ["--levels", "twice"]),
    (["--episodes", "100000000"], ["--episodes", "100,000"]),
])
def test_bad_sweep_values_are_refused(trained, args, names):
    line = one_error_line(invoke("sweep", "--env", "pendulum", "--param", "mass", "--results-dir", trained / "r",
                                 *QUICK, *args))
    for name in names:
        assert name in line, line


def test_fqi_takes_the_options_that_undo_the_authors_pql_bcq(trained, tmp_path):
    """Zero state-VAE steps, a negative filter threshold, BCQ's backup: what the README offers parses."""
    r = tmp_path / "r"
    out = invoke("train", "fqi", "--dry-run", "--option", "backup=bcq", "--option", "state_filter=false",
                 "--option", "state_vae_steps=0", "--data-dir", trained / "d", "--results-dir", r, *QUICK)
    assert out.exit_code == 0, out.output
    assert "backup=bcq" in out.stdout and "state_filter=False" in out.stdout and "state_vae_steps=0" in out.stdout
    out = invoke("train", "fqi", "--dry-run", "--option", "filter_beta=-1.5", "--data-dir", trained / "d",
                 "--results-dir", r, *QUICK)
    assert out.exit_code == 0 and "filter_beta=-1.5" in out.stdout, out.output
    assert not r.exists()


NO_CUDA = pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="needs a machine without CUDA")


@pytest.mark.parametrize("algo, args, names", [
    pytest.param("fqi", ["--device", "cuda"], ["--device", "cuda", "cpu", "no CUDA device"], marks=NO_CUDA),
    pytest.param("rfqi", ["--option", "device=cuda:0"], ["device", "cuda:0", "cpu"], marks=NO_CUDA),
    ("fqi", ["--device", "gpu"], ["--device", "gpu", "cpu"]),
    ("sac", ["--device", "cpu"], ["--device", "sac trains on the CPU only", "fqi, rfqi"]),
    ("fqi", ["--device", "cpu", "--option", "device=cuda"], ["--device cpu", "device=cuda", "disagree"]),
])
def test_bad_devices_are_one_line_naming_what_is_valid(trained, tmp_path, algo, args, names):
    r = tmp_path / "r"
    line = one_error_line(invoke("train", algo, *args, "--data-dir", trained / "d", "--results-dir", r, *QUICK))
    for name in names:
        assert name in line, line
    assert not r.exists()


def test_the_device_names_no_run_and_the_cpu_gives_the_same_files(trained, tmp_path):
    """``--device cpu`` trains the run that no ``--device`` trains, bit for bit, and records the device;
    a rerun naming it skips the complete run."""
    runs = []
    for name, extra in (("plain", []), ("cpu", ["--device", "cpu"])):
        r = tmp_path / name
        out = invoke("train", "fqi", "--steps", "3", "--eval-episodes", "0", "--option", "state_vae_steps=2",
                     *extra, "--data-dir", trained / "d", "--results-dir", r, *QUICK)
        assert out.exit_code == 0, out.output
        (run,) = (r / "runs" / "pendulum").glob("fqi*_seed0")
        runs.append(run)
    assert runs[0].name == runs[1].name
    plain, cpu = (files_of(run) for run in runs)
    assert plain.keys() == cpu.keys() and "COMPLETE" in cpu
    assert plain["checkpoint.pt"] == cpu["checkpoint.pt"]
    assert json.loads(cpu["config.json"])["algo_config"]["device"] == "cpu"
    assert json.loads(cpu["config.json"])["options"] == {"state_vae_steps": 2}
    # as a run trained on a GPU records itself: evaluated here on the CPU, and complete for a rerun here
    config = json.loads(cpu["config.json"])
    config["algo_config"]["device"] = "cuda:0"
    (runs[1] / "config.json").write_text(json.dumps(config))
    marker = json.loads((runs[1] / "COMPLETE").read_text())  # written with it, as the GPU machine's run is
    marker["config_sha256"] = store.sha256_file(runs[1] / "config.json")
    (runs[1] / "COMPLETE").write_text(json.dumps(marker))
    from robustbench_rl.policy import Policy

    obs = np.zeros((2, 3), np.float32)
    np.testing.assert_array_equal(Policy(runs[1])(obs), Policy(runs[0])(obs))
    out = invoke("train", "fqi", "--steps", "3", "--eval-episodes", "0", "--option", "state_vae_steps=2",
                 "--data-dir", trained / "d", "--results-dir", tmp_path / "cpu", *QUICK)
    assert out.exit_code == 0 and "skip (complete)" in out.output, out.output


def test_options_are_stored_with_their_types(trained, tmp_path):
    r = tmp_path / "r"
    out = invoke("train", "sac", "--steps", "5", "--eval-episodes", "0", "--option", "use_v_network=0",
                 "--option", "hidden=3.2e1", "--option", "target_entropy=none", "--data-dir", trained / "d",
                 "--results-dir", r, *QUICK)
    assert out.exit_code == 0, out.output
    run = next((r / "runs" / "pendulum").glob("sac_*_seed0"))
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["algo_config"]["use_v_network"] is False and cfg["algo_config"]["hidden"] == 32
    assert cfg["algo_config"]["target_entropy"] is None


# -- 7. a lock per run ---------------------------------------------------------------------------------
HOLD = ("import sys, time; from robustbench_rl import store\nwith store.locked(sys.argv[1], sys.argv[2], 'run'):\n"
        "    print('held', flush=True); time.sleep(60)")


def test_a_second_process_on_the_same_run_exits_2_naming_the_holder_then_takes_over_a_dead_lock(trained, tmp_path):
    d, r = trained / "d", tmp_path / "r"
    run = store.run_dir(r, "pendulum", "sac", None, 0)
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(run), str(r)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        line = one_error_line(invoke("train", "sac", "--steps", "5", "--eval-episodes", "0", "--data-dir", d,
                                     "--results-dir", r, *QUICK))
        assert f"process {holder.pid}" in line and "in use" in line
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    assert store.lock_path(run, r) == r / ".locks" / "runs" / "pendulum" / "sac_seed0.lock"
    assert store.lock_path(run, r).read_text().split()[0] == str(holder.pid)  # left behind by the killed holder
    out = invoke("train", "sac", "--steps", "5", "--eval-episodes", "0", "--data-dir", d, "--results-dir", r, *QUICK)
    assert out.exit_code == 0, out.output
    assert store.is_complete(run)


@pytest.mark.slow
def test_two_identical_trainings_at_once_train_once(trained, tmp_path):
    d, r = trained / "d", tmp_path / "r"
    cmd = [sys.executable, "-m", "robustbench_rl.cli", "train", "sac", "--steps", "400", "--eval-episodes", "0",
           "--data-dir", str(d), "--results-dir", str(r), *QUICK]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env) for _ in range(2)]
    outs = [p.communicate(timeout=300) + (p.returncode,) for p in procs]
    codes = sorted(rc for _, _, rc in outs)
    refused = [err for _, err, rc in outs if rc == 2]
    # either the second waited for nothing (refused while the first held the lock) or came after it
    # and found the run complete; it never trains the run a second time
    assert codes in ([0, 2], [0, 0]), outs
    if codes == [0, 2]:
        assert "in use by process" in refused[0]
    else:
        assert sum("skip (complete" in out for out, _, _ in outs) == 1
    assert store.is_complete(store.run_dir(r, "pendulum", "sac", None, 0))


@pytest.mark.slow
def test_training_done_when_the_disk_fills_is_kept_in_the_recovery_location_and_finished_by_a_rerun(
        trained, tmp_path, monkeypatch):
    import errno

    from robustbench_rl import training

    d, r = trained / "d", tmp_path / "r"
    monkeypatch.setenv("ROBUSTBENCH_RECOVERY", str(tmp_path / "recovery"))
    args = ["train", "sac", "--steps", "40", "--eval-episodes", "0", "--data-dir", d, "--results-dir", r, *QUICK]
    reference = tmp_path / "ref"
    assert invoke(*args[:-len(QUICK) - 2], "--results-dir", reference, *QUICK).exit_code == 0

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(r))

    real_write_resume = training._write_resume
    with monkeypatch.context() as m:  # the disk fills once the checks have passed
        m.setattr(training.store, "staging_dir", full)
        m.setattr(training, "_write_resume",
                  lambda path, state: full() if str(path).startswith(f"{r}/") else real_write_resume(path, state))
        line = one_error_line(invoke(*args))
    assert "No space left" in line and str(tmp_path / "recovery") in line
    assert not store.is_complete(r / "runs" / "pendulum" / "sac_seed0")
    (saved,) = (tmp_path / "recovery").rglob("*.pt")
    shown = invoke("status", "--data-dir", d, "--results-dir", r).stdout  # the training kept there is under way
    assert "sac_seed0  interrupted at step 40 of 40" in shown and "robustbench train sac" in shown.split("next:\n")[1], shown
    out = invoke(*args)  # room again: the rerun finishes from the recovery checkpoint, no step trained twice
    assert out.exit_code == 0, out.output
    assert "from step 40 of 40" in out.stderr
    assert not saved.exists()
    ours, theirs = (pd.read_csv(x / "runs" / "pendulum" / "sac_seed0" / "metrics.csv") for x in (r, reference))
    pd.testing.assert_frame_equal(ours.drop(columns="wall_time"), theirs.drop(columns="wall_time"))


@pytest.mark.slow
def test_gen_data_when_the_disk_fills_keeps_its_behavior_policy_in_the_recovery_location(tmp_path, monkeypatch):
    import errno

    monkeypatch.setenv("ROBUSTBENCH_RECOVERY", str(tmp_path / "recovery"))
    args = ["gen-data", "pendulum", "--behavior-steps", "300", "--samples", "800", *QUICK]
    assert invoke(*args, "--data-dir", tmp_path / "ref").exit_code == 0
    d = tmp_path / "d"
    real = store.atomic_write

    def full(path, write):
        if str(path).startswith(f"{d}/"):
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, write)

    with monkeypatch.context() as m:  # the disk fills once the checks have passed
        m.setattr(store, "atomic_write", full)
        line = one_error_line(invoke(*args, "--data-dir", d))
    assert "No space left" in line and str(tmp_path / "recovery") in line and "behavior policy" in line
    # the behavior policy kept there makes the dataset resumable
    shown = invoke("status", "--data-dir", d, "--results-dir", tmp_path / "r").stdout
    assert "resumable: behavior policy trained, collection not started" in shown, shown
    assert "robustbench gen-data pendulum" in shown.split("next:\n")[1], shown
    out = invoke(*args, "--data-dir", d)  # room again: the behavior policy is not trained again
    assert out.exit_code == 0, out.output
    assert "resume: " in out.output  # from the behavior training or the collection saved there
    assert not any((tmp_path / "recovery").rglob("*.pt"))
    ours, theirs = (json.loads(next((x / "pendulum").glob("td3*")).joinpath("manifest.json").read_text())
                    for x in (d, tmp_path / "ref"))
    assert ours["sha256"] == theirs["sha256"]
