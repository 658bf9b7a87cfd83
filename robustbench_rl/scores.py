"""Robustness scores of a perturbation sweep, and their statistics over seeds and over tasks.

A *task* is one (env, perturbed parameter); a *run* is one training seed of one algorithm. On the
normalized return (0 = a uniform-random policy, 100 = the dataset's behavior policy, both on the
nominal env; :func:`normalize`), each run of a task gets three scores (:func:`curve_scores`):

- ``area``: the trapezoid area under the normalized curve divided by the grid's width, i.e. the mean
  normalized return over the perturbation grid (the headline score);
- ``worst``: the minimum over the levels;
- ``drop``: the normalized return at the nominal level minus ``worst``.

Across tasks the statistics are those of Agarwal et al. (2021, "Deep RL at the edge of the
statistical precipice", the rliable library): the interquartile mean (IQM) and the mean of every
run of every task, with stratified bootstrap CIs (runs resampled with replacement within each task);
performance profiles; and the probability of improvement P(X > Y). Every interval is a percentile
bootstrap interval from a fixed random state, so a report gives the same numbers on every run.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

METRICS = ("area", "worst", "drop")
CI_LEVEL = 0.95
RESAMPLES = 10_000
BOOTSTRAP_SEED = 0


def normalize(returns, random_return: float, behavior_return: float) -> np.ndarray:
    """100 * (R - R_random) / (R_behavior - R_random): 0 is the random policy, 100 the behavior policy."""
    span = behavior_return - random_return
    if not np.isfinite(span) or span == 0:
        raise ValueError(f"references do not span a range: random {random_return:g}, behavior {behavior_return:g}")
    return 100.0 * (np.asarray(returns, dtype=float) - random_return) / span


def curve_scores(levels: Sequence[float], values: Sequence[float], nominal: float) -> dict[str, float]:
    """Area, worst and drop of one run's normalized curve. One level: area = worst = that value.
    Drop is NaN when the grid does not hold the nominal level."""
    x, y = np.asarray(levels, dtype=float), np.asarray(values, dtype=float)
    order = np.argsort(x)
    x, y = x[order], y[order]
    if x.size == 0:
        raise ValueError("curve_scores of an empty curve")
    area = float(y[0]) if x.size == 1 else float(np.trapezoid(y, x) / (x[-1] - x[0]))
    worst = float(y.min())
    at = np.flatnonzero(np.isclose(x, nominal))
    drop = float(y[at[0]] - worst) if at.size else float("nan")
    return {"area": area, "worst": worst, "drop": drop}


def iqm(scores, axis: int | None = None) -> np.ndarray:
    """Interquartile mean: the mean of the middle half, int(n/4) sorted values cut at each end (as
    ``scipy.stats.trim_mean(scores, 0.25)`` and rliable's ``aggregate_iqm``); ``axis=None`` pools all."""
    x = np.asarray(scores, dtype=float)
    if axis is None:
        x, axis = x.ravel(), 0
    x = np.sort(x, axis=axis)
    n = x.shape[axis]
    cut = int(0.25 * n)
    return np.take(x, np.arange(cut, n - cut), axis=axis).mean(axis=axis)


AGGREGATES: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "IQM": lambda runs: iqm(runs, axis=-1),
    "mean": lambda runs: np.mean(runs, axis=-1),
}


def _draws(tasks: Sequence[np.ndarray], rng: np.random.Generator, resamples: int) -> list[np.ndarray]:
    """Each task's runs resampled with replacement, ``resamples`` times: one ``[resamples, n_t]`` per task."""
    return [x[rng.integers(0, x.size, size=(resamples, x.size))] for x in tasks]


def _interval(stats: np.ndarray, level: float) -> tuple[np.ndarray, np.ndarray]:
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(stats, [alpha, 1.0 - alpha], axis=0)
    return lo, hi


def _tasks(tasks: Sequence) -> list[np.ndarray]:
    out = [np.asarray(t, dtype=float).ravel() for t in tasks]
    if not out or any(t.size == 0 for t in out):
        raise ValueError("every task needs at least one run")
    return out


def stratified_bootstrap_ci(tasks: Sequence, aggregate: Callable[[np.ndarray], np.ndarray], level: float = CI_LEVEL,
                            resamples: int = RESAMPLES, seed: int = BOOTSTRAP_SEED) -> tuple[float, float, float]:
    """(point, low, high) of ``aggregate`` over every run of every task (``aggregate(runs [..., N])``
    reduces the last axis); the CI resamples runs within each task (rliable's StratifiedBootstrap)."""
    tasks = _tasks(tasks)
    point = float(aggregate(np.concatenate(tasks)))
    stats = aggregate(np.concatenate(_draws(tasks, np.random.default_rng(seed), resamples), axis=1))
    lo, hi = _interval(stats, level)
    return point, float(lo), float(hi)


def performance_profile(tasks: Sequence, taus: np.ndarray, level: float = CI_LEVEL, resamples: int = 2_000,
                        seed: int = BOOTSTRAP_SEED) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fraction of runs scoring above each tau, averaged over tasks (each task weighs the same), with
    a stratified bootstrap band: (profile, low, high), each ``[len(taus)]``."""
    tasks = _tasks(tasks)
    taus = np.asarray(taus, dtype=float)
    point = np.mean([(t[:, None] > taus).mean(axis=0) for t in tasks], axis=0)
    draws = _draws(tasks, np.random.default_rng(seed), resamples)
    stats = np.mean([(d[:, :, None] > taus).mean(axis=1) for d in draws], axis=0)  # [resamples, taus]
    lo, hi = _interval(stats, level)
    return point, lo, hi


def _p_greater(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) + P(X = Y) / 2 over the last axes of x [..., m] and y [..., n] (Mann-Whitney U / mn)."""
    gt = (x[..., :, None] > y[..., None, :]).mean(axis=(-2, -1))
    eq = (x[..., :, None] == y[..., None, :]).mean(axis=(-2, -1))
    return gt + 0.5 * eq


def probability_of_improvement(x_tasks: Sequence, y_tasks: Sequence, level: float = CI_LEVEL,
                               resamples: int = 2_000, seed: int = BOOTSTRAP_SEED) -> tuple[float, float, float]:
    """P(X > Y): per task the probability that a run of X scores above a run of Y (ties count a half),
    averaged over tasks; the CI resamples X's and Y's runs within each task. Returns (point, low, high)."""
    xs, ys = _tasks(x_tasks), _tasks(y_tasks)
    if len(xs) != len(ys):
        raise ValueError(f"X has {len(xs)} tasks, Y {len(ys)}")
    point = float(np.mean([_p_greater(x, y) for x, y in zip(xs, ys)]))
    rng = np.random.default_rng(seed)
    dx, dy = _draws(xs, rng, resamples), _draws(ys, rng, resamples)
    stats = np.mean([_p_greater(a, b) for a, b in zip(dx, dy)], axis=0)
    lo, hi = _interval(stats, level)
    return point, float(lo), float(hi)


def difference_ci(a: Sequence[float], b: Sequence[float], level: float = CI_LEVEL, resamples: int = RESAMPLES,
                  seed: int = BOOTSTRAP_SEED) -> tuple[float, float, float]:
    """mean(a) - mean(b) with a percentile bootstrap CI, a's and b's seeds resampled apart."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    rng = np.random.default_rng(seed)
    da, db = _draws([a, b], rng, resamples)
    stats = da.mean(axis=1) - db.mean(axis=1)
    lo, hi = _interval(stats, level)
    return float(a.mean() - b.mean()), float(lo), float(hi)


# below this many runs a percentile bootstrap of the mean is no interval at all: with 3 runs its 95%
# interval is the runs' min-max range. A Student t interval over the run means is valid at any n >= 2
# (for roughly normal scores), so one task's interval takes it below SMALL_N
SMALL_N = 5


def t_interval(values: Sequence[float], level: float = CI_LEVEL) -> tuple[float, float, float]:
    """(mean, low, high): the Student t interval mean +- t_{(1+level)/2, n-1} s / sqrt(n); one value
    gives the degenerate (v, v, v)."""
    from scipy import stats

    v = np.asarray(values, dtype=float)
    if v.size < 2:
        return float(v.mean()), float(v.mean()), float(v.mean())
    half = float(stats.t.ppf((1 + level) / 2, v.size - 1) * v.std(ddof=1) / np.sqrt(v.size))
    return float(v.mean()), float(v.mean()) - half, float(v.mean()) + half


def mean_ci(values: Sequence[float], level: float = CI_LEVEL, resamples: int = RESAMPLES,
            seed: int = BOOTSTRAP_SEED) -> tuple[float, float, float]:
    """(mean, low, high) of one task's per-seed scores: a t interval below :data:`SMALL_N` seeds
    (:func:`t_interval`), a percentile bootstrap from there; one seed gives the degenerate (v, v, v)."""
    if len(values) < SMALL_N:
        return t_interval(values, level)
    point, lo, hi = stratified_bootstrap_ci([values], AGGREGATES["mean"], level, resamples, seed)
    return point, lo, hi


def paired_difference(a: dict, b: dict, margin: float, level: float = CI_LEVEL, power: float = 0.8) -> dict:
    """A - B over the seeds both have, with its t interval, the two one-sided tests (TOST) of
    equivalence within +-``margin``, and the smallest difference those seeds could detect.

    ``a`` and ``b`` map a seed to its score. Paired by seed where they share at least 2 seeds (the
    same dataset and start states; a seed's own luck shared only as far as the two runs share it),
    else Welch's unpaired comparison. ``tost_p`` is the larger of the two one-sided p-values:
    equivalent at 1 - level when it is below 1 - level, i.e. when the (2 level - 1) interval lies
    inside the margin. ``detectable``: the true difference a two-sided test at 1 - level would find
    with probability ``power``, given the observed spread.
    """
    from scipy import stats

    common = sorted(set(a) & set(b))
    alpha = 1 - level
    if len(common) >= 2:
        d = np.array([a[s] - b[s] for s in common], dtype=float)
        n, mean, se, df, kind = d.size, float(d.mean()), float(d.std(ddof=1) / np.sqrt(d.size)), d.size - 1, "paired"
    else:
        va, vb = np.asarray(list(a.values()), float), np.asarray(list(b.values()), float)
        if va.size < 2 or vb.size < 2:
            return {"kind": "none", "n": int(min(va.size, vb.size)), "difference": float(va.mean() - vb.mean()),
                    "ci_low": np.nan, "ci_high": np.nan, "p_different": np.nan, "tost_p": np.nan,
                    "detectable": np.nan, "margin": margin, "verdict": "not resolved (one seed)"}
        sa, sb = va.var(ddof=1) / va.size, vb.var(ddof=1) / vb.size
        n, mean, se, kind = int(min(va.size, vb.size)), float(va.mean() - vb.mean()), float(np.sqrt(sa + sb)), "welch"
        df = (sa + sb) ** 2 / (sa**2 / (va.size - 1) + sb**2 / (vb.size - 1)) if sa + sb > 0 else va.size + vb.size - 2
    if se == 0.0:
        se = 1e-12
    half = float(stats.t.ppf(1 - alpha / 2, df)) * se
    p_diff = float(2 * stats.t.sf(abs(mean) / se, df))
    tost = float(max(stats.t.sf((mean + margin) / se, df), stats.t.cdf((mean - margin) / se, df)))
    detectable = float((stats.t.ppf(1 - alpha / 2, df) + stats.t.ppf(power, df)) * se)
    if tost < alpha:
        verdict = f"equivalent within +-{margin:g}"
    elif p_diff < alpha:
        verdict = "different"
    else:
        verdict = f"not resolved by {n} seeds"
    return {"kind": kind, "n": int(n), "difference": mean, "ci_low": mean - half, "ci_high": mean + half,
            "p_different": p_diff, "tost_p": tost, "detectable": detectable, "margin": margin, "verdict": verdict}
