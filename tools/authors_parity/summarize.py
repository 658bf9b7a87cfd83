"""Tables of the fidelity comparison, in Markdown.

    python tools/authors_parity/summarize.py parity AUTHORS_SWEEP.csv PROJECT_SWEEP.csv[:label] ...
    python tools/authors_parity/summarize.py paired AUTHORS_SWEEP.csv PROJECT_SWEEP.csv [--margin-frac 0.1] [--algo sac]
    python tools/authors_parity/summarize.py diagnosis RUNS_DIR[:label] ...
    python tools/authors_parity/summarize.py figure OUT.png PROJECT_SWEEP.csv ... [--title TITLE]

``parity``: per (code, algorithm) and length, the mean over seeds of each seed's mean return
(50 episodes) with a 95% t interval over the seeds. AUTHORS_SWEEP is evaluate_authors.py's output,
each PROJECT_SWEEP a ``robustbench sweep`` CSV (results/sweeps/<env>/length.csv).

``diagnosis``: per group of runs (a results/runs/<env> directory or a glob of run directories),
the learning curve (eval/return_mean at each evaluation, mean over seeds) and the means over
training of the diagnostics DR-SAC logs with ``--option diagnose_every=N``.

``figure``: Figure 1(a)'s layout from ``robustbench sweep`` CSVs: per algorithm, the mean over seeds
of each seed's mean return at each length, with its 95% t interval as a band; the legend gives each
algorithm's seed count.
"""

from __future__ import annotations

import argparse
import glob
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd


def t_interval(values) -> tuple[float, float, float]:
    from scipy import stats

    v = np.asarray(values, dtype=float)
    mean = float(v.mean())
    if len(v) < 2:
        return mean, math.nan, math.nan
    half = float(stats.t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / math.sqrt(len(v)))
    return mean, mean - half, mean + half


def cell(values) -> str:
    mean, lo, hi = t_interval(values)
    if math.isnan(lo):
        return f"{mean:.0f}"
    return f"{mean:.0f} [{lo:.0f}, {hi:.0f}]"


def parity(authors_csv: str, project_specs: list[str]) -> str:
    frames = []
    a = pd.read_csv(authors_csv)
    a["who"] = "authors' code: " + a["run"].str.split(";").str[0]
    frames.append(a[["who", "seed", "level", "return_mean"]])
    for spec in project_specs:
        path, _, label = spec.partition(":")
        p = pd.read_csv(path)
        # diagnose_every only logs (training's numbers are unchanged): not part of the label
        algo = p["algo"].str.replace(r"\[diagnose_every=\d+\]", "", regex=True)
        algo = algo.str.replace(r"diagnose_every=\d+,?", "", regex=True).str.replace(",]", "]")
        p["who"] = (label + ": " if label else "project: ") + algo
        frames.append(p[["who", "seed", "level", "return_mean"]])
    df = pd.concat(frames)
    levels = sorted(df["level"].unique())
    lines = ["| code: algorithm | seeds | " + " | ".join(f"x{lv:g}" for lv in levels) + " |",
             "|---|---|" + "---|" * len(levels)]
    for who, g in df.groupby("who", sort=False):
        cells = [cell(g[g["level"] == lv]["return_mean"]) for lv in levels]
        lines.append(f"| {who} | {g['seed'].nunique()} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def paired(authors_csv: str, project_csv: str, margin_frac: float, algo: str | None = None) -> str:
    """Per length: the suite's and the authors' mean over seeds, the paired difference (suite minus
    authors, seed k against seed k, both evaluated from the same start states) with its 95% t
    interval, the equivalence verdict within +-margin_frac of the authors' mean (two one-sided tests),
    and the smallest difference the seeds could detect (80% power)."""
    from robustbench_rl.scores import paired_difference

    a = pd.read_csv(authors_csv)
    p = pd.read_csv(project_csv)
    if algo is not None:
        p = p[p["algo"] == algo]
    levels = sorted(set(a["level"]) & set(p["level"]))
    lines = ["| length | suite | authors | suite - authors [95% CI] | pairs | margin | verdict (TOST p) | detectable |",
             "|---|---|---|---|---|---|---|---|"]
    for lv in levels:
        sa = dict(zip(p[p["level"] == lv]["seed"].astype(int), p[p["level"] == lv]["return_mean"]))
        sb = dict(zip(a[a["level"] == lv]["seed"].astype(int), a[a["level"] == lv]["return_mean"]))
        margin = margin_frac * abs(float(np.mean(list(sb.values()))))
        d = paired_difference(sa, sb, margin)
        lines.append(f"| x{lv:g} | {np.mean(list(sa.values())):.0f} | {np.mean(list(sb.values())):.0f} | "
                     f"{d['difference']:+.0f} [{d['ci_low']:+.0f}, {d['ci_high']:+.0f}] | {d['n']} {d['kind']} | "
                     f"+-{margin:.0f} | {d['verdict'].replace(f'+-{margin:g}', f'+-{margin:.0f}')} ({d['tost_p']:.2f}) | "
                     f"{d['detectable']:.0f} |")
    return "\n".join(lines)


def diagnosis(specs: list[str]) -> str:
    rows = []
    curve_steps: set[int] = set()
    for spec in specs:
        pattern, _, label = spec.partition(":")
        run_dirs = sorted(p for p in map(Path, glob.glob(pattern)) if (p / "metrics.csv").is_file())
        if not run_dirs:
            raise SystemExit(f"no runs match {pattern}")
        curves, diags = [], []
        for run in run_dirs:
            m = pd.read_csv(run / "metrics.csv")
            cfg = json.loads((run / "config.json").read_text())
            pretrain = int(cfg["algo_config"].get("vae_pretrain_steps", 0))
            ev = m.dropna(subset=["eval/return_mean"]) if "eval/return_mean" in m else m.iloc[:0]
            ev = ev[ev["step"] > pretrain]
            curves.append(pd.Series(ev["eval/return_mean"].values, index=ev["step"].values - pretrain))
            diag_cols = [c for c in m.columns if c.startswith("diag/")]
            if diag_cols:
                diags.append(m[diag_cols].dropna(how="all").mean())
        curve = pd.concat(curves, axis=1)
        curve_steps |= set(curve.index)
        diag = pd.concat(diags, axis=1).mean(axis=1) if diags else pd.Series(dtype=float)
        rows.append((label or pattern, len(run_dirs), curve, diag))
    steps = sorted(s for s in curve_steps if s % 2000 == 0 or s == max(curve_steps))
    diag_keys = ["diag/sample_bias", "diag/sample_abs_bias", "diag/off_support", "diag/dual_gap", "diag/beta_q50"]
    head = ("| runs | seeds | " + " | ".join(f"{s // 1000}k" for s in steps) + " | "
            + " | ".join(k.removeprefix("diag/") for k in diag_keys) + " |")
    lines = [head, "|---|---|" + "---|" * (len(steps) + len(diag_keys))]
    for label, n, curve, diag in rows:
        cells = [cell(curve.loc[s].dropna()) if s in curve.index else "" for s in steps]
        dcells = [f"{diag[k]:.4g}" if k in diag else "" for k in diag_keys]
        lines.append(f"| {label} | {n} | " + " | ".join(cells + dcells) + " |")
    return "\n".join(lines)


def figure(out: str, sweeps: list[str], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from robustbench_rl.publish import display_name

    df = pd.concat([pd.read_csv(path) for path in sweeps])
    fig, ax = plt.subplots(figsize=(5.2, 3.6))
    for algo, g in sorted(df.groupby("algo"), key=lambda kv: kv[0]):
        levels = sorted(g["level"].unique())
        stats = [t_interval(g[g["level"] == lv]["return_mean"]) for lv in levels]
        mean = [m for m, _, _ in stats]
        line, = ax.plot(levels, mean, marker="o", ms=3, label=f"{display_name(algo)} ({g['seed'].nunique()} seeds)")
        ax.fill_between(levels, [lo for _, lo, _ in stats], [hi for _, _, hi in stats], color=line.get_color(),
                        alpha=0.15, lw=0)
    ax.set_xlabel("pendulum length (x nominal)")
    ax.set_ylabel("return (50 episodes per seed)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower left")
    fig.savefig(out, dpi=200, bbox_inches="tight")
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="what", required=True)
    a = sub.add_parser("parity")
    a.add_argument("authors_csv")
    a.add_argument("project", nargs="+")
    q = sub.add_parser("paired")
    q.add_argument("authors_csv")
    q.add_argument("project_csv")
    q.add_argument("--margin-frac", type=float, default=0.1)
    q.add_argument("--algo", default=None, help="the project CSV's algo label to take (default: all rows)")
    d = sub.add_parser("diagnosis")
    d.add_argument("runs", nargs="+")
    f = sub.add_parser("figure")
    f.add_argument("out")
    f.add_argument("sweeps", nargs="+")
    f.add_argument("--title", default="Pendulum, length sweep: mean and 95% interval over seeds")
    args = p.parse_args()
    if args.what == "figure":
        figure(args.out, args.sweeps, args.title)
    elif args.what == "paired":
        print(paired(args.authors_csv, args.project_csv, args.margin_frac, args.algo))
    else:
        print(parity(args.authors_csv, args.project) if args.what == "parity" else diagnosis(args.runs))


if __name__ == "__main__":
    main()
