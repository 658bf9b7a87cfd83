"""The command line of the authors_parity scripts: their own options, then ``--`` and Hydra overrides."""

import sys


def split_args(argv: list[str] | None = None) -> tuple[list[str], list[str]]:
    """``(own options, Hydra overrides)`` of ``argv`` (default ``sys.argv[1:]``), split at ``--``."""
    argv = sys.argv[1:] if argv is None else argv
    if "--" not in argv:
        return argv, []
    k = argv.index("--")
    return argv[:k], argv[k + 1 :]
