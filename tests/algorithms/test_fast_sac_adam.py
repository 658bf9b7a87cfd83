"""The fast SAC step's written-out AdamW (fast_sac.adam_update) against torch's, which the reference SAC steps with."""

import pytest
import torch

from robustbench_rl.algorithms.fast_sac import adam_scales, adam_update, decay_factor
from robustbench_rl.algorithms.sac import adam


def test_written_out_adamw_equals_torch_adamw():
    torch.manual_seed(1)
    params = [torch.randn(7, 5), torch.randn(5)]
    ours = [p.clone() for p in params]
    theirs = [p.clone().requires_grad_() for p in params]
    opt = adam(theirs, 1e-2, weight_decay=0.01)
    assert isinstance(opt, torch.optim.AdamW) and decay_factor(opt) == pytest.approx(1 - 1e-4)
    m, v, counters = [torch.zeros_like(p) for p in ours], [torch.zeros_like(p) for p in ours], [torch.zeros(())]
    for t in range(30):
        grads = [torch.randn_like(p) for p in ours]
        for p, g in zip(theirs, grads):
            p.grad = g.clone()
        opt.step()
        scales = adam_scales(counters, 1e-2, 0.9, 0.999)[0]
        adam_update(ours, grads, m, v, scales, 0.9, 0.999, 1e-8, decay=1 - 1e-2 * 0.01)
    for a, b in zip(ours, theirs):
        torch.testing.assert_close(a, b.detach(), rtol=1e-5, atol=1e-6)
    assert decay_factor(adam([torch.zeros(1, requires_grad=True)], 1e-2)) == 1.0
