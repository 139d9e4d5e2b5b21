"""The README's main job, to the end: case 3 on the CPU meets the success criterion (pytest -m slow)."""

import json

import pytest

from train import train as truss_train


@pytest.mark.slow
def test_case3_reaches_success_within_the_readme_run(tmp_path):
    out = tmp_path / "case3"
    argv = ["--case", "3", "--num-envs", "1024", "--iterations", "250", "--until-success", "--out", str(out), "--quiet"]
    assert truss_train.main(argv) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["first_success"] is not None
    d = summary["test"]["deployments"][0]
    assert abs(d["t_latch_s"] - 10.0) <= 0.5 and d["latch_velocity_rad_s"] <= 0.1
