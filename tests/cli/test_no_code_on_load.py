"""Loading what someone else made never runs code: a pickle payload planted in a run's checkpoint, a
kept model, a training's resume checkpoint, a gen-data checkpoint (in its folder or in the recovery
location; of this format, or a pickle of the format before) or a dataset's behavior policy (its
parameters, or an older dataset's d3rlpy pickle), with checksums to match, as its author would write
them, is refused with one line by every command that reads it, and never runs. A recovery location
that others can write to is refused."""

import hashlib
import io
import json
import os
import pickle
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
def test_a_payload_in_a_policy_file_never_runs(trained, payload, tmp_path):
    """A run kept with its policy.pt alone (a repository of results), the policy planted."""
    r = tmp_path / "r"
    shutil.copytree(trained / "r", r)
    run = r / "runs" / "pendulum" / "sac_seed0"
    (run / "checkpoint.pt").unlink()
    (run / "policy.pt").write_bytes(poisoned(torch.load(run / "policy.pt", weights_only=True)))
    marker = json.loads((run / store.COMPLETE).read_text())
    marker["policy_sha256"] = store.sha256_file(run / "policy.pt")
    (run / store.COMPLETE).write_text(json.dumps(marker))
    out = invoke("sweep", "--env", "pendulum", "--param", "length", "--levels", "1.0", "--episodes", 1,
                 "--results-dir", r, "--workers", 1, *COMMON)
    assert not payload.exists()
    assert out.exit_code == 2 and "policy.pt: not loaded" in out.output and "Traceback" not in out.output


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


# -- the dataset side: gen-data's checkpoints, the behavior policy file, the recovery location -------------
GEN = ["gen-data", "pendulum", "--behavior-steps", 200, "--samples", 800, "--checkpoint-every", 40, *COMMON]
NAME = store.DatasetSpec(env="pendulum", behavior="td3", behavior_steps=200, epsilon=0.5, samples=800, seed=0).name


def interrupted(data_dir, label: str, done: int) -> None:
    """gen-data stopped (Ctrl-C) when the progress of ``label`` reaches ``done``: its checkpoints left."""
    from robustbench_rl.progress import Progress

    update = Progress.update

    def update_or_interrupt(self, n, *args, **kwargs):
        if self.label.startswith(label) and n >= done:
            raise KeyboardInterrupt
        return update(self, n, *args, **kwargs)

    with pytest.MonkeyPatch.context() as m:
        m.setattr(Progress, "update", update_or_interrupt)
        assert invoke(*GEN, "--data-dir", data_dir).exit_code == 130


@pytest.fixture(scope="module")
def checkpointed(tmp_path_factory):
    """Data directories of a gen-data stopped in its behavior training, and in its collection."""
    root = tmp_path_factory.mktemp("checkpointed")
    with pytest.MonkeyPatch.context() as m:
        m.setenv("ROBUSTBENCH_RECOVERY", str(root / "recovery"))
        interrupted(root / "behavior", "behavior", 190)
        interrupted(root / "collect", "collect", 500)
    return root


def poison_checkpoint(folder, stage: str, old_format: bool = False) -> str:
    """The stage's checkpoint in ``folder`` replaced by one that also holds a payload, its metadata's
    hash made to match, as its author would; ``old_format``: a pickle of the format before (1)."""
    meta = json.loads((folder / f"{stage}.json").read_text())
    state = store.load_tensors((folder / meta["file"]).read_bytes())
    (folder / meta["file"]).unlink()
    if old_format:
        raw, meta["format"], meta["file"] = pickle.dumps({**state, "extra": Payload()}), 1, f"{stage}-1.pkl"
    else:
        raw = poisoned(state)
    (folder / meta["file"]).write_bytes(raw)
    meta["sha256"] = hashlib.sha256(raw).hexdigest()
    (folder / f"{stage}.json").write_text(json.dumps(meta))
    return meta["file"]


def warnings_of(out) -> list[str]:
    return [ln for ln in out.output.splitlines() if ln.startswith("warning:")]
def reference_hashes(trained) -> dict:
    """The SHA-256s of the uninterrupted generation (the ``trained`` fixture's, same settings)."""
    return json.loads((trained / "d" / "pendulum" / NAME / "manifest.json").read_text())["sha256"]


@pytest.mark.slow
def test_a_payload_in_a_gen_data_checkpoint_never_runs(trained, checkpointed, payload, tmp_path):
    d = tmp_path / "d"
    shutil.copytree(checkpointed / "behavior", d)
    resume = store.dataset_resume_dir(d, "pendulum", NAME)
    planted = poison_checkpoint(resume, "behavior")
    status = invoke("status", "--data-dir", d, "--results-dir", tmp_path / "r")
    assert status.exit_code == 0 and "Traceback" not in status.output, status.output
    out = invoke(*GEN, "--data-dir", d)
    assert not payload.exists()
    assert out.exit_code == 0 and "Traceback" not in out.output, out.output
    (line,) = warnings_of(out)
    assert f"{planted}: not loaded" in line and "the behavior training starts over" in line
    assert json.loads((d / "pendulum" / NAME / "manifest.json").read_text())["sha256"] == reference_hashes(trained)


@pytest.mark.slow
def test_a_payload_in_the_recovery_location_or_an_old_pickled_checkpoint_never_runs(trained, checkpointed,
                                                                                    payload, tmp_path):
    """The collection's checkpoints in the recovery location: the behavior training's of the format
    before (a pickle, never read), the collection's with a payload."""
    d = tmp_path / "d"
    shutil.copytree(checkpointed / "collect", d)
    resume = store.dataset_resume_dir(d, "pendulum", NAME)
    recovery = store.recovery_path(resume)
    shutil.move(resume, recovery)
    poison_checkpoint(recovery, "behavior", old_format=True)
    planted = poison_checkpoint(recovery, "collect")
    status = invoke("status", "--data-dir", d, "--results-dir", tmp_path / "r")
    assert status.exit_code == 0 and "Traceback" not in status.output, status.output
    out = invoke(*GEN, "--data-dir", d)
    assert not payload.exists()
    assert out.exit_code == 0 and "Traceback" not in out.output, out.output
    old, collect = warnings_of(out)
    assert "behavior.json: a checkpoint of an older version (a pickle, which this suite never loads)" in old
    assert f"{recovery / planted}: not loaded" in collect and "the collection starts over" in collect
    assert json.loads((d / "pendulum" / NAME / "manifest.json").read_text())["sha256"] == reference_hashes(trained)


@pytest.fixture(scope="module")
def swept(trained):
    """The ``trained`` fixture's run swept (one level, one episode): a report measures its references."""
    out = invoke("sweep", "--env", "pendulum", "--param", "length", "--levels", "1.0", "--episodes", 1,
                 "--results-dir", trained / "r", "--workers", 1, *COMMON)
    assert out.exit_code == 0, out.output
    return trained


def old_dataset(ds, d3: bytes) -> None:
    """``ds`` made a dataset of the versions before: ``behavior_policy.d3`` (``d3``) in place of
    behavior_policy.pt, hashed in the manifest."""
    manifest = json.loads((ds / "manifest.json").read_text())
    (ds / "behavior_policy.pt").unlink()
    del manifest["sha256"]["behavior_policy.pt"], manifest["behavior_policy"]
    (ds / "behavior_policy.d3").write_bytes(d3)
    manifest["sha256"]["behavior_policy.d3"] = hashlib.sha256(d3).hexdigest()
    manifest.pop(store.SEAL, None)  # those versions wrote no seal
    (ds / "manifest.json").write_text(json.dumps(manifest))


def measuring(swept, d, r, tmp_path):
    """The commands that read the behavior policy of the dataset under ``d`` (its references), and a
    ``train --dry-run`` from it, which reads its arrays only."""
    ds = d / "pendulum" / NAME
    return [["report", "--results-dir", r, "--data-dir", d, "--preset", "quick"],
            ["export", ds, "--episodes", 1, "--results-dir", r, "--preset", "quick"],
            ["train", "sac", "--steps", 20, "--dataset", ds, "--results-dir", tmp_path / "r2", "--dry-run", *COMMON]]


def copies(swept, tmp_path):
    d, r = tmp_path / "d", tmp_path / "r"
    shutil.copytree(swept / "d", d)
    shutil.copytree(swept / "r", r)
    shutil.rmtree(r / "references", ignore_errors=True)  # measured again
    for path in (r / "runs").glob("*/*/config.json"):  # trained on the copy
        cfg = json.loads(path.read_text())
        cfg["dataset"]["path"] = str(d / "pendulum" / cfg["dataset"]["name"])
        path.write_text(json.dumps(cfg))
        marker = json.loads((path.parent / store.COMPLETE).read_text())  # as a run trained there records it
        marker["config_sha256"] = store.sha256_file(path)
        (path.parent / store.COMPLETE).write_text(json.dumps(marker))
    return d, r, d / "pendulum" / NAME


@pytest.mark.slow
@pytest.mark.parametrize("planted", ["parameters", "old pickle", "old pickle, payload in its model"])
def test_a_payload_in_the_behavior_policy_never_runs(swept, payload, planted, tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    d, r, ds = copies(swept, tmp_path)
    model = (ds / "behavior_policy.pt").read_bytes()
    if planted == "parameters":
        raw = poisoned(store.load_tensors(model))
        (ds / "behavior_policy.pt").write_bytes(raw)
        manifest = json.loads((ds / "manifest.json").read_text())
        manifest["sha256"]["behavior_policy.pt"] = hashlib.sha256(raw).hexdigest()
        (ds / "manifest.json").write_text(json.dumps(store.sealed(manifest)))  # as the file's author would
        why = "behavior_policy.pt: not loaded: it holds more than tensors and plain data"
    else:
        config = json.dumps(json.loads((ds / "manifest.json").read_text())["behavior_policy"]["d3rlpy_config"])
        if planted == "old pickle":  # d3rlpy's dict and one more entry
            d3 = pickle.dumps({"torch": model, "config": config, "version": "2.8.1", "extra": Payload()})
            why = "behavior_policy.d3: not loaded: not d3rlpy's plain behavior policy file"
        else:  # d3rlpy's dict exactly, the payload in its torch bytes
            d3 = pickle.dumps({"torch": poisoned(store.load_tensors(model)), "config": config, "version": "2.8.1"})
            why = "behavior_policy.d3: not loaded: it holds more than tensors and plain data"
        old_dataset(ds, d3)
    for args in measuring(swept, d, r, tmp_path):
        out = invoke(*args)
        assert not payload.exists(), args
        assert "Traceback" not in out.output, (args, out.output)
        if args[0] == "train":
            assert out.exit_code == 0, out.output
            continue
        lines = [ln for ln in out.output.splitlines() if why in ln]
        assert len(lines) == 1, (args, out.output)
        assert out.exit_code == (0 if args[0] == "report" else 2), (args, out.output)  # report: a note, no score
        assert "regenerate the dataset (robustbench gen-data pendulum --behavior td3 --behavior-steps 200" in lines[0]


@pytest.mark.slow
def test_an_old_datasets_d3rlpy_file_gives_the_references_of_its_policy_without_being_unpickled(
        swept, tmp_path, monkeypatch):
    """d3rlpy's own ``save_learnable`` file of a dataset of the versions before: read by its opcodes,
    the dataset left as it is, the same references as the policy's parameters give."""
    from robustbench_rl import behavior_policy, references

    d, r, ds = copies(swept, tmp_path)
    manifest = json.loads((ds / "manifest.json").read_text())
    policy = behavior_policy.load(ds, manifest)
    fresh = references.measure("pendulum", ds, 2)
    policy.save(str(tmp_path / "saved.d3"))  # d3rlpy's writer
    old_dataset(ds, (tmp_path / "saved.d3").read_bytes())
    before = {p.name: p.read_bytes() for p in ds.iterdir()}
    monkeypatch.setattr(pickle, "loads", None)  # nothing unpickles it
    monkeypatch.setattr(pickle, "load", None)
    monkeypatch.setattr(pickle, "Unpickler", None)
    old = references.measure("pendulum", ds, 2)
    assert {p.name: p.read_bytes() for p in ds.iterdir()} == before
    assert old["behavior"] == fresh["behavior"] and old["random"] == fresh["random"]
    assert old["behavior_sha256"] == json.loads((ds / "manifest.json").read_text())["sha256"]["behavior_policy.d3"]
    monkeypatch.undo()
    out = invoke("report", "--results-dir", r, "--data-dir", d, "--preset", "quick")
    assert out.exit_code == 0 and "no references" not in out.output, out.output


@pytest.mark.parametrize("problem", ["mode 0777", "another user's"])
def test_a_recovery_location_that_is_not_the_users_alone_is_refused(trained, problem, tmp_path, monkeypatch):
    recovery = tmp_path / "recovery"
    recovery.mkdir()
    monkeypatch.setenv("ROBUSTBENCH_RECOVERY", str(recovery))
    if problem == "mode 0777":
        os.chmod(recovery, 0o777)
        why = "writable by group or others (mode 0777)"
    else:
        uid = os.getuid()
        monkeypatch.setattr(os, "getuid", lambda: uid + 1)
        why = f"owned by another user (uid {uid})"
    d, r = trained / "d", trained / "r"
    for args in (["status", "--data-dir", d, "--results-dir", r], [*GEN, "--data-dir", d, "--dry-run", "--force"],
                 ["train", "sac", "--steps", 20, "--data-dir", d, "--results-dir", r, "--dry-run", "--force",
                  *COMMON]):
        out = invoke(*args)
        assert out.exit_code == 2, (args, out.output)
        (line,) = [ln for ln in out.stderr.splitlines() if ln.strip()]
        assert f"recovery location {recovery}: {why}" in line, (args, line)


def test_the_recovery_location_is_made_the_users_alone(tmp_path, monkeypatch):
    monkeypatch.delenv("ROBUSTBENCH_RECOVERY", raising=False)
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    old = os.umask(0o022)
    try:
        path = store.recovery_path(tmp_path / "runs" / ".resume-x.pt")
    finally:
        os.umask(old)
    root = tmp_path / "state" / "robustbench" / "recovery"
    assert path.parent.parent == root and (os.stat(root).st_mode & 0o777) == 0o700
