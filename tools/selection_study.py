"""The checkpoint-selection study's tables from a results directory: per algorithm and selection, the
mean return over seeds at each level with its 95% t interval, and each selection's paired difference
from the final models (seed by seed).

    python tools/selection_study.py RESULTS_DIR [--env pendulum] [--param length] [--csv OUT.csv]

The sweeps are those of ``robustbench sweep --select final|best-nominal:K`` over the same runs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from robustbench_rl import scores
from robustbench_rl.publish import split_selection


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", type=Path)
    ap.add_argument("--env", default="pendulum")
    ap.add_argument("--param", default="length")
    ap.add_argument("--csv", type=Path, help="write the sweep rows used (with their selections) here")
    args = ap.parse_args()
    rows = pd.read_csv(args.results / "sweeps" / args.env / f"{args.param}.csv")
    if "selection" not in rows.columns:
        rows = rows.assign(selection="final", selected_step=float("nan"), selection_episodes=0)
    rows = rows.assign(base=[split_selection(a)[0] for a in rows["algo"]])
    if args.csv is not None:
        rows.drop(columns="base").to_csv(args.csv, index=False)
    levels = sorted(rows["level"].unique())
    print(f"| algorithm | selection | seeds | online episodes per run | "
          + " | ".join(f"x{lv:g}" for lv in levels) + " |")
    print("|---|---|---|---|" + "---|" * len(levels))
    for (base, selection), g in sorted(rows.groupby(["base", "selection"]), key=lambda kv: (kv[0][0], kv[0][1] != "final", kv[0][1])):
        cells = []
        for lv in levels:
            v = g[g["level"] == lv]["return_mean"].to_numpy()
            m, lo, hi = scores.mean_ci(v)
            cells.append(f"{m:.0f} [{lo:.0f}, {hi:.0f}]" if len(v) > 1 else f"{m:.0f}")
        spent = sorted(set(g["selection_episodes"].astype(int)))
        print(f"| {base} | {selection} | {g['seed'].nunique()} | {'/'.join(map(str, spent))} | " + " | ".join(cells) + " |")
    print()
    print("Paired by seed, selection minus final (95% t interval):")
    print(f"| algorithm | selection | " + " | ".join(f"x{lv:g}" for lv in levels) + " |")
    print("|---|---|" + "---|" * len(levels))
    for (base, selection), g in sorted(rows.groupby(["base", "selection"])):
        if selection == "final":
            continue
        final = rows[(rows["base"] == base) & (rows["selection"] == "final")]
        cells = []
        for lv in levels:
            a = dict(zip(g[g["level"] == lv]["seed"], g[g["level"] == lv]["return_mean"]))
            b = dict(zip(final[final["level"] == lv]["seed"], final[final["level"] == lv]["return_mean"]))
            d = scores.paired_difference(a, b, margin=1.0)
            cells.append(f"{d['difference']:+.0f} [{d['ci_low']:+.0f}, {d['ci_high']:+.0f}]"
                         if d["kind"] == "paired" else f"{d['difference']:+.0f}")
        print(f"| {base} | {selection} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
