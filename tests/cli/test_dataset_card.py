"""A dataset's card, DATASET.md: gen-data writes it, `robustbench card` writes it again, and its numbers
are the arrays', the manifest's and the references' own."""

import re
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from robustbench_rl import references, store
from robustbench_rl.cli import app
from robustbench_rl.datasets import load_dataset

runner = CliRunner()
TINY = ["--behavior-steps", "300", "--samples", "800", "--preset", "quick", "--no-progress"]
NAME = store.DatasetSpec(env="pendulum", behavior="td3", behavior_steps=300, epsilon=0.5, samples=800, seed=0, protocol="project").name
AUTHORS = store.DatasetSpec(env="pendulum", behavior="sac", behavior_steps=300, epsilon=0.5, samples=800, seed=0, protocol="authors").name


def gen_data(data_dir, *extra):
    return runner.invoke(app, ["gen-data", "pendulum", *TINY, "--data-dir", str(data_dir), *extra])


def one_error_line(out) -> str:
    lines = out.stderr.strip().splitlines()
    assert out.exit_code == 2 and len(lines) == 1 and lines[0].startswith("Error: "), out.output
    return lines[0]


def table_row(card: str, first_cell: str, header: str = "") -> list[str]:
    """The cells of the row that starts with ``first_cell`` in the card's table whose header line
    starts with ``header``."""
    rows, table = [], None
    for line in card.splitlines():
        if not line.startswith("|"):
            table = None
        elif table is None:
            table = line
        elif table.startswith(f"| {header}") and line.startswith(f"| {first_cell} |"):
            rows.append(line)
    (row,) = rows
    return [c.strip() for c in row.strip("|").split("|")]


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    root = tmp_path_factory.mktemp("card")
    r = gen_data(root)
    assert r.exit_code == 0, r.output
    path = store.dataset_dir(root, "pendulum", NAME)
    assert f"card: {path / 'DATASET.md'}" in r.output
    return path, (path / "DATASET.md").read_text(encoding="utf-8")


def test_the_card_holds_the_arrays_numbers_and_the_manifests_hashes(made):
    path, card = made
    ds = load_dataset(path)
    ends = np.flatnonzero(ds.terminated | ds.truncated)
    returns = [float(ds.rewards[a:b + 1].astype(np.float64).sum()) for a, b in zip(np.r_[0, ends[:-1] + 1], ends)]
    assert len(returns) == 16  # 16 streams of 50 transitions, each cut short
    episodes, mean, std, low, q25, median, q75, high = table_row(card, "16")
    assert (mean, std, low, high) == tuple(f"{x:.2f}" for x in (np.mean(returns), np.std(returns), min(returns),
                                                                  max(returns)))
    assert (q25, median, q75) == tuple(f"{x:.2f}" for x in np.percentile(returns, [25, 50, 75]))
    _, env_range, a_min, a_max, share, _ = table_row(card, "0", "action dim")
    assert env_range == "[-2, 2]"
    assert (a_min, a_max) == (f"{ds.actions[:, 0].min():.3f}", f"{ds.actions[:, 0].max():.3f}")
    for name, digest in ds.manifest["sha256"].items():
        assert table_row(card, name) == [name, f"`{digest}`"]
    assert len(re.findall(r"^\| \S+\.(npy|pt) \|", card, flags=re.M)) == len(ds.manifest["sha256"]) == 7
    assert "| transitions | 800 |" in card and "| terminated | 0 |" in card and "| truncated | 16 |" in card
    assert "| length | 1 |" in card and "| gravity | 10 |" in card  # the registry's nominal values
    assert "update_start_step 60" in card and "gamma 0.99" in card and "suite engine" in card
    assert "--behavior-steps 300 --samples 800 --epsilon 0.5 --seed 0 --protocol project --force" in card
    assert str(path.parent) not in card  # no path of this machine: the card is the dataset's
    assert "DATASET.md" not in ds.manifest["sha256"]  # the manifest and its hashes stay as they were


def test_the_references_are_the_ones_the_report_measures(made):
    path, card = made
    refs = references.measure("pendulum", path, 10)  # the quick preset's episodes
    for score, key in ((0, "random"), (100, "behavior")):
        cells = table_row(card, str(score), "normalized")
        assert cells[2:] == [f"{refs[key]['return_mean']:.2f}", f"{refs[key]['return_std']:.2f}", "10"]
    assert (f"| final return | {refs['behavior']['return_mean']:.2f} ± {refs['behavior']['return_std']:.2f}"
            in card)


@pytest.mark.slow
def test_the_same_settings_twice_and_the_recipe_rebuilt_give_the_same_card(made, tmp_path):
    path, card = made
    r = gen_data(tmp_path / "again")
    assert r.exit_code == 0, r.output
    assert (tmp_path / "again" / "pendulum" / NAME / "DATASET.md").read_text(encoding="utf-8") == card
    recipe = tmp_path / "recipe" / "pendulum" / NAME
    recipe.mkdir(parents=True)
    for name in ("manifest.json", "behavior_policy.pt"):
        shutil.copyfile(path / name, recipe / name)
    line = one_error_line(runner.invoke(app, ["card", str(recipe)]))
    assert "only its recipe" in line and "robustbench gen-data pendulum" in line and "its card" in line
    r = gen_data(tmp_path / "recipe")
    assert r.exit_code == 0 and "rebuilt: every array's SHA-256 is the recipe's" in r.output, r.output
    assert (recipe / "DATASET.md").read_bytes() == (path / "DATASET.md").read_bytes()


def test_card_writes_the_card_again_and_gen_data_writes_a_missing_one(made, tmp_path):
    path, card = made
    copy = tmp_path / "pendulum" / NAME
    shutil.copytree(path, copy)
    (copy / "DATASET.md").unlink()
    r = runner.invoke(app, ["card", NAME, "--data-dir", str(tmp_path), "--preset", "quick"])
    assert r.exit_code == 0, r.output
    assert (copy / "DATASET.md").read_text(encoding="utf-8") == card
    (copy / "DATASET.md").unlink()
    r = gen_data(tmp_path)
    assert r.exit_code == 0 and "skip (exists, verified)" in r.output, r.output
    assert (copy / "DATASET.md").read_text(encoding="utf-8") == card
    r = runner.invoke(app, ["card", str(copy), "--episodes", "3"])
    assert r.exit_code == 0, r.output
    assert "| 100 | the behavior policy" in (copy / "DATASET.md").read_text() and (copy / "DATASET.md").read_text() != card


def test_a_path_that_is_not_a_dataset_is_one_line(tmp_path):
    (tmp_path / "empty").mkdir()
    for target in (tmp_path / "empty", tmp_path / "absent"):
        line = one_error_line(runner.invoke(app, ["card", str(target), "--data-dir", str(tmp_path)]))
        assert f"no dataset at '{target}'" in line and "expected a dataset directory" in line
    assert not list(tmp_path.rglob("DATASET.md"))


@pytest.mark.slow
def test_the_authors_protocol_card_says_which_part_of_the_action_box_the_policy_reaches(tmp_path):
    r = gen_data(tmp_path, "--behavior", "sac", "--protocol", "authors", "--epsilon", "0")
    assert r.exit_code == 0, r.output
    path = store.dataset_dir(tmp_path, "pendulum", store.DatasetSpec(env="pendulum", behavior="sac", behavior_steps=300, epsilon=0.0, samples=800, seed=0, protocol="authors").name)
    card, ds = (path / "DATASET.md").read_text(encoding="utf-8"), load_dataset(path)
    assert np.abs(ds.actions).max() <= 1.0  # epsilon 0: the policy's own actions only
    _, env_range, a_min, a_max, share, sparse = table_row(card, "0", "action dim")
    assert env_range == "[-2, 2]" and share == f"{(float(ds.actions.max()) - float(ds.actions.min())) / 4:.0%}"
    counts, _ = np.histogram(ds.actions[:, 0], bins=10, range=(-2, 2))
    assert counts[0] == counts[1] == counts[-1] == counts[-2] == 0  # the policy never leaves [-1.2, 1.2]
    empty = [-2 + 0.4 * k for k in range(10) if counts[k] < 8]  # under 1% of 800
    named = [tuple(float(x) for x in part.strip("[]").split(", ")) for part in sparse.split("], [")]
    assert named[0][0] == -2 and named[-1][1] == 2
    covered = [lo for lo, hi in named for lo in np.arange(lo, hi - 1e-9, 0.4)]  # the tenths each part spans
    np.testing.assert_allclose(covered, empty)
    assert "0.0% of the actions lie outside [-1, 1]" in card
