"""Labels and tables as a paper prints them: display names of run labels, LaTeX of a table."""

import pandas as pd

from robustbench_rl.publish import display_name, split_label, to_latex


def test_display_names_of_run_labels():
    assert split_label("drsac-accurate-delta0.25[latent_dim=20]") == ("drsac-accurate", "0.25", "latent_dim=20")
    assert display_name("drsac-accurate") == "DR-SAC-Accurate" and display_name("rfqi") == "RFQI"
    assert display_name("drsac-delta0.5[n_next_samples=8,use_v_network=False]") == \
        "DR-SAC (δ=0.5; n_next_samples=8, use_v_network=False)"
    assert display_name("drsac-delta0.5[use_v_network=False]", tex=True) == \
        "DR-SAC ($\\delta$=0.5; use\\_v\\_network=False)"

    tex = to_latex(pd.DataFrame({"a_b": ["50% ± 1"]}, index=pd.Index(["SAC"], name="algorithm")), "T & U")
    assert "\\caption{T \\& U}" in tex and "a\\_b" in tex and "50\\% $\\pm$ 1" in tex
