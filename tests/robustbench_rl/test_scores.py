"""Robustness scores and their statistics against hand-computed values, closed forms, coverage over
many trials, and rliable where it is installed."""

import numpy as np
import pytest

from robustbench_rl import scores


def test_area_worst_and_drop_of_fixed_curves():
    # trapezoids 0.2 * (100 + 80) / 2 + 0.2 * (80 + 40) / 2 = 30 over a width of 0.4
    s = scores.curve_scores([1.0, 1.2, 1.4], [100.0, 80.0, 40.0], nominal=1.0)
    assert s == pytest.approx({"area": 75.0, "worst": 40.0, "drop": 60.0})
    assert scores.curve_scores([1.4, 1.0, 1.2], [40.0, 100.0, 80.0], nominal=1.0) == pytest.approx(s)  # order-free
    # uneven grid: 0.1 * 50 + 0.4 * (50 + 0) / 2 = 15 over 0.5
    s = scores.curve_scores([0.0, 0.1, 0.5], [50.0, 50.0, 0.0], nominal=0.0)
    assert s == pytest.approx({"area": 30.0, "worst": 0.0, "drop": 50.0})
    # a curve that rises under the perturbation: the drop is negative only if the nominal is the worst
    s = scores.curve_scores([1.0, 2.0], [20.0, 60.0], nominal=1.0)
    assert s == pytest.approx({"area": 40.0, "worst": 20.0, "drop": 0.0})
    assert scores.curve_scores([1.0], [12.5], nominal=1.0) == pytest.approx({"area": 12.5, "worst": 12.5, "drop": 0.0})
    assert np.isnan(scores.curve_scores([1.2, 1.4], [1.0, 2.0], nominal=1.0)["drop"])  # no nominal level in the grid


def test_normalize_puts_random_at_0_and_behavior_at_100():
    np.testing.assert_allclose(scores.normalize([-1200.0, -200.0, -700.0, 0.0], -1200.0, -200.0), [0, 100, 50, 120])
    with pytest.raises(ValueError, match="span"):
        scores.normalize([1.0], 5.0, 5.0)


def test_iqm_closed_forms_and_scipy():
    assert scores.iqm(np.arange(1.0, 9.0)) == 4.5  # n = 8: cut 2 each end, mean of 3, 4, 5, 6
    assert scores.iqm(np.arange(1.0, 8.0)) == 4.0  # n = 7: cut 1 each end, mean of 2..6
    assert scores.iqm([0.0, 0.0, 0.0, 100.0]) == 0.0  # the outlier is trimmed; the mean is 25
    assert scores.iqm([3.0, 1.0, 2.0]) == 2.0  # n = 3: nothing cut
    np.testing.assert_allclose(scores.iqm([[1.0, 2, 3, 100], [0, 0, 10, 10]], axis=1), [2.5, 5.0])
    from scipy.stats import trim_mean

    rng = np.random.default_rng(3)
    for n in (5, 12, 33):
        x = rng.standard_cauchy(n)
        assert scores.iqm(x) == pytest.approx(trim_mean(x, 0.25))


def test_stratified_bootstrap_keeps_each_tasks_runs_apart():
    # every resample keeps three runs of each task, so the pooled mean is always 50: a degenerate CI
    # (pooled resampling would mix the tasks' runs and widen it)
    point, lo, hi = scores.stratified_bootstrap_ci([[0.0, 0.0, 0.0], [100.0, 100.0, 100.0]], scores.AGGREGATES["mean"])
    assert (point, lo, hi) == (50.0, 50.0, 50.0)
    point, lo, hi = scores.stratified_bootstrap_ci([[0.0, 10.0], [100.0, 110.0]], scores.AGGREGATES["mean"])
    # per task the mean of two resampled runs is 0, 5 or 10 with probabilities 1/4, 1/2, 1/4: the pooled
    # mean is 50 + (u + v) / 2 with u, v in {0, 5, 10}, so its 2.5% and 97.5% quantiles are 50 and 60
    assert point == 55.0 and (lo, hi) == (50.0, 60.0)
    assert scores.stratified_bootstrap_ci([[1.0, 2.0, 7.0]], scores.AGGREGATES["IQM"]) == \
        scores.stratified_bootstrap_ci([[1.0, 2.0, 7.0]], scores.AGGREGATES["IQM"])  # a fixed random state


def test_stratified_bootstrap_ci_covers_the_true_mean_about_95_percent_of_the_time():
    # three tasks of 10 runs each, normal around different means; the pooled mean's percentile CI
    # covers the true mean of the task means about 94% of the time (the percentile bootstrap
    # under-covers a little at n = 10 per task); 400 trials: a standard error of about 1.2%
    rng = np.random.default_rng(11)
    mus = np.array([0.0, 40.0, 80.0])
    covered = 0
    trials = 400
    for _ in range(trials):
        tasks = [rng.normal(mu, 10.0, 10) for mu in mus]
        _, lo, hi = scores.stratified_bootstrap_ci(tasks, scores.AGGREGATES["mean"], resamples=1000, seed=int(rng.integers(1 << 30)))
        covered += lo <= mus.mean() <= hi
    assert 0.90 <= covered / trials <= 0.98, covered / trials


def test_probability_of_improvement_closed_forms():
    assert scores.probability_of_improvement([[1.0, 2.0]], [[0.0, 0.0]])[0] == 1.0
    assert scores.probability_of_improvement([[5.0, 5.0]], [[5.0, 5.0]])[0] == 0.5  # ties count a half
    assert scores.probability_of_improvement([[1.0, 3.0]], [[2.0]])[0] == 0.5
    # averaged over tasks: 1 on the first, 0 on the second
    assert scores.probability_of_improvement([[3.0], [0.0]], [[1.0], [2.0]])[0] == 0.5
    rng = np.random.default_rng(0)
    x, y = [rng.normal(0, 1, 5), rng.normal(1, 1, 4)], [rng.normal(0.5, 1, 3), rng.normal(0, 1, 6)]
    assert scores.probability_of_improvement(x, y)[0] + scores.probability_of_improvement(y, x)[0] == pytest.approx(1.0)
    p, lo, hi = scores.probability_of_improvement(x, y)
    assert 0.0 <= lo <= p <= hi <= 1.0
    with pytest.raises(ValueError):
        scores.probability_of_improvement([[1.0]], [[1.0], [2.0]])


def test_performance_profile_counts_runs_above_tau_averaged_over_tasks():
    prof, lo, hi = scores.performance_profile([[10.0, 20.0, 30.0, 40.0]], np.array([0.0, 15.0, 35.0, 50.0]))
    np.testing.assert_allclose(prof, [1.0, 0.75, 0.25, 0.0])
    assert (lo <= prof).all() and (prof <= hi).all()
    # a task of one run and a task of four runs weigh the same
    prof, _, _ = scores.performance_profile([[100.0], [0.0, 0.0, 0.0, 0.0]], np.array([50.0]))
    np.testing.assert_allclose(prof, [0.5])


def test_difference_and_mean_ci():
    assert scores.difference_ci([5.0, 5.0], [3.0, 3.0, 3.0]) == (2.0, 2.0, 2.0)
    d, lo, hi = scores.difference_ci([1.0, 2.0, 3.0, 4.0], [0.0, 0.0])
    assert d == 2.5 and lo < d < hi
    assert scores.mean_ci([7.0]) == (7.0, 7.0, 7.0)  # one seed: degenerate


def test_small_n_intervals_are_t_intervals():
    """Below 5 seeds a task's interval is Student's t over the seed means, not the bootstrap (whose 95%
    interval over 3 seeds is their min-max range)."""
    from scipy import stats

    v = [72.5, 75.0, 78.9]
    m, lo, hi = scores.mean_ci(v)
    half = stats.t.ppf(0.975, 2) * np.std(v, ddof=1) / np.sqrt(3)
    assert (m, lo, hi) == pytest.approx((np.mean(v), np.mean(v) - half, np.mean(v) + half))
    assert lo < min(v) and hi > max(v)  # wider than the range, as 3 seeds warrant
    five = [1.0, 2.0, 3.0, 4.0, 5.0]
    assert scores.mean_ci(five) == scores.stratified_bootstrap_ci([five], scores.AGGREGATES["mean"])


def test_paired_difference_matches_scipy_and_says_what_the_seeds_resolve():
    from scipy import stats

    a = {0: 10.0, 1: 12.0, 2: 11.0, 3: 13.0, 4: 12.5}
    b = {0: 9.0, 1: 11.5, 2: 10.0, 3: 12.0, 4: 12.0}
    out = scores.paired_difference(a, b, margin=2.0)
    d = np.array([a[s] - b[s] for s in a])
    assert out["kind"] == "paired" and out["n"] == 5 and out["difference"] == pytest.approx(d.mean())
    assert out["p_different"] == pytest.approx(stats.ttest_rel(list(a.values()), list(b.values())).pvalue)
    lo, hi = stats.t.interval(0.95, 4, loc=d.mean(), scale=stats.sem(d))
    assert (out["ci_low"], out["ci_high"]) == pytest.approx((lo, hi))
    # TOST within +-2: both one-sided tests reject, so equivalent (the 90% interval is inside the margin)
    assert out["tost_p"] < 0.05 and out["verdict"] == "equivalent within +-2"
    assert scores.paired_difference(a, b, margin=0.5)["verdict"] == "different"
    noisy = scores.paired_difference({0: 0.0, 1: 10.0, 2: -5.0}, {0: 1.0, 1: 2.0, 2: 3.0}, margin=1.0)
    assert noisy["verdict"] == "not resolved by 3 seeds" and noisy["detectable"] > abs(noisy["difference"])
    # no common seeds: Welch
    welch = scores.paired_difference({0: 1.0, 1: 2.0, 2: 3.0}, {5: 0.0, 6: 1.0}, margin=1.0)
    assert welch["kind"] == "welch"
    assert welch["p_different"] == pytest.approx(stats.ttest_ind([1.0, 2.0, 3.0], [0.0, 1.0], equal_var=False).pvalue)


def test_agreement_with_rliable():
    rly = pytest.importorskip("rliable")
    from rliable import library as rl
    from rliable import metrics

    rng = np.random.default_rng(5)
    score_dict = {"a": rng.normal(50, 20, size=(10, 4)), "b": rng.normal(40, 20, size=(10, 4))}
    agg = lambda x: np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x)])  # noqa: E731
    points, cis = rl.get_interval_estimates(score_dict, agg, reps=20_000)
    for name, matrix in score_dict.items():
        tasks = [matrix[:, t] for t in range(matrix.shape[1])]
        for k, fn in enumerate((scores.AGGREGATES["IQM"], scores.AGGREGATES["mean"])):
            point, lo, hi = scores.stratified_bootstrap_ci(tasks, fn, resamples=20_000)
            assert point == pytest.approx(points[name][k])
            width = cis[name][1, k] - cis[name][0, k]
            assert lo == pytest.approx(cis[name][0, k], abs=0.05 * width)
            assert hi == pytest.approx(cis[name][1, k], abs=0.05 * width)
    poi = metrics.probability_of_improvement(score_dict["a"], score_dict["b"])
    tasks = lambda m: [m[:, t] for t in range(m.shape[1])]  # noqa: E731
    assert scores.probability_of_improvement(tasks(score_dict["a"]), tasks(score_dict["b"]))[0] == pytest.approx(poi)
    taus = np.linspace(0.0, 100.0, 21)
    profiles, _ = rl.create_performance_profile(score_dict, taus)
    for name, matrix in score_dict.items():
        np.testing.assert_allclose(scores.performance_profile(tasks(matrix), taus)[0], profiles[name])
    assert rly is not None
