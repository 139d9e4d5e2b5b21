"""The classical baselines (envs/controllers/section_baselines.py) and the evaluation over draws
(truss-eval --mismatch).

A controller maps the measured (phi, phidot, t) of a batch of envs to the torque it asks for;
the open-loop schedule ignores the sensors, the tracking controllers follow the paper's
parabolic profile with the model's inverse dynamics, told the true friction or not.
"""

import json

import numpy as np
import pytest
import torch

from envs import mismatch as mm
from envs.cases import load_case
from envs.controllers import section_baselines as B
from envs.controllers.tracking import crossing_profile
from envs.evaluate import evaluate_draws
from kernels.geometry import load_section
from train.commands import truss_eval
from train.structures.section import rollout_section

G = load_section()
CASE = load_case(3)


def at_friction(c):
    return mm.Mismatch(friction_nms=(c, c))


def test_reference_crosses_phi_d_at_t_d_at_the_chosen_velocity():
    phi0 = torch.tensor([G.phi0_rad, 0.1, 0.25], dtype=torch.float64)
    amp, t_end = crossing_profile(phi0, G.phi_latch_rad, 10.0, 0.02)
    s = 10.0 / t_end
    assert torch.allclose(phi0 + amp * (3 * s**2 - 2 * s**3), torch.full_like(phi0, G.phi_latch_rad), atol=1e-12)
    assert torch.allclose(6 * amp * s * (1 - s) / t_end, torch.full_like(phi0, 0.02), rtol=1e-9)


@pytest.mark.parametrize("c", [0.0005, 0.001, 0.0015])
def test_tracking_told_the_friction_latches_at_10_s_gently(c):
    r = evaluate_draws(B.Tracking(G, friction="true"), CASE, at_friction(c), draws=1)
    assert r.latched[0]
    assert abs(r.t_latch_s[0] - 10.0) < 0.05 and r.latch_velocity_rad_s[0] < 0.03


def test_tracking_not_told_assumes_the_nominal_friction():
    # at the nominal friction both are the same controller; away from it only the told one keeps 10 s
    same = [
        evaluate_draws(B.make_controller(n, G), CASE, at_friction(0.001), draws=1).t_latch_s[0]
        for n in ("tracking-true", "tracking-nominal")
    ]
    assert same[0] == same[1]
    told, blind = (
        evaluate_draws(B.make_controller(n, G), CASE, at_friction(0.002), draws=1).t_latch_s[0]
        for n in ("tracking-true", "tracking-nominal")
    )
    assert abs(told - 10.0) < abs(blind - 10.0)


def test_tracking_is_told_each_hinges_friction():
    env_mismatch = mm.Mismatch(hinge_friction_frac=0.5)
    ctrl = B.Tracking(G, friction="true")
    evaluate_draws(ctrl, CASE, env_mismatch, draws=8, seed=2)
    assert not torch.allclose(ctrl.hinges[:, 0], ctrl.hinges[:, 1])


def test_open_loop_replays_its_schedule_as_truss_rollout_does():
    torque = np.concatenate([np.full(20, G.u_max_nm), np.full(280, 0.05 * G.u_max_nm)])
    r = evaluate_draws(B.OpenLoop(torque, G.control_dt_s), CASE, mm.Mismatch(), draws=1)
    ref = rollout_section(torque, 0.001, geometry=G)  # float64, the env float32
    assert r.t_latch_s[0] == pytest.approx(ref["t_latch_s"], abs=1e-3)
    assert r.latch_velocity_rad_s[0] == pytest.approx(ref["phidot_latch_rad_s"], rel=1e-3)


def test_open_loop_ignores_the_sensors():
    torque = B.read_schedule(B.OPEN_LOOP_FILE)
    quiet = evaluate_draws(B.OpenLoop(torque, G.control_dt_s), CASE, mm.Mismatch(), draws=4)
    noisy = evaluate_draws(B.OpenLoop(torque, G.control_dt_s), CASE, mm.axis("noise"), draws=4)
    np.testing.assert_array_equal(quiet.t_latch_s, noisy.t_latch_s)


def test_committed_open_loop_schedule_latches_the_nominal_section_at_10_s():
    r = evaluate_draws(B.make_controller("open-loop", G), CASE, mm.Mismatch(), draws=1)
    assert r.latched[0] and abs(r.t_latch_s[0] - 10.0) < 1e-3
    assert r.latch_velocity_rad_s[0] == pytest.approx(0.02, rel=0.02)


def test_optimizer_meets_the_latch_time_and_velocity():
    r = B.optimize_open_loop(G, 0.01, maxiter=40)
    assert abs(r["t_latch_s"] - 10.0) < 1e-4
    assert r["latch_velocity_rad_s"] == pytest.approx(0.01, rel=1e-3)
    assert r["torque_nm"].min() >= 0.0 and r["torque_nm"].max() <= G.u_max_nm


def test_policy_controller_feeds_the_policy_its_inputs():
    seen = []

    def module(obs):
        seen.append(obs.shape[1])
        return torch.full((obs.shape[0], 1), 2.0)  # clipped to 1: full torque

    ctrl = B.PolicyController(module, ["phi_rad", "phidot_rad_s"], G.u_max_nm)
    u = ctrl(torch.zeros(3, 3))
    assert seen == [2] and torch.allclose(u, torch.full((3,), G.u_max_nm))


# --- the command line --------------------------------------------------------------------------
def test_truss_eval_reports_each_axis_as_a_table_and_json(tmp_path, capsys):
    out = tmp_path / "r.json"
    assert (
        truss_eval.main(
            ["--baseline", "tracking-true", "--mismatch", "friction,delay", "--draws", "16", "--json", str(out)]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "friction" in text and "delay" in text and "success" in text
    data = json.loads(out.read_text())
    assert data["draws"] == 16 and data["seed"] == 0 and set(data["axes"]) == {"friction", "delay"}
    axis = data["axes"]["friction"]
    assert axis["ranges"] == {"friction_nms": [0.0003, 0.002]}
    assert 0.0 <= axis["success_rate"] <= 1.0 and axis["draws"] == 16
    assert 0.0003 <= axis["worst_draw"]["friction_nms"] <= 0.002
    assert "machine" in data and "date" in data


def test_truss_eval_draws_the_ranges_of_a_files_mismatch_table(tmp_path):
    """--mismatch FILE.toml: the draws of its [mismatch] ranges, the same as a named axis of those ranges."""
    ranges = tmp_path / "ranges.toml"
    ranges.write_text("[mismatch]\nfriction_nms = [0.0003, 0.002]\n")
    runs = {}
    for axis in ("friction", str(ranges)):
        out = tmp_path / "r.json"
        assert (
            truss_eval.main(["--baseline", "tracking-true", "--mismatch", axis, "--draws", "8", "--json", str(out)])
            == 0
        )
        runs[axis] = json.loads(out.read_text())["axes"][axis]
    assert runs["friction"] == runs[str(ranges)]
    assert runs["friction"]["ranges"] == {"friction_nms": [0.0003, 0.002]}


def test_tracking_gains_reach_the_baseline(tmp_path):
    law = B.make_controller("tracking-nominal", G, tracking_gains=(10.0, 0.5))
    assert (law.settings.omega_rad_s, law.settings.zeta) == (10.0, 0.5)
    runs = {}
    for gains in (None, "12,0.7"):
        out = tmp_path / f"{gains}.json"
        argv = ["--baseline", "tracking-nominal", "--mismatch", "noise", "--draws", "8", "--json", str(out)]
        assert truss_eval.main(argv + ([] if gains is None else ["--tracking-gains", gains])) == 0
        runs[gains] = json.loads(out.read_text())
    assert runs["12,0.7"]["controller"] == "baseline tracking-nominal (omega 12 rad/s, zeta 0.7)"
    worst = [r["axes"]["noise"]["worst_latch_velocity_rad_s"] for r in runs.values()]
    assert worst[0] != worst[1]  # a lower damping, another deployment


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--baseline", "pid", "--mismatch", "all"], "unknown baseline 'pid'"),
        (["--baseline", "open-loop", "--mismatch", "gravity"], "unknown axis 'gravity'"),
        (["--baseline", "open-loop", "--mismatch", "all", "--draws", "0"], "--draws must be >= 1"),
        # the memory the draws need is checked before allocating (not a MemoryError mid-run)
        (["--baseline", "open-loop", "--mismatch", "nominal", "--draws", "1000000000"], "--draws 1000000000 (one"),
        (["--baseline", "open-loop", "--open-loop-csv", "nope.csv"], "open-loop schedule not found"),
        (["--baseline", "open-loop", "--policy", "p.pt"], "not both"),
        (["--mismatch", "all"], "--policy or --baseline is required"),
        (["--baseline", "open-loop", "--mismatch", "missing.toml"], "config file not found: missing.toml"),
        (["--baseline", "open-loop", "--mismatch", "assets/ring.toml"], "has no [mismatch] table"),
        (["--baseline", "open-loop", "--mismatch", "RANGES"], "mismatch.friction_nms must be [low, high]"),
        (["--baseline", "open-loop", "--tracking-gains", "12,1"], "--tracking-gains sets a tracking baseline"),
        (["--baseline", "tracking-true", "--tracking-gains", "12"], "must be OMEGA,ZETA"),
        (["--baseline", "tracking-true", "--tracking-gains", "12,-1"], "must be > 0"),
        # a flag that this evaluation does not read is refused, not ignored
        (["--baseline", "open-loop", "--mcap", "x.mcap"], "--mcap is not read with --mismatch or --baseline"),
        (["--policy", "p.pt", "--mismatch", "all", "--plots", "d"], "--plots is not read with --mismatch"),
        (["--baseline", "open-loop", "--friction-nms", "0.001"], "--friction-nms is not read with --mismatch"),
        (["--policy", "p.pt", "--hinge-scatter", "0.1"], "--hinge-scatter is not read with --structure section"),
        (["--policy", "p.pt", "--draws", "5"], "--draws is not read with --structure section"),
        (["--policy", "p.pt", "--seed", "3"], "(it goes with --structure ring or --mismatch or --baseline)"),
        (["--structure", "ring", "--policy", "p.pt", "--failing", "2"], "--failing is not read with --structure ring"),
    ],
)
def test_bad_flags_are_one_line_errors(tmp_path, capsys, argv, message):
    out = tmp_path / "r.json"
    if "RANGES" in argv:  # a ranges file with a bad range
        ranges = tmp_path / "bad.toml"
        ranges.write_text("[mismatch]\nfriction_nms = [0.002, 0.0003]\n")
        argv = [str(ranges) if a == "RANGES" else a for a in argv]
    assert truss_eval.main([*argv, "--json", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and message in err and "\n" not in err
    assert not out.exists()


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err, err
    return err


def test_a_friction_range_past_the_integrators_bound_is_refused_as_truss_train_refuses_it(tmp_path, capsys):
    """The ranges of --mismatch FILE meet the bound a case file's [mismatch] meets in truss-train
    (kernels.bounds: 0.0056 N m s at one substep), naming the file and the key: a draw at 0.02
    N m s would integrate an unstable hinge."""
    ranges = tmp_path / "wide.toml"
    ranges.write_text("[mismatch]\nfriction_nms = [0.001, 0.02]\n")
    out = tmp_path / "r.json"
    argv = ["--baseline", "tracking-true", "--mismatch", str(ranges), "--draws", "4", "--json", str(out)]
    assert truss_eval.main(argv) == 2
    err = one_line_error(capsys)
    assert f"{ranges}: mismatch.friction_nms" in err and "must be <= 0.0056" in err and "got 0.02" in err
    assert not out.exists()
    # the hinge factors multiply the range's end: 0.004 x 1.5 = 0.006 is past it too
    ranges.write_text("[mismatch]\nfriction_nms = [0.001, 0.004]\nhinge_friction_frac = 0.5\n")
    assert truss_eval.main(argv) == 2
    assert "times 1.5 (1 + mismatch.hinge_friction_frac)" in one_line_error(capsys)


@pytest.mark.parametrize("which", ["--open-loop-csv", "--mismatch"])
def test_the_json_never_overwrites_an_input(tmp_path, capsys, which):
    inp = tmp_path / ("schedule.csv" if which == "--open-loop-csv" else "ranges.toml")
    inp.write_text(B.OPEN_LOOP_FILE.read_text() if which == "--open-loop-csv" else "[mismatch]\nphi0_deg = [5, 15]\n")
    before = inp.read_text()
    argv = ["--baseline", "open-loop", "--open-loop-csv" if which == "--open-loop-csv" else "--mismatch", str(inp)]
    argv += [] if which == "--mismatch" else ["--mismatch", "nominal"]
    assert truss_eval.main([*argv, "--draws", "2", "--json", str(inp)]) == 2
    assert f"--json {inp} is the input {which}" in one_line_error(capsys)
    assert inp.read_text() == before


def test_an_open_loop_schedule_of_another_shape_is_refused_naming_the_file(tmp_path, capsys):
    """--open-loop-csv takes the t_s,torque_nm table that `open_loop optimize` writes: one row per
    control period from 0; another header, a row off the grid or a torque past the integrator's
    bound is named, not replayed."""
    good = B.OPEN_LOOP_FILE.read_text().splitlines()
    cases = {
        "t_s,tension_n": "header must be t_s,torque_nm, got 't_s,tension_n'",
        "time,torque_nm": "header must be t_s,torque_nm",
        "t_s,torque_nm,extra": "header must be t_s,torque_nm",
    }
    for header, says in cases.items():
        bad = tmp_path / "schedule.csv"
        bad.write_text("\n".join([header, *good[1:]]) + "\n")
        with pytest.raises(Exception) as err:
            B.read_schedule(bad)
        assert str(bad) in str(err.value) and says in str(err.value)
    bad.write_text("t_s,torque_nm\n0.00,0.001\n0.10,0.001\n")
    with pytest.raises(Exception, match=r"line 3: t_s must be 0.05"):
        B.read_schedule(bad)
    bad.write_text("t_s,torque_nm\n0.00,0.001\n0.05,10\n")
    with pytest.raises(Exception, match=r"line 3: torque_nm must lie in \[0, 0.2\]"):
        B.read_schedule(bad)
    bad.write_text("t_s,tension_n\n0,0.5\n1,0\n")
    out = tmp_path / "r.json"
    argv = ["--baseline", "open-loop", "--open-loop-csv", str(bad), "--mismatch", "nominal", "--json", str(out)]
    assert truss_eval.main(argv) == 2
    assert str(bad) in one_line_error(capsys) and not out.exists()
    np.testing.assert_array_equal(B.read_schedule(B.OPEN_LOOP_FILE)[:3], [float(r.split(",")[1]) for r in good[1:4]])
