"""The repository stays lean: no tracked file over 5 MB, and at most 100 MB of binary files in the
paper campaign's tree (datasets are kept as their recipes, runs with their policy.pt)."""

import shutil
import subprocess
from pathlib import Path

import pytest

import robustbench_rl

ROOT = Path(robustbench_rl.__file__).resolve().parents[1]
MAX_FILE = 5 * 2**20
MAX_CAMPAIGN_BINARY = 100 * 2**20


def tracked() -> list[Path]:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    return [ROOT / name for name in out.decode().split("\0") if name and (ROOT / name).is_file()]


def is_binary(path: Path) -> bool:
    with path.open("rb") as f:
        return b"\0" in f.read(8192)


def test_no_tracked_file_is_over_5_mb():
    big = [f"{p.relative_to(ROOT)} ({p.stat().st_size / 2**20:.1f} MB)" for p in tracked() if p.stat().st_size > MAX_FILE]
    assert not big, f"over 5 MB: {', '.join(big)}"


def test_the_campaigns_binary_files_stay_under_100_mb():
    campaign = [p for p in tracked() if p.relative_to(ROOT).parts[0] == "campaign" and is_binary(p)]
    total = sum(p.stat().st_size for p in campaign)
    assert total <= MAX_CAMPAIGN_BINARY, f"{total / 2**20:.1f} MB of binary files under campaign/"
