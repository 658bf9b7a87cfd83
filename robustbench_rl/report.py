"""Reports: Figure-1-style robustness plots per (env, param), learning curves (Figures 7 and 11),
Table 1's training-time table, Tables 5 and 6, and the best delta of a grid.

Two spreads are drawn, each labelled: the paper's band, +-0.5 std of the returns pooled over every
episode of every seed; and, where a curve has several seeds, a bootstrap confidence interval of
the mean across seeds (BOOTSTRAP_LEVEL, BOOTSTRAP_RESAMPLES resamples of the seeds, a fixed random
state), drawn as error bars.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

import envs
from robustbench_rl import store
from robustbench_rl.evaluation import level_label


def load_sweeps(results_dir: Path) -> list[tuple[str, str, pd.DataFrame, pd.DataFrame | None]]:
    """Every sweep CSV under results/sweeps as (env, param, summary, episodes-or-None)."""
    out = []
    base = Path(results_dir) / "sweeps"
    if not base.is_dir():
        return out
    for env_dir in sorted(p for p in base.iterdir() if p.is_dir()):
        for summary in sorted(env_dir.glob("*.csv")):
            if summary.name.endswith("_episodes.csv") or summary.name.startswith("."):
                continue
            param = summary.stem
            episodes_path = summary.with_name(f"{param}_episodes.csv")
            df = pd.read_csv(summary)
            ep = pd.read_csv(episodes_path) if episodes_path.is_file() else None
            out.append((env_dir.name, param, df, ep))
    return out


BOOTSTRAP_LEVEL = 0.95
BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0


def bootstrap_ci(values, level: float = BOOTSTRAP_LEVEL, resamples: int = BOOTSTRAP_RESAMPLES,
                 seed: int = BOOTSTRAP_SEED) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``values`` (resampled with replacement), from a
    fixed random state: the same numbers on every run. One value gives the degenerate (v, v)."""
    x = np.asarray(values, dtype=float)
    if x.size == 0:
        raise ValueError("bootstrap_ci of no values")
    if x.size == 1:
        return float(x[0]), float(x[0])
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, size=(resamples, x.size))].mean(axis=1)
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def curve_table(summary: pd.DataFrame, episodes: pd.DataFrame | None) -> pd.DataFrame:
    """Per (algo, level): the mean return, the std over every episode of every seed (the paper's
    band), the number of seeds and the bootstrap CI of the mean across seeds."""
    if episodes is not None and len(episodes):
        g = episodes.groupby(["algo", "level"])["return"]
        table = g.agg(return_mean="mean", return_std="std", episodes="count").reset_index().fillna({"return_std": 0.0})
    else:
        g = summary.groupby(["algo", "level"])
        table = g.agg(return_mean=("return_mean", "mean"), return_std=("return_std", "mean"),
                      episodes=("episodes", "sum")).reset_index()
    per_seed = summary.groupby(["algo", "level"])["return_mean"].apply(list)
    cis = [bootstrap_ci(per_seed[(a, lv)]) for a, lv in zip(table["algo"], table["level"])]
    table["seeds"] = [len(per_seed[(a, lv)]) for a, lv in zip(table["algo"], table["level"])]
    table["seed_mean"] = [float(np.mean(per_seed[(a, lv)])) for a, lv in zip(table["algo"], table["level"])]
    table["ci_low"], table["ci_high"] = [c[0] for c in cis], [c[1] for c in cis]
    table["ci_level"] = BOOTSTRAP_LEVEL
    return table


def plot_sweep(env_key: str, param: str, summary: pd.DataFrame, episodes: pd.DataFrame | None, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    spec = envs.get_spec(env_key)
    xlabel, is_factor = level_label(spec, param)
    table = curve_table(summary, episodes)
    fig, ax = plt.subplots(figsize=(5.0, 3.6), dpi=120)
    any_ci = False
    for algo, g in table.groupby("algo", sort=True):
        g = g.sort_values("level")
        x = (g["level"] - 1.0) * 100.0 if is_factor else g["level"]
        mean, half = g["return_mean"].to_numpy(), 0.5 * g["return_std"].to_numpy()
        line, = ax.plot(x, mean, marker="o", ms=3, label=f"{algo} ({_seeds(int(g['seeds'].max()))})")
        ax.fill_between(x, mean - half, mean + half, alpha=0.2, color=line.get_color())
        if g["seeds"].max() > 1:
            any_ci = True
            err = np.vstack([g["seed_mean"] - g["ci_low"], g["ci_high"] - g["seed_mean"]])
            ax.errorbar(x, g["seed_mean"], yerr=err, fmt="none", capsize=2, lw=0.8, color=line.get_color())
    ax.set_xlabel(xlabel)
    ax.set_ylabel("average return")
    n_ep = int(summary["episodes"].max()) if len(summary) else 0
    spread = "band ±0.5 std over episodes"
    if any_ci:
        spread += f"; bars {BOOTSTRAP_LEVEL:.0%} bootstrap CI of the mean over seeds"
    ax.set_title(f"{env_key}: {param} ({n_ep} episodes/seed)\n{spread}", fontsize=8)
    return _save(fig, ax, path)


def _seeds(n: int) -> str:
    return f"{n} seed{'s' if n != 1 else ''}"


def _save(fig, ax, path: Path) -> Path:
    import matplotlib.pyplot as plt

    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    store.atomic_write(path, lambda p: fig.savefig(p, format="png"))
    plt.close(fig)
    return path


def training_times(results_dir: Path) -> pd.DataFrame:
    """One row per complete run: env, algo, delta, options, seed, steps, minutes, unperturbed return."""
    from robustbench_rl.cli import run_labels

    rows, configs = [], []
    base = Path(results_dir) / "runs"
    if base.is_dir():
        for run in sorted(base.glob("*/*")):
            if not store.is_complete(run):
                continue
            cfg = store.read_run_config(run)
            t = store.read_json(run / "training_time.json")
            ev = store.read_json(run / "evaluation.json") if (run / "evaluation.json").is_file() else {}
            configs.append(cfg)
            rows.append({"env": cfg["env"], "algo": cfg["algo"], "delta": cfg.get("delta"),
                         "options": store.options_tag(cfg.get("options")), "seed": cfg["seed"],
                         "preset": cfg.get("preset"), "gradient_steps": t["gradient_steps"], "minutes": t["minutes"],
                         "steps_per_s": t.get("steps_per_s"), "dual_steps": cfg["algo_config"].get("dual_steps"),
                         "return_mean": ev.get("return_mean"), "return_std": ev.get("return_std")})
    columns = ["env", "algo", "label", "delta", "options", "seed", "preset", "gradient_steps", "minutes",
               "steps_per_s", "dual_steps", "return_mean", "return_std"]
    df = pd.DataFrame(rows, columns=[c for c in columns if c != "label"])
    labels = [""] * len(configs)
    for env in {c["env"] for c in configs}:  # an algorithm's delta shows only where one env has several
        idx = [i for i, c in enumerate(configs) if c["env"] == env]
        for i, label in zip(idx, run_labels([configs[i] for i in idx])):
            labels[i] = label
    df.insert(2, "label", labels)
    return df


def functional_vs_accurate_table(times: pd.DataFrame) -> pd.DataFrame:
    """Table 5's layout: steps, minutes and unperturbed return of SAC, DR-SAC and DR-SAC-Accurate."""
    sub = times[times["algo"].isin(["sac", "drsac", "drsac-accurate"]) & (times["options"] == "")]
    return sub.groupby(["env", "algo"]).agg(steps=("gradient_steps", "mean"), minutes=("minutes", "mean"),
                                            return_mean=("return_mean", "mean")).round(2)


def rfqi_dual_steps_table(times: pd.DataFrame) -> pd.DataFrame:
    """Table 6's layout: RFQI's dual (GD) steps vs training time and unperturbed return."""
    sub = times[times["algo"] == "rfqi"].astype({"dual_steps": int})
    return sub.groupby(["env", "dual_steps"]).agg(steps=("gradient_steps", "mean"), minutes=("minutes", "mean"),
                                                  return_mean=("return_mean", "mean")).round(2)


def training_time_table(times: pd.DataFrame) -> pd.DataFrame:
    """Table 1's layout: minutes per algorithm (columns, ablations by label) per env (rows), mean over seeds."""
    if times.empty:
        return pd.DataFrame()
    return times.pivot_table(index="env", columns="label", values="minutes", aggfunc="mean").round(2)


def to_markdown(table: pd.DataFrame, title: str) -> str:
    names = [n or "" for n in table.index.names]
    cols = names + [str(c) for c in table.columns]
    lines = [f"# {title}", "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for idx, row in table.iterrows():
        idx = idx if isinstance(idx, tuple) else (idx,)
        cells = ["" if pd.isna(v) else f"{v:g}" for v in row.to_numpy()]
        lines.append("| " + " | ".join([str(i) for i in idx] + cells) + " |")
    return "\n".join(lines) + "\n"


def learning_curves(results_dir: Path) -> pd.DataFrame:
    """Every run's evaluation points (``train --eval-every``): env, label, seed, delta, step, wall time, return."""
    from robustbench_rl.cli import run_labels

    frames = []
    base = Path(results_dir) / "runs"
    for env_dir in sorted(p for p in base.iterdir() if p.is_dir()) if base.is_dir() else []:
        runs = [r for r in sorted(env_dir.iterdir()) if store.is_complete(r)]
        configs = [store.read_run_config(r) for r in runs]
        for run, cfg, label in zip(runs, configs, run_labels(configs)):
            m = pd.read_csv(run / "metrics.csv")
            if "eval/return_mean" not in m.columns:
                continue
            m = m.dropna(subset=["eval/return_mean"])
            frames.append(pd.DataFrame({"env": cfg["env"], "algo": cfg["algo"], "label": label, "seed": cfg["seed"],
                                        "delta": cfg.get("delta"), "step": m["step"], "wall_time": m["wall_time"],
                                        "return_mean": m["eval/return_mean"]}))
    columns = ["env", "algo", "label", "seed", "delta", "step", "wall_time", "return_mean"]
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=columns)


def plot_learning_curves(env_key: str, curves: pd.DataFrame, x: str, path: Path) -> Path:
    """Return against gradient steps (x="step") or training wall-clock minutes (x="wall_time"),
    one line per algorithm: the mean over seeds, band +-0.5 std across seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.0, 3.6), dpi=120)
    for label, g in curves.groupby("label", sort=True):
        agg = g.groupby("step").agg(ret=("return_mean", "mean"), sd=("return_mean", "std"),
                                    wall=("wall_time", "mean"), seeds=("seed", "nunique")).reset_index()
        xs = agg["step"] if x == "step" else agg["wall"] / 60.0
        line, = ax.plot(xs, agg["ret"], label=f"{label} ({_seeds(int(agg['seeds'].max()))})")
        sd = agg["sd"].fillna(0.0).to_numpy()
        ax.fill_between(xs, agg["ret"] - 0.5 * sd, agg["ret"] + 0.5 * sd, alpha=0.2, color=line.get_color())
    ax.set_xlabel("gradient steps" if x == "step" else "training wall-clock time (minutes)")
    ax.set_ylabel("average return (nominal env)")
    ax.set_title(f"{env_key}: learning curves (band ±0.5 std over seeds)", fontsize=8)
    return _save(fig, ax, path)


def best_delta_table(times: pd.DataFrame, curves: pd.DataFrame) -> pd.DataFrame:
    """Per (env, robust algorithm with runs of several deltas): every delta's score and the best one.

    The score is the unperturbed return at the end of training, averaged over seeds: the last point
    of the learning curve where there is one, else the run's evaluation.json (section C.2's grid
    search picks the radius by performance).
    """
    sub = times[times["delta"].notna()].copy()
    if sub.empty:
        return pd.DataFrame()
    if len(curves):
        last = curves.sort_values("step").groupby(["env", "label", "seed"]).tail(1)
        final = {(r.env, r.label, int(r.seed)): r.return_mean for r in last.itertuples()}
        sub["score"] = [final.get((r.env, r.label, int(r.seed)), r.return_mean) for r in sub.itertuples()]
    else:
        sub["score"] = sub["return_mean"]
    sub = sub.dropna(subset=["score"])
    keys = ["env", "algo", "options"]  # one grid per algorithm and set of options
    table = sub.groupby(keys + ["delta"]).agg(score=("score", "mean"), seeds=("seed", "nunique")).reset_index()
    table = table[table.groupby(keys)["delta"].transform("nunique") > 1].reset_index(drop=True)
    if table.empty:
        return pd.DataFrame()
    best = set(table.groupby(keys)["score"].idxmax())
    table["best"] = [i in best for i in table.index]
    return table.set_index(keys + ["delta"]).round(3)


def write_report(results_dir: Path) -> list[Path]:
    """Every figure and table; returns the paths written."""
    results_dir = Path(results_dir)
    written = []
    tables = results_dir / "tables"
    for env_key, param, summary, episodes in load_sweeps(results_dir):
        written.append(plot_sweep(env_key, param, summary, episodes, results_dir / "figures" / f"{env_key}_{param}.png"))
        stats = tables / f"{env_key}_{param}_curve.csv"  # the plotted numbers, CI included
        store.atomic_write_text(stats, curve_table(summary, episodes).to_csv(index=False))
        written.append(stats)
    curves = learning_curves(results_dir)
    for env_key, g in curves.groupby("env"):
        for x, name in (("step", "steps"), ("wall_time", "wallclock")):
            written.append(plot_learning_curves(env_key, g, x, results_dir / "figures" / f"{env_key}_learning_{name}.png"))
    if len(curves):
        store.atomic_write_text(tables / "learning_curves.csv", curves.to_csv(index=False))
        written.append(tables / "learning_curves.csv")
    times = training_times(results_dir)
    table = training_time_table(times)
    store.atomic_write_text(tables / "training_time.csv", table.to_csv())
    store.atomic_write_text(tables / "training_time.md", to_markdown(table, "Training time (minutes)"))
    store.atomic_write_text(tables / "training_runs.csv", times.to_csv(index=False))
    written += [tables / "training_time.csv", tables / "training_time.md", tables / "training_runs.csv"]
    for name, title, fn in (("functional_vs_accurate", "DR-SAC functional vs accurate (Table 5)", functional_vs_accurate_table),
                            ("rfqi_dual_steps", "RFQI dual steps (Table 6)", rfqi_dual_steps_table),
                            ("best_delta", "Best delta of each grid (unperturbed return at the end of training)",
                             lambda t: best_delta_table(t, curves))):
        t = fn(times) if not times.empty else pd.DataFrame()
        if len(t):
            store.atomic_write_text(tables / f"{name}.csv", t.to_csv())
            store.atomic_write_text(tables / f"{name}.md", to_markdown(t, title))
            written += [tables / f"{name}.csv", tables / f"{name}.md"]
    return written
