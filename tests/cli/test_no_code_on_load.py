"""Loading what someone else made never runs code: a pickle payload planted in a run's checkpoint, a
kept model or a training's resume checkpoint (with checksums to match, as its author would write
them) is refused with one line by every command that reads it, and never runs."""

import io
import json
import os
import shutil

import pytest
import torch
from typer.testing import CliRunner

from robustbench_rl import store
from robustbench_rl.cli import app

runner = CliRunner()
COMMON = ["--preset", "quick", "--no-progress"]


class Payload:
    """Unpickled, it creates the file named by ``ROBUSTBENCH_TEST_PAYLOAD``."""

    def __reduce__(self):
        return (open, (os.environ["ROBUSTBENCH_TEST_PAYLOAD"], "w"))


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("payload")
    out = invoke("gen-data", "pendulum", "--behavior-steps", 200, "--samples", 800, "--data-dir", root / "d", *COMMON)
    assert out.exit_code == 0, out.output
    out = invoke("train", "sac", "--steps", 20, "--eval-every", 10, "--eval-episodes", 1, "--keep-checkpoints",
                 "--data-dir", root / "d", "--results-dir", root / "r", *COMMON)
    assert out.exit_code == 0, out.output
    return root


@pytest.fixture
def payload(tmp_path, monkeypatch):
    marker = tmp_path / "PAYLOAD_RAN"
    monkeypatch.setenv("ROBUSTBENCH_TEST_PAYLOAD", str(marker))
    monkeypatch.setenv("ROBUSTBENCH_RECOVERY", str(tmp_path / "recovery"))
    return marker


def poisoned(state) -> bytes:
    buf = io.BytesIO()
    torch.save({**state, "extra": Payload()}, buf)
    return buf.getvalue()


def rehash(run, name, step=None):
    """The run's COMPLETE marker made to match the planted file, as the file's author would."""
    marker = json.loads((run / store.COMPLETE).read_text())
    if step is None:
        marker["checkpoint_sha256"] = store.sha256_file(run / name)
    else:
        marker["kept_checkpoints"][str(step)] = store.sha256_file(run / name)
    (run / store.COMPLETE).write_text(json.dumps(marker))


@pytest.mark.slow
def test_a_payload_in_a_checkpoint_never_runs(trained, payload, tmp_path):
    r = tmp_path / "r"
    shutil.copytree(trained / "r", r)
    run = r / "runs" / "pendulum" / "sac_seed0"
    (run / "checkpoint.pt").write_bytes(poisoned(torch.load(run / "checkpoint.pt", weights_only=True)))
    rehash(run, "checkpoint.pt")
    out = invoke("sweep", "--env", "pendulum", "--param", "length", "--levels", "1.0", "--episodes", 1,
                 "--results-dir", r, "--workers", 1, *COMMON)
    assert not payload.exists()
    assert out.exit_code == 2 and "checkpoint.pt: not loaded" in out.output and "Traceback" not in out.output
    # a kept model too, through sweep --select
    ckpt = run / "checkpoints" / "step_10.pt"
    ckpt.write_bytes(poisoned(torch.load(ckpt, weights_only=True)))
    rehash(run, "checkpoints/step_10.pt", step=10)
    out = invoke("sweep", "--env", "pendulum", "--param", "length", "--levels", "1.0", "--episodes", 1,
                 "--select", "best-nominal:1", "--results-dir", r, "--workers", 1, *COMMON)
    assert not payload.exists()
    assert out.exit_code == 2 and "step_10.pt: not loaded" in out.output and "Traceback" not in out.output


@pytest.mark.slow
def test_a_payload_in_a_resume_checkpoint_never_runs(trained, payload, tmp_path):
    r = tmp_path / "r"
    run = r / "runs" / "pendulum" / "sac_seed3"
    train = ["train", "sac", "--seed", 3, "--steps", 20, "--data-dir", trained / "d", "--results-dir", r, *COMMON]
    resume = store.resume_path([run])
    resume.parent.mkdir(parents=True)
    state = {"fingerprint": {}, "step": 5, "rngs": {}, "payload": Payload()}
    buf = io.BytesIO()
    torch.save(state, buf)
    store.atomic_write_checked(resume, buf.getvalue())  # with its checksum, as the suite writes one
    recovery = store.recovery_path(resume)
    recovery.parent.mkdir(parents=True, exist_ok=True)
    store.atomic_write_checked(recovery, buf.getvalue())
    for args in (["status", "--results-dir", r, "--data-dir", trained / "d"], [*train, "--dry-run"], train):
        out = invoke(*args)
        assert not payload.exists(), args
        assert "Traceback" not in out.output and out.exit_code == 0, (args, out.output)
    assert store.is_complete(run)  # trained from step 0, the planted file not used
