"""The process-wide CPU settings of ``robustbench_rl.runtime``, checked in a fresh interpreter."""

import subprocess
import sys

import pytest


@pytest.mark.slow
def test_tune_process_sets_the_heap_thresholds_and_flushes_denormals():
    code = (
        "import torch\n"
        "from robustbench_rl.runtime import tune_process\n"
        "tiny = torch.tensor([1e-39])\n"
        "assert (tiny * 1.0).item() != 0.0\n"  # a denormal survives by default
        "print(tune_process())\n"
        "assert (tiny * 1.0).item() == 0.0\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "{'malloc_thresholds': True, 'flush_denormal': True}"
