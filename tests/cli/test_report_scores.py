"""The robustness report and `compare` on a planted results directory whose scores are known by hand:
the leaderboard's numbers, the new figures and tables, index.html's links, the std convention,
a run without finite results, and bad input for compare."""

import dataclasses
import re
from html.parser import HTMLParser
from pathlib import Path
from types import MappingProxyType

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from robustbench_rl import presets, report
from robustbench_rl.cli import app

runner = CliRunner()
R_RANDOM, R_BEHAVIOR = -1000.0, 0.0  # normalized = 100 + R / 10


def raw(normalized: float) -> float:
    return R_RANDOM + normalized * (R_BEHAVIOR - R_RANDOM) / 100.0


# normalized curves per (param, algo): seed s adds s to every level
CURVES = {
    "length": ([1.0, 1.2, 1.4], {"sac": [80, 60, 40], "drsac": [90, 85, 80], "fqi": [50, 50, 50]}),
    "mass": ([1.0, 1.5], {"sac": [70, 50], "drsac": [90, 80], "fqi": [55, 45]}),
}
SEEDS = {"sac": [0, 1, 2], "drsac": [0, 1, 2], "fqi": [0], "cql": [0, 1]}
HALF_SPREAD = 7.0  # two episodes per (run, level): mean -/+ this, so each seed's population std is 7


def fixed_references(monkeypatch):
    quick = dict(presets.PRESETS["quick"])
    quick["pendulum"] = dataclasses.replace(quick["pendulum"],
                                            references=MappingProxyType({"random": R_RANDOM, "behavior": R_BEHAVIOR}))
    monkeypatch.setattr(presets, "PRESETS", MappingProxyType({**presets.PRESETS, "quick": MappingProxyType(quick)}))


def plant(results: Path) -> None:
    for param, (levels, algos) in CURVES.items():
        rows, episodes = [], []
        for algo in ("sac", "drsac", "fqi", "cql"):
            for seed in SEEDS[algo]:
                for i, level in enumerate(levels):
                    ret = np.nan if algo == "cql" else raw(algos[algo][i] + seed)
                    base = {"env": "pendulum", "algo": algo, "seed": seed, "param": param, "level": level}
                    rows.append({**base, "return_mean": ret, "return_std": HALF_SPREAD, "episodes": 2})
                    episodes += [{**base, "episode": k, "return": ret + d} for k, d in enumerate((-HALF_SPREAD, HALF_SPREAD))]
        out = results / "sweeps" / "pendulum"
        out.mkdir(parents=True, exist_ok=True)
        pd.DataFrame(rows).to_csv(out / f"{param}.csv", index=False)
        if param == "length":  # mass keeps only its summary: the pooled std from the seeds' means and stds
            pd.DataFrame(episodes).to_csv(out / f"{param}_episodes.csv", index=False)


@pytest.fixture(scope="module")
def planted(tmp_path_factory):
    results = tmp_path_factory.mktemp("planted") / "results"
    plant(results)
    legends = {}
    save = report.save_figure

    def recording_save(fig, path):
        legends[Path(path).name] = [t.get_text() for ax in fig.axes if ax.get_legend() for t in ax.get_legend().get_texts()]
        return save(fig, path)

    with pytest.MonkeyPatch.context() as mp:
        fixed_references(mp)
        mp.setattr(report, "save_figure", recording_save)
        out = runner.invoke(app, ["report", "--results-dir", str(results), "--preset", "quick"])
    assert out.exit_code == 0, out.output
    return results, out, legends


def test_leaderboard_holds_the_hand_computed_scores(planted):
    results, _, _ = planted
    board = pd.read_csv(results / "tables" / "leaderboard.csv").set_index("label")
    assert list(board.index) == ["drsac", "sac", "fqi"]  # DR-SAC first; CQL has no finite result
    assert list(board["algorithm"]) == ["DR-SAC", "SAC", "FQI"]
    # length, SAC seed s: (0.2 * 140 / 2 + 0.2 * 100 / 2) / 0.4 = 60 + s; worst 40 + s; drop 40
    expected = {("sac", "length"): (61, 41, 40), ("drsac", "length"): (86, 81, 10), ("fqi", "length"): (50, 50, 0),
                ("sac", "mass"): (61, 51, 20), ("drsac", "mass"): (86, 81, 10), ("fqi", "mass"): (50, 45, 10)}
    for (algo, param), (area, worst, drop) in expected.items():
        row = board.loc[algo]
        assert row[f"pendulum/{param}/area"] == pytest.approx(area)
        assert row[f"pendulum/{param}/worst"] == pytest.approx(worst)
        assert row[f"pendulum/{param}/drop"] == pytest.approx(drop)
        assert row[f"pendulum/{param}/area_seeds"] == len(SEEDS[algo])
        assert row[f"pendulum/{param}/area_ci_low"] <= area <= row[f"pendulum/{param}/area_ci_high"]
    # SAC's six areas 60, 61, 62, 60, 61, 62: the IQM cuts one at each end, mean of 60, 61, 61, 62
    assert board.loc["sac", "area_IQM"] == pytest.approx(61.0) and board.loc["sac", "area_mean"] == pytest.approx(61.0)
    assert board.loc["sac", "area_IQM_tasks"] == 2 and board.loc["sac", "area_IQM_runs"] == 6
    md = (results / "tables" / "leaderboard.md").read_text()
    assert "86.0 [" in md and "(n=3)" in md and "(n=1)†" in md  # FQI's cells rest on one seed
    tex = (results / "tables" / "leaderboard.tex").read_text()
    assert "\\begin{tabular}" in tex and "\\toprule" in tex and "$^\\dagger$" in tex and "DR-SAC" in tex


def test_probability_of_improvement_puts_drsac_against_sac_first(planted):
    results, _, _ = planted
    poi = pd.read_csv(results / "tables" / "probability_of_improvement.csv")
    assert (poi.loc[0, "x"], poi.loc[0, "y"]) == ("drsac", "sac")
    assert poi.loc[0, "p_x_better"] == 1.0 and poi.loc[0, "ci_low"] == 1.0
    fqi = poi[(poi["x"] == "sac") & (poi["y"] == "fqi")].iloc[0]
    assert fqi["p_x_better"] == 1.0 and fqi["tasks"] == 2
    agg = pd.read_csv(results / "tables" / "aggregates.csv")
    assert set(agg["aggregate"]) == {"IQM", "mean"} and set(agg["metric"]) == {"area", "worst", "drop"}


def test_report_writes_the_new_figures_in_png_at_200_dpi_and_pdf(planted):
    from PIL import Image

    results, _, _ = planted
    figures = results / "figures"
    for name in ("pendulum_length_normalized", "aggregates", "performance_profile", "probability_of_improvement",
                 "pendulum_length", "pendulum_mass_normalized"):
        png, pdf = figures / f"{name}.png", figures / f"{name}.pdf"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and pdf.read_bytes()[:5] == b"%PDF-", name
        assert Image.open(png).info["dpi"] == pytest.approx((200, 200), abs=0.5)
    for name in ("leaderboard", "aggregates", "probability_of_improvement", "references", "pendulum_length_curve"):
        assert {f"{name}.{ext}" for ext in ("csv", "md", "tex")} <= {p.name for p in (results / "tables").iterdir()}


def test_a_run_without_finite_results_is_in_a_note_not_in_the_legend(planted):
    results, out, legends = planted
    assert legends["pendulum_length.png"] == ["DR-SAC (3 seeds)", "SAC (3 seeds)", "FQI (1 seed)"]
    assert not any("CQL" in label for labels in legends.values() for label in labels)
    assert "note: pendulum length: CQL has runs without finite normalized returns" in out.stderr
    assert "CQL" in (results / "index.html").read_text()  # the page lists the note


def test_one_std_convention_the_population_std(planted):
    results, _, _ = planted
    sweep = pd.read_csv(results / "sweeps" / "pendulum" / "length.csv")
    curve = pd.read_csv(results / "tables" / "pendulum_length_curve.csv")
    fqi = curve[curve["algo"] == "fqi"]
    # one seed: the curve's std is the sweep's (numpy's ddof=0), not the sample std (7 * sqrt(2))
    np.testing.assert_allclose(fqi["return_std"], sweep[sweep["algo"] == "fqi"]["return_std"])
    assert np.allclose(fqi["return_std"], HALF_SPREAD)
    # several seeds: pooled over every episode of every seed, from the episode file or from the
    # seeds' means and stds (mass has no episode file); the same formula either way
    episodes = pd.read_csv(results / "sweeps" / "pendulum" / "length_episodes.csv")
    pooled = episodes[(episodes["algo"] == "sac") & (episodes["level"] == 1.0)]["return"]
    assert curve[(curve["algo"] == "sac") & (curve["level"] == 1.0)]["return_std"].item() == pytest.approx(np.std(pooled))
    mass = pd.read_csv(results / "tables" / "pendulum_mass_curve.csv")
    seeds = np.array([raw(70 + s) for s in SEEDS["sac"]])
    expected = np.sqrt(HALF_SPREAD ** 2 + seeds.var())
    assert mass[(mass["algo"] == "sac") & (mass["level"] == 1.0)]["return_std"].item() == pytest.approx(expected)


class Links(HTMLParser):
    def __init__(self):
        super().__init__()
        self.links, self.remote = [], []

    def handle_starttag(self, tag, attrs):
        for key, value in attrs:
            if key in ("href", "src") and value:
                if re.match(r"^[a-z]+:", value) or value.startswith("//"):
                    self.remote.append(value)
                elif not value.startswith("#"):
                    self.links.append(value)


def test_index_html_links_every_figure_and_table_to_files_that_exist(planted):
    results, _, _ = planted
    page = results / "index.html"
    parser = Links()
    parser.feed(page.read_text(encoding="utf-8"))
    assert parser.remote == [] and "<script" not in page.read_text()  # offline: nothing fetched
    for link in parser.links:
        assert not Path(link).is_absolute() and (results / link).is_file(), link
    linked = {Path(link).as_posix() for link in parser.links}
    for name in ("aggregates", "performance_profile", "probability_of_improvement", "pendulum_length_normalized"):
        assert f"figures/{name}.png" in linked and f"figures/{name}.pdf" in linked
    for ext in ("csv", "md", "tex"):
        assert f"tables/leaderboard.{ext}" in linked
    text = page.read_text()
    assert "robustbench sweep --env pendulum --param length --levels 1,1.2,1.4 --episodes 2" in text
    assert "robustbench report --results-dir" in text


def test_compare_gives_the_difference_in_area_and_p_a_better(planted, monkeypatch):
    results, _, _ = planted
    fixed_references(monkeypatch)
    out = runner.invoke(app, ["compare", "drsac", "sac", "--results-dir", str(results), "--preset", "quick"])
    assert out.exit_code == 0, out.output
    rows = {line.split("|")[2].strip(): [c.strip() for c in line.split("|")[1:-1]]
            for line in out.output.splitlines() if line.startswith("| pendulum")}
    assert set(rows) == {"length", "mass"}
    for cells in rows.values():
        assert cells[2:4] == ["86.0", "61.0"] and cells[4].startswith("25.0 [") and cells[5] == "3 paired"
        assert cells[6].startswith("different") and cells[8] == "1.00 [1.00, 1.00]"
    assert "P(A > B) over the 2 tasks: 1.00" in out.output
    by_name = runner.invoke(app, ["compare", "SAC", "FQI", "--results-dir", str(results), "--preset", "quick"])
    # FQI has one seed: no interval (its spread is unknown) and no test
    assert by_name.exit_code == 0 and "| pendulum | length | 61.0 | 50.0 | 11.0 | - | not resolved (one seed) |" in by_name.output
    assert "one seed" in by_name.output
    row = next(line for line in by_name.output.splitlines() if line.startswith("| pendulum | length"))
    assert "nan" not in row and "not resolved (one seed)" in row


@pytest.mark.parametrize("args, needle", [
    (["drsac", "nope"], "unknown run label 'nope'; valid: drsac, sac, fqi"),
    (["sac", "sac"], "the same run label"),
    (["sac", "drsac", "--preset", "fast"], "valid: paper, quick"),
])
def test_compare_bad_input_is_one_line_exit_2(planted, monkeypatch, args, needle):
    results, _, _ = planted
    fixed_references(monkeypatch)
    out = runner.invoke(app, ["compare", *args, "--results-dir", str(results)] + ([] if "--preset" in args else ["--preset", "quick"]))
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert out.exit_code == 2 and len(lines) == 1 and needle in lines[0] and "Traceback" not in out.output, out.output


def test_compare_without_sweeps_names_the_command(tmp_path):
    out = runner.invoke(app, ["compare", "drsac", "sac", "--results-dir", str(tmp_path)])
    assert out.exit_code == 2 and out.stderr.count("\n") == 1 and "robustbench sweep" in out.stderr


def test_table_5_needs_dr_sac_accurate_and_lists_its_three_algorithms():
    times = pd.DataFrame({"env": "pendulum", "algo": ["sac", "drsac", "drsac-accurate", "sac"],
                          "label": ["sac", "drsac", "drsac-accurate", "sac[use_v_network=False]"], "seed": 0,
                          "gradient_steps": [10, 10, 5, 10], "minutes": [1.0, 2.0, 9.0, 1.5], "return_mean": -150.0})
    table = report.functional_vs_accurate_table(times)
    assert list(table.index.get_level_values("algorithm")) == [
        "SAC", "SAC (use_v_network=False)", "DR-SAC", "DR-SAC-Accurate"]
    assert table.loc[("pendulum", "DR-SAC-Accurate"), "minutes"] == 9.0
    assert report.functional_vs_accurate_table(times[times["algo"] != "drsac-accurate"]).empty
    assert report.rfqi_dual_steps_table(times).empty
