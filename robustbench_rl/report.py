"""Reports: Figure-1-style robustness plots per (env, param), in raw and normalized returns, the
robustness leaderboard and its aggregate figures, learning curves (Figures 7 and 11), Table 1's
training-time table, Tables 5 and 6, the best delta of a grid, and ``results/index.html``.

One std convention everywhere: the population std (``ddof=0``, numpy's default), as the sweep CSV
writes it. Two spreads are drawn, each labelled: the paper's band, +-0.5 std of the returns pooled
over every episode of every seed; and, where a curve has several seeds, a bootstrap confidence
interval of the mean across seeds (BOOTSTRAP_LEVEL, BOOTSTRAP_RESAMPLES resamples of the seeds, a
fixed random state), drawn as error bars.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from robustbench_rl import envs
from robustbench_rl import leaderboard, scores, store
from robustbench_rl.evaluation import level_label, load_sweeps
from robustbench_rl.publish import Artifact, display_name, legend_outside, save_figure, sort_key, write_index, write_table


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
    band; population std), the number of seeds and the CI of the mean across seeds
    (:func:`scores.mean_ci`: a t interval below 5 seeds, a bootstrap from 5)."""
    if episodes is not None and len(episodes):
        g = episodes.groupby(["algo", "level"])["return"]
        table = g.agg(return_mean="mean", return_std=lambda r: float(np.std(r)), episodes="count").reset_index()
    else:  # the pooled std from each seed's mean and std (equal episodes per seed)
        pooled = summary.assign(second=summary["return_std"] ** 2 + summary["return_mean"] ** 2)
        g = pooled.groupby(["algo", "level"])
        table = g.agg(return_mean=("return_mean", "mean"), second=("second", "mean"),
                      episodes=("episodes", "sum")).reset_index()
        table.insert(3, "return_std", np.sqrt(np.maximum(table.pop("second") - table["return_mean"] ** 2, 0.0)))
    per_seed = summary.groupby(["algo", "level"])["return_mean"].apply(list)
    cis = [scores.mean_ci(per_seed[(a, lv)])[1:] for a, lv in zip(table["algo"], table["level"])]
    table["seeds"] = [len(per_seed[(a, lv)]) for a, lv in zip(table["algo"], table["level"])]
    table["seed_mean"] = [float(np.mean(per_seed[(a, lv)])) for a, lv in zip(table["algo"], table["level"])]
    table["ci_low"], table["ci_high"] = [c[0] for c in cis], [c[1] for c in cis]
    table["ci_level"] = BOOTSTRAP_LEVEL
    return table


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _finish(fig, ax, path: Path, left_out: list[str]) -> list[Path]:
    """Grid, the legend outside the data, a note naming the runs without finite results; PNG and PDF."""
    ax.grid(alpha=0.3)
    legend_outside(ax)
    if left_out:
        fig.text(0.0, -0.02, "no finite results (not drawn): " + ", ".join(left_out), fontsize=7, va="top")
    return save_figure(fig, path)


def plot_sweep(env_key: str, param: str, summary: pd.DataFrame, episodes: pd.DataFrame | None, path: Path,
               normalized: pd.DataFrame | None = None) -> list[Path]:
    """The robustness curve of every run label: raw returns with the paper's band and the seeds' CI;
    with ``normalized`` (columns algo, seed, level, normalized), the normalized return instead, its
    mean over seeds with the seeds' bootstrap CI."""
    plt = _pyplot()
    spec = envs.get_spec(env_key)
    xlabel, is_factor = level_label(spec, param)
    if normalized is None:
        table = curve_table(summary, episodes)
    else:
        per = normalized.groupby(["algo", "level"])["normalized"]
        table = per.agg(return_mean="mean", seeds="count").reset_index()
        table["return_std"] = np.nan
        cis = [bootstrap_ci(v) if np.isfinite(v).all() else (np.nan, np.nan) for v in per.apply(list)]
        table["seed_mean"] = table["return_mean"]
        table["ci_low"], table["ci_high"] = [c[0] for c in cis], [c[1] for c in cis]
    fig, ax = plt.subplots(figsize=(5.0, 3.4))
    any_ci, left_out = False, []
    for algo in sorted(table["algo"].unique(), key=sort_key):
        g = table[table["algo"] == algo].sort_values("level")
        if not np.isfinite(g["return_mean"]).any():
            left_out.append(display_name(algo))
            continue
        x = (g["level"] - 1.0) * 100.0 if is_factor else g["level"]
        mean = g["return_mean"].to_numpy()
        line, = ax.plot(x, mean, marker="o", ms=3, label=f"{display_name(algo)} ({_seeds(int(g['seeds'].max()))})")
        if normalized is None:
            half = 0.5 * g["return_std"].to_numpy()
            ax.fill_between(x, mean - half, mean + half, alpha=0.2, color=line.get_color())
        if g["seeds"].max() > 1:
            any_ci = True
            err = np.vstack([g["seed_mean"] - g["ci_low"], g["ci_high"] - g["seed_mean"]])
            ax.errorbar(x, g["seed_mean"], yerr=err, fmt="none", capsize=2, lw=0.8, color=line.get_color())
    ax.set_xlabel(xlabel)
    n_ep = int(summary["episodes"].max()) if len(summary) else 0
    if normalized is None:
        ax.set_ylabel("average return")
        spread = "band ±0.5 std over episodes"
    else:
        ax.set_ylabel("normalized return (0 random, 100 behavior)")
        spread = "mean over seeds"
        ax.axhline(0.0, color="0.5", lw=0.6, ls=":")
        ax.axhline(100.0, color="0.5", lw=0.6, ls="--")
    if any_ci:
        spread += f"; bars {BOOTSTRAP_LEVEL:.0%} bootstrap CI of the mean over seeds"
    ax.set_title(f"{env_key}: {param} ({n_ep} episodes/seed)\n{spread}", fontsize=8)
    return _finish(fig, ax, path, left_out)


def _seeds(n: int) -> str:
    return f"{n} seed{'s' if n != 1 else ''}"


def training_times(results_dir: Path) -> pd.DataFrame:
    """One row per complete run: env, algo, delta, options, seed, steps, minutes, unperturbed return."""
    rows, configs = [], []
    base = Path(results_dir) / "runs"
    if base.is_dir():
        for run in sorted(base.glob("*/*")):
            if not store.is_complete(run):
                continue
            cfg = store.read_run_config(run)
            t = store.read_json(run / store.TRAINING_TIME_FILE)
            ev = store.read_json(run / store.EVALUATION_FILE) if (run / store.EVALUATION_FILE).is_file() else {}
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
        for i, label in zip(idx, store.run_labels([configs[i] for i in idx])):
            labels[i] = label
    df.insert(2, "label", labels)
    return df


def functional_vs_accurate_table(times: pd.DataFrame) -> pd.DataFrame:
    """Table 5's layout: steps, minutes and unperturbed return of SAC, DR-SAC and DR-SAC-Accurate (one
    row per run label); empty unless there are runs of both DR-SAC and DR-SAC-Accurate."""
    sub = times[times["algo"].isin(["sac", "drsac", "drsac-accurate"])]
    if not {"drsac", "drsac-accurate"} <= set(sub["algo"]):
        return pd.DataFrame()
    table_order = ("sac", "drsac", "drsac-accurate")
    sub = sub.assign(algorithm=[display_name(label) for label in sub["label"]],
                     order=[(table_order.index(a), sort_key(label)) for a, label in zip(sub["algo"], sub["label"])])
    sub = sub.sort_values(["env", "order"])
    return sub.groupby(["env", "algorithm"], sort=False).agg(
        steps=("gradient_steps", "mean"), minutes=("minutes", "mean"), return_mean=("return_mean", "mean"),
        seeds=("seed", "nunique")).round(2)


def rfqi_dual_steps_table(times: pd.DataFrame) -> pd.DataFrame:
    """Table 6's layout: RFQI's dual (GD) steps vs training time and unperturbed return; empty without RFQI runs."""
    sub = times[times["algo"] == "rfqi"]
    if sub.empty:
        return pd.DataFrame()
    sub = sub.astype({"dual_steps": int})
    return sub.groupby(["env", "dual_steps"]).agg(steps=("gradient_steps", "mean"), minutes=("minutes", "mean"),
                                                  return_mean=("return_mean", "mean"),
                                                  seeds=("seed", "nunique")).round(2)


def training_time_table(times: pd.DataFrame) -> pd.DataFrame:
    """Table 1's layout: minutes per algorithm (columns, ablations by label) per env (rows), mean over seeds,
    unrounded (a run of a few seconds is not 0)."""
    if times.empty:
        return pd.DataFrame()
    return times.pivot_table(index="env", columns="label", values="minutes", aggfunc="mean")


def learning_curves(results_dir: Path) -> pd.DataFrame:
    """Every run's evaluation points (``train --eval-every``): env, label, seed, delta, step, wall time, return."""
    frames = []
    base = Path(results_dir) / "runs"
    for env_dir in sorted(p for p in base.iterdir() if p.is_dir()) if base.is_dir() else []:
        runs = [r for r in sorted(env_dir.iterdir()) if store.is_complete(r)]
        configs = [store.read_run_config(r) for r in runs]
        for run, cfg, label in zip(runs, configs, store.run_labels(configs)):
            m = pd.read_csv(run / store.METRICS_FILE)
            if "eval/return_mean" not in m.columns:
                continue
            m = m.dropna(subset=["eval/return_mean"])
            frames.append(pd.DataFrame({"env": cfg["env"], "algo": cfg["algo"], "label": label, "seed": cfg["seed"],
                                        "delta": cfg.get("delta"), "step": m["step"], "wall_time": m["wall_time"],
                                        "return_mean": m["eval/return_mean"]}))
    columns = ["env", "algo", "label", "seed", "delta", "step", "wall_time", "return_mean"]
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=columns)


def plot_learning_curves(env_key: str, curves: pd.DataFrame, x: str, path: Path) -> list[Path]:
    """Return against gradient steps (x="step") or training wall-clock minutes (x="wall_time"),
    one line per algorithm: the mean over seeds, band +-0.5 std across seeds (population std)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.0, 3.4))
    left_out = []
    for label in sorted(curves["label"].unique(), key=sort_key):
        g = curves[curves["label"] == label]
        agg = g.groupby("step").agg(ret=("return_mean", "mean"), sd=("return_mean", lambda r: float(np.std(r))),
                                    wall=("wall_time", "mean"), seeds=("seed", "nunique")).reset_index()
        if not np.isfinite(agg["ret"]).any():
            left_out.append(display_name(label))
            continue
        xs = agg["step"] if x == "step" else agg["wall"] / 60.0
        line, = ax.plot(xs, agg["ret"], label=f"{display_name(label)} ({_seeds(int(agg['seeds'].max()))})")
        sd = agg["sd"].fillna(0.0).to_numpy()
        ax.fill_between(xs, agg["ret"] - 0.5 * sd, agg["ret"] + 0.5 * sd, alpha=0.2, color=line.get_color())
    ax.set_xlabel("gradient steps" if x == "step" else "training wall-clock time (minutes)")
    ax.set_ylabel("average return (nominal env)")
    ax.set_title(f"{env_key}: learning curves (band ±0.5 std over seeds)", fontsize=8)
    return _finish(fig, ax, path, left_out)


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


def plot_aggregates(agg: pd.DataFrame, path: Path) -> list[Path]:
    """rliable's interval plot: per panel (aggregate of a score) each algorithm's point and 95% CI."""
    plt = _pyplot()
    panels = [(m, a) for m in ("area", "worst") for a in scores.AGGREGATES]
    labels = sorted(agg["algo"].unique(), key=sort_key)
    fig, axes = plt.subplots(1, len(panels), figsize=(2.3 * len(panels), 0.45 * len(labels) + 1.2), sharey=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, (metric, name) in zip(axes, panels):
        rows = agg[(agg["metric"] == metric) & (agg["aggregate"] == name)]
        lo, hi = rows["ci_low"].min(), rows["ci_high"].max()
        pad = 0.05 * (hi - lo) if hi > lo else 1.0
        for i, label in enumerate(labels):
            r = rows[rows["algo"] == label]
            if r.empty:
                continue
            r = r.iloc[0]
            ax.barh(i, r.ci_high - r.ci_low, left=r.ci_low, height=0.6, color=colors[i % len(colors)], alpha=0.6)
            ax.plot([r.value, r.value], [i - 0.3, i + 0.3], color="k", lw=1.5)
        ax.set_xlim(lo - pad, hi + pad)
        ax.set_title(f"{name} of {metric}", fontsize=9)
        ax.set_xlabel("normalized score", fontsize=8)
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(range(len(labels)), [display_name(label) for label in labels], fontsize=8)
    axes[0].invert_yaxis()
    fig.suptitle(f"Aggregates over tasks of the normalized scores: point (black) and {scores.CI_LEVEL:.0%} "
                 "stratified bootstrap CI (bar)", fontsize=9, y=1.0)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_profiles(sc: leaderboard.Scores, path: Path) -> list[Path]:
    """Performance profiles of the area: the fraction of runs (averaged over tasks) above each tau."""
    plt = _pyplot()
    values = sc.runs["area"].to_numpy()
    lo, hi = min(0.0, values.min()), max(100.0, values.max())
    taus = np.linspace(lo - 0.02 * (hi - lo), hi + 0.02 * (hi - lo), 201)  # from below every run: the profile starts at 1
    fig, ax = plt.subplots(figsize=(5.0, 3.4))
    for label in sc.labels:
        tasks = list(sc.task_values(label, "area").values())
        prof, lo, hi = scores.performance_profile(tasks, taus)
        line, = ax.plot(taus, prof, label=f"{display_name(label)} ({len(tasks)} tasks)")
        ax.fill_between(taus, lo, hi, alpha=0.15, color=line.get_color())
    ax.set_xlabel(r"normalized area $\tau$")
    ax.set_ylabel(r"fraction of runs with area > $\tau$")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"Performance profiles (bands: {scores.CI_LEVEL:.0%} stratified bootstrap CI)", fontsize=8)
    return _finish(fig, ax, path, [])


def plot_improvement(poi: pd.DataFrame, labels: list[str], path: Path) -> list[Path]:
    """P(row > column) of the area for every ordered pair (ties count a half, so P(Y > X) = 1 - P(X > Y))."""
    plt = _pyplot()
    n = len(labels)
    matrix = np.full((n, n), np.nan)
    for r in poi.itertuples():
        i, j = labels.index(r.x), labels.index(r.y)
        matrix[i, j], matrix[j, i] = r.p_x_better, 1.0 - r.p_x_better
    fig, ax = plt.subplots(figsize=(1.0 + 0.9 * n, 0.8 + 0.7 * n))
    cmap = plt.get_cmap("RdBu").with_extremes(bad="0.85")  # the diagonal, and pairs with no task in common
    im = ax.imshow(np.ma.masked_invalid(matrix), vmin=0.0, vmax=1.0, cmap=cmap)
    for i in range(n):
        for j in range(n):
            if np.isfinite(matrix[i, j]):
                ax.text(j, i, f"{matrix[i, j]:.2f}", ha="center", va="center", fontsize=8,
                        color="white" if abs(matrix[i, j] - 0.5) > 0.3 else "black")
    names = [display_name(label) for label in labels]
    ax.set_xticks(range(n), names, rotation=30, ha="right", fontsize=8)
    ax.set_yticks(range(n), names, fontsize=8)
    ax.set_xlabel("Y")
    ax.set_ylabel("X")
    ax.set_title("P(X > Y) of the area, over the tasks both have", fontsize=8)
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    return save_figure(fig, path)


def _sweep_command(results_dir: Path, env_key: str, param: str, summary: pd.DataFrame,
                   data_dir: Path | None = None) -> str:
    """The sweep commands that wrote the summary's rows: one per selection its rows were chosen by
    (fqe's with the data directory it read the runs' datasets from, the report's)."""
    levels = ",".join(store.fmt_number(v) for v in sorted(summary["level"].unique()))
    base = (f"robustbench sweep --env {env_key} --param {param} --levels {levels} "
            f"--episodes {int(summary['episodes'].max())} --results-dir {results_dir}")
    chosen = sorted(set(summary["selection"].dropna()) - {"final"}) if "selection" in summary.columns else []
    data = f" --data-dir {data_dir}" if data_dir is not None else ""
    return " && ".join([base] + [f"{base} --select {s}" + (data if s.startswith("fqe") else "") for s in chosen])


def train_commands(results_dir: Path, env_key: str | None = None, learning: bool = False) -> list[str]:
    """The ``robustbench train`` commands that made the complete runs (of one env; with ``learning``,
    only those with ``--eval-every``), one per (env, algo, delta, options, steps), seeds joined."""
    groups: dict[tuple, list[int]] = {}
    base = Path(results_dir) / "runs"
    for run in sorted(base.glob(f"{env_key or '*'}/*")):
        if not store.is_complete(run):
            continue
        cfg = store.read_run_config(run)
        if learning and not cfg.get("eval_every"):
            continue
        options = dict(cfg.get("options") or {})
        timeouts = options.pop("timeouts_as_terminals", None)
        flags = f" --delta {store.fmt_number(cfg['delta'])}" if cfg.get("delta") is not None else ""
        flags += "".join(f" --option {k}={options[k]}" for k in sorted(options))
        if timeouts is not None:
            flags += " --timeouts-as-terminals" if timeouts else " --timeouts-apart"
        if cfg.get("eval_every"):
            flags += f" --eval-every {cfg['eval_every']}"
        if cfg.get("dataset", {}).get("minari"):
            flags += f" --dataset minari:{cfg['dataset']['minari']['id']}"
        elif cfg.get("dataset", {}).get("path"):
            flags += f" --data-dir {Path(cfg['dataset']['path']).parent.parent}"
        key = (cfg["env"], cfg["algo"], flags, cfg.get("steps"), cfg.get("preset"))
        groups.setdefault(key, []).append(int(cfg["seed"]))
    return [f"robustbench train {algo} --env {env} --preset {preset} --steps {steps} "
            f"--seeds {','.join(map(str, sorted(seeds)))}{flags} --results-dir {results_dir}"
            for (env, algo, flags, steps, preset), seeds in groups.items()]


STD_NOTE = "std: population std (ddof=0) everywhere."
CI_NOTE = (f"Cells: mean over seeds [{scores.CI_LEVEL:.0%} CI over seeds] (n = seeds): a Student t interval "
           f"below {scores.SMALL_N} seeds, a percentile bootstrap from {scores.SMALL_N}; "
           f"{leaderboard.ONE_SEED} one seed (its CI is degenerate); {leaderboard.FEW_RUNS} an aggregate over "
           f"a task with fewer than {scores.SMALL_N} runs, whose stratified bootstrap interval is close to "
           "the runs' range rather than a 95% interval.")


FIGURES = ("aggregates", "performance_profile", "probability_of_improvement")  # under figures/, .png and .pdf
TABLES = ("leaderboard", "selection", "aggregates", "probability_of_improvement", "references", "learning_best",
          "training_time",
          "functional_vs_accurate", "rfqi_dual_steps", "best_delta", "scores", "learning_curves", "training_runs")


SELECTION_NOTE = ("ALGO@best-nominal:K: each run's model chosen among the models it kept at its evaluation points, "
                  "the best mean return over K online episodes on the nominal env (start states apart from the "
                  "sweeps'). Those episodes are online interaction: such a row is not an offline result. "
                  "ALGO@fqe:N: the kept model with the highest initial-state value by d3rlpy's fitted Q "
                  "evaluation, N gradient steps on the run's own dataset: offline, no online episode; its cost "
                  "is the FQE fits (models that act alike share one) and their seconds.")


def _span(values: list, fmt: str) -> str:
    """'' for none; one value; or min-max."""
    if not values:
        return ""
    lo, hi = min(values), max(values)
    return fmt.format(lo) if lo == hi else f"{fmt.format(lo)}-{fmt.format(hi)}"


def selection_table(sweeps: list, results_dir: Path | None = None) -> pd.DataFrame:
    """Per env and selected algorithm: its runs, the online episodes each spent choosing its model,
    the FQE fits and seconds of an offline choice (read from the choices kept under
    ``results_dir``), and the gradient steps chosen. Empty where every sweep row is of a final model."""
    from robustbench_rl.selection import choice_path, parse_selection

    rows = []
    for env_key, param, summary, _ in sweeps:
        if "selection" not in summary.columns:
            continue
        models = {}  # (label, seed) -> the model's name in the sweep's files (its run's, with the selection's tag)
        if results_dir is not None:
            try:
                record = store.read_json(store.sweep_record_path(results_dir, env_key, param))
                models = {(m["label"], int(m["seed"])): name for name, m in record.get("models", {}).items()}
            except (store.StoreError, KeyError, TypeError, ValueError, AttributeError):
                models = {}
        chosen = summary[summary["selection"].fillna("final") != "final"]
        for (algo, selection), g in chosen.groupby(["algo", "selection"]):
            per_run = g.drop_duplicates("seed").sort_values("seed")
            episodes = per_run["selection_episodes"].astype(int)
            fits, seconds = [], []
            if results_dir is not None and str(selection).startswith("fqe"):
                chosen_by = parse_selection(selection)
                for seed in per_run["seed"]:
                    name = models.get((algo, int(seed)), "")
                    try:
                        if not name.endswith(chosen_by.tag):
                            raise KeyError(name)
                        saved = store.read_json(choice_path(results_dir, env_key, Path(name[:-len(chosen_by.tag)]),
                                                            chosen_by))
                        fits.append(int(saved["fits"]))
                        seconds.append(float(saved["fqe_seconds"]))
                    except (store.StoreError, KeyError, TypeError, ValueError):
                        continue
            rows.append({"env": env_key, "algorithm": display_name(algo), "selection": selection,
                         "runs": len(per_run),
                         "online episodes per run": (f"{episodes.iloc[0]:,}" if episodes.nunique() == 1
                                                     else f"{episodes.min():,}-{episodes.max():,}"),
                         "FQE fits per run": _span(fits, "{:,}"),
                         "FQE seconds per run": _span(seconds, "{:,.0f}"),
                         "chosen steps (by seed)": ", ".join(f"{int(s):,}" for s in per_run["selected_step"])})
    return pd.DataFrame(rows).drop_duplicates() if rows else pd.DataFrame()


def artifact_names(sweeps: list[tuple[str, str]], envs: list[str]) -> tuple[list[str], list[str]]:
    """The names of the figures (``figures/<name>.png``) and tables (``tables/<name>.csv``) that
    :func:`write_report` can write for sweeps of these (env, param) and runs of these envs."""
    figures = [f"{e}_{p}{tail}" for e, p in sweeps for tail in ("", "_normalized")] + list(FIGURES)
    figures += [f"{e}_learning_{x}" for e in envs for x in ("steps", "wallclock")]
    return figures, [f"{e}_{p}_curve" for e, p in sweeps] + list(TABLES)


def write_report(results_dir: Path, data_dir: Path | None = None, preset: str = "paper", command: str | None = None,
                 log=None) -> list[Path]:
    """Every figure and table, and results/index.html; returns the paths written. ``log`` gets one
    line per note (a run left out, a figure that cannot be drawn and the command that draws it)."""
    results_dir = Path(results_dir)
    tables, figures = results_dir / "tables", results_dir / "figures"
    report_cmd = command or f"robustbench report --results-dir {results_dir}"
    artifacts: list[Artifact] = []
    sweeps = load_sweeps(results_dir)
    sc = leaderboard.compute(results_dir, data_dir, lambda env: leaderboard.preset_references(preset, env))
    notes = list(sc.notes)
    sweep_cmds = [_sweep_command(results_dir, e, p, summary, data_dir) for e, p, summary, _ in sweeps]
    for (env_key, param, summary, episodes), sweep_cmd in zip(sweeps, sweep_cmds):
        made_by = [sweep_cmd, report_cmd]
        files = plot_sweep(env_key, param, summary, episodes, figures / f"{env_key}_{param}.png")
        artifacts.append(Artifact("figure", f"{env_key} {param}: average return", files, made_by))
        artifacts.append(write_table(tables, f"{env_key}_{param}_curve", curve_table(summary, episodes),
                                     f"{env_key} {param}: the plotted numbers", made_by, STD_NOTE, index=False))
        norm = sc.curves[(sc.curves["env"] == env_key) & (sc.curves["param"] == param)]
        if np.isfinite(norm["normalized"]).any():
            files = plot_sweep(env_key, param, summary, episodes, figures / f"{env_key}_{param}_normalized.png", norm)
            artifacts.append(Artifact("figure", f"{env_key} {param}: normalized return", files, made_by))
    if not sweeps:
        env_key = next((p.name for p in sorted((results_dir / "runs").glob("*")) if p.is_dir()), "pendulum")
        param = (_preset_figure_param(preset, env_key) or "<param>")
        notes.append(f"no sweeps under {store.sweeps_root(results_dir)}, so no robustness figures or leaderboard; "
                     f"run: robustbench sweep --env {env_key} --param {param} --results-dir {results_dir}")
    if not sc.runs.empty:
        artifacts += _score_artifacts(sc, tables, figures, train_commands(results_dir) + sweep_cmds + [report_cmd])
    chosen = selection_table(sweeps, results_dir)
    if len(chosen):
        artifacts.append(write_table(tables, "selection", chosen.set_index(["env", "algorithm"]),
                                     "Checkpoint selection: what choosing spent", sweep_cmds + [report_cmd],
                                     SELECTION_NOTE))
    else:  # a table of an earlier report that no longer has its rows
        for ext in ("csv", "md", "tex"):
            (tables / f"selection.{ext}").unlink(missing_ok=True)
    curves = learning_curves(results_dir)
    for env_key, g in curves.groupby("env"):
        for x, name in (("step", "steps"), ("wall_time", "wallclock")):
            files = plot_learning_curves(env_key, g, x, figures / f"{env_key}_learning_{name}.png")
            artifacts.append(Artifact("figure", f"{env_key}: learning curves ({name})", files,
                                      train_commands(results_dir, env_key, learning=True) + [report_cmd]))
    data_files = []
    if len(curves):
        store.atomic_write_text(tables / "learning_curves.csv", curves.to_csv(index=False))
        data_files.append(tables / "learning_curves.csv")
        best, best_numbers = leaderboard.learning_best(sc, curves)
        if len(best):
            note = ("The headline is the final policy. The best point of the learning curve is chosen with "
                    "hindsight on its own evaluation episodes, so it is optimistic. " + CI_NOTE)
            artifacts.append(write_table(
                tables, "learning_best", best, "Final vs best normalized return during training (nominal env)",
                train_commands(results_dir, learning=True) + sweep_cmds + [report_cmd], note, csv=best_numbers))
    times = training_times(results_dir)
    train_cmds = train_commands(results_dir) + [report_cmd]
    table = training_time_table(times)
    store.atomic_write_text(tables / "training_runs.csv", times.to_csv(index=False))
    data_files.append(tables / "training_runs.csv")
    if len(table):
        shown = table.round(2).rename(columns={c: display_name(c) for c in table.columns})
        artifacts.append(write_table(tables, "training_time", shown, "Training time (minutes)", train_cmds,
                                     "Mean over seeds.", csv=table.reset_index()))
    for name, title, fn in (("functional_vs_accurate", "DR-SAC functional vs accurate (Table 5)", functional_vs_accurate_table),
                            ("rfqi_dual_steps", "RFQI dual steps (Table 6)", rfqi_dual_steps_table),
                            ("best_delta", "Best delta of each grid (unperturbed return at the end of training)",
                             lambda t: best_delta_table(t, curves))):
        t = fn(times) if not times.empty else pd.DataFrame()
        if len(t):
            artifacts.append(write_table(tables, name, t, title, train_cmds))
        else:  # a table of an earlier report that no longer has its rows
            for ext in ("csv", "md", "tex"):
                (tables / f"{name}.{ext}").unlink(missing_ok=True)
    for note in notes if log is not None else []:
        log(f"note: {note}")
    if not sc.runs.empty:
        data_files.insert(0, tables / "scores.csv")
    artifacts.append(Artifact("data", "Data files (CSV)", data_files, [report_cmd],
                              "scores.csv: every run's area, worst and drop; learning_curves.csv: every --eval-every "
                              "point; training_runs.csv: one row per complete run."))
    index = write_index(results_dir, artifacts, notes, report_cmd)
    return [p for a in artifacts for p in a.files] + [index]


def _preset_figure_param(preset: str, env_key: str) -> str | None:
    from robustbench_rl.presets import get_preset

    try:
        params = get_preset(preset, env_key).figure_params
    except ValueError:
        return None
    return params[0] if params else None


def _score_artifacts(sc: leaderboard.Scores, tables: Path, figures: Path, made_by: list[str]) -> list[Artifact]:
    """The leaderboard, the aggregates, the probabilities of improvement and the references, with
    their figures; ``scores.csv`` holds every run's scores."""
    store.atomic_write_text(tables / "scores.csv", sc.runs.to_csv(index=False))
    summary = leaderboard.task_summary(sc)
    agg = leaderboard.aggregates(sc)
    poi = leaderboard.improvement(sc)
    cells, numbers = leaderboard.leaderboard(sc, summary, agg)
    norm_note = "Normalized return: 0 = a uniform-random policy, 100 = the dataset's behavior policy (epsilon 0), nominal env."
    selected = any("@" in str(a) for a in sc.runs["algo"])
    title = ("Robustness leaderboard (normalized return; ALGO@best-nominal:K rows chose their model online, "
             "ALGO@fqe:N rows offline: see Checkpoint selection)" if selected else "Robustness leaderboard (final policies, normalized return)")
    out = [write_table(tables, "leaderboard", cells, title,
                       made_by, f"{norm_note} Area: mean normalized return over the grid (trapezoid); worst: the "
                       f"minimum over levels; drop: nominal minus worst. IQM and mean of the area over every run of "
                       f"every task, stratified bootstrap CI. {CI_NOTE}", csv=numbers)]
    shown = agg.assign(algorithm=[display_name(a) for a in agg["algo"]],
                       value=[leaderboard.fmt_ci(r.value, r.ci_low, r.ci_high) for r in agg.itertuples()])
    shown = shown.set_index(["algorithm", "metric", "aggregate"])[["value", "tasks", "runs"]]
    out.append(write_table(tables, "aggregates", shown, "Aggregates over tasks (IQM and mean, stratified bootstrap CI)",
                           made_by, norm_note, csv=agg))
    if len(poi):
        shown = pd.DataFrame({"X": [display_name(x) for x in poi["x"]], "Y": [display_name(y) for y in poi["y"]],
                              "P(X > Y)": [leaderboard.fmt_ci(r.p_x_better, r.ci_low, r.ci_high, digits=2)
                                           for r in poi.itertuples()], "tasks": poi["tasks"]}).set_index(["X", "Y"])
        out.append(write_table(tables, "probability_of_improvement", shown,
                               "Probability of improvement of the area, P(X > Y)", made_by,
                               "Per task the probability that a run of X has a larger area than a run of Y (ties "
                               "count a half), averaged over the tasks both have; stratified bootstrap CI.", csv=poi))
    refs = sc.references.rename(columns={"random": "random (0)", "behavior": "behavior (100)"}).set_index(["env", "dataset"])
    out.append(write_table(tables, "references", refs.round(2), "References of the normalized return", made_by,
                           "Mean return on the nominal env over the sweeps' episode seeds; source 'preset': "
                           "fixed in the preset.", csv=sc.references))
    out.append(Artifact("figure", "Aggregates over tasks", plot_aggregates(agg, figures / "aggregates.png"), made_by))
    out.append(Artifact("figure", "Performance profiles of the area", plot_profiles(sc, figures / "performance_profile.png"),
                        made_by))
    if len(poi):
        out.append(Artifact("figure", "Probability of improvement", plot_improvement(
            poi, sc.labels, figures / "probability_of_improvement.png"), made_by))
    return out
