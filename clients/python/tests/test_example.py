"""The example script runs as a user would run it (a subprocess, settings from the
environment) against the test coordinator, and writes its report and figures."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "select_from_dataframe.py"


def test_the_example_selects_a_policy_and_draws_its_figures(service, tmp_path):
    env = {**os.environ, "OPESEL_COORDINATOR": service.url, "OPESEL_TOKEN": service.token, "MPLBACKEND": "Agg"}
    out = subprocess.run(
        [sys.executable, str(EXAMPLE), "--out", str(tmp_path / "figs"), "--episodes", "1000"],
        env=env, capture_output=True, text=True, timeout=300,
    )
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert "behaviour cloning" in text and "Q-iteration" in text
    assert "(simulated)" in text  # the exported DataFrame is the simulator's data, so truth is known
    assert "chosen: " in text and "regret " in text
    for name in ("scores_vs_truth", "regret_vs_alpha", "cost_vs_alpha"):
        assert (tmp_path / "figs" / f"{name}.svg").stat().st_size > 1000
    print(text)
