"""Command-line values, typed and bounded before any work starts.

``--option key=value`` is parsed to the type of the algorithm config's field (int, float, bool,
text from a fixed set of choices, an optional number, a tuple of widths) and checked against the
field's valid range; the lists of ``--seeds``, ``--delta`` and ``--levels`` refuse empty elements
and duplicates. Every refusal is a :class:`OptionError` whose message is one line naming the field,
the bad value and what is valid.

Bounds of the command line (the README lists them):

=============  ==================================================
``--delta``    a KL radius in (0, 100]  (``MAX_DELTA``)
``--steps``    1 .. 100,000,000 gradient steps  (``MAX_STEPS``)
``--episodes`` 1 .. 100,000 episodes per point  (``MAX_EPISODES``)
``--seeds``    0 .. 2**31 - 1, no duplicates
``--levels``   each env parameter's own range, no duplicates
=============  ==================================================
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing

MAX_DELTA = 100.0  # KL radius in nats: e**-100 of a nominal probability survives the worst case
MAX_STEPS = 100_000_000
MAX_EPISODES = 100_000
MAX_SEED = 2**31 - 1


class OptionError(ValueError):
    """A command-line value of the wrong type or out of range; the message is one line."""


# text fields of the configs and their valid values
def _choices() -> dict[str, tuple[str, ...]]:
    from robustbench_rl.algorithms.common import BACKENDS, INITS, PRECISIONS
    from robustbench_rl.algorithms.d3rlpy_algos import TEXT_CHOICES
    from robustbench_rl.algorithms.dr_sac import TARGETS
    from robustbench_rl.algorithms.fqi import BACKUPS
    from robustbench_rl.algorithms.generative import GENERATIVE_MODELS

    return {"init": tuple(INITS), "target": tuple(TARGETS), "generative_model": tuple(GENERATIVE_MODELS),
            "train_precision": tuple(PRECISIONS), "sample_precision": tuple(PRECISIONS), "backend": tuple(BACKENDS),
            "backup": BACKUPS, **TEXT_CHOICES}


# (low, high, low inclusive, high inclusive) of numeric fields, by name; a learning rate or an
# epsilon ("*_lr", "*_eps") is > 0 and a count ("n_*", "*_steps", "hidden*", ...) >= 1 unless listed
_RANGES: dict[str, tuple[float, float, bool, bool]] = {
    "gamma": (0.0, 1.0, True, False),
    "tau": (0.0, 1.0, False, True),
    "lmbda": (0.0, 1.0, True, True),
    "phi": (0.0, 2.0, True, True),
    "rho": (0.0, 1.0, False, True),
    "delta": (0.0, MAX_DELTA, False, True),
    "init_alpha": (0.0, math.inf, False, False),
    "initial_temperature": (0.0, math.inf, False, False),
    "conservative_weight": (0.0, math.inf, True, False),
    "weight_decay": (0.0, math.inf, True, False),
    "log_std_min": (-math.inf, 2.0, False, False),
    "dual_steps": (0, MAX_STEPS, True, True),
    "vae_pretrain_steps": (0, MAX_STEPS, True, True),
    "diagnose_every": (0, MAX_STEPS, True, True),
    "state_vae_steps": (0, MAX_STEPS, True, True),  # FQI's (PQL-BCQ's) state VAE; 0 with no filter
    "ql_noise": (0.0, math.inf, True, False),
    "target_entropy": (-math.inf, math.inf, False, False),
    # the d3rlpy baselines' (algorithms.d3rlpy_algos)
    "warmup_steps": (0, MAX_STEPS, True, True),
    "rl_start_step": (0, MAX_STEPS, True, True),
    "expectile": (0.0, 1.0, False, False),
    "weight_temp": (0.0, math.inf, True, False),
    "max_weight": (0.0, math.inf, False, False),
    "initial_alpha": (0.0, math.inf, False, False),
    "lam": (0.0, math.inf, False, False),  # BCQ's soft clipping weight, AWAC's temperature
    "beta": (0.0, math.inf, False, False),  # a VAE's KL weight (BCQ, PLAS), CRR's temperature
    "alpha": (0.0, math.inf, True, False),  # TD3+BC's weight of Q against BC
    "action_flexibility": (0.0, math.inf, True, False),
    "target_smoothing_sigma": (0.0, math.inf, True, False),
    "target_smoothing_clip": (0.0, math.inf, True, False),
    "actor_beta": (0.0, math.inf, True, False),
    "critic_beta": (0.0, math.inf, True, False),
    "mmd_sigma": (0.0, math.inf, False, False),
    "vae_kl_weight": (0.0, math.inf, True, False),
}


def _field_range(name: str, kind: type) -> tuple[float, float, bool, bool]:
    if name in _RANGES:
        return _RANGES[name]
    if name.endswith("lr") or name.endswith("_eps"):
        return (0.0, math.inf, False, False)
    if kind is int:
        return (1, MAX_STEPS, True, True)
    return (-math.inf, math.inf, False, False)


def _num(x: float) -> str:
    return f"{int(x):,}" if float(x).is_integer() and abs(x) < 1e15 else f"{x:g}"


def range_text(lo: float, hi: float, lo_in: bool, hi_in: bool) -> str:
    if math.isinf(lo) and math.isinf(hi):
        return "finite"
    if math.isinf(hi):
        return f"{'>=' if lo_in else '>'} {_num(lo)}"
    if math.isinf(lo):
        return f"{'<=' if hi_in else '<'} {_num(hi)}"
    return f"in {'[' if lo_in else '('}{_num(lo)}, {_num(hi)}{']' if hi_in else ')'}"


def in_range(x: float, lo: float, hi: float, lo_in: bool, hi_in: bool) -> bool:
    return math.isfinite(x) and (x >= lo if lo_in else x > lo) and (x <= hi if hi_in else x < hi)


def field_types(config_cls) -> dict[str, object]:
    """Each field of a config dataclass and its type (annotations resolved)."""
    hints = typing.get_type_hints(config_cls)
    return {f.name: hints.get(f.name, type(f.default)) for f in dataclasses.fields(config_cls)}


def _unwrap_optional(tp) -> tuple[object, bool]:
    args = typing.get_args(tp)
    if (typing.get_origin(tp) in (typing.Union, types.UnionType)) and type(None) in args:
        rest = [a for a in args if a is not type(None)]
        return (rest[0] if len(rest) == 1 else tp), True
    return tp, False


def describe(name: str, tp) -> str:
    """What a field takes, in words: 'an integer >= 1', 'true or false', 'one of vae, flow'."""
    tp, optional = _unwrap_optional(tp)
    tail = " or none" if optional else ""
    if tp is bool:
        return "true or false (1 or 0)" + tail
    if tp is int or tp is float:
        what = "an integer" if tp is int else "a number"
        return f"{what} {range_text(*_field_range(name, tp))}{tail}"
    if typing.get_origin(tp) is tuple:
        return "comma-separated integer widths >= 1, e.g. 256,256" + tail
    choices = _choices().get(name)
    if choices:
        return "one of " + ", ".join(choices) + tail
    return "text" + tail


def parse_value(name: str, tp, text: str):
    """``text`` as a value of the field ``name`` of type ``tp``, or OptionError (one line)."""
    import yaml

    base, optional = _unwrap_optional(tp)
    raw = text.strip()

    def bad() -> OptionError:
        return OptionError(f"--option {name}={text}: {name} takes {describe(name, tp)}")

    if optional and raw.lower() in ("none", "null", "~", ""):
        return None
    if base is bool:
        low = raw.lower()
        if low in ("true", "1", "yes", "on"):
            return True
        if low in ("false", "0", "no", "off"):
            return False
        raise bad()
    if base is int:
        try:
            value = int(raw, 10)
        except ValueError:
            try:  # 1e4 and 10000.0 are integers written as floats
                f = float(raw)
            except ValueError:
                raise bad() from None
            if not (math.isfinite(f) and f == int(f)):
                raise bad() from None
            value = int(f)
        if not in_range(value, *_field_range(name, int)):
            raise bad()
        return value
    if base is float:
        try:
            value = float(raw)
        except ValueError:
            raise bad() from None
        if not in_range(value, *_field_range(name, float)):
            raise bad()
        return value
    if typing.get_origin(base) is tuple:
        try:
            parsed = yaml.safe_load(raw)
        except yaml.YAMLError:
            raise bad() from None
        items = parsed if isinstance(parsed, list) else [parsed] if isinstance(parsed, int) else raw.split(",")
        try:
            widths = tuple(int(str(w).strip(), 10) for w in items)
        except ValueError:
            raise bad() from None
        if not widths or min(widths) < 1:
            raise bad()
        return widths
    if base is str:
        choices = _choices().get(name)
        if choices is not None and raw not in choices:
            raise bad()
        return raw
    try:
        return yaml.safe_load(raw)
    except yaml.YAMLError:
        raise bad() from None


# options of earlier versions -> what replaced them
REPLACED = {"compile_step": "backend=fast-compiled (true) or backend=fast (false)"}


def parse_options(items: list[str], config_cls, algo: str) -> dict:
    """``--option key=value`` items as typed values of the config ``config_cls`` of ``algo``."""
    types_ = field_types(config_cls)
    out = {}
    for item in items:
        if "=" not in item:
            raise OptionError(f"malformed --option '{item}': expected key=value, e.g. --option use_v_network=false")
        key, text = (s.strip() for s in item.split("=", 1))
        if key not in types_:
            import difflib

            close = difflib.get_close_matches(key, list(types_), n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            if key in REPLACED and REPLACED[key].split("=")[0] in types_:
                hint = f" (replaced by {REPLACED[key]})"
            raise OptionError(f"unknown option '{key}' for {algo}{hint}; valid: {', '.join(sorted(types_))}")
        if key in out:
            raise OptionError(f"--option {key} given twice")
        out[key] = parse_value(key, types_[key], text)
    return out


def _split(text: str, what: str, example: str) -> list[str]:
    parts = [p.strip() for p in text.split(",")]
    if not text.strip() or any(p == "" for p in parts):
        raise OptionError(f"malformed {what} '{text}': an empty element; expected comma-separated values, e.g. {example}")
    return parts


def _no_duplicates(values: list, what: str, text: str) -> None:
    seen = set()
    for v in values:
        if v in seen:
            raise OptionError(f"malformed {what} '{text}': {v:g} is given twice" if isinstance(v, float)
                              else f"malformed {what} '{text}': {v} is given twice")
        seen.add(v)


def parse_floats(text: str, what: str, example: str = "1.0,1.2,1.4") -> list[float]:
    """Comma-separated finite numbers, no empty element, no duplicate."""
    parts = _split(text, what, example)
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise OptionError(f"malformed {what} '{text}': expected comma-separated numbers, e.g. {example}") from None
    if not all(math.isfinite(v) for v in values):
        raise OptionError(f"malformed {what} '{text}': expected finite comma-separated numbers, e.g. {example}")
    _no_duplicates(values, what, text)
    return values


def parse_ints(text: str, what: str, example: str = "0,1,2", high: int = MAX_SEED) -> list[int]:
    """Comma-separated integers in [0, high], no empty element, no duplicate."""
    parts = _split(text, what, example)
    try:
        values = [int(p, 10) for p in parts]
    except ValueError:
        raise OptionError(f"malformed {what} '{text}': expected comma-separated integers, e.g. {example}") from None
    if any(v < 0 or v > high for v in values):
        raise OptionError(f"malformed {what} '{text}': expected integers in [0, {high}], e.g. {example}")
    _no_duplicates(values, what, text)
    return values


def parse_deltas(text: str) -> list[float]:
    """KL radii in (0, MAX_DELTA], no empty element, no duplicate."""
    values = parse_floats(text, "--delta", "0.1,0.5")
    for d in values:
        if not 0.0 < d <= MAX_DELTA:
            raise OptionError(f"--delta must be in (0, {MAX_DELTA:g}] (a KL radius in nats), got {d:g}")
    return values


def check_count(value: int | None, what: str, high: int) -> None:
    """A count option in [1, high]."""
    if value is not None and not 1 <= value <= high:
        raise OptionError(f"{what} must be in [1, {high:,}], got {value}")


def check_choice(value: str, valid, what: str) -> str:
    """``value`` if it is one of ``valid``; else OptionError naming the valid choices (and the closest)."""
    import difflib

    valid = sorted(valid)
    if value in valid:
        return value
    close = difflib.get_close_matches(str(value), valid, n=1)
    hint = f" (did you mean '{close[0]}'?)" if close else ""
    raise OptionError(f"unknown {what} '{value}'{hint}; valid: {', '.join(valid)}")
