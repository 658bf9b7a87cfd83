import pandas as pd
import pytest

from robustbench_rl.report import training_time_table


def test_training_time_table_keeps_a_run_of_seconds_apart_from_zero():
    times = pd.DataFrame({"env": ["pendulum"] * 3, "label": ["td3plusbc", "td3plusbc", "sac"],
                          "minutes": [0.0012, 0.0018, 12.3456]})
    table = training_time_table(times)
    assert table.loc["pendulum", "td3plusbc"] == pytest.approx(0.0015)  # mean over seeds, not rounded to 0.00
    assert table.loc["pendulum", "sac"] == pytest.approx(12.3456)
