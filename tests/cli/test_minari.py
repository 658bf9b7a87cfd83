"""Minari datasets both ways through the CLI, in process: ``export --format minari`` writes a real
Minari dataset, and ``train --dataset minari:ID`` trained from it gives the metrics of training from
the original. Minari's datasets path points into the test's temporary directory."""

import hashlib
import json
import sys

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from robustbench_rl.cli import app

runner = CliRunner()
QUICK = ["--preset", "quick", "--no-progress"]
NAME = "td3300_eps0.5_n1200_seed0"
EXPORT_ID = "robustbench/pendulum-td3300_eps0_5_n1200_seed0-v0"


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def one_error_line(out) -> str:
    lines = out.stderr.strip().splitlines()
    assert out.exit_code == 2 and len(lines) == 1 and lines[0].startswith("Error: "), out.output
    assert "Traceback" not in out.output
    return lines[0]


def checksum(directory) -> str:
    """The SHA-256 of ``sha256sum``'s lines for every file under ``directory``, sorted by path."""
    files = sorted((p.relative_to(directory).as_posix(), p) for p in directory.rglob("*") if p.is_file())
    listing = "".join(f"{hashlib.sha256(p.read_bytes()).hexdigest()}  {name}\n" for name, p in files)
    return hashlib.sha256(listing.encode()).hexdigest()


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return tmp_path_factory.mktemp("minari")


@pytest.fixture(autouse=True)
def minari_path(root, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root / "minari"))
    return root / "minari"


@pytest.fixture(scope="module")
def exported(root):
    """A tiny quick Pendulum dataset, exported to Minari once for the module."""
    pytest.importorskip("minari")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MINARI_DATASETS_PATH", str(root / "minari"))
        r = invoke("gen-data", "pendulum", "--behavior-steps", 300, "--samples", 1200, "--data-dir", root / "d", *QUICK)
        assert r.exit_code == 0, r.output
        r = invoke("export", NAME, "--format", "minari", "--episodes", 2, "--data-dir", root / "d",
                   "--results-dir", root / "r", "--preset", "quick")
        assert r.exit_code == 0, r.output
    return root, r.output


def test_export_prints_the_id_and_path_and_writes_episodes_spec_and_references(exported, minari_path):
    import minari

    from robustbench_rl.datasets import load_dataset

    root, output = exported
    path = minari_path / EXPORT_ID
    assert f"minari dataset: {EXPORT_ID}" in output and f"path: {path}" in output
    ds = load_dataset(root / "d" / "pendulum" / NAME)
    data = minari.load_dataset(EXPORT_ID)
    ends = np.flatnonzero(ds.terminated | ds.truncated)
    assert data.total_steps == 1200 and data.total_episodes == len(ends) == 16  # 16 streams, each cut short
    assert data.env_spec.id == "robustbench/pendulum-v0" and data.env_spec.kwargs == {
        "length": 1.0, "mass": 1.0, "gravity": 10.0}
    first = next(data.iterate_episodes())
    assert len(first) == ends[0] + 1
    np.testing.assert_array_equal(first.observations[:-1], ds.observations[:ends[0] + 1])
    np.testing.assert_array_equal(first.observations[-1], ds.next_observations[ends[0]])
    np.testing.assert_array_equal(first.actions, ds.actions[:ends[0] + 1])  # the env's own action space
    refs = json.loads((root / "r" / "references" / "pendulum" / f"{NAME}.json").read_text())
    metadata = data.storage.metadata
    assert metadata["ref_min_score"] == refs["random"]["return_mean"]
    assert metadata["ref_max_score"] == refs["behavior"]["return_mean"]
    assert metadata["num_episodes_average_score"] == 2 and refs["behavior"]["episodes"] == 2
    assert metadata["robustbench"]["manifest"]["sha256"] == ds.manifest["sha256"]


def test_the_export_carries_the_cards_facts_in_minaris_own_fields(exported, minari_path):
    import minari

    from robustbench_rl.doctor import suite_revision

    root, _ = exported
    path = root / "d" / "pendulum" / NAME
    r = invoke("card", path, "--episodes", 2)  # the export's episodes
    assert r.exit_code == 0, r.output
    card = (path / "DATASET.md").read_text(encoding="utf-8")
    metadata = minari.load_dataset(EXPORT_ID).storage.metadata
    (random_row,) = [ln for ln in card.splitlines() if ln.startswith("| 0 | uniformly random")]
    (behavior_row,) = [ln for ln in card.splitlines() if ln.startswith("| 100 | the behavior policy")]
    assert random_row.split(" | ")[2] == f"{metadata['ref_min_score']:.2f}"
    assert behavior_row.split(" | ")[2] == f"{metadata['ref_max_score']:.2f}"
    assert metadata["description"] == card  # the card's text, its numbers the same references'
    card_facts = metadata["robustbench"]["card"]
    assert card_facts["references"]["random"]["return_mean"] == metadata["ref_min_score"]
    assert card_facts["episode_returns"]["episodes"] == metadata["total_episodes"] == 16
    commit = suite_revision()["commit"]
    assert metadata["code_permalink"].startswith(f"robustbench-rl commit {commit}" if commit else "robustbench-rl 0")
    assert metadata["algorithm_name"] == "TD3 (d3rlpy, 300 online steps), epsilon-greedy at epsilon 0.5"
    assert json.loads(metadata["eval_env_spec"]) == json.loads(metadata["env_spec"])  # the nominal env
    assert "author" not in metadata and "author_email" not in metadata


@pytest.mark.slow
def test_round_trip_trains_to_exactly_the_metrics_of_the_original(exported, minari_path, tmp_path):
    from robustbench_rl import store
    from robustbench_rl.report import train_commands

    root, _ = exported
    common = ["--eval-episodes", 2, "--eval-every", 30, *QUICK]
    for algo, steps in (("sac", 60), ("ddpg", 40)):  # the suite's sampler, and d3rlpy's MDPDataset
        a, b = tmp_path / f"{algo}-original", tmp_path / f"{algo}-minari"
        r = invoke("train", algo, "--steps", steps, "--data-dir", root / "d", "--results-dir", a, *common)
        assert r.exit_code == 0, r.output
        # no --env: the env is the one the Minari dataset's env spec names
        r = invoke("train", algo, "--steps", steps, "--dataset", f"minari:{EXPORT_ID}", "--results-dir", b, *common)
        assert r.exit_code == 0, r.output
        run_a, run_b = (d / "runs" / "pendulum" / f"{algo}_seed0" for d in (a, b))
        metrics = [pd.read_csv(run / "metrics.csv").drop(columns="wall_time") for run in (run_a, run_b)]
        assert len(metrics[0]) >= 2 and "eval/return_mean" in metrics[0]
        pd.testing.assert_frame_equal(metrics[0], metrics[1], check_exact=True)
        assert (run_a / "evaluation.json").read_text() == (run_b / "evaluation.json").read_text()
        source = json.loads((run_b / "config.json").read_text())["dataset"]
        assert source["minari"] == {"id": EXPORT_ID, "sha256": checksum(minari_path / EXPORT_ID)}
        assert source["transitions"] == 1200
        # the commands that train the run again name its Minari dataset
        assert f"--dataset minari:{EXPORT_ID}" in store.retrain_command(run_b)
        assert any(f"--dataset minari:{EXPORT_ID}" in c for c in train_commands(b, "pendulum"))


def test_an_export_is_not_replaced_without_force_and_the_same_data_gives_the_same_files(exported, minari_path):
    root, _ = exported
    path = minari_path / EXPORT_ID
    before = checksum(path)
    args = ["export", NAME, "--episodes", 2, "--data-dir", root / "d", "--results-dir", root / "r", "--preset", "quick"]
    line = one_error_line(invoke(*args))
    assert "exists" in line and "--force" in line and checksum(path) == before
    r = invoke(*args, "--force")
    assert r.exit_code == 0, r.output
    assert checksum(path) == before  # the same episodes, spec and references: the same bytes
    assert not (path.parent / f".{path.name}.old").exists()  # the replaced copy removed


def test_export_under_another_name_and_bad_names_or_formats(exported, minari_path):
    root, _ = exported
    args = ["export", NAME, "--episodes", 2, "--data-dir", root / "d", "--results-dir", root / "r", "--preset", "quick"]
    r = invoke(*args, "--name", "mine/pendulum-small-v3")
    assert r.exit_code == 0, r.output
    assert (minari_path / "mine" / "pendulum-small-v3" / "data" / "main_data.hdf5").is_file()
    assert "valid: minari" in one_error_line(invoke(*args, "--format", "d4rl"))
    assert "namespace/name-vN" in one_error_line(invoke(*args, "--name", "no.version"))
    assert "pendulum/" + NAME in one_error_line(invoke("export", "nope", "--data-dir", root / "d"))


def test_train_from_a_minari_dataset_that_is_not_there_or_of_another_env(exported, minari_path, tmp_path):
    line = one_error_line(invoke("train", "sac", "--dataset", "minari:robustbench/absent-v0", "--results-dir", tmp_path))
    assert "no Minari dataset robustbench/absent-v0" in line and EXPORT_ID in line
    line = one_error_line(invoke("train", "sac", "--env", "cartpole", "--dataset", f"minari:{EXPORT_ID}",
                                 "--results-dir", tmp_path, *QUICK))
    assert "of env 'pendulum'" in line
    assert not (tmp_path / "runs").exists()


def _plain_minari_dataset(dataset_id: str, env_id: str, steps: int = 5):
    """A Minari dataset made with Minari alone, from random actions on Gymnasium env ``env_id``."""
    import gymnasium as gym
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    env = gym.make(env_id)
    env.action_space.seed(0)
    obs, _ = env.reset(seed=0)
    observations, actions, rewards = [obs], [], []
    for _ in range(steps):
        actions.append(env.action_space.sample())
        obs, r, _, _, _ = env.step(actions[-1])
        observations.append(obs)
        rewards.append(r)
    buffer = EpisodeBuffer(observations=np.stack(observations), actions=np.stack(actions), rewards=rewards,
                           terminations=[False] * steps, truncations=[False] * steps)
    with pytest.warns(UserWarning):  # the metadata left out
        minari.create_dataset_from_buffers(dataset_id, [buffer], env=env_id)


def test_a_minari_dataset_of_gymnasium_pendulum_trains_and_one_of_an_unknown_env_needs_env(
        tmp_path, monkeypatch):
    pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    _plain_minari_dataset("plain/pendulum-v0", "Pendulum-v1")
    _plain_minari_dataset("plain/mountaincar-v0", "MountainCarContinuous-v0")
    r = invoke("train", "sac", "--steps", 10, "--eval-episodes", 0, "--dataset", "minari:plain/pendulum-v0",
               "--results-dir", tmp_path / "r", *QUICK)
    assert r.exit_code == 0, r.output
    cfg = json.loads((tmp_path / "r" / "runs" / "pendulum" / "sac_seed0" / "config.json").read_text())
    # an episode ended by neither flag is read as cut short: truncated at its last step
    assert cfg["dataset"]["transitions"] == 5 and cfg["action_low"] == [-2.0]
    line = one_error_line(invoke("train", "sac", "--dataset", "minari:plain/mountaincar-v0", "--results-dir",
                                 tmp_path / "r", *QUICK))
    assert "MountainCarContinuous-v0" in line and "--env" in line and "pendulum (robustbench/pendulum-v0" in line
    line = one_error_line(invoke("train", "sac", "--env", "pendulum", "--dataset", "minari:plain/mountaincar-v0",
                                 "--results-dir", tmp_path / "r", *QUICK))
    assert "observation space" in line and "3-dimensional box of pendulum" in line


def test_minari_episodes_read_back_as_the_suites_transitions(tmp_path, monkeypatch):
    pytest.importorskip("minari")
    from robustbench_rl.minari_datasets import open_dataset

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    _plain_minari_dataset("plain/pendulum-v0", "Pendulum-v1", steps=4)
    ds = open_dataset("minari:plain/pendulum-v0")
    assert ds.manifest["env"] == "pendulum" and len(ds) == 4
    np.testing.assert_array_equal(ds.next_observations[:-1], ds.observations[1:])
    assert ds.truncated.tolist() == [False, False, False, True] and not ds.terminated.any()
    assert ds.observations.dtype == np.float32 and ds.rewards.dtype == np.float32 and ds.actions.shape == (4, 1)


def test_without_the_extra_one_line_names_the_install(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "minari", None)  # import minari raises ImportError
    for args in (["export", NAME, "--data-dir", tmp_path], ["train", "sac", "--dataset", "minari:x/y-v0"]):
        line = one_error_line(invoke(*args))
        assert 'pip install "robustbench-rl[minari]"' in line
