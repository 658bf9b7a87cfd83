"""Fixtures the command-line tests share."""

import pytest
from typer.testing import CliRunner

from robustbench_rl.cli import app


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """A tiny Pendulum dataset of the quick preset (200 behavior steps, 800 transitions), one per test file."""
    root = tmp_path_factory.mktemp("data")
    r = CliRunner().invoke(app, ["gen-data", "pendulum", "--behavior-steps", "200", "--samples", "800", "--data-dir",
                                 str(root), "--preset", "quick", "--no-progress"])
    assert r.exit_code == 0, r.output
    return root
