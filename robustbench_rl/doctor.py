"""``robustbench doctor``: the facts a bug report needs, and whether every env of the suite can be made.

- :func:`environment` is cheap (no env is built) and has the same keys on every machine: the versions
  of Python and the packages the suite's numbers depend on, the CPU (model, the flags that decide its
  speed: avx2, avx512*, amx*) and what ``"auto"`` precision resolves to on it, the thread count the
  suite uses, CUDA, and which optional extras are installed. A run can record it in its config.
- :func:`check_envs` builds each env of the registry, resets it with a seed and takes one step.

A missing package or an env that cannot be made is a ``problem``: one line, with the fix (the
``pip install`` of the requirement as the suite's metadata states it).
"""

from __future__ import annotations

import importlib.metadata
import os
import platform
import re
import shlex
import time
import warnings

DISTRIBUTION = "robustbench-rl"
PACKAGES = ("torch", "d3rlpy", "gymnasium", "mujoco", "box2d", "numpy")  # besides Python
CPU_FLAGS = re.compile(r"^(avx2|avx512.*|amx.*)$")  # the flags that decide the fast paths' speed
REINSTALL = "pip install -e .  (from the suite's checkout), then rerun robustbench doctor"


def _name(requirement: str) -> str:
    """The distribution name of a requirement string (``"minari[hdf5]<0.6"`` -> ``"minari"``)."""
    return re.match(r"[A-Za-z0-9._-]+", requirement).group(0)


def _requirements() -> dict[str | None, list[str]]:
    """The suite's requirements by extra (None: the core dependencies), from its installed metadata."""
    try:
        requires = importlib.metadata.requires(DISTRIBUTION) or []
    except importlib.metadata.PackageNotFoundError:
        return {}
    out: dict[str | None, list[str]] = {}
    for line in requires:
        spec, extra = _split(line)
        out.setdefault(extra, []).append(spec)
    return out


def _split(line: str) -> tuple[str, str | None]:
    """A metadata requirement line as (requirement, the extra that brings it or None)."""
    spec, _, marker = line.partition(";")
    extra = re.search(r"""extra\s*==\s*["']([^"']+)["']""", marker)
    return spec.strip(), extra.group(1) if extra else None


def _version(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def install_fix(name: str, requirements: dict[str | None, list[str]] | None = None) -> str:
    """The ``pip install`` that brings distribution (or import name) ``name``, with the suite's version bounds."""
    requirements = _requirements() if requirements is None else requirements
    for reqs in requirements.values():
        for req in reqs:
            if _name(req).lower() == name.lower():
                return f"pip install {shlex.quote(req)}"
    return f"pip install {shlex.quote(name)}"


def _versions(requirements) -> tuple[dict[str, str | None], list[dict]]:
    versions: dict[str, str | None] = {"python": platform.python_version()}
    problems = []
    for name in PACKAGES:
        versions[name] = _version(name)
        if versions[name] is None:
            problems.append({"what": name, "problem": f"{name} is not installed",
                             "fix": install_fix(name, requirements)})
    return versions, problems


def _cpu() -> dict:
    """Model and relevant flags: /proc/cpuinfo on Linux, ``platform`` elsewhere (no flags there)."""
    model, flags = None, []
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "model name" and model is None:
                    model = value.strip()
                elif key in ("flags", "Features") and not flags:
                    flags = sorted(w for w in value.split() if CPU_FLAGS.match(w))
                if model is not None and flags:
                    break
    except OSError:
        pass
    return {"model": model or platform.processor() or platform.machine() or None,
            "machine": platform.machine() or None, "cores": os.cpu_count(), "flags": flags}


def _torch_facts() -> tuple[dict, list[dict]]:
    """Precision, threads and CUDA: what needs torch (and the suite's own resolution of "auto")."""
    facts = {"torch_cpu_capability": None, "precision_auto": None, "threads": None,
             "cuda": {"available": False, "torch_cuda": None, "devices": []}}
    try:
        import torch
    except ImportError as e:  # a missing torch is a problem of the versions already
        broken = [{"what": "torch", "problem": f"torch cannot be imported ({_first_line(e)})",
                   "fix": install_fix("torch")}]
        return facts, broken if _version("torch") else []
    from robustbench_rl.runtime import fair_threads, live_processes

    problems = []
    facts["torch_cpu_capability"] = torch.backends.cpu.get_cpu_capability()
    try:
        from robustbench_rl.algorithms.common import resolve_precision

        facts["precision_auto"] = resolve_precision("train_precision", "auto")
    except Exception as e:  # an algorithm's import failed (d3rlpy missing): the rest still reports
        problems.append({"what": "precision", "problem": f"'auto' precision cannot be resolved ({_first_line(e)})",
                         "fix": _fix_for(e)})
    facts["threads"] = {
        "suite": fair_threads(),  # None: torch's own (ROBUSTBENCH_THREADS=default)
        "torch": torch.get_num_threads(),
        "cores_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "robustbench_processes": live_processes(),
        "ROBUSTBENCH_THREADS": os.environ.get("ROBUSTBENCH_THREADS"),
        "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS"),
    }
    available = bool(torch.cuda.is_available())
    facts["cuda"] = {"available": available, "torch_cuda": torch.version.cuda,
                     "devices": [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())]
                     if available else []}
    return facts, problems


def _missing(requirement: str) -> bool:
    """Whether the distribution of ``requirement``, or one its own extras bring (``minari[hdf5]``), is missing."""
    name = _name(requirement)
    if _version(name) is None:
        return True
    wanted = set(re.findall(r"[A-Za-z0-9._-]+", requirement.partition("[")[2].partition("]")[0]))
    try:
        lines = importlib.metadata.requires(name) or []
    except importlib.metadata.PackageNotFoundError:
        return False
    return any(extra in wanted and _version(_name(spec)) is None for spec, extra in map(_split, lines))


def _extras(requirements) -> dict[str, dict]:
    """Per optional extra of the suite: installed or not, its missing requirements and their install."""
    out = {}
    for extra in sorted(k for k in requirements if k is not None):
        missing = [req for req in requirements[extra] if _missing(req)]
        out[extra] = {"installed": not missing, "missing": missing,
                      "fix": "pip install " + " ".join(shlex.quote(r) for r in missing) if missing else None}
    return out


def environment() -> dict:
    """The machine and the installation, without building an env (fast; the same keys everywhere)."""
    requirements = _requirements()
    versions, problems = _versions(requirements)
    torch_facts, torch_problems = _torch_facts()
    cpu = _cpu()
    cpu["torch_capability"] = torch_facts.pop("torch_cpu_capability")
    return {"versions": versions, "cpu": cpu, "precision_auto": torch_facts["precision_auto"],
            "threads": torch_facts["threads"], "cuda": torch_facts["cuda"], "extras": _extras(requirements),
            "suite_installed": bool(requirements), "problems": problems + torch_problems}


def suite_revision() -> dict:
    """The suite's version and, where it runs from a git checkout, its commit and whether the
    checkout's tracked files differ from it (None where it is not one: an installed wheel, no git)."""
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    commit, dirty = None, None
    try:
        if not (root / "pyproject.toml").is_file():  # an installed copy: no checkout of its own
            raise OSError
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip() or None
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                                    capture_output=True, text=True, timeout=10, check=True).stdout.strip())
    except (OSError, subprocess.SubprocessError):
        pass  # not a git checkout (an installed wheel), or no git
    from robustbench_rl import __version__

    return {"version": __version__, "commit": commit, "uncommitted_changes": dirty}


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return f"{type(e).__name__}: {text.splitlines()[0]}" if text else type(e).__name__


def _fix_for(e: BaseException) -> str:
    """The install that fixes a failed import somewhere in ``e``'s chain (gymnasium raises
    DependencyNotInstalled from the ImportError), else reinstalling the suite."""
    seen = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, ImportError) and e.name:
            return install_fix(e.name.split(".")[0])
        e = e.__cause__ or e.__context__
    return REINSTALL


def check_envs() -> list[dict]:
    """Each env of the registry built (``envs.make``), reset with seed 0, one sampled action stepped,
    closed: ``{"env", "gym_id", "made", "seconds", "error", "fix"}`` per env (error and fix None when made)."""
    try:
        from robustbench_rl import envs
    except Exception as e:
        return [{"env": "all", "gym_id": None, "made": False, "seconds": 0.0, "error": _first_line(e),
                 "fix": _fix_for(e)}]
    out = []
    for key, spec in envs.ENVS.items():
        t0, error, fix = time.perf_counter(), None, None
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                env = envs.make(key, seed=0)
                try:
                    env.reset(seed=0)
                    env.step(env.action_space.sample())
                finally:
                    env.close()
        except Exception as e:
            error, fix = _first_line(e), _fix_for(e)
        out.append({"env": key, "gym_id": spec.gym_id, "made": error is None,
                    "seconds": round(time.perf_counter() - t0, 3), "error": error, "fix": fix})
    return out


def format_report(env: dict, checks: list[dict]) -> list[str]:
    """The human-readable report: aligned sections, a problem as one line with its fix."""
    lines = ["versions"]
    fixes = {p["what"]: p["fix"] for p in env["problems"]}
    for name, version in env["versions"].items():
        lines.append(f"  {name:<12} {version}" if version else f"  {name:<12} MISSING; fix: {fixes[name]}")
    cpu, precision = env["cpu"], env["precision_auto"]
    why = {"bfloat16": " (native bf16: AMX or avx512-bf16)", "float32": " (no native bf16: no AMX, no avx512-bf16)"}
    lines += ["cpu", f"  {'model':<12} {cpu['model']} ({cpu['machine']}, {cpu['cores']} cores)",
              f"  {'flags':<12} {' '.join(cpu['flags']) or 'none of avx2, avx512*, amx*'}"
              + (f"  (torch uses {cpu['torch_capability']})" if cpu["torch_capability"] else ""),
              f"  {'precision':<12} auto -> {precision or 'unknown'}{why.get(precision, '')}; the reference "
              "backend: float32"]
    threads = env["threads"]
    lines.append("threads")
    if threads:
        if threads["suite"] is None:
            suite = "torch's own (ROBUSTBENCH_THREADS=default)"
        elif threads["ROBUSTBENCH_THREADS"] or threads["OMP_NUM_THREADS"]:
            var = "ROBUSTBENCH_THREADS" if threads["ROBUSTBENCH_THREADS"] else "OMP_NUM_THREADS"
            suite = f"{threads['suite']} (set by {var}={threads[var]})"
        else:
            suite = (f"{threads['suite']} (its share of {threads['cores_usable']} usable cores among the "
                     f"{threads['robustbench_processes']} robustbench process(es) registered now)")
        lines += [f"  {'suite':<12} {suite}", f"  {'torch':<12} {threads['torch']} (torch's count in this process)"]
    cuda = env["cuda"]
    lines += ["cuda", f"  {'available':<12} " + (", ".join(cuda["devices"]) if cuda["available"] else
                                                 "no" + ("" if cuda["torch_cuda"] else " (torch built without CUDA)"))]
    lines.append("extras")
    for name, extra in env["extras"].items():
        lines.append(f"  {name:<12} installed" if extra["installed"] else
                     f"  {name:<12} not installed (optional); to add it: {extra['fix']}")
    if not env["suite_installed"]:
        lines.append(f"  robustbench-rl's metadata is not installed; fix: {REINSTALL}")
    lines.append("envs")
    width = max([len(c["env"]) for c in checks] + [12])
    for c in checks:
        lines.append(f"  {c['env']:<{width}} ok ({c['gym_id']}, {c['seconds']:.2f} s)" if c["made"] else
                     f"  {c['env']:<{width}} CANNOT BE MADE: {c['error']}; fix: {c['fix']}")
    others = [p for p in env["problems"] if p["what"] not in env["versions"] or env["versions"][p["what"]]]
    lines += [f"problem: {p['problem']}; fix: {p['fix']}" for p in others]
    failed = sum(not c["made"] for c in checks)
    n = len(env["problems"]) + failed
    lines.append(f"{len(checks) - failed} of {len(checks)} envs made; "
                 + (f"{n} problem(s), each on its line above with its fix" if n else "no problems"))
    return lines
