"""A dataset kept as its recipe (manifest and behavior policy, no arrays) is written again by gen-data."""

import json
import shutil

import pytest
from typer.testing import CliRunner

from robustbench_rl import store
from robustbench_rl.cli import app
from robustbench_rl.datasets import ARRAYS, is_recipe, load_dataset

from tests.cli.test_gen_data_resume import interrupt_at

runner = CliRunner()
TINY = ["--behavior-steps", "300", "--samples", "800", "--preset", "quick", "--no-progress"]


def gen_data(data_dir, *extra):
    return runner.invoke(app, ["gen-data", "pendulum", *TINY, "--data-dir", str(data_dir), *extra])


@pytest.fixture(scope="module", params=[("td3", "project"), ("sac", "authors")], ids=["td3-project", "sac-authors"])
def made(request, tmp_path_factory):
    behavior, protocol = request.param
    root = tmp_path_factory.mktemp(f"{behavior}_{protocol}")
    r = gen_data(root, "--behavior", behavior, "--protocol", protocol)
    assert r.exit_code == 0, r.output
    path = store.dataset_dir(root, "pendulum", store.DatasetSpec(env="pendulum", behavior=behavior, behavior_steps=300, epsilon=0.5, samples=800, seed=0, protocol=protocol).name)
    return path, ["--behavior", behavior, "--protocol", protocol]


def recipe_of(path, data_dir):
    """The dataset's manifest and behavior policy alone, under ``data_dir`` (what a repository keeps)."""
    target = data_dir / "pendulum" / path.name
    target.mkdir(parents=True)
    for name in ("manifest.json", "behavior_policy.pt"):
        shutil.copyfile(path / name, target / name)
    return target


@pytest.mark.slow
def test_the_recipe_gives_the_same_arrays_bit_for_bit(made, tmp_path):
    path, args = made
    recipe = recipe_of(path, tmp_path)
    assert is_recipe(recipe) and not is_recipe(path)
    r = runner.invoke(app, ["train", "sac", "--preset", "quick", "--steps", "2", "--dataset", str(recipe),
                            "--results-dir", str(tmp_path / "results"), "--no-progress"])
    assert r.exit_code == 2
    (line,) = r.output.strip().splitlines()
    assert "only its recipe" in line and "robustbench gen-data pendulum" in line and "--force" not in line
    r = gen_data(tmp_path, *args, "--dry-run")
    assert r.exit_code == 0 and "its recipe only, the arrays would be rebuilt" in r.output
    r = runner.invoke(app, ["status", "--data-dir", str(tmp_path), "--results-dir", str(tmp_path / "results")])
    assert r.exit_code == 0, r.output
    (line,) = [ln for ln in r.output.splitlines() if path.name in ln and "recipe only" in ln]
    assert "its gen-data writes them again; estimate" in line
    (todo,) = [ln for ln in r.output.splitlines() if "from its recipe" in ln]
    assert "robustbench gen-data pendulum" in todo and f"--data-dir {tmp_path}" in todo
    assert not (recipe / "observations.npy").exists()
    r = gen_data(tmp_path, *args)
    assert r.exit_code == 0, r.output
    assert "rebuilt: every array's SHA-256 is the recipe's" in r.output
    for k in ARRAYS:
        assert (recipe / f"{k}.npy").read_bytes() == (path / f"{k}.npy").read_bytes()
    assert (recipe / "manifest.json").read_bytes() == (path / "manifest.json").read_bytes()
    load_dataset(recipe)
    assert not store.dataset_resume_dir(tmp_path, "pendulum", path.name).exists()
    r = gen_data(tmp_path, *args)  # now a dataset: verified and skipped
    assert r.exit_code == 0 and "skip (exists, verified)" in r.output


@pytest.mark.slow
def test_an_interrupted_rebuild_resumes(made, tmp_path, monkeypatch):
    path, args = made
    recipe = recipe_of(path, tmp_path)
    with monkeypatch.context() as m:
        interrupt_at(m, "collect", 500)
        r = gen_data(tmp_path, *args, "--checkpoint-every", "40")
    assert r.exit_code == 130
    assert is_recipe(recipe)
    r = gen_data(tmp_path, *args, "--checkpoint-every", "40")
    assert r.exit_code == 0, r.output
    assert "resume: collection from 480 transitions" in r.output
    for k in ARRAYS:
        assert (recipe / f"{k}.npy").read_bytes() == (path / f"{k}.npy").read_bytes()


@pytest.mark.slow
def test_other_bytes_are_recorded_not_passed_off_as_the_recipe(made, tmp_path):
    """As on a CPU kind whose kernels round otherwise: the rebuilt arrays are this machine's, and the
    manifest says so."""
    path, args = made
    recipe = recipe_of(path, tmp_path)
    manifest = json.loads((recipe / "manifest.json").read_text())
    planted = "0" * 64
    manifest["sha256"]["observations.npy"] = planted
    (recipe / "manifest.json").write_text(json.dumps(store.sealed(manifest)))  # as that machine wrote it
    r = gen_data(tmp_path, *args)
    assert r.exit_code == 0, r.output
    assert "differ from its recipe's (observations.npy)" in r.output
    rebuilt = load_dataset(recipe).manifest
    assert rebuilt["rebuilt"]["differ"] == ["observations.npy"]
    assert rebuilt["rebuilt"]["recipe_sha256"]["observations.npy"] == planted
    assert rebuilt["sha256"]["observations.npy"] == store.sha256_file(path / "observations.npy")
    assert rebuilt["rebuilt"]["determinism"]["cpu"]
