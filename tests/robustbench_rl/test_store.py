"""Crash safety of the store: atomic writes, staged directories, verified checkpoints."""

import json
import os
import signal
import subprocess
import sys

import pytest

from robustbench_rl import store


def test_atomic_write_never_shows_a_partial_file(tmp_path):
    target = tmp_path / "out.json"
    seen = []

    def write(p):
        p.write_text('{"half": ')
        seen.append(target.exists())  # mid-write the target is not there yet
        p.write_text('{"half": 1}')

    store.atomic_write(target, write)
    assert seen == [False] and json.loads(target.read_text()) == {"half": 1}

    def crash(p):
        p.write_text('{"broken')
        raise RuntimeError("killed mid-write")

    with pytest.raises(RuntimeError):
        store.atomic_write(target, crash)
    assert json.loads(target.read_text()) == {"half": 1}  # the old file is intact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]  # and no temp file is left


def test_a_writer_killed_with_sigkill_leaves_the_old_file_and_only_a_temp_file(tmp_path):
    target = tmp_path / "out.txt"
    store.atomic_write_text(target, "old")
    code = (f"import os, signal; from robustbench_rl import store\n"
            f"def w(p):\n    p.write_text('new but partial')\n    os.kill(os.getpid(), signal.SIGKILL)\n"
            f"store.atomic_write({str(target)!r}, w)\n")
    proc = subprocess.run([sys.executable, "-c", code])
    assert proc.returncode == -signal.SIGKILL
    assert target.read_text() == "old"
    leftovers = [p.name for p in tmp_path.iterdir() if p.name != "out.txt"]
    assert all(n.startswith(".out.txt.") and n.endswith(".tmp") for n in leftovers)  # never read as data


def test_staging_dir_is_renamed_into_place_only_when_complete(tmp_path):
    final = tmp_path / "runs" / "env" / "sac_seed0"
    with pytest.raises(RuntimeError):
        with store.staging_dir(final) as tmp:
            (tmp / "checkpoint.pt").write_bytes(b"x")
            raise RuntimeError("killed")
    assert not final.exists() and not store.is_complete(final)
    with store.staging_dir(final) as tmp:
        (tmp / "checkpoint.pt").write_bytes(b"abc")
        store.atomic_write_json(tmp / store.COMPLETE, {"checkpoint_sha256": store.sha256_file(tmp / "checkpoint.pt")})
    assert store.is_complete(final) and store.verify_checkpoint(final) == final / "checkpoint.pt"
    assert os.listdir(final.parent) == ["sac_seed0"]


def test_a_corrupt_checkpoint_is_refused_by_checksum(tmp_path):
    run = tmp_path / "runs" / "pendulum" / "sac_seed0"
    run.mkdir(parents=True)
    (run / "checkpoint.pt").write_bytes(b"weights")
    store.atomic_write_json(run / store.COMPLETE, {"checkpoint_sha256": store.sha256_file(run / "checkpoint.pt")})
    raw = bytearray((run / "checkpoint.pt").read_bytes())
    raw[0] ^= 0x01
    (run / "checkpoint.pt").write_bytes(bytes(raw))
    with pytest.raises(store.StoreError, match="checkpoint.pt: checksum mismatch"):
        store.verify_checkpoint(run)


@pytest.mark.parametrize("mask, file_mode, dir_mode", [(0o022, 0o644, 0o755), (0o077, 0o600, 0o700), (0o002, 0o664, 0o775)])
def test_written_files_and_directories_follow_the_umask(tmp_path, mask, file_mode, dir_mode):
    old = os.umask(mask)
    try:
        store.atomic_write_text(tmp_path / "a.txt", "x")
        store.atomic_write_json(tmp_path / "sub" / "b.json", {"k": 1})
        with store.staging_dir(tmp_path / "run") as d:
            (d / "inside.txt").write_text("y")
        plain = tmp_path / "plain.txt"
        plain.write_text("z")  # what an ordinary write gives under this umask
    finally:
        os.umask(old)
    assert (plain.stat().st_mode & 0o777) == file_mode
    for f in (tmp_path / "a.txt", tmp_path / "sub" / "b.json", tmp_path / "run" / "inside.txt"):
        assert (f.stat().st_mode & 0o777) == file_mode, f
    assert ((tmp_path / "run").stat().st_mode & 0o777) == dir_mode


# every preset's dataset name, as the datasets made before DatasetSpec are named on disk
PRESET_DATASETS = {
    ("paper", "pendulum"): "td350000_eps0.5_n1000000_seed0_authors",
    ("paper", "cartpole"): "sac500000_eps0.5_n1000000_seed0_authors",
    ("paper", "lunarlander"): "td3300000_eps0.5_n1000000_seed0_authors",
    ("paper", "reacher"): "td31000000_eps0.3_n1000000_seed0_authors",
    ("paper", "halfcheetah"): "td31000000_eps0.3_n1000000_seed0_authors",
    ("quick", "pendulum"): "td310000_eps0.5_n50000_seed0",
    ("quick", "cartpole"): "sac10000_eps0.5_n50000_seed0",
}


def test_a_dataset_spec_names_the_datasets_on_disk(tmp_path):
    from robustbench_rl.presets import PRESETS

    for (preset, env), name in PRESET_DATASETS.items():
        spec = store.DatasetSpec.of_preset(env, PRESETS[preset][env])
        assert spec.name == name
        assert spec.path(tmp_path) == tmp_path / env / name
        assert spec.resume_dir(tmp_path) == tmp_path / env / f".{name}.resume"
    spec = store.DatasetSpec(env="pendulum", behavior="sac", behavior_steps=300, epsilon=0.25, samples=800, seed=7)
    assert spec.name == "sac300_eps0.25_n800_seed7"  # the suite's own protocol adds nothing
    with pytest.raises(TypeError):  # keywords only: no two orders of six numbers
        store.DatasetSpec("pendulum", "sac", 300, 0.25, 800, 7)


def test_a_job_file_name_parses_back_and_other_names_do_not():
    key = store.job_key("sac_train_precision=float32_seed0@fqe-5000", "obs_noise", 0.05, 50)
    assert key == "sac_train_precision=float32_seed0@fqe-5000__obs_noise=0.05__ep50"
    assert store.parse_job_key(key) == ("sac_train_precision=float32_seed0@fqe-5000", "obs_noise", 0.05, 50)
    for other in ("sac_seed0", "a__b__c", "a__length=x__ep5", "a__length=1.0__e5", "a__length=1.0__epx"):
        assert store.parse_job_key(other) is None, other


LAYOUT = ("manifest.json", "config.json", "metrics.csv", "evaluation.json", "training_time.json",
          "provenance.json", "behavior_policy.pt", "DATASET.md", "checkpoints", ".resume-*.pt", ".jobs", "COMPLETE",
          "DIVERGED", "checkpoint.pt", "policy.pt")


def test_the_store_alone_names_the_files_of_runs_datasets_and_sweeps():
    import re
    from pathlib import Path

    import robustbench_rl
    import robustbench_rl.algorithms

    root = Path(robustbench_rl.__file__).parent
    found = []
    for path in sorted(root.glob("*.py")) + sorted(Path(robustbench_rl.algorithms.__file__).parent.glob("*.py")):
        if path.name == "store.py":
            continue
        text = path.read_text(encoding="utf-8")
        for name in LAYOUT:
            for m in re.finditer(rf"[\"']{re.escape(name)}[\"']", text):
                found.append(f"{path.name}:{text[:m.start()].count(chr(10)) + 1}: {name}")
        for m in re.finditer(r"[\"'](sweeps|references|selection|experiments)[\"']\s*/|/\s*[\"'](sweeps|references|selection|experiments)[\"']", text):
            found.append(f"{path.name}:{text[:m.start()].count(chr(10)) + 1}: {m.group(0)}")
    assert not found, "layout names outside store.py:\n" + "\n".join(found)
