"""Experiment files: a whole study in one YAML file, run by ``robustbench run FILE``.

An experiment names the envs, the algorithms, the seeds, the dataset's and the training's settings,
the sweeps and the report. ``preset`` (quick | paper) fills what the file leaves out (``null``), env
by env, as the commands' own defaults do. It expands to the ``robustbench`` command lines a user
would type (``gen-data``, ``train``, ``sweep``, ``report``) and runs those very commands, so it
writes the same datasets, run directories and sweep jobs as they do, and a rerun skips what is
complete, whichever of the two made it.

The schema (every key but ``envs`` and ``algorithms`` may be left out)::

    name: figure1a          # the saved copy's name (default: the file's name without .yaml)
    preset: paper           # quick | paper
    envs: [pendulum]
    algorithms: [sac, drsac, {name: drsac, options: {latent_dim: 20}, deltas: [0.1], seeds: [0, 1, 2, 3, 4], steps: 500}]
    deltas: [0.5]           # KL radii of the robust algorithms (default: the preset's)
    seeds: [0, 1, 2]
    options: {sac: {use_v_network: false}}   # per algorithm, as train --option key=value
    dataset: {preset, protocol, behavior, behavior_steps, samples, epsilon, seed, checkpoint_every, behavior_engine}
    train: {steps, eval_every, eval_episodes, timeouts_as_terminals, checkpoint_every, keep_checkpoints,
            logger: [csv, tensorboard]}   # logger: a list or a comma string, as train --logger
    sweeps: [length, {param: mass, levels: [1.0, 1.4], envs: [pendulum], episodes: 20, select: best-nominal:10}]
    episodes: 50            # episodes per sweep level (default: the preset's)
    executor: {name: local, workers: null, address: null}
    report: {enabled: true, figures: [pendulum_length], tables: [leaderboard], output: null}
    data_dir: datasets      # --data-dir and --results-dir on the command line win over these
    results_dir: results

An algorithm entry is a name or a mapping; a sweep is a parameter or a mapping (a sweep without
``envs`` covers every env of the experiment). An entry's options go over ``options`` of its
algorithm. Overrides ``key.path=value`` are typed by the schema, lists comma-separated:
``seeds=0,1``, ``train.steps=2000``, ``options.drsac.latent_dim=20``,
``sweeps.length.levels=1.0,1.2`` (an entry by its name or its index: ``algorithms.0.steps=500``).

``robustbench run`` saves the experiment as it ran (every key explicit, and under ``resolved``
what each env's preset gave) to ``<results-dir>/experiments/<name>.yaml``; ``resolved`` is a
record, and running that file resolves it anew.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

from robustbench_rl import costs, store
from robustbench_rl.loggers import CSV, LOGGERS
from robustbench_rl.options import (MAX_DELTA, MAX_EPISODES, MAX_SEED, MAX_STEPS, OptionError, check_choice, describe,
                                    field_types, in_range, parse_value, range_text)
from robustbench_rl.presets import PRESET_NAMES, EnvPreset, get_preset
from robustbench_rl.selection import cached_choice, parse_selection


class ExperimentError(OptionError):
    """An experiment file or override that does not fit the schema: one line naming the dotted key."""


class Text(str):
    """A value from the command line: parsed to the schema's type (YAML's own values come typed)."""


def _bounds(lo: float, hi: float, lo_in: bool = True, hi_in: bool = True, nonempty: bool = False) -> dict:
    return {"range": (lo, hi, lo_in, hi_in), "nonempty": nonempty}


COUNT = _bounds(1, MAX_STEPS)
SEEDS = _bounds(0, MAX_SEED, nonempty=True)
DELTAS = _bounds(0.0, MAX_DELTA, lo_in=False, nonempty=True)
EPISODES = _bounds(1, MAX_EPISODES)
NONEMPTY = {"nonempty": True}
ENV_NAMES = {"nonempty": True, "what": "an env name (robustbench envs)"}
LOGGER_NAMES = {"nonempty": True, "comma_text": True, "what": "a logger (csv, tensorboard, wandb, mlflow)"}


# -- the schema ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DatasetSettings:
    """``gen-data``'s settings; null: the env's value in ``preset`` (default: the experiment's)."""

    preset: str | None = None
    protocol: str | None = None
    behavior: str | None = None
    behavior_steps: int | None = field(default=None, metadata=COUNT)
    samples: int | None = field(default=None, metadata=COUNT)
    epsilon: float | None = field(default=None, metadata=_bounds(0.0, 1.0))
    seed: int = field(default=0, metadata=SEEDS)
    checkpoint_every: int | None = field(default=None, metadata=COUNT)
    behavior_engine: str | None = None  # suite | d3rlpy (the same dataset either way)


@dataclass(frozen=True)
class TrainSettings:
    """``train``'s settings for every algorithm; null: the preset's."""

    steps: int | None = field(default=None, metadata=COUNT)
    eval_every: int | None = field(default=None, metadata=COUNT)
    eval_episodes: int | None = field(default=None, metadata=_bounds(0, MAX_EPISODES))
    timeouts_as_terminals: bool | None = None
    checkpoint_every: int = field(default=1000, metadata=COUNT)
    keep_checkpoints: bool = False  # the model at each eval_every point, for a sweep's select
    logger: tuple[str, ...] = field(default=("csv",), metadata=LOGGER_NAMES)  # train --logger


@dataclass(frozen=True)
class AlgorithmEntry:
    """An algorithm to train; ``options``, ``deltas``, ``seeds`` and ``steps`` go over the experiment's."""

    SHORT: ClassVar[str] = "name"
    name: str
    options: dict[str, object] = field(default_factory=dict)
    deltas: tuple[float, ...] | None = field(default=None, metadata=DELTAS)
    seeds: tuple[int, ...] | None = field(default=None, metadata=SEEDS)
    steps: int | None = field(default=None, metadata=COUNT)


@dataclass(frozen=True)
class SweepSettings:
    """A sweep of one perturbation; null: the preset's levels, the experiment's envs and episodes."""

    SHORT: ClassVar[str] = "param"
    param: str
    levels: tuple[float, ...] | None = field(default=None, metadata=NONEMPTY)
    envs: tuple[str, ...] | None = field(default=None, metadata=ENV_NAMES)
    episodes: int | None = field(default=None, metadata=EPISODES)
    select: str = "final"  # final | best-nominal:K | fqe[:N] (sweep --select)


@dataclass(frozen=True)
class ExecutorSettings:
    """Where train's and sweep's jobs run (their --executor, --workers and --address)."""

    name: str = "local"
    workers: int | None = field(default=None, metadata=COUNT)
    address: str | None = None


@dataclass(frozen=True)
class ReportSettings:
    """``report`` after the sweeps; ``figures`` and ``tables`` (default: each sweep's figure, the
    leaderboard and the training times) are checked and copied to ``output`` when it is given."""

    enabled: bool = True
    figures: tuple[str, ...] | None = None
    tables: tuple[str, ...] | None = None
    output: str | None = None


@dataclass(frozen=True, kw_only=True)
class Experiment:
    name: str | None = None
    preset: str = "paper"
    envs: tuple[str, ...] = field(metadata=ENV_NAMES)
    algorithms: tuple[AlgorithmEntry, ...] = field(metadata=NONEMPTY)
    deltas: tuple[float, ...] | None = field(default=None, metadata=DELTAS)
    seeds: tuple[int, ...] = field(default=(0,), metadata=SEEDS)
    options: dict[str, dict] = field(default_factory=dict)
    dataset: DatasetSettings = DatasetSettings()
    train: TrainSettings = TrainSettings()
    sweeps: tuple[SweepSettings, ...] = ()
    episodes: int | None = field(default=None, metadata=EPISODES)
    executor: ExecutorSettings = ExecutorSettings()
    report: ReportSettings = ReportSettings()
    data_dir: str | None = None
    results_dir: str | None = None


# -- reading values by the schema ------------------------------------------------------------------
def _unwrap(tp) -> tuple[object, bool]:
    args = typing.get_args(tp)
    if type(None) in args:
        rest = [a for a in args if a is not type(None)]
        return rest[0], True
    return tp, False


def _hints(cls) -> dict:
    return typing.get_type_hints(cls)


def _keys(cls) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)]


def _mapping_text(cls) -> str:
    short = getattr(cls, "SHORT", None)
    return f"a mapping with keys {', '.join(_keys(cls))}" + (f", or a {short} alone" if short else "")


def _describe(tp, meta) -> str:
    """What a value of type ``tp`` takes, in words."""
    base, optional = _unwrap(tp)
    tail = " or null" if optional else ""
    if dataclasses.is_dataclass(base):
        return _mapping_text(base) + tail
    if typing.get_origin(base) is tuple:
        return f"a list, each {_describe(typing.get_args(base)[0], meta)}{tail}"
    if typing.get_origin(base) is dict:
        nested = typing.get_args(base)[1] is dict
        return ("a mapping of algorithm to {option: value}" if nested else "a mapping of option to value") + tail
    if base is bool:
        return "true or false" + tail
    if base in (int, float):
        lo, hi, lo_in, hi_in = meta.get("range", (-math.inf, math.inf, False, False))
        what = "an integer" if base is int else "a number"
        return (what if math.isinf(lo) and math.isinf(hi) else f"{what} {range_text(lo, hi, lo_in, hi_in)}") + tail
    return meta.get("what", "text") + tail


def _join(path: str, key) -> str:
    return f"{path}.{key}" if path else str(key)


def _shown(raw) -> str:
    if isinstance(raw, Text):
        return f"'{raw}' (command line)"
    if isinstance(raw, dict):
        return "a mapping"
    if isinstance(raw, list):
        return "a list"
    return repr(raw)


def _bad(path: str, tp, meta, raw) -> ExperimentError:
    return ExperimentError(f"{path}: takes {_describe(tp, meta)}, got {_shown(raw)}")


def _unknown_key(path: str, key, valid: list[str]) -> ExperimentError:
    close = difflib.get_close_matches(str(key), valid, n=1)
    hint = f" (did you mean '{close[0]}'?)" if close else ""
    return ExperimentError(f"{_join(path, key)}: unknown key{hint}; valid: {', '.join(valid)}")


def _build(cls, raw, path: str):
    """An instance of the schema class ``cls`` from YAML's (or the command line's) ``raw``."""
    short = getattr(cls, "SHORT", None)
    if isinstance(raw, str) and short:
        raw = {short: raw}
    if not isinstance(raw, dict):
        raise ExperimentError(f"{path or 'the file'}: takes {_mapping_text(cls)}, got {_shown(raw)}")
    keys, hints = _keys(cls), _hints(cls)
    for key in raw:
        if key not in keys:
            raise _unknown_key(path, key, keys)
    values = {}
    for f in dataclasses.fields(cls):
        if f.name in raw:
            values[f.name] = _value(hints[f.name], raw[f.name], _join(path, f.name), f.metadata)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ExperimentError(f"{_join(path, f.name)}: missing; it takes {_describe(hints[f.name], f.metadata)}")
    return cls(**values)


def _number(tp, base, raw, path: str, meta):
    """An int or float from YAML or text (YAML 1.1 reads 1e-3 as text, so numbers may come as text)."""
    if isinstance(raw, bool) or not isinstance(raw, (int, float, str)):
        raise _bad(path, tp, meta, raw)
    try:
        value = float(raw) if isinstance(raw, str) else raw
    except ValueError:
        raise _bad(path, tp, meta, raw) from None
    if base is int:
        if isinstance(raw, str) and re.fullmatch(r"\s*[-+]?\d+\s*", raw):
            value = int(raw)
        elif not (math.isfinite(value) and float(value).is_integer()):
            raise _bad(path, tp, meta, raw)
        value = int(value)
    else:
        value = float(value)
    if not in_range(value, *meta.get("range", (-math.inf, math.inf, False, False))):
        raise _bad(path, tp, meta, raw)
    return value


def _value(tp, raw, path: str, meta):
    """``raw`` as a value of the schema type ``tp`` (with ``meta``: bounds, non-empty lists)."""
    base, optional = _unwrap(tp)
    if raw is None or (optional and isinstance(raw, Text) and raw.strip().lower() in ("none", "null")):
        if optional:
            return None
        raise _bad(path, tp, meta, raw)
    if dataclasses.is_dataclass(base):
        return _build(base, raw, path)
    origin = typing.get_origin(base)
    if origin is tuple:
        item = typing.get_args(base)[0]
        if isinstance(raw, Text) or (meta.get("comma_text") and isinstance(raw, str)):  # a comma list
            kind = type(raw)
            items = [kind(p.strip()) for p in raw.split(",")] if raw.strip() else []
            if any(p == "" for p in items):
                raise ExperimentError(f"{path}: an empty element in {_shown(raw)}; expected comma-separated values")
        else:
            items = raw if isinstance(raw, list) else [raw]
        if meta.get("nonempty") and not items:
            raise ExperimentError(f"{path}: takes a non-empty list, each {_describe(item, meta)}")
        values = tuple(_value(item, x, _join(path, i), meta) for i, x in enumerate(items))
        if not dataclasses.is_dataclass(item):
            seen = set()
            for v in values:
                if v in seen:
                    raise ExperimentError(f"{path}: {v} is given twice")
                seen.add(v)
        return values
    if origin is dict:  # options, typed by the algorithm's config later (_typed_options)
        nested = typing.get_args(base)[1] is dict
        if not isinstance(raw, dict) or (nested and not all(isinstance(v, dict) for v in raw.values())):
            raise _bad(path, tp, meta, raw)
        return {str(k): dict(v) if nested else v for k, v in raw.items()}
    if base is bool:
        if isinstance(raw, bool):
            return raw
        low = raw.strip().lower() if isinstance(raw, Text) else None
        if low in ("true", "1", "yes", "on", "false", "0", "no", "off"):
            return low in ("true", "1", "yes", "on")
        raise _bad(path, tp, meta, raw)
    if base in (int, float):
        return _number(tp, base, raw, path, meta)
    if not isinstance(raw, str):
        raise _bad(path, tp, meta, raw)
    return str(raw)


# -- overrides on the command line -----------------------------------------------------------------
def _as_mapping(raw, cls, path: str, item: str) -> dict:
    short = getattr(cls, "SHORT", None)
    if raw is None:
        return {}
    if isinstance(raw, str) and short:
        return {short: raw}
    if isinstance(raw, dict):
        return raw
    raise ExperimentError(f"override {item}: {path} takes {_mapping_text(cls)}, got {_shown(raw)}")


def _entry_index(entries: list, cls, part: str, path: str, item: str) -> int:
    """The entry of a list of ``cls`` that ``part`` names: its index, or its name (``SHORT``)."""
    if part.isdigit():
        if int(part) < len(entries):
            return int(part)
        raise ExperimentError(f"override {item}: {path} has {len(entries)} entries (0..{len(entries) - 1})")
    names = [e if isinstance(e, str) else e.get(cls.SHORT) if isinstance(e, dict) else None for e in entries]
    hits = [i for i, n in enumerate(names) if n == part]
    if len(hits) == 1:
        return hits[0]
    where = path.rsplit(".", 1)[0]
    if hits:
        raise ExperimentError(f"override {item}: {len(hits)} entries of {where} are '{part}'; name one by its "
                              f"index ({', '.join(map(str, hits))})")
    raise ExperimentError(f"override {item}: no entry '{part}' in {where}; entries: "
                          f"{', '.join(str(n) for n in names) or 'none'} (or an index)")


def apply_override(raw: dict, item: str) -> None:
    """Set ``key.path=value`` in the raw experiment ``raw``, checking each key against the schema."""
    key, sep, text = item.partition("=")
    parts = key.strip().split(".")
    if not sep or any(p == "" for p in parts):
        raise ExperimentError(f"malformed override '{item}': expected key=value, e.g. seeds=0,1 or train.steps=2000")
    node, tp = raw, Experiment
    for i, part in enumerate(parts):
        path, last = ".".join(parts[: i + 1]), i == len(parts) - 1
        base = _unwrap(tp)[0]
        if dataclasses.is_dataclass(base):
            if part not in _keys(base):
                raise _unknown_key(".".join(parts[:i]), part, _keys(base))
            child_tp = _hints(base)[part]
            if last:
                node[part] = Text(text)
                return
            child_base = _unwrap(child_tp)[0]
            if dataclasses.is_dataclass(child_base):
                node[part] = _as_mapping(node.get(part), child_base, path, item)
            elif typing.get_origin(child_base) is tuple and dataclasses.is_dataclass(typing.get_args(child_base)[0]):
                entries = node.get(part)
                node[part] = [] if entries is None else entries if isinstance(entries, list) else [entries]
            elif typing.get_origin(child_base) is dict:
                node[part] = {} if node.get(part) is None else node[part]
            else:
                raise ExperimentError(f"override {item}: {path} takes {_describe(child_tp, {})}; it has no keys")
            node, tp = node[part], child_tp
        elif typing.get_origin(base) is tuple:  # a list of entries, by index or name
            cls = typing.get_args(base)[0]
            index = _entry_index(node, cls, part, path, item)
            if last:
                node[index] = Text(text)
                return
            node[index] = _as_mapping(node[index], cls, path, item)
            node, tp = node[index], cls
        else:  # options: {option: value}, or per algorithm {algorithm: {option: value}}
            nested = typing.get_args(base)[1] is dict
            if len(parts) - i != (2 if nested else 1):
                where, example = ".".join(parts[:i]), ("options.drsac.latent_dim=20" if nested
                                                       else "algorithms.1.options.latent_dim=20")
                raise ExperimentError(f"override {item}: {where} takes {where}.{'ALGORITHM.' if nested else ''}"
                                      f"OPTION=VALUE, e.g. {example}")
            if nested:
                if not isinstance(node.setdefault(part, {}), dict):
                    raise ExperimentError(f"override {item}: {path} takes a mapping of option to value")
                node = node[part]
            node[parts[-1]] = Text(text)
            return


# -- checks against the registries and presets -----------------------------------------------------
def _at(path: str, fn, *args):
    """``fn(*args)``, with an OptionError or ValueError as an ExperimentError naming ``path``."""
    try:
        return fn(*args)
    except (OptionError, ValueError) as e:
        raise ExperimentError(f"{path}: {e}") from None


def _option_text(value) -> str:
    """A typed option value as ``train --option`` reads it."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "none"
    if isinstance(value, (tuple, list)):
        return ",".join(str(v) for v in value)
    return repr(value) if isinstance(value, float) else str(value)


def _typed_options(raw: dict, spec, path: str) -> dict:
    """An algorithm's options typed and bounded by its config's fields."""
    types = field_types(spec.config_cls)
    out = {}
    for key, value in raw.items():
        if key not in types:
            raise _unknown_key(path, key, sorted(types))
        try:
            out[key] = parse_value(key, types[key], value if isinstance(value, str) else _option_text(value))
        except OptionError:
            raise ExperimentError(f"{_join(path, key)}: {key} takes {describe(key, types[key])}, "
                                  f"got {_shown(value)}") from None
    return out


def _check(exp: Experiment) -> Experiment:
    """The experiment with its names checked against the registries and its options typed."""
    from robustbench_rl import envs as env_registry
    from robustbench_rl.algorithms import ALGORITHMS
    from robustbench_rl.datasets import BEHAVIORS, ENGINES, PROTOCOLS
    from robustbench_rl.executors import EXECUTORS
    from robustbench_rl.report import artifact_names

    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", exp.name or ""):
        raise ExperimentError(f"name: '{exp.name}' is not a file name (letters, digits, '.', '_', '-')")
    _at("preset", check_choice, exp.preset, PRESET_NAMES, "preset")
    for i, env in enumerate(exp.envs):
        _at(f"envs.{i}", check_choice, env, env_registry.ENVS, "env")
        _at(f"envs.{i}", get_preset, exp.preset, env)
    d = exp.dataset
    if d.preset is not None:
        _at("dataset.preset", check_choice, d.preset, PRESET_NAMES, "preset")
    if d.protocol is not None:
        _at("dataset.protocol", check_choice, d.protocol, PROTOCOLS, "data protocol")
    if d.behavior is not None:
        _at("dataset.behavior", check_choice, d.behavior, BEHAVIORS, "behavior algorithm")
    if d.behavior_engine is not None:
        _at("dataset.behavior_engine", check_choice, d.behavior_engine, ENGINES, "behavior engine")
    _at("executor.name", check_choice, exp.executor.name, EXECUTORS, "executor")
    options = {}
    for algo, raw in exp.options.items():
        _at(f"options.{algo}", check_choice, algo, ALGORITHMS, "algorithm")
        options[algo] = _typed_options(raw, ALGORITHMS[algo], f"options.{algo}")
    entries = []
    for i, entry in enumerate(exp.algorithms):
        path = f"algorithms.{i}"
        _at(f"{path}.name", check_choice, entry.name, ALGORITHMS, "algorithm")
        spec = ALGORITHMS[entry.name]
        if entry.deltas is not None and not spec.robust:
            raise ExperimentError(f"{path}.deltas: {entry.name} is not robust; it takes no deltas")
        entries.append(dataclasses.replace(entry, options=_typed_options(entry.options, spec, f"{path}.options")))
    if exp.train.keep_checkpoints and exp.train.eval_every is None:
        raise ExperimentError("train.keep_checkpoints: keeps the model at each evaluation point; give "
                              "train.eval_every with it")
    for i, name in enumerate(exp.train.logger):
        _at(f"train.logger.{i}", check_choice, name, LOGGERS, "logger")
    tasks = []
    for i, sweep in enumerate(exp.sweeps):
        path = f"sweeps.{i}"
        _at(f"{path}.select", parse_selection, sweep.select)
        for j, env in enumerate(sweep.envs or ()):
            if env not in exp.envs:
                raise ExperimentError(f"{path}.envs.{j}: '{env}' is not an env of the experiment; envs: "
                                      f"{', '.join(exp.envs)}")
        for env in sweep.envs or exp.envs:
            spec = env_registry.get_spec(env)
            valid = [p.name for p in spec.params] + list(env_registry.PERTURBATION_KINDS)
            _at(f"{path}.param", check_choice, sweep.param, valid, f"parameter of {env}")
            if (env, sweep.param) in tasks:
                raise ExperimentError(f"{path}: a second sweep of {env} {sweep.param}")
            tasks.append((env, sweep.param))
            for lv in sweep.levels or ():
                _at(f"{path}.levels", spec.validate, env_registry.Perturbation.single(sweep.param, lv))
    figures, tables = artifact_names(tasks, list(exp.envs))
    for what, names, valid in (("figures", exp.report.figures, figures), ("tables", exp.report.tables, tables)):
        for i, name in enumerate(names or ()):
            _at(f"report.{what}.{i}", check_choice, name, valid, what[:-1])
    return dataclasses.replace(exp, options=options, algorithms=tuple(entries))


MAX_FILE_BYTES = 256 * 1024  # an experiment file's size, checked before it is parsed
MAX_DEPTH = 12  # its nesting (the schema's deepest is 4: algorithms.0.options.key)


def _check_shape(text: str, path: Path) -> None:
    """Before anything is built from it: no YAML alias (``*name``, with which a few hundred bytes
    expand to gigabytes once walked) and no nesting deeper than MAX_DEPTH; ExperimentError (one line)."""
    import yaml

    depth = 0
    for event in yaml.parse(text, Loader=yaml.SafeLoader):
        if isinstance(event, yaml.AliasEvent):
            line = event.start_mark.line + 1
            raise ExperimentError(f"{path}: line {line}: a YAML alias (*{event.anchor}); experiment files take none, "
                                  f"write the value out")
        if isinstance(event, (yaml.MappingStartEvent, yaml.SequenceStartEvent)):
            depth += 1
            if depth > MAX_DEPTH:
                raise ExperimentError(f"{path}: line {event.start_mark.line + 1}: nested deeper than {MAX_DEPTH} "
                                      f"levels; the schema's deepest is 4")
        elif isinstance(event, (yaml.MappingEndEvent, yaml.SequenceEndEvent)):
            depth -= 1


def load(path: Path, overrides: list[str] = ()) -> Experiment:
    """The experiment of the YAML file ``path`` with ``overrides`` (``key.path=value``) applied,
    checked against the schema, the registries and the presets; ExperimentError (one line) otherwise."""
    import yaml

    path = Path(path)
    try:
        if path.is_file() and path.stat().st_size > MAX_FILE_BYTES:
            raise ExperimentError(f"{path}: {path.stat().st_size:,} bytes; an experiment file takes at most "
                                  f"{MAX_FILE_BYTES:,}")
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ExperimentError(f"no experiment file at {path}; e.g. configs/quick/pendulum.yaml") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ExperimentError(f"{path}: cannot read it ({getattr(e, 'strerror', None) or e})") from None
    try:
        _check_shape(text, path)
        raw = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise ExperimentError(f"{path}: not valid YAML{where}: {getattr(e, 'problem', None) or e}") from None
    raw = {} if raw is None else raw
    if not isinstance(raw, dict):
        raise ExperimentError(f"{path}: takes {_mapping_text(Experiment)}, got {_shown(raw)}")
    raw.pop("resolved", None)  # a saved copy's record of what the presets gave: resolved anew
    try:
        for item in overrides:
            apply_override(raw, item)
        exp = _build(Experiment, raw, "")
        return _check(exp if exp.name is not None else dataclasses.replace(exp, name=path.stem))
    except ExperimentError as e:
        raise ExperimentError(f"{path}: {e}") from None


# -- what an experiment resolves to ----------------------------------------------------------------
@dataclass(frozen=True)
class DatasetPlan:
    env: str
    preset: str
    behavior: str
    behavior_steps: int
    samples: int
    epsilon: float
    protocol: str
    seed: int
    path: Path

    @property
    def spec(self) -> store.DatasetSpec:
        return store.DatasetSpec(env=self.env, behavior=self.behavior, behavior_steps=self.behavior_steps,
                                 epsilon=self.epsilon, samples=self.samples, seed=self.seed, protocol=self.protocol)


@dataclass(frozen=True)
class TrainPlan:
    env: str
    entry: AlgorithmEntry
    options: dict  # the entry's options over the experiment's for its algorithm
    deltas: tuple  # (None,) for a non-robust algorithm
    steps: int  # policy steps (train --steps)
    gradient_steps: int  # with the VAE's pre-training
    configs: tuple  # the algorithm's config for each delta
    runs: tuple  # (delta, seed, run directory)
    timeouts_as_terminals: bool
    seeds: tuple[int, ...]  # the entry's, else the experiment's


@dataclass(frozen=True)
class SweepPlan:
    env: str
    sweep: SweepSettings
    levels: tuple
    episodes: int


@dataclass(frozen=True)
class Resolved:
    experiment: Experiment
    data_dir: Path
    results_dir: Path
    datasets: tuple[DatasetPlan, ...]
    trainings: tuple[TrainPlan, ...]
    sweeps: tuple[SweepPlan, ...]
    figures: tuple[str, ...]
    tables: tuple[str, ...]

    @property
    def algorithms(self) -> list[str]:
        """The experiment's algorithm names, each once, in order: the sweeps' --algos."""
        return list(dict.fromkeys(e.name for e in self.experiment.algorithms))


def resolve(exp: Experiment, data_dir: Path, results_dir: Path) -> Resolved:
    """Every dataset, training and sweep of ``exp`` with the preset's values where the file has none,
    and every run directory, as the commands resolve them."""
    from robustbench_rl.algorithms import ALGORITHMS
    from robustbench_rl.pipeline import run_options
    from robustbench_rl.training import build_config

    datasets, trainings, sweeps = [], [], []
    entry_of: dict[Path, int] = {}  # run directory -> the entry that trains it
    for env in exp.envs:
        d = exp.dataset
        dp = get_preset(d.preset or exp.preset, env)
        behavior, protocol = d.behavior or dp.behavior, d.protocol or dp.data_protocol
        steps, samples = d.behavior_steps or dp.behavior_steps, d.samples or dp.samples
        eps = dp.epsilon if d.epsilon is None else d.epsilon
        spec = store.DatasetSpec(env=env, behavior=behavior, behavior_steps=steps, epsilon=eps, samples=samples,
                                 seed=d.seed, protocol=protocol)
        datasets.append(DatasetPlan(env, d.preset or exp.preset, behavior, steps, samples, eps, protocol, d.seed,
                                    spec.path(data_dir)))
        p = get_preset(exp.preset, env)
        for i, entry in enumerate(exp.algorithms):
            spec = ALGORITHMS[entry.name]
            options = {**exp.options.get(entry.name, {}), **entry.options}
            deltas = (entry.deltas or exp.deltas or (p.delta,)) if spec.robust else (None,)
            configs = tuple(_at(f"algorithms.{i}", build_config, spec, p, delta, options) for delta in deltas)
            name_options, timeouts = run_options(options, exp.train.timeouts_as_terminals, p)
            steps = entry.steps or exp.train.steps or p.steps_for(entry.name)
            runs = tuple((delta, s, store.run_dir(results_dir, env, entry.name, delta, s, name_options))
                         for delta in deltas for s in entry.seeds or exp.seeds)
            for _, _, path in runs:
                if entry_of.setdefault(path, i) != i:
                    raise ExperimentError(f"algorithms.{i}: trains {path.name} of {env} as algorithms.{entry_of[path]} "
                                          f"does; give one entry per run")
            trainings.append(TrainPlan(env, entry, options, deltas, steps,
                                       steps + spec.cls.pretrain_steps(configs[0]), configs, runs,
                                       timeouts, tuple(entry.seeds or exp.seeds)))
        for sweep in exp.sweeps:
            if env in (sweep.envs or exp.envs):
                levels = sweep.levels or p.sweep_levels.get(sweep.param)
                if levels is None:
                    raise ExperimentError(f"sweeps: no default levels for {env} {sweep.param} in the {exp.preset} "
                                          f"preset; give them, e.g. sweeps.{sweep.param}.levels=1.0,1.2,1.4")
                sweeps.append(SweepPlan(env, sweep, tuple(levels), sweep.episodes or exp.episodes or p.episodes))
    tasks = [(s.env, s.sweep.param) for s in sweeps]
    figures = exp.report.figures if exp.report.figures is not None else tuple(f"{e}_{p}" for e, p in tasks)
    tables = exp.report.tables if exp.report.tables is not None else (
        ("leaderboard",) if tasks else ()) + ("training_time",)
    return Resolved(exp, Path(data_dir), Path(results_dir), tuple(datasets), tuple(trainings), tuple(sweeps),
                    tuple(figures), tuple(tables))


# -- the commands and the plan ---------------------------------------------------------------------
def _common(r: Resolved, preset: str, data: bool = True, results: bool = True) -> list[str]:
    """--preset, --data-dir and --results-dir where they differ from the commands' defaults."""
    out = ["--preset", preset] if preset != "paper" else []
    if data and r.data_dir != Path("datasets"):
        out += ["--data-dir", str(r.data_dir)]
    if results and r.results_dir != Path("results"):
        out += ["--results-dir", str(r.results_dir)]
    return out


def _flag(name: str, value) -> list[str]:
    return [] if value is None else [name, str(value)]


def _executor(exp: Experiment) -> list[str]:
    x = exp.executor
    return (["--executor", x.name] if x.name != "local" else []) + _flag("--workers", x.workers) + _flag(
        "--address", x.address)


def _numbers(values) -> str:
    return ",".join(repr(float(v)) for v in values)


def gen_data_words(r: Resolved, ds: DatasetPlan) -> list[str]:
    d = r.experiment.dataset
    return (["gen-data", ds.env] + _flag("--behavior", d.behavior) + _flag("--behavior-steps", d.behavior_steps)
            + _flag("--samples", d.samples) + _flag("--epsilon", None if d.epsilon is None else repr(d.epsilon))
            + _flag("--protocol", d.protocol) + (["--seed", str(d.seed)] if d.seed else [])
            + _flag("--checkpoint-every", d.checkpoint_every) + _flag("--behavior-engine", d.behavior_engine)
            + _common(r, ds.preset, results=False))


def train_words(r: Resolved, t: TrainPlan, ds: DatasetPlan) -> list[str]:
    exp, entry = r.experiment, t.entry
    words = ["train", entry.name, "--env", t.env]
    if t.deltas != (None,) and (entry.deltas or exp.deltas):
        words += ["--delta", _numbers(t.deltas)]
    words += _flag("--steps", entry.steps or exp.train.steps)
    words += ["--seeds", ",".join(map(str, t.seeds)), "--dataset", ds.path.name]
    for key, value in t.options.items():
        words += ["--option", f"{key}={_option_text(value)}"]
    tr = exp.train
    words += _flag("--eval-every", tr.eval_every) + _flag("--eval-episodes", tr.eval_episodes)
    if tr.timeouts_as_terminals is not None:
        words.append("--timeouts-as-terminals" if tr.timeouts_as_terminals else "--timeouts-apart")
    if tr.checkpoint_every != 1000:
        words += ["--checkpoint-every", str(tr.checkpoint_every)]
    if tr.keep_checkpoints:
        words.append("--keep-checkpoints")
    if tuple(tr.logger) != (CSV,):
        words += ["--logger", ",".join(tr.logger)]
    return words + _executor(exp) + _common(r, exp.preset)


def sweep_words(r: Resolved, s: SweepPlan) -> list[str]:
    exp = r.experiment
    words = ["sweep", "--param", s.sweep.param, "--env", s.env]
    if s.sweep.levels is not None:
        words += ["--levels", _numbers(s.levels)]
    words += _flag("--episodes", s.sweep.episodes or exp.episodes)
    if s.sweep.select != "final":
        words += ["--select", s.sweep.select]
    return words + ["--algos", ",".join(r.algorithms)] + _executor(exp) + _common(r, exp.preset)


def report_words(r: Resolved) -> list[str]:
    return ["report"] + _common(r, r.experiment.preset)


@dataclass(frozen=True)
class Stage:
    """One command of an experiment: its command line (after ``robustbench``), the jobs it has left
    and had done before, what it does, its estimate, its run directories, and the complete runs of
    other settings that its training would refuse."""

    kind: str  # gen-data | train | sweep | report
    title: str
    words: tuple[str, ...]
    todo: int
    done: int
    detail: str
    estimate: costs.Estimate
    runs: str = ""
    refused: tuple[str, ...] = ()


def _gen_data_stage(r: Resolved, ds: DatasetPlan) -> Stage:
    from robustbench_rl.datasets import is_recipe, saved_progress

    recipe = is_recipe(ds.path)  # as gen-data decides (and then verifies)
    exists = ds.path.is_dir() and not recipe
    detail = (f"{ds.path}: exists" if exists else f"{ds.path}: {ds.behavior}, {ds.behavior_steps:,} behavior steps, "
              f"{ds.protocol} protocol, {ds.samples:,} transitions at epsilon {ds.epsilon:g}"
              + ("; its recipe only, the arrays rebuilt from its behavior policy" if recipe else ""))
    engine = r.experiment.dataset.behavior_engine or "suite"
    done = (ds.behavior_steps, 0) if recipe else saved_progress(r.data_dir, ds.spec)
    if not exists and not recipe and any(done):  # as gen-data plans it: from its checkpoint
        detail += (f"; resumes at {done[1]:,} transitions" if done[1] else f"; resumes at {done[0]:,} behavior steps")
    est = costs.Estimate() if exists else costs.gen_data_estimate(
        ds.env, ds.behavior, ds.behavior_steps, ds.samples, ds.protocol, done, engine)
    return Stage("gen-data", f"gen-data {ds.env}", tuple(gen_data_words(r, ds)), 0 if exists else 1,
                 1 if exists else 0, detail, est)


def _train_stage(r: Resolved, t: TrainPlan, ds: DatasetPlan, p: EnvPreset) -> Stage:
    from robustbench_rl.algorithms import ALGORITHMS
    from robustbench_rl.pipeline import group_jobs, run_differences

    exp, spec = r.experiment, ALGORITHMS[t.entry.name]
    manifest_path = ds.path / store.MANIFEST_FILE
    manifest = store.read_json(manifest_path) if manifest_path.is_file() else None
    todo: dict = {}
    refused = []
    for delta, seed, path in t.runs:
        if not store.is_complete(path):
            todo.setdefault(delta, []).append(seed)
            continue
        differs = [] if manifest is None else run_differences(
            path, t.steps, manifest, ds.path.name, t.configs[t.deltas.index(delta)], exp.train.eval_every,
            t.timeouts_as_terminals, exp.train.keep_checkpoints)
        if differs:
            refused.append(f"{path} ({'; '.join(differs)})")
    jobs = [len(job) for seeds in todo.values() for job in group_jobs(spec.seed_vectorized, seeds)]
    n_eval = p.episodes if exp.train.eval_episodes is None else exp.train.eval_episodes
    curve_points = costs.curve_points(t.gradient_steps, exp.train.eval_every)
    est = costs.Estimate()
    for seeds in jobs:
        est += costs.train_estimate(t.env, t.entry.name, exp.preset, t.gradient_steps, seeds, n_eval, curve_points)
    n_todo = sum(map(len, todo.values()))
    label = t.entry.name + (f"[{store.options_tag(t.options)}]" if t.options else "")
    deltas = "" if t.deltas == (None,) else f" x {len(t.deltas)} delta{'s' if len(t.deltas) > 1 else ''}"
    detail = (f"{len(t.seeds)} seed{'s' if len(t.seeds) > 1 else ''}{deltas}, {t.gradient_steps:,} gradient "
              f"steps each: {len(t.runs) - n_todo} of {len(t.runs)} runs complete before")
    complete = {path for delta, seed, path in t.runs if seed not in todo.get(delta, [])}
    runs = f"{t.runs[0][2].parent}/: " + ", ".join(path.name + (" (complete)" if path in complete else "")
                                                    for _, _, path in t.runs)
    return Stage("train", f"train {label} on {t.env}", tuple(train_words(r, t, ds)), len(jobs),
                 len(t.runs) - n_todo, detail, est, runs, tuple(refused))


def _sweep_stage(r: Resolved, s: SweepPlan, planned: list[Path]) -> Stage:
    from robustbench_rl.evaluation import EvalJob, job_path, load_job_result
    from robustbench_rl.executors import default_workers

    exp = r.experiment
    wanted = set(r.algorithms)
    # as sweep --algos picks them: every complete run of the env of these algorithms, and those to train
    complete = [run for run in sorted(store.runs_dir(r.results_dir, s.env).glob("*")) if store.is_complete(run)]
    runs = [run for run in complete if store.read_run_config(run)["algo"] in wanted]
    runs += [path for path in planned if not store.is_complete(path)]
    done = 0
    for run in runs:
        if not store.is_complete(run):
            continue
        selection = parse_selection(s.sweep.select)
        chosen = cached_choice(r.results_dir, s.env, run, selection)  # None: a selection still to make
        if chosen is None:
            continue
        for lv in s.levels:
            job = EvalJob(str(run), "", 0, s.env, s.sweep.param, float(lv), s.episodes, chosen.checkpoint_sha256,
                          chosen.step, str(selection), selection.tag, chosen.episodes)
            done += load_job_result(job_path(r.results_dir, job), job) is not None
    total = len(runs) * len(s.levels)
    x = exp.executor
    workers = min(x.workers or default_workers(), max(1, total - done)) if x.name == "local" else (
        x.workers or default_workers())
    detail = (f"{len(runs)} run{'s' if len(runs) != 1 else ''} x {len(s.levels)} levels of {s.sweep.param}, "
              f"{s.episodes} episodes each: {done} of {total} jobs done before")
    return Stage("sweep", f"sweep {s.env} {s.sweep.param}", tuple(sweep_words(r, s)), total - done, done, detail,
                 costs.sweep_estimate(s.env, total - done, s.episodes, workers))


def plan(r: Resolved) -> list[Stage]:
    """The experiment's commands in order (per env: gen-data, train, sweep; then report), each with
    what it has left to do as the files on disk say now."""
    by_env = {ds.env: ds for ds in r.datasets}
    stages = []
    for env in r.experiment.envs:
        p = get_preset(r.experiment.preset, env)
        stages.append(_gen_data_stage(r, by_env[env]))
        trainings = [t for t in r.trainings if t.env == env]
        stages += [_train_stage(r, t, by_env[env], p) for t in trainings]
        planned = [path for t in trainings for _, _, path in t.runs]
        stages += [_sweep_stage(r, s, planned) for s in r.sweeps if s.env == env]
    if r.experiment.report.enabled:
        what = ", ".join([f"figures/{n}.png" for n in r.figures] + [f"tables/{n}.md" for n in r.tables])
        output = r.experiment.report.output
        stages.append(Stage("report", "report", tuple(report_words(r)), 0, 0,
                            f"{what or 'every figure and table'} under {r.results_dir}"
                            + (f", copied to {output}" if output else ""), costs.Estimate()))
    return stages


# -- the saved copy and the report's outputs -------------------------------------------------------
def _plain(value):
    """A schema value as plain YAML data; an entry with nothing but its name as the name alone."""
    if dataclasses.is_dataclass(value):
        out = {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        short = getattr(type(value), "SHORT", None)
        if short and all(v in (None, {}) for k, v in out.items() if k != short):
            return out[short]
        return out
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, Path) or isinstance(value, str):
        return str(value)
    return value


def to_yaml(r: Resolved) -> str:
    """The experiment as it runs: every key explicit, and under ``resolved`` what the presets gave."""
    import yaml

    exp = dataclasses.replace(r.experiment, data_dir=str(r.data_dir), results_dir=str(r.results_dir))
    doc = _plain(exp)
    resolved = {}
    for ds in r.datasets:
        resolved[ds.env] = {
            "dataset": {k: _plain(v) for k, v in dataclasses.asdict(ds).items() if k != "env"},
            "runs": [{"algo": t.entry.name, "options": _plain(t.options), "delta": delta, "seed": seed,
                      "steps": t.steps, "gradient_steps": t.gradient_steps,
                      "timeouts_as_terminals": t.timeouts_as_terminals, "path": str(path)}
                     for t in r.trainings if t.env == ds.env for delta, seed, path in t.runs],
            "sweeps": [{"param": s.sweep.param, "levels": list(s.levels), "episodes": s.episodes}
                       for s in r.sweeps if s.env == ds.env],
        }
    doc["resolved"] = resolved
    header = ("# The experiment as `robustbench run` ran it: the file with its overrides, every key explicit.\n"
              "# `resolved` records what each env's preset gave; running this file resolves it anew.\n")
    class NoAliases(yaml.SafeDumper):  # a value met twice is written out twice: load takes no alias
        def ignore_aliases(self, data):
            return True

    return header + yaml.dump(doc, Dumper=NoAliases, sort_keys=False, default_flow_style=None, width=110)


def saved_path(r: Resolved) -> Path:
    return store.experiment_copy(r.results_dir, r.experiment.name)


def report_files(r: Resolved) -> tuple[list[Path], list[str]]:
    """The files of the experiment's figures and tables under the results directory, and the names
    of those the report has not written."""
    found, missing = [], []
    for what, folder, exts, names in (("figure", "figures", ("png", "pdf"), r.figures),
                                      ("table", "tables", ("csv", "md", "tex"), r.tables)):
        for name in names:
            files = [r.results_dir / folder / f"{name}.{ext}" for ext in exts]
            files = [f for f in files if f.is_file()]
            found += files
            if not files:
                missing.append(f"{what} {name}")
    return found, missing


def copy_outputs(files: list[Path], output: Path) -> list[Path]:
    """Each file copied (atomically) into ``output``; the copies."""
    import shutil

    out = []
    for src in files:
        dst = Path(output) / src.parent.name / src.name
        store.atomic_write(dst, lambda p, src=src: shutil.copyfile(src, p))
        out.append(dst)
    return out
