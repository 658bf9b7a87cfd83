"""Carry the unfinished stages of a campaign piece in the repository, whose files stay under 5 MB.

    python tools/campaign/carry.py pack campaign/      # at the end of a piece, its jobs stopped
    python tools/campaign/carry.py unpack campaign/    # at the start of the next, before any command

``pack`` splits every resume checkpoint over ``--part-mb`` (default 4) under the folder (a generation's
``.<dataset>.resume/*.pt``, a training job's ``runs/<env>/.resume-*.pt``) into parts
``<file>.part000``, ``<file>.part001``, ... and a ``<file>.parts.json`` naming each part and the whole
file's SHA-256, then removes the file. ``unpack`` joins them back, checks the SHA-256 and removes the
parts: the checkpoint is the one the stage wrote, byte for byte, and its own checksum is checked again
when the stage resumes. A checkpoint split this way is never read by the suite until it is joined.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
from pathlib import Path

SUFFIX = ".parts.json"


def resume_files(root: Path) -> list[Path]:
    """The resume checkpoints under ``root``: a generation's stage files and a training job's."""
    stages = [p for p in root.rglob("*.pt") if p.parent.name.startswith(".") and p.parent.name.endswith(".resume")]
    jobs = [p for p in root.rglob(".resume-*.pt") if p.parent.parent.name == "runs"]
    return sorted(set(stages) | set(jobs))


def _write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def pack(root: Path, part_bytes: int) -> list[Path]:
    packed = []
    for path in resume_files(root):
        data = path.read_bytes()
        if len(data) <= part_bytes:
            continue
        parts = []
        for i in range(0, len(data), part_bytes):
            part = path.with_name(f"{path.name}.part{i // part_bytes:03d}")
            chunk = data[i : i + part_bytes]
            _write(part, chunk)
            parts.append({"file": part.name, "sha256": hashlib.sha256(chunk).hexdigest()})
        index = {"file": path.name, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest(), "parts": parts}
        _write(path.with_name(path.name + SUFFIX), (json.dumps(index, indent=1) + "\n").encode())
        path.unlink()
        packed.append(path)
    return packed


def unpack(root: Path) -> list[Path]:
    joined = []
    for index_path in sorted(root.rglob(f"*{SUFFIX}")):
        index = json.loads(index_path.read_text())
        target = index_path.with_name(index["file"])
        chunks = []
        for part in index["parts"]:
            chunk = (index_path.parent / part["file"]).read_bytes()
            if hashlib.sha256(chunk).hexdigest() != part["sha256"]:
                raise SystemExit(f"error: {index_path.parent / part['file']}: checksum mismatch with {index_path.name}")
            chunks.append(chunk)
        data = b"".join(chunks)
        if len(data) != index["bytes"] or hashlib.sha256(data).hexdigest() != index["sha256"]:
            raise SystemExit(f"error: {target}: the joined parts are not the file {index_path.name} names")
        if target.exists() and target.read_bytes() != data:
            raise SystemExit(f"error: {target}: exists and differs from its parts; remove one of the two")
        _write(target, data)
        for part in index["parts"]:
            (index_path.parent / part["file"]).unlink()
        index_path.unlink()
        joined.append(target)
    return joined


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("action", choices=("pack", "unpack"))
    parser.add_argument("root", type=Path)
    parser.add_argument("--part-mb", type=float, default=4.0, help="largest part, in MiB (default 4)")
    args = parser.parse_args(argv)
    if not args.root.is_dir():
        parser.error(f"{args.root}: not a directory")
    if args.action == "pack":
        done = pack(args.root, int(args.part_mb * 2**20))
    else:
        done = unpack(args.root)
    for path in done:
        print(f"{args.action}ed: {path}")
    if not done:
        print(f"nothing to {args.action} under {args.root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
