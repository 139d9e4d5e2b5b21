"""Training to the end on the CPU (pytest -m slow): the README's main job meets the success
criterion, and the curriculum policy meets its target."""

import json

import pytest

from kernels.configfile import ASSETS_DIR
from train import evaluate as truss_eval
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


@pytest.mark.slow
@pytest.mark.parametrize("recipe, seed", [("case3-robust.toml", 0), ("case3-tracking.toml", 3)])
def test_the_curriculum_policy_meets_its_target_over_the_whole_friction_range(tmp_path, recipe, seed):
    """assets/curriculum/case3-robust.toml (seed 0) and the residual over the tracking law,
    case3-tracking.toml (seed 3, where the plain recipe misses most), as their headers say: one
    controller, not told the friction, latches within 10 +- 0.3 s at no more than 0.05 rad/s from
    0.0005 to 0.0015 N m s."""
    out = tmp_path / "robust"
    argv = [
        "--case-file",
        str(ASSETS_DIR / "curriculum" / recipe),
        "--friction-curriculum",
        "0.0005,0.0015,250",
        "--num-envs",
        "1024",
        "--iterations",
        "1000",
        "--seed",
        str(seed),
        "--out",
        str(out),
        "--quiet",
    ]
    assert truss_train.main(argv) == 0
    js = tmp_path / "eval.json"
    frictions = ",".join(f"{c:.5f}" for c in [0.0005 + 0.0001 * k for k in range(11)])
    assert (
        truss_eval.main(
            ["--policy", str(out / "exported" / "policy.pt"), "--friction-nms", frictions, "--json", str(js)]
        )
        == 0
    )
    for d in json.loads(js.read_text())["deployments"]:
        assert d["latched"] and abs(d["t_latch_s"] - 10.0) <= 0.3 and d["latch_velocity_rad_s"] <= 0.05, d
