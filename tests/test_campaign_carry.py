"""tools/campaign/carry.py: resume checkpoints split into parts under 5 MB and joined back byte for byte."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

import robustbench_rl

ROOT = Path(robustbench_rl.__file__).resolve().parents[1]
TOOL = ROOT / "tools" / "campaign" / "carry.py"


def carry(*args):
    return subprocess.run([sys.executable, str(TOOL), *map(str, args)], capture_output=True, text=True, timeout=120)


def test_pack_splits_resume_checkpoints_and_unpack_joins_them(tmp_path):
    rng = np.random.default_rng(0)
    stage = tmp_path / "datasets" / "cartpole" / ".sac500000_eps0.5_n1000000_seed0_authors.resume" / "behavior-48100.pt"
    job = tmp_path / "results" / "runs" / "cartpole" / ".resume-0123456789abcdef0123.pt"
    small = tmp_path / "results" / "runs" / "cartpole" / ".resume-small.pt"
    other = tmp_path / "results" / "runs" / "cartpole" / "sac_seed0" / "checkpoint.pt"  # not a resume file
    contents = {stage: rng.bytes(9 * 2**20 + 17), job: rng.bytes(5 * 2**20), small: rng.bytes(1000),
                other: rng.bytes(6 * 2**20)}
    for path, data in contents.items():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
    out = carry("pack", tmp_path)
    assert out.returncode == 0, out.stderr
    assert not stage.exists() and not job.exists() and small.exists() and other.exists()
    parts = sorted(stage.parent.glob(stage.name + ".part[0-9]*"))
    assert [p.name[-3:] for p in parts] == ["000", "001", "002"]
    assert all(p.stat().st_size <= 4 * 2**20 for p in parts)
    assert json.loads((stage.parent / (stage.name + ".parts.json")).read_text())["bytes"] == 9 * 2**20 + 17
    out = carry("unpack", tmp_path)
    assert out.returncode == 0, out.stderr
    for path, data in contents.items():
        assert path.read_bytes() == data
    assert not list(tmp_path.rglob("*.part*")) and not list(tmp_path.rglob("*.parts.json"))


def test_a_changed_part_is_refused_and_nothing_is_joined(tmp_path):
    job = tmp_path / "runs" / "pendulum" / ".resume-aaaa.pt"
    job.parent.mkdir(parents=True)
    job.write_bytes(np.random.default_rng(1).bytes(3 * 2**20))
    assert carry("pack", tmp_path, "--part-mb", "1").returncode == 0
    part = job.with_name(job.name + ".part001")
    data = bytearray(part.read_bytes())
    data[5] ^= 1
    part.write_bytes(bytes(data))
    out = carry("unpack", tmp_path)
    assert out.returncode == 1 and "part001: checksum mismatch" in out.stderr
    assert not job.exists()
