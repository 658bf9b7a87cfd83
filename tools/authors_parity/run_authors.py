"""Run the DR-SAC authors' ``train_sac.py`` from a checkout outside this project, on the CPU.

    python tools/authors_parity/run_authors.py AUTHORS_DIR [--no-patch] [--fingerprint FILE --steps N] \
        -- HYDRA_OVERRIDES...

Nothing of the authors' code is copied here: this script puts their checkout on ``sys.path``, imports
their modules and calls their Hydra entry point with the overrides given after ``--``.

One patch is applied unless ``--no-patch``: their robust step evaluates the V target network on the
B x m sampled next states in each of its six calls of the dual function (five dual steps and the
final value), with the same network and the same samples each time. The patch evaluates it once per
training step and reuses the values; it draws no random number and changes no operation's inputs,
so every number is unchanged. ``--fingerprint FILE --steps N`` records, after each of the first N
policy steps, the float64 sum and sum of squares of every network's parameters and the V loss,
writes them to FILE (JSON) and exits: run it with and without the patch and compare the files
(``check_patch.py``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

import torch


def _patch_dual(sac_module) -> None:
    cls = sac_module.SAC_continuous

    def dual_func_g(self, s, a, s_next):
        # Vbar(s'_j) once per sampled tensor: the authors' formula, its V values reused
        if getattr(self, "_v_cache_src", None) is not s_next:
            with torch.no_grad():
                self._v_cache = self.v_critic_target(s_next).squeeze(-1)
            self._v_cache_src = s_next  # held, so its id cannot be reused by another tensor
        size = s_next.shape[1]
        dual_sa = self.g(s, a)
        return -dual_sa * (torch.logsumexp(-self._v_cache / dual_sa, dim=1, keepdim=True) - math.log(size)) \
            - dual_sa * self.delta

    cls.dual_func_g = dual_func_g


def _fingerprint(sac_module, path: str, steps: int) -> None:
    cls = sac_module.SAC_continuous
    original_train = cls.train
    rows: list[dict] = []
    v_losses: list[float] = []

    class _Functional:  # the module's F, recording the V loss (the step's first mse_loss)
        def __getattr__(self, name):
            return getattr(torch.nn.functional, name)

        def mse_loss(self, *args, **kwargs):
            out = torch.nn.functional.mse_loss(*args, **kwargs)
            v_losses.append(float(out))
            return out

    sac_module.F = _Functional()

    def train(self, writer, step):
        v_losses.clear()
        original_train(self, writer, step)
        row = {"step": step, "v_loss": v_losses[0] if v_losses else None}
        nets = {"actor": self.actor, "q": self.q_critic, "v": getattr(self, "v_critic", None),
                "g": getattr(self, "g", None), "vae": getattr(self, "transition", None)}
        for name, net in nets.items():
            if net is not None:
                flat = torch.cat([p.detach().double().reshape(-1) for p in net.parameters()])
                row[name] = [float(flat.sum()), float(flat.pow(2).sum())]
        row["log_alpha"] = float(self.log_alpha)
        rows.append(row)
        if len(rows) >= steps:
            with open(path, "w") as f:
                json.dump(rows, f)
            os._exit(0)

    cls.train = train


def main() -> None:
    from split_args import split_args  # beside this script

    own, overrides = split_args()
    p = argparse.ArgumentParser()
    p.add_argument("authors_dir")
    p.add_argument("--no-patch", action="store_true")
    p.add_argument("--fingerprint")
    p.add_argument("--steps", type=int, default=100)
    args = p.parse_args(own)
    authors = os.path.abspath(args.authors_dir)
    sys.path.insert(0, authors)
    import sac as sac_module  # noqa: E402  (the authors' module)

    if not args.no_patch:
        _patch_dual(sac_module)
    if args.fingerprint:
        _fingerprint(sac_module, os.path.abspath(args.fingerprint), args.steps)
    import runpy

    # run as __main__, as Hydra finds its config directory beside the script; its `from sac import`
    # gets the module patched above
    script = os.path.join(authors, "train_sac.py")
    sys.argv = [script, *overrides]
    runpy.run_path(script, run_name="__main__")


if __name__ == "__main__":
    main()
