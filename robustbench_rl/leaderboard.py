"""The robustness scores of every swept run, from what is on disk: sweeps normalized by their
dataset's references (:mod:`robustbench_rl.references`), per-seed area/worst/drop
(:mod:`robustbench_rl.scores`), per-task CIs over seeds, aggregates over tasks, probabilities of
improvement and the comparison of two runs' labels.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from robustbench_rl import envs
from robustbench_rl import references, scores, store
from robustbench_rl.evaluation import load_sweeps
from robustbench_rl.publish import display_name, sort_key, split_label

ONE_SEED = "†"  # marks a cell that rests on one seed (its CI is degenerate)
# marks an aggregate over a task with fewer than scores.SMALL_N runs: its stratified bootstrap
# interval is then close to the runs' range, not a 95% interval
FEW_RUNS = "‡"
DEFAULT_MARGIN = 5.0  # compare's equivalence margin, in normalized-return points of area


@dataclass
class Scores:
    curves: pd.DataFrame  # env, param, algo, seed, level, return_mean, normalized
    runs: pd.DataFrame  # env, param, algo, seed, area, worst, drop (one row per run with finite scores)
    references: pd.DataFrame  # env, dataset, source, random, behavior, episodes
    notes: list[str]

    @property
    def labels(self) -> list[str]:
        return sorted(self.runs["algo"].unique(), key=sort_key)

    @property
    def tasks(self) -> list[tuple[str, str]]:
        return sorted({(e, p) for e, p in zip(self.runs["env"], self.runs["param"])})

    def task_values(self, label: str, metric: str) -> dict[tuple[str, str], np.ndarray]:
        sub = self.runs[self.runs["algo"] == label]
        return {(e, p): g[metric].to_numpy() for (e, p), g in sub.groupby(["env", "param"]) if len(g)}


def nominal_level(env_key: str, param: str) -> float:
    """The level at which the perturbation leaves the env nominal (0 for the noise kinds)."""
    if param in envs.PERTURBATION_KINDS:
        return 0.0
    return envs.get_spec(env_key).param(param).nominal_level


def _run_datasets(results_dir: Path, data_dir: Path | None, env_key: str) -> dict[tuple[str, int], Path | None]:
    """(sweep label, seed) -> the directory of the dataset the run trained on, or None when it is not on disk."""
    runs = [r for r in sorted(store.runs_dir(results_dir, env_key).glob("*")) if store.is_complete(r)]
    configs = [store.read_run_config(r) for r in runs]
    out = {}
    for cfg, label in zip(configs, store.run_labels(configs)):
        ds = cfg.get("dataset", {})
        path = Path(ds.get("path", ""))
        if not (path / store.MANIFEST_FILE).is_file() and data_dir is not None:
            path = store.dataset_dir(data_dir, env_key, ds.get("name", ""))
        out[(label, int(cfg["seed"]))] = path if (path / store.MANIFEST_FILE).is_file() else None
    return out


def _env_references(results_dir, data_dir, env_key, sweeps, preset_refs, notes) -> dict[tuple[str, int], dict]:
    """(label, seed) -> its references, for every swept run of the env that has them."""
    keys = {(a, int(s)) for _, _, summary, _ in sweeps for a, s in zip(summary["algo"], summary["seed"])}
    if preset_refs is not None:
        ref = references.from_preset(env_key, preset_refs)
        return {k: ref for k in keys}
    datasets = _run_datasets(results_dir, data_dir, env_key)
    known = {p for p in datasets.values() if p is not None}
    episodes = int(max(int(s["episodes"].max()) for _, _, s, _ in sweeps))
    by_dataset, out = {}, {}
    for key in sorted(keys):
        ds = datasets.get(key, next(iter(known)) if len(known) == 1 else None)
        if ds is None:
            notes.append(f"{env_key} {display_name(key[0])} seed {key[1]}: its dataset is not on disk "
                         f"(--data-dir), so it has no references and no normalized score")
            continue
        if ds not in by_dataset:
            try:
                by_dataset[ds] = references.load_or_measure(results_dir, env_key, ds, episodes)
            except store.StoreError as e:
                notes.append(f"{env_key}: no references ({e}); its runs have no normalized score")
                by_dataset[ds] = None
            ref = by_dataset[ds]
            if ref is not None and not ref["behavior"]["return_mean"] != ref["random"]["return_mean"]:
                notes.append(f"{env_key}: the behavior policy's return equals the random policy's "
                             f"({ref['random']['return_mean']:g}); no normalized score for its runs")
                by_dataset[ds] = None
        if by_dataset[ds] is not None:
            out[key] = by_dataset[ds]
    return out


def compute(results_dir: Path, data_dir: Path | None, preset_refs: Callable[[str], object]) -> Scores:
    """Every sweep under ``results_dir`` normalized and scored. ``preset_refs(env)`` gives the preset's
    fixed references of an env, or None to measure them."""
    sweeps = load_sweeps(results_dir)
    notes: list[str] = []
    curves, ref_rows = [], {}
    for env_key in sorted({s[0] for s in sweeps}):
        env_sweeps = [s for s in sweeps if s[0] == env_key]
        refs = _env_references(results_dir, data_dir, env_key, env_sweeps, preset_refs(env_key), notes)
        for ref in refs.values():
            ref_rows[(env_key, ref["dataset"])] = {
                "env": env_key, "dataset": ref["dataset"], "source": ref["source"],
                "random": ref["random"]["return_mean"], "behavior": ref["behavior"]["return_mean"],
                "episodes": ref["behavior"].get("episodes")}
        for _, param, summary, _ in env_sweeps:
            df = summary[["env", "algo", "seed", "param", "level", "return_mean"]].copy()
            rand = [refs[(a, int(s))]["random"]["return_mean"] if (a, int(s)) in refs else np.nan
                    for a, s in zip(df["algo"], df["seed"])]
            beh = [refs[(a, int(s))]["behavior"]["return_mean"] if (a, int(s)) in refs else np.nan
                   for a, s in zip(df["algo"], df["seed"])]
            df["normalized"] = 100.0 * (df["return_mean"] - np.array(rand)) / (np.array(beh) - np.array(rand))
            curves.append(df)
    columns = ["env", "param", "algo", "seed", "level", "return_mean", "normalized"]
    curves = pd.concat(curves, ignore_index=True)[columns] if curves else pd.DataFrame(columns=columns)
    rows, no_finite = [], set()
    for (env_key, param, algo, seed), g in curves.groupby(["env", "param", "algo", "seed"]):
        if not np.isfinite(g["normalized"]).all():
            no_finite.add((env_key, param, algo))
            continue
        s = scores.curve_scores(g["level"], g["normalized"], nominal_level(env_key, param))
        rows.append({"env": env_key, "param": param, "algo": algo, "seed": int(seed), **s})
    for env_key, param, algo in sorted(no_finite):
        notes.append(f"{env_key} {param}: {display_name(algo)} has runs without finite normalized returns; "
                     "they are left out of the scores")
    runs = pd.DataFrame(rows, columns=["env", "param", "algo", "seed", *scores.METRICS])
    refs_df = pd.DataFrame(list(ref_rows.values()), columns=["env", "dataset", "source", "random", "behavior", "episodes"])
    return Scores(curves, runs, refs_df, notes)


def task_summary(sc: Scores) -> pd.DataFrame:
    """Per (algo, env, param, metric): the mean over seeds, its 95% bootstrap CI and the seeds."""
    rows = []
    for (algo, env_key, param), g in sc.runs.groupby(["algo", "env", "param"]):
        for metric in scores.METRICS:
            values = g[metric].dropna().to_numpy()
            if values.size == 0:
                continue
            point, lo, hi = scores.mean_ci(values)
            rows.append({"algo": algo, "env": env_key, "param": param, "metric": metric, "mean": point,
                         "ci_low": lo, "ci_high": hi, "seeds": int(values.size)})
    return pd.DataFrame(rows, columns=["algo", "env", "param", "metric", "mean", "ci_low", "ci_high", "seeds"])


def aggregates(sc: Scores) -> pd.DataFrame:
    """Per (algo, metric, aggregate): IQM and mean over every run of every task it has, stratified CIs."""
    rows = []
    for algo in sc.labels:
        for metric in scores.METRICS:
            tasks = [v[np.isfinite(v)] for v in sc.task_values(algo, metric).values()]
            tasks = [t for t in tasks if t.size]
            if not tasks:
                continue
            for name, fn in scores.AGGREGATES.items():
                point, lo, hi = scores.stratified_bootstrap_ci(tasks, fn)
                rows.append({"algo": algo, "metric": metric, "aggregate": name, "value": point, "ci_low": lo,
                             "ci_high": hi, "tasks": len(tasks), "runs": int(sum(t.size for t in tasks)),
                             "fewest_runs": int(min(t.size for t in tasks))})
    return pd.DataFrame(rows, columns=["algo", "metric", "aggregate", "value", "ci_low", "ci_high", "tasks", "runs",
                                       "fewest_runs"])


def pairs(labels: list[str]) -> list[tuple[str, str]]:
    """Every unordered pair of labels, DR-SAC's against SAC's first."""
    out = [(a, b) for i, a in enumerate(labels) for b in labels[i + 1:]]
    first = [(a, b) for a, b in out if split_label(a)[0] == "drsac" and split_label(b)[0] == "sac"]
    return first + [p for p in out if p not in first]


def improvement(sc: Scores, metric: str = "area") -> pd.DataFrame:
    """P(X > Y) of ``metric`` for every pair, over the tasks both have, with its stratified CI."""
    rows = []
    for x, y in pairs(sc.labels):
        vx, vy = sc.task_values(x, metric), sc.task_values(y, metric)
        common = sorted(set(vx) & set(vy))
        if not common:
            continue
        point, lo, hi = scores.probability_of_improvement([vx[t] for t in common], [vy[t] for t in common])
        rows.append({"x": x, "y": y, "p_x_better": point, "ci_low": lo, "ci_high": hi, "tasks": len(common)})
    return pd.DataFrame(rows, columns=["x", "y", "p_x_better", "ci_low", "ci_high", "tasks"])


def seed_values(sc: Scores, label: str, metric: str) -> dict[tuple[str, str], dict[int, float]]:
    """Per task: seed -> ``metric`` of ``label``'s run of that seed."""
    sub = sc.runs[sc.runs["algo"] == label]
    return {(e, p): dict(zip(g["seed"].astype(int), g[metric].astype(float))) for (e, p), g in sub.groupby(["env", "param"])}


def compare(sc: Scores, a: str, b: str, margin: float = DEFAULT_MARGIN) -> pd.DataFrame:
    """Per task both have: A's area minus B's, paired by seed (:func:`scores.paired_difference`: its
    t interval, the equivalence test within +-``margin`` and the smallest detectable difference), and
    P(A > B) with its CI."""
    va, vb = sc.task_values(a, "area"), sc.task_values(b, "area")
    sa, sb = seed_values(sc, a, "area"), seed_values(sc, b, "area")
    rows = []
    for task in sorted(set(va) & set(vb)):
        diff = scores.paired_difference(sa[task], sb[task], margin)
        p, plo, phi = scores.probability_of_improvement([va[task]], [vb[task]])
        rows.append({"env": task[0], "param": task[1], "area_a": float(va[task].mean()), "area_b": float(vb[task].mean()),
                     "difference": diff["difference"], "diff_ci_low": diff["ci_low"], "diff_ci_high": diff["ci_high"],
                     "pairing": diff["kind"], "pairs": diff["n"], "tost_p": diff["tost_p"],
                     "detectable": diff["detectable"], "verdict": diff["verdict"], "p_a_better": p, "p_ci_low": plo,
                     "p_ci_high": phi, "seeds_a": int(va[task].size), "seeds_b": int(vb[task].size)})
    return pd.DataFrame(rows)


def resolve_label(sc: Scores, name: str) -> str | None:
    """A run label from its label or its display name (as the report prints it); None when neither."""
    if name in sc.labels:
        return name
    by_display = {display_name(label): label for label in sc.labels}
    return by_display.get(name)


def fmt_ci(mean: float, lo: float, hi: float, n: int | None = None, digits: int = 1) -> str:
    """'72.3 [65.1, 80.2] (n=5)', with the one-seed mark where n is 1."""
    if not np.isfinite(mean):
        return "n/a"
    text = f"{mean:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"
    if n is not None:
        text += f" (n={n}){ONE_SEED if n == 1 else ''}"
    return text


def leaderboard(sc: Scores, summary: pd.DataFrame, agg: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    """One row per algorithm: area, worst and drop per task and the area's IQM and mean over tasks.
    Returns (formatted cells for Markdown/LaTeX, the numbers apart for CSV)."""
    cells, numbers = [], []
    for algo in sc.labels:
        cell, num = {"algorithm": display_name(algo)}, {"algorithm": display_name(algo), "label": algo}
        for name in ("IQM", "mean"):
            r = agg[(agg["algo"] == algo) & (agg["metric"] == "area") & (agg["aggregate"] == name)]
            if len(r):
                r = r.iloc[0]
                few = FEW_RUNS if r.fewest_runs < scores.SMALL_N else ""
                cell[f"area {name}"] = fmt_ci(r.value, r.ci_low, r.ci_high) + f"{few} ({r.tasks} tasks, {r.runs} runs)"
                num.update({f"area_{name}": r.value, f"area_{name}_ci_low": r.ci_low,
                            f"area_{name}_ci_high": r.ci_high, f"area_{name}_tasks": r.tasks, f"area_{name}_runs": r.runs})
        for env_key, param in sc.tasks:
            for metric in scores.METRICS:
                r = summary[(summary["algo"] == algo) & (summary["env"] == env_key) & (summary["param"] == param)
                            & (summary["metric"] == metric)]
                key = f"{env_key}/{param}/{metric}"
                if len(r):
                    r = r.iloc[0]
                    cell[f"{env_key} {param} {metric}"] = fmt_ci(r["mean"], r.ci_low, r.ci_high, int(r.seeds))
                    num.update({key: r["mean"], f"{key}_ci_low": r.ci_low, f"{key}_ci_high": r.ci_high,
                                f"{key}_seeds": int(r.seeds)})
                else:
                    cell[f"{env_key} {param} {metric}"] = ""
        cells.append(cell)
        numbers.append(num)
    return pd.DataFrame(cells).set_index("algorithm"), pd.DataFrame(numbers)


def learning_best(sc: Scores, curves: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    """From the learning curves (nominal env, ``train --eval-every``): per (env, label) the final and
    the best normalized return over training, the mean over seeds with its CI. The best is selected
    with hindsight on the curve's own evaluation episodes; the headline stays the final policy.
    Returns (formatted cells, the numbers apart); empty where the env has no single references."""
    rows, numbers = [], []
    for (env_key, label), g in curves.groupby(["env", "label"]):
        refs = sc.references[sc.references["env"] == env_key]
        if len(refs) != 1:
            continue  # no sweep (no references yet), or the env's runs on several datasets
        rand, beh = refs["random"].item(), refs["behavior"].item()
        per_seed = g.sort_values("step").groupby("seed")["return_mean"]
        final = scores.normalize(per_seed.last().to_numpy(), rand, beh)
        best = scores.normalize(per_seed.max().to_numpy(), rand, beh)
        (f, flo, fhi), (b, blo, bhi) = scores.mean_ci(final), scores.mean_ci(best)
        rows.append({"env": env_key, "algorithm": display_name(label), "final point": fmt_ci(f, flo, fhi, final.size),
                     "best point (hindsight; not the headline)": fmt_ci(b, blo, bhi, best.size)})
        numbers.append({"env": env_key, "label": label, "final": f, "final_ci_low": flo, "final_ci_high": fhi,
                        "best": b, "best_ci_low": blo, "best_ci_high": bhi, "seeds": int(final.size)})
    if not rows:
        return pd.DataFrame(), pd.DataFrame()
    return pd.DataFrame(rows).set_index(["env", "algorithm"]), pd.DataFrame(numbers)


def preset_references(preset: str, env_key: str):
    """The references a preset fixes for an env, or None (measured then)."""
    from robustbench_rl.presets import get_preset

    try:
        return get_preset(preset, env_key).references
    except ValueError:
        return None


def compare_text(results_dir: Path, data_dir: Path | None, preset: str, a: str, b: str,
                 margin: float = DEFAULT_MARGIN) -> str:
    """``robustbench compare A B`` as Markdown; ValueError (one line) on labels it does not know."""
    if not any(store.sweeps_root(results_dir).glob("*/*.csv")):
        raise ValueError(f"no sweeps under {store.sweeps_root(results_dir)}; run: robustbench sweep --env <env> --param <param>")
    sc = compute(results_dir, data_dir, lambda env: preset_references(preset, env))
    if sc.runs.empty:
        raise ValueError("no swept run has a normalized score: " + ("; ".join(sc.notes) or "no finite returns"))
    la, lb = resolve_label(sc, a), resolve_label(sc, b)
    for name, label in ((a, la), (b, lb)):
        if label is None:
            raise ValueError(f"unknown run label '{name}'; valid: {', '.join(sc.labels)}")
    if la == lb:
        raise ValueError(f"A and B are the same run label '{la}'; valid: {', '.join(sc.labels)}")
    table = compare(sc, la, lb, margin)
    if table.empty:
        raise ValueError(f"'{la}' and '{lb}' have no task (env, param) in common")
    name_a, name_b = display_name(la), display_name(lb)
    lines = [f"A = {name_a} ({la}), B = {name_b} ({lb}): area of the final policies, normalized return "
             f"(0 random, 100 behavior). A - B is paired by seed where both have the same seeds (else Welch), "
             f"with its {scores.CI_LEVEL:.0%} t interval; equivalence by two one-sided tests within "
             f"+-{margin:g}; 'detectable' is the difference these seeds would find with 80% power; "
             f"P(A > B) with its {scores.CI_LEVEL:.0%} bootstrap CI",
             "", "| env | param | area A | area B | A - B [CI] | pairs | verdict (TOST p) | detectable | "
             "P(A > B) [CI] | seeds A | seeds B |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    def mark(n: int) -> str:
        return f"{n}{ONE_SEED if n == 1 else ''}"

    for r in table.itertuples():
        if r.pairing == "none":  # a side with one seed: no interval, no test
            diff, pairs_text, verdict, detectable = f"{r.difference:.1f}", "-", r.verdict, "-"
        else:
            diff = fmt_ci(r.difference, r.diff_ci_low, r.diff_ci_high)
            pairs_text, verdict, detectable = f"{r.pairs} {r.pairing}", f"{r.verdict} ({r.tost_p:.2f})", f"{r.detectable:.1f}"
        lines.append(f"| {r.env} | {r.param} | {r.area_a:.1f} | {r.area_b:.1f} | "
                     f"{diff} | {pairs_text} | {verdict} | {detectable} | "
                     f"{fmt_ci(r.p_a_better, r.p_ci_low, r.p_ci_high, digits=2)} | {mark(r.seeds_a)} | {mark(r.seeds_b)} |")
    if len(table) > 1:
        va, vb = sc.task_values(la, "area"), sc.task_values(lb, "area")
        tasks = list(zip(table["env"], table["param"]))
        p, lo, hi = scores.probability_of_improvement([va[t] for t in tasks], [vb[t] for t in tasks])
        lines += ["", f"P(A > B) over the {len(tasks)} tasks: {fmt_ci(p, lo, hi, digits=2)}"]
    if (table["seeds_a"] == 1).any() or (table["seeds_b"] == 1).any():
        lines += ["", f"{ONE_SEED} one seed: its CI is degenerate"]
    return "\n".join(lines) + "\n"
