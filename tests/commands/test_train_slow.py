"""Training to the end on the CPU (pytest -m slow): the README's main job meets the success
criterion, and the curriculum policies hold over the friction range."""

import json

import pytest

from kernels.configfile import ASSETS_DIR
from train.commands import truss_eval, truss_train


@pytest.mark.slow
def test_case3_reaches_success_within_the_readme_run(tmp_path):
    out = tmp_path / "case3"
    argv = ["--case", "3", "--num-envs", "1024", "--iterations", "250", "--until-success", "--out", str(out), "--quiet"]
    assert truss_train.main(argv) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["first_success"] is not None
    d = summary["test"]["deployments"][0]
    assert abs(d["t_latch_s"] - 10.0) <= 0.5 and d["latch_velocity_rad_s"] <= 0.1


# (recipe, seed, time tolerance s, velocity limit rad/s): the residual over the tracking law meets
# the robust target (10 +- 0.3 s at 0.05 rad/s) at every seed, seed 3 among them, where the plain
# recipe misses most. The plain recipe's seed 0 meets the target on some CPUs only (PPO's runs part
# ways with the CPU's arithmetic, docs/results/curriculum-2026-12.md), the success criterion on every CPU seen.
CURRICULUM_RUNS = [("case3-robust.toml", 0, 0.5, 0.1), ("case3-tracking.toml", 3, 0.3, 0.05)]


@pytest.mark.slow
@pytest.mark.parametrize("recipe, seed, time_tol_s, velocity_rad_s", CURRICULUM_RUNS)
def test_the_curriculum_policy_holds_over_the_whole_friction_range(tmp_path, recipe, seed, time_tol_s, velocity_rad_s):
    """One controller, not told the friction, latches within 10 +- time_tol_s at no more than
    velocity_rad_s from 0.0005 to 0.0015 N m s."""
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
        assert d["latched"] and abs(d["t_latch_s"] - 10.0) <= time_tol_s, d
        assert d["latch_velocity_rad_s"] <= velocity_rad_s, d
