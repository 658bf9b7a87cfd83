"""Every paper-preset number held to the DR-SAC authors' config files (tests/data/preset_audit.json)."""

import dataclasses
from types import MappingProxyType

import pytest

from robustbench_rl import preset_audit, presets


def test_every_preset_number_equals_the_file_it_cites_or_says_why_not():
    rows = preset_audit.audit(preset_audit.load())
    assert len(rows) > 200 and {r["env"] for r in rows} == set(preset_audit.ENVS)
    broken = [(r["env"], r["algo"], r["field"], r["preset"], r["code"]) for r in rows if not r["holds"]]
    assert not broken


def test_the_tables_in_docs_are_the_audit_as_it_stands():
    assert preset_audit.DOC_PATH.read_text() == preset_audit.render(preset_audit.load())


@pytest.mark.parametrize(("env", "change", "field"), [
    ("reacher", {"hidden_layers": 4}, "hidden_layers"),  # the paper's value, not the code's
    ("halfcheetah", {"vae_hidden_layers": 2}, "vae_hidden_layers"),
    ("lunarlander", {"latent_dim": 5}, "latent_dim"),
    ("pendulum", {"paper_values": MappingProxyType({})}, "dual_lr"),  # the code's value, the paper's unrecorded
    ("cartpole", {"epsilon": 0.3}, "epsilon"),
])
def test_a_preset_off_its_source_is_caught(monkeypatch, env, change, field):
    table = dict(presets.PRESETS["paper"])
    table[env] = dataclasses.replace(table[env], **change)
    monkeypatch.setattr(presets, "PRESETS", MappingProxyType({**presets.PRESETS, "paper": MappingProxyType(table)}))
    rows = [r for r in preset_audit.audit(preset_audit.load()) if r["env"] == env and r["field"] == field]
    assert rows and not all(r["holds"] for r in rows)
