"""Reports: Figure-1-style robustness plots per (env, param) and Table 1's training-time table."""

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


def curve_table(summary: pd.DataFrame, episodes: pd.DataFrame | None) -> pd.DataFrame:
    """Per (algo, level): mean return over every episode of every seed and its std (the paper's band)."""
    if episodes is not None and len(episodes):
        g = episodes.groupby(["algo", "level"])["return"]
        return g.agg(return_mean="mean", return_std="std", episodes="count").reset_index().fillna({"return_std": 0.0})
    g = summary.groupby(["algo", "level"])
    return g.agg(return_mean=("return_mean", "mean"), return_std=("return_std", "mean"),
                 episodes=("episodes", "sum")).reset_index()


def plot_sweep(env_key: str, param: str, summary: pd.DataFrame, episodes: pd.DataFrame | None, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    spec = envs.get_spec(env_key)
    xlabel, is_factor = level_label(spec, param)
    table = curve_table(summary, episodes)
    fig, ax = plt.subplots(figsize=(5.0, 3.6), dpi=120)
    for algo, g in table.groupby("algo", sort=True):
        g = g.sort_values("level")
        x = (g["level"] - 1.0) * 100.0 if is_factor else g["level"]
        mean, half = g["return_mean"].to_numpy(), 0.5 * g["return_std"].to_numpy()
        ax.plot(x, mean, marker="o", ms=3, label=algo)
        ax.fill_between(x, mean - half, mean + half, alpha=0.2)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("average return")
    n_ep = int(summary["episodes"].max()) if len(summary) else 0
    ax.set_title(f"{env_key}: {param} ({n_ep} episodes, band ±0.5 std)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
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
            cfg = store.read_json(run / "config.json")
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
    sub = times[times["algo"] == "rfqi"]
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


def write_report(results_dir: Path) -> list[Path]:
    """Every figure and table; returns the paths written."""
    results_dir = Path(results_dir)
    written = []
    for env_key, param, summary, episodes in load_sweeps(results_dir):
        written.append(plot_sweep(env_key, param, summary, episodes, results_dir / "figures" / f"{env_key}_{param}.png"))
    times = training_times(results_dir)
    table = training_time_table(times)
    tables = results_dir / "tables"
    store.atomic_write_text(tables / "training_time.csv", table.to_csv())
    store.atomic_write_text(tables / "training_time.md", to_markdown(table, "Training time (minutes)"))
    store.atomic_write_text(tables / "training_runs.csv", times.to_csv(index=False))
    written += [tables / "training_time.csv", tables / "training_time.md", tables / "training_runs.csv"]
    for name, title, fn in (("functional_vs_accurate", "DR-SAC functional vs accurate (Table 5)", functional_vs_accurate_table),
                            ("rfqi_dual_steps", "RFQI dual steps (Table 6)", rfqi_dual_steps_table)):
        t = fn(times) if not times.empty else pd.DataFrame()
        if len(t):
            store.atomic_write_text(tables / f"{name}.csv", t.to_csv())
            store.atomic_write_text(tables / f"{name}.md", to_markdown(t, title))
            written += [tables / f"{name}.csv", tables / f"{name}.md"]
    return written
