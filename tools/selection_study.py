"""The checkpoint-selection study's tables from a results directory: per algorithm and selection, the
mean return over seeds at each level with its 95% t interval, and each selection's paired difference
from the final models (seed by seed).

    python tools/selection_study.py RESULTS_DIR [--env pendulum] [--param length] [--csv OUT.csv]

The sweeps are those of ``robustbench sweep --select final|best-nominal:K|fqe:N`` over the same runs.
With ``--agreement A B`` (two selections, e.g. ``fqe:5000 best-nominal:50``) it also prints, run by run,
the rank correlation (Spearman) between the scores the two gave the same kept models, from the
choices kept under ``RESULTS_DIR/selection/``.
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
    ap.add_argument("--agreement", nargs=2, metavar=("A", "B"), help="two selections whose scores to correlate")
    ap.add_argument("--extra", type=Path, action="append", default=[],
                    help="sweep rows of other runs (a CSV of --csv's columns), e.g. seeds trained elsewhere; a "
                         "(algorithm, seed, level) the results directory has is taken from there")
    args = ap.parse_args()
    rows = pd.read_csv(args.results / "sweeps" / args.env / f"{args.param}.csv")
    for extra in args.extra:
        more = pd.read_csv(extra)
        more = more[(more["env"] == args.env) & (more["param"] == args.param)]
        have = set(zip(rows["algo"], rows["seed"], rows["level"]))
        rows = pd.concat([rows, more[[k not in have for k in zip(more["algo"], more["seed"], more["level"])]]],
                         ignore_index=True)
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


    if args.agreement:
        agreement(args.results, args.env, *args.agreement)


def agreement(results: Path, env: str, a: str, b: str) -> None:
    """Per run: Spearman's rank correlation between the scores selections a and b gave its kept models,
    and the step each picked."""
    from scipy.stats import spearmanr

    from robustbench_rl import store
    from robustbench_rl.selection import parse_selection

    ta, tb = parse_selection(a).tag, parse_selection(b).tag
    print()
    print(f"Agreement of {a} with {b}, run by run (Spearman over the kept models' scores):")
    print(f"| run | models | {a} picks | {b} picks | rank correlation |")
    print("|---|---|---|---|---|")
    for path in sorted(store.selection_dir(results, env).glob(f"*{ta}.json")):
        run = path.name[: -len(ta) - len(".json")]
        other = store.selection_dir(results, env) / f"{run}{tb}.json"
        if not other.is_file():
            continue
        x, y = store.read_json(path), store.read_json(other)
        steps = sorted(set(x["scores"]) & set(y["scores"]), key=int)
        rho = spearmanr([x["scores"][s] for s in steps], [y["scores"][s] for s in steps]).statistic
        print(f"| {run} | {len(steps)} | {int(x['step']):,} | {int(y['step']):,} | {rho:+.2f} |")


if __name__ == "__main__":
    main()
