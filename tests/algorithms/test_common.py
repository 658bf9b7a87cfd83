"""The shared building blocks of the algorithms: the initialisation of the DR-SAC authors' code."""

import torch

from robustbench_rl.algorithms.common import EnsembleCritic, TanhGaussianActor, init_edac
from robustbench_rl.algorithms.sac import SAC, SACConfig


def test_edac_init_matches_the_authors_bounds():
    torch.manual_seed(0)
    critic = EnsembleCritic(3, 1, 256, 2, n_critics=2)
    init_edac(critic.net, 3e-3, hidden_fan_out=True)
    first, hidden, out = critic.net.layers
    assert torch.all(first.bias == 0.1) and torch.all(hidden.bias == 0.1)
    # kaiming-uniform on an [in, out] tensor: bound 1/sqrt(out) = 1/16, not 1/sqrt(4) = 0.5
    assert first.weight.abs().max() <= 1 / 16 and first.weight.abs().max() > 0.9 / 16
    assert out.weight.abs().max() <= 3e-3 and out.bias.abs().max() <= 3e-3
    actor = TanhGaussianActor(3, 1, 256, 2)
    init_edac(actor.trunk, 1e-3, hidden_fan_out=False)
    assert actor.trunk.layers[0].weight.abs().max() > 0.4  # nn.Linear's 1/sqrt(3)
    assert actor.trunk.layers[-1].weight.abs().max() <= 1e-3
    sac = SAC(3, 1, SACConfig(init="edac", log_std_min=-20.0))
    assert torch.all(sac.actor.trunk.layers[1].bias == 0.1) and sac.actor.log_std_min == -20.0
    assert not torch.all(sac.value.layers[0].bias == 0.1)  # V keeps PyTorch's default, as theirs
