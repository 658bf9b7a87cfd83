"""Tests use tiny networks: one intra-op thread is faster for them and keeps a shared 2-core machine usable.
The measured-rates cache of robustbench_rl.costs goes to a temporary file, not the user's cache."""

import os
import tempfile

import torch


def pytest_configure(config):
    torch.set_num_threads(1)
    os.environ.setdefault("ROBUSTBENCH_THREADS", "1")  # robustbench_rl.runtime.share_cores keeps it
    os.environ["ROBUSTBENCH_RATES"] = os.path.join(tempfile.mkdtemp(prefix="robustbench-rates-"), "rates.json")
