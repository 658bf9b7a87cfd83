"""Tests use tiny networks: one intra-op thread is faster for them and keeps a shared 2-core machine usable."""

import torch


def pytest_configure(config):
    torch.set_num_threads(1)
