"""``robustbench evaluate``: a policy the suite did not train (TorchScript, d3rlpy's files, a Python
callable) swept as the suite's runs are, into the same files, from the same start states; its rows
labelled by its name and carrying its content hash; bad input refused with one line before any work."""

import hashlib
import json
import pickle
import sys
import textwrap

import numpy as np
import pandas as pd
import pytest
import torch
from typer.testing import CliRunner

from robustbench_rl.cli import app
from robustbench_rl.policy import Policy

runner = CliRunner()
COMMON = ["--preset", "quick", "--no-progress"]
LEVELS = "1.0,1.3"


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


class DeterministicAct(torch.nn.Module):
    """A run's ``Policy`` as a module: the actor's deterministic action in [-1, 1], mapped to the env's
    action box as ``policy.to_env_action`` does (``scale`` 0 makes another policy: the box's middle)."""

    def __init__(self, policy: Policy, scale: float = 1.0) -> None:
        super().__init__()
        self.actor = policy.algo.actor
        self.scale = scale
        self.register_buffer("low", torch.as_tensor(policy.low))
        self.register_buffer("high", torch.as_tensor(policy.high))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        a = self.actor.mean_action(obs)[0].clamp(-1.0, 1.0) * self.scale
        return self.low + (a + 1.0) * 0.5 * (self.high - self.low)


def export_torchscript(run, path, scale: float = 1.0):
    """The run's deterministic policy as a TorchScript file (traced)."""
    module = DeterministicAct(Policy(run), scale).eval()
    with torch.no_grad():
        torch.jit.trace(module, torch.zeros(2, 3)).save(str(path))
    return path


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny SAC run of the quick preset swept; its actor as TorchScript and as a module:callable."""
    root = tmp_path_factory.mktemp("evaluate")
    out = invoke("gen-data", "pendulum", "--behavior-steps", 200, "--samples", 800, "--data-dir", root / "d", *COMMON)
    assert out.exit_code == 0, out.output
    out = invoke("train", "sac", "--steps", 20, "--eval-episodes", 0, "--data-dir", root / "d",
                 "--results-dir", root / "r", *COMMON)
    assert out.exit_code == 0, out.output
    run = root / "r" / "runs" / "pendulum" / "sac_seed0"
    out = invoke("sweep", "--env", "pendulum", "--param", "length", "--levels", LEVELS, "--episodes", 2,
                 "--results-dir", root / "r", "--workers", 1, *COMMON)
    assert out.exit_code == 0, out.output
    export_torchscript(run, root / "sac_actor.pt")
    (root / "rb_eval_suite_policy.py").write_text(textwrap.dedent(f"""\
        from robustbench_rl.policy import Policy

        POLICY = Policy({str(run)!r})


        def act(observations):
            return POLICY(observations)
        """))
    return root


def evaluate(root, policy, *extra):
    return invoke("evaluate", policy, "--env", "pendulum", "--param", "length", "--levels", LEVELS, "--episodes", 2,
                  "--results-dir", root / "r", "--workers", 1, *extra, *COMMON)


def episodes(root, algo) -> dict[float, np.ndarray]:
    rows = pd.read_csv(root / "r" / "sweeps" / "pendulum" / "length_episodes.csv")
    rows = rows[rows["algo"] == algo].sort_values(["level", "episode"])
    return {level: g["return"].to_numpy() for level, g in rows.groupby("level")}


@pytest.mark.slow
def test_a_torchscript_export_of_a_run_gives_the_runs_rows(trained):
    out = evaluate(trained, trained / "sac_actor.pt", "--name", "sac-torchscript")
    assert out.exit_code == 0, out.output
    assert out.stdout.startswith("plan: evaluate pendulum length, preset quick: 2 jobs (policy sac-torchscript")
    ours, suite = episodes(trained, "sac-torchscript"), episodes(trained, "sac")
    assert sorted(ours) == sorted(suite) == [1.0, 1.3]
    for level in suite:  # the same start states, the same actions: the same returns
        assert np.array_equal(ours[level], suite[level]), level
    summary = pd.read_csv(trained / "r" / "sweeps" / "pendulum" / "length.csv")
    row = summary[summary["algo"] == "sac-torchscript"]
    assert list(row["seed"]) == [0, 0] and list(row["episodes"]) == [2, 2]
    job, = (trained / "r" / "sweeps" / "pendulum" / ".jobs" / "length").glob("sac-torchscript__length=1__ep2.json")
    digest = json.loads(job.read_text())["checkpoint_sha256"]
    assert digest == hashlib.sha256((trained / "sac_actor.pt").read_bytes()).hexdigest()
    record = json.loads((trained / "r" / "policies" / "pendulum" / "sac-torchscript.json").read_text())
    assert record["form"] == "torchscript" and record["sha256"] == digest


@pytest.mark.slow
def test_a_callable_gives_the_runs_rows_and_a_sweep_keeps_them(trained, monkeypatch, imports):
    monkeypatch.chdir(trained)  # the module is found in the current directory
    out = evaluate(trained, "rb_eval_suite_policy:act")
    assert out.exit_code == 0, out.output
    ours, suite = episodes(trained, "act"), episodes(trained, "sac")
    assert sorted(ours) == [1.0, 1.3] and all(np.array_equal(ours[lv], suite[lv]) for lv in suite)
    job, = (trained / "r" / "sweeps" / "pendulum" / ".jobs" / "length").glob("act__length=1.3__ep2.json")
    source = hashlib.sha256((trained / "rb_eval_suite_policy.py").read_bytes()).hexdigest()
    assert json.loads(job.read_text())["checkpoint_sha256"] == f"{source}:rb_eval_suite_policy:act"
    # a sweep of the suite's runs afterwards keeps the external policy's rows (the summary is merged)
    out = invoke("sweep", "--env", "pendulum", "--param", "length", "--levels", "1.0", "--episodes", 2,
                 "--results-dir", trained / "r", "--workers", 1, *COMMON)
    assert out.exit_code == 0, out.output
    assert sorted(episodes(trained, "act")) == [1.0, 1.3]
    # a rerun finds its jobs done
    again = evaluate(trained, "rb_eval_suite_policy:act")
    assert again.exit_code == 0 and "2 done before" in again.stdout, again.output


@pytest.mark.slow
def test_a_changed_policy_is_evaluated_again(trained, tmp_path):
    path = tmp_path / "changing.pt"
    run = trained / "r" / "runs" / "pendulum" / "sac_seed0"
    assert evaluate(trained, export_torchscript(run, path)).exit_code == 0
    before = episodes(trained, "changing")
    export_torchscript(run, path, scale=0.0)  # the same file name, another policy: torque 0 throughout
    out = evaluate(trained, path)
    assert out.exit_code == 0, out.output
    assert "0 done before" in out.stdout and "note: changing named another policy before" in out.stderr
    after = episodes(trained, "changing")
    assert all(not np.array_equal(before[lv], after[lv]) for lv in before)


@pytest.mark.slow
def test_d3rlpy_files_are_evaluated_without_unpickling(trained, tmp_path, monkeypatch):
    """d3rlpy's save_learnable (.d3) and save_model (.pt with params.json) of a dataset's behavior
    policy: the same network, the same rows, and nothing unpickled."""
    from robustbench_rl import behavior_policy
    from robustbench_rl.algorithms.d3rlpy_algos import import_d3rlpy

    ds, = (trained / "d" / "pendulum").iterdir()
    manifest = json.loads((ds / "manifest.json").read_text())
    behavior_policy.load(ds, manifest).save(str(tmp_path / "behavior.d3"))  # d3rlpy's own writer
    (tmp_path / "params.json").write_text(json.dumps(manifest["behavior_policy"]["d3rlpy_config"]))
    import_d3rlpy()
    for name in ("loads", "load", "Unpickler"):
        monkeypatch.setattr(pickle, name, None)
    out = evaluate(trained, tmp_path / "behavior.d3")
    assert out.exit_code == 0, out.output
    out = evaluate(trained, ds / "behavior_policy.pt", "--d3rlpy-config", tmp_path / "params.json",
                   "--name", "behavior-model")
    assert out.exit_code == 0, out.output
    learnable, model = episodes(trained, "behavior"), episodes(trained, "behavior-model")
    assert sorted(learnable) == sorted(model) == [1.0, 1.3]
    assert all(np.array_equal(learnable[lv], model[lv]) for lv in learnable)
    assert not np.array_equal(learnable[1.0], episodes(trained, "sac")[1.0])
    record = json.loads((trained / "r" / "policies" / "pendulum" / "behavior-model.json").read_text())
    assert record["form"] == "d3rlpy-model" and "+" in record["sha256"]


@pytest.mark.slow
def test_the_report_shows_the_policy_by_name(trained):
    out = evaluate(trained, trained / "sac_actor.pt", "--name", "my-policy")
    assert out.exit_code == 0, out.output
    out = invoke("report", "--results-dir", trained / "r", "--data-dir", trained / "d", "--preset", "quick")
    assert out.exit_code == 0, out.output
    curve = pd.read_csv(trained / "r" / "tables" / "pendulum_length_curve.csv")
    assert {"my-policy", "sac"} <= set(curve["algo"])
    assert "| my-policy |" in (trained / "r" / "tables" / "leaderboard.md").read_text()
    out = invoke("compare", "my-policy", "sac", "--results-dir", trained / "r", "--data-dir", trained / "d",
                 "--preset", "quick")
    assert out.exit_code == 0 and "pendulum" in out.stdout, out.output


# -- bad input: one line, exit code 2, nothing written ---------------------------------------------
BAD_MODULE = """\
import numpy as np

CONSTANT = 3


def outside(obs):
    return np.full((len(obs), 1), 5.0, dtype=np.float32)


def flat(obs):
    return np.zeros(len(obs), dtype=np.float32)


def nan(obs):
    return np.full((len(obs), 1), np.nan, dtype=np.float32)


def inf(obs):
    return np.full((len(obs), 1), np.inf, dtype=np.float32)


def raises(obs):
    raise ValueError("this policy wants 5 numbers")
"""


@pytest.fixture
def imports(monkeypatch):
    """sys.path and the test's policy modules as they were before the test (evaluate imports them)."""
    monkeypatch.setattr(sys, "path", list(sys.path))
    yield
    for name in [m for m in sys.modules if m.startswith("rb_eval_")]:
        del sys.modules[name]


@pytest.fixture
def bad(tmp_path, monkeypatch, imports):
    """A directory with policies that cannot be swept, made the current directory."""
    (tmp_path / "rb_eval_bad_policies.py").write_text(BAD_MODULE)
    torch.jit.trace(torch.nn.Linear(5, 1), torch.zeros(2, 5)).save(str(tmp_path / "five_inputs.pt"))
    still = torch.nn.Linear(3, 1)  # torque 0 whatever it sees
    torch.nn.init.zeros_(still.weight), torch.nn.init.zeros_(still.bias)
    torch.jit.trace(still, torch.zeros(2, 3)).save(str(tmp_path / "good.pt"))
    (tmp_path / "garbage.pt").write_bytes(b"\x00not a model\xff" * 10)
    (tmp_path / "extra.d3").write_bytes(pickle.dumps({"torch": b"", "config": "{}", "version": "2.8.1", "x": 1}))
    monkeypatch.chdir(tmp_path)
    return tmp_path


BAD = {  # case: (POLICY, extra arguments, what the line says)
    "unknown env": ("good.pt", ["--env", "nope"], "unknown env 'nope'"),
    "unknown param": ("good.pt", ["--param", "nope"], "unknown parameter of pendulum 'nope'"),
    "bad level": ("good.pt", ["--levels", "0"], "bad level 0 for length"),
    "missing file": ("missing.pt", [], "POLICY missing.pt: no such file, and not module:callable"),
    "not a policy file": ("garbage.pt", [], "not a TorchScript file"),
    "a directory": (".", [], "POLICY .: not a file"),
    "a .d3 that holds more": ("extra.d3", [], "extra.d3: not loaded: not d3rlpy's plain"),
    "module does not import": ("rb_no_such_module:act", [], "module rb_no_such_module does not import"),
    "no such callable": ("rb_eval_bad_policies:nope", [], "has no nope; its callables: flat, inf, nan, outside"),
    "not callable": ("rb_eval_bad_policies:CONSTANT", [], "has int, not a callable, CONSTANT"),
    "outside the action space": ("rb_eval_bad_policies:outside", [], "outside pendulum's action space; valid: [-2, 2]"),
    "wrong shape": ("rb_eval_bad_policies:flat", [], "returns actions of shape [2] for observations [2, 3]"),
    "nan": ("rb_eval_bad_policies:nan", [], "returns non-finite actions"),
    "inf": ("rb_eval_bad_policies:inf", [], "returns non-finite actions"),
    "raises": ("rb_eval_bad_policies:raises", [], "fails on pendulum's observations (float32 [2, 3]): ValueError"),
    "observation shape": ("five_inputs.pt", [],
                          "fails on pendulum's observations (float32 [2, 3]): RuntimeError: mat1 and mat2"),
    "config with a callable": ("rb_eval_bad_policies:flat", ["--d3rlpy-config", "good.pt"],
                               "--d3rlpy-config goes with d3rlpy's save_model file"),
    "config with a .d3": ("extra.d3", ["--d3rlpy-config", "good.pt"],
                          "extra.d3, a save_learnable .d3 file, holds its own"),
    "a bad name": ("good.pt", ["--name", "my policy"], "--name 'my policy': a name is 1-64 letters"),
    "a run's label": ("good.pt", ["--name", "drsac"], "--name drsac: a name of the suite's algorithms"),
    "a run's name": ("good.pt", ["--name", "mine_seed0"], "a trailing '_seed<N>'"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_is_one_line_and_writes_nothing(bad, case):
    policy, extra, why = BAD[case]
    args = {"--env": "pendulum", "--param": "length", "--levels": LEVELS}
    for flag, value in zip(extra[::2], extra[1::2]):
        args[flag] = value
    out = invoke("evaluate", policy, *[w for kv in args.items() for w in kv], "--episodes", 1,
                 "--results-dir", bad / "r", *COMMON)
    assert out.exit_code == 2, out.output
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: ") and why in lines[0], out.stderr
    assert "Traceback" not in out.output and out.stdout == ""
    assert not (bad / "r").exists()


def test_a_good_policy_passes_the_same_checks(bad):
    """The cases' counterpart: a policy of the right shape in the action space plans (dry run: nothing written)."""
    out = invoke("evaluate", "good.pt", "--env", "pendulum", "--param", "length", "--episodes", 1, "--dry-run",
                 "--results-dir", bad / "r", *COMMON)
    assert out.exit_code == 0, out.output
    assert "policy good (torchscript" in out.stdout and "levels 1, 1.1, 1.2" in out.stdout
    assert not (bad / "r").exists()


def test_an_external_policys_rows_do_not_count_as_a_runs(tmp_path):
    """reproduce skips a sweep whose summary has a row of every complete run at every level: the rows
    of an external policy are not a run's."""
    from robustbench_rl import external_policy, pipeline, store

    results = tmp_path / "r"
    (store.runs_dir(results, "pendulum") / "sac_seed0").mkdir(parents=True)
    (store.runs_dir(results, "pendulum") / "sac_seed0" / store.COMPLETE).write_text("{}")
    external_policy.save(results, "pendulum", external_policy.ExternalPolicy("mine", "torchscript", "/x.pt", "0" * 64))
    summary, _ = store.sweep_paths(results, "pendulum", "length")
    summary.parent.mkdir(parents=True)
    summary.write_text("env,algo,seed,param,level,return_mean,return_std,episodes\n"
                       "pendulum,mine,0,length,1.0,-100.0,0.0,1\n")
    assert not pipeline.sweep_is_complete(results, "pendulum", "length", [1.0])
    summary.write_text(summary.read_text() + "pendulum,sac,0,length,1.0,-90.0,0.0,1\n")
    assert pipeline.sweep_is_complete(results, "pendulum", "length", [1.0])
