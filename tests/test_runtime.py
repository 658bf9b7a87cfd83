"""The process-wide CPU settings of ``robustbench_rl.runtime``, checked in a fresh interpreter."""

import subprocess
import sys

import torch

from algorithms.fast_dr_sac import fp32_linear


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


def test_fp32_linear_in_blocks_equals_one_fp32_matmul():
    """bf16 rows converted block by block (ragged last block) give the fp32 matmul of the whole."""
    g = torch.Generator().manual_seed(0)
    x = torch.randn(1234, 64, generator=g).bfloat16()
    weight, bias = torch.randn(64, 1, generator=g), torch.randn(1, generator=g)
    want = torch.addmm(bias, x.float(), weight)
    got = fp32_linear(x, bias, weight, block=100)
    assert got.dtype == torch.float32 and got.shape == (1234, 1)
    torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-5)
    assert torch.equal(fp32_linear(x.float(), bias, weight), want)
