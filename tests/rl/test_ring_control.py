"""A whole-ring controller trained for one actuation design (envs/ring_control.py): its file, the
rings it is trained and judged on, its action and reward, and the commands end to end."""

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from envs.cases import load_case
from envs.controllers.governor import GovernorSettings
from envs.ring_control import (
    RING_CONTROL_DIR,
    RingRandomization,
    RingReward,
    design_capstan_mu,
    ensemble_rings,
    load_ring_control,
)
from envs.ring_env import RingDeployEnv
from kernels import ring
from kernels.configfile import ConfigError

ROOT = Path(__file__).resolve().parents[2]
DESIGNS = sorted(RING_CONTROL_DIR.glob("*.toml"))


def write(tmp_path, text: str) -> Path:
    path = tmp_path / "design.toml"
    path.write_text(text)
    return path


MINIMAL = """
[rings]
friction_nms = [0.0005, 0.0015]
"""


# --- the file --------------------------------------------------------------------------------
@pytest.mark.parametrize("path", DESIGNS, ids=[p.stem for p in DESIGNS])
def test_every_shipped_design_loads_and_names_a_valid_ring(path):
    control = load_ring_control(path)
    import dataclasses

    params = dataclasses.replace(ring.load_ring(), **control.design)
    assert params.sections % params.motors == 0
    assert control.randomization.varies


def test_a_minimal_file_takes_the_defaults(tmp_path):
    c = load_ring_control(write(tmp_path, MINIMAL))
    assert c.randomization.friction_nms == (0.0005, 0.0015)
    assert c.randomization.hinge_scatter == 0.0 and c.randomization.capstan_mu_scale == (1.0, 1.0)
    assert c.case_reward == {} and c.design == {}
    assert c.eval_friction_nms == [0.0005, 0.001, 0.0015]
    assert c.governor == GovernorSettings()


@pytest.mark.parametrize(
    "text, says",
    [
        (MINIMAL + "[policy]\nwidth = 3\n", "unknown key policy.width"),
        ("[rings]\nfriction_nms = [0.002, 0.001]\n", "low <= high"),
        ("[rings]\nfriction_nms = [0.001, 1.0]\n", "<= 0.1 N m s"),
        (MINIMAL + "hinge_scatter = 0.95\n", "hinge_scatter must be <= 0.9"),
        ("[design]\nhinge_damper_nms = -0.001\n" + MINIMAL, "design.hinge_damper_nms must be >= 0"),
        (
            MINIMAL + "[reward]\nlatch_velocity_cap_rad_s = 20.0\nunlatched_velocity_rad_s = 10.0\n",
            "must cost more than any latch",
        ),
        (MINIMAL + "[reward]\ntracking_weights = [1.0]\n", "[q_phi, q_phidot]"),
        (MINIMAL + "[policy]\nhidden_dims = [64.5]\n", "integers in [1, 4096]"),
        (MINIMAL + "[policy]\nnominal_tension_n = 1e308\n", "nominal_tension_n must be <= 100"),
        (
            MINIMAL + '[policy]\nresidual_outputs = "shared"\n',
            "set policy.governor_residual_n or policy.governor_residual_fraction too",
        ),
        (MINIMAL + '[policy]\ngovernor_residual_n = 0.05\nresidual_outputs = "one"\n', "residual_outputs"),
        (
            MINIMAL + "[policy]\ngovernor_residual_n = 0.05\ngovernor_residual_fraction = 0.25\n",
            "two forms of the residual over the governor: set one",
        ),
        (MINIMAL + "[policy]\ngovernor_residual_fraction = 1.5\n", "governor_residual_fraction must be <= 1"),
        (MINIMAL + "[reward]\nlatch_time_cap_s = 0.0\n", "latch_time_cap_s"),
        (MINIMAL + "[governor]\nfriction_margin = 1.5\n", "governor: friction_margin must lie in [0, 1)"),
        (MINIMAL + "[governor]\nsection_guard = 1\n", "governor.section_guard must be of type bool"),
        (MINIMAL + "[governor]\nmargin = 0.1\n", "unknown key governor.margin"),
        # every friction the file's rings and its evaluation ensemble can give a hinge, against the
        # integrator's bound (0.0056 N m s): 0.09 N m s "latched" at 182 rad/s
        (MINIMAL + "[evaluation]\nfriction_nms = [0.09]\n", "evaluation.friction_nms times 1 + rings.hinge_scatter"),
        ("[rings]\nfriction_nms = [0.001, 0.006]\n", "rings.friction_nms times 1 + hinge_scatter"),
        ("[rings]\nfriction_nms = [0.001, 0.005]\nhinge_scatter = 0.5\n", "got 0.0075"),
        ("[design]\nhinge_damper_nms = 0.01\n" + MINIMAL, "plus the design's hinge damper"),
        # the design over assets/ring.toml, and every ring's real cable
        ("[design]\ntension_max_n = 500.0\n" + MINIMAL, "hinge torque of 5 N m, above the 0.2 N m"),
        ('[design]\ngrading = "capstan"\ncapstan_mu = 0.5\n' + MINIMAL, "largest pulley radius"),
        ("[design]\ncapstan_mu = 0.5\n" + MINIMAL + "capstan_mu_scale = [1.0, 3.0]\n", "capstan_mu_scale's high end"),
    ],
)
def test_bad_files_are_refused_with_the_key_named(tmp_path, text, says):
    with pytest.raises(ConfigError, match=None) as err:
        load_ring_control(write(tmp_path, text))
    assert says in str(err.value)
    assert str(err.value).startswith(str(tmp_path / "design.toml")), "the file is named"


def test_a_ring_control_file_that_is_not_utf8_is_named(tmp_path):
    path = tmp_path / "design.toml"
    path.write_text(MINIMAL, encoding="utf-16")
    with pytest.raises(ConfigError) as err:
        load_ring_control(path)
    assert str(err.value).startswith(f"{path}: not a UTF-8 text file") and "codec" not in str(err.value)


def test_a_file_can_start_from_another_and_replace_its_keys(tmp_path):
    (tmp_path / "base.toml").write_text(MINIMAL + "hinge_scatter = 0.1\n\n[design]\nmotors = 4\n")
    c = load_ring_control(
        write(tmp_path, 'base = "base.toml"\n\n[design]\nsections = 12\n\n[rings]\nhinge_scatter = 0.2\n')
    )
    assert c.design == {"motors": 4, "sections": 12}  # the base's key kept, the file's added
    assert c.randomization.friction_nms == (0.0005, 0.0015) and c.randomization.hinge_scatter == 0.2


@pytest.mark.parametrize(
    "text, says",
    [
        ("base = 3\n", "base must be the path of a file of the same kind, got 3"),
        ('base = "missing.toml"\n', "base = 'missing.toml': file not found"),
        ('base = "design.toml"\n', "a cycle of bases"),
    ],
)
def test_a_bad_base_is_named_in_one_line(tmp_path, text, says):
    with pytest.raises(ConfigError) as err:
        load_ring_control(write(tmp_path, text + MINIMAL))
    assert str(err.value).startswith(str(tmp_path / "design.toml")) and says in str(err.value)


@pytest.mark.parametrize("sections", [48, 96])
def test_the_bigger_reflectors_are_the_chosen_design_on_more_sections(sections):
    chosen = load_ring_control(RING_CONTROL_DIR / "m24-damped.toml")
    bigger = load_ring_control(RING_CONTROL_DIR / f"m{sections}-damped.toml")
    assert bigger.design["sections"] == bigger.design["motors"] == sections  # a motor per section
    assert bigger.design["grading"] == chosen.design["grading"]
    # the bigger ring's stronger whip takes heavier dampers (the file says why)
    assert bigger.design["hinge_damper_nms"] > chosen.design["hinge_damper_nms"]
    for same in ("randomization", "reward", "case_reward", "hidden_dims", "ppo", "governor", "governor_residual_n"):
        assert getattr(bigger, same) == getattr(chosen, same), same


# --- the rings ---------------------------------------------------------------------------------
def test_friction_draws_stay_in_their_ranges_and_repeat_with_the_seed():
    rnd = RingRandomization((0.0005, 0.0015), 0.1)
    draw = lambda seed: rnd.draw_friction(torch.Generator().manual_seed(seed), 200, 6, "cpu")  # noqa: E731
    a, b = draw(3), draw(3)
    assert a.shape == (200, 6, 3) and torch.equal(a, b)
    assert float(a.min()) >= 0.0005 * 0.9 and float(a.max()) <= 0.0015 * 1.1
    per_ring = a / a.mean(dim=(1, 2), keepdim=True)
    assert float(per_ring.std()) > 0.02  # the hinges of one ring differ


def test_the_evaluation_ensemble_is_fixed_and_spans_its_frictions():
    params = ring.load_ring()
    rnd = RingRandomization((0.0005, 0.0015), 0.1, (0.7, 1.3))
    a = ensemble_rings(rnd, [0.0005, 0.001], 3, params, seed=7)
    b = ensemble_rings(rnd, [0.0005, 0.001], 3, params, seed=7)
    assert a.friction_nms == [0.0005] * 3 + [0.001] * 3
    assert np.array_equal(a.hinge_friction_nms, b.hinge_friction_nms) and np.array_equal(a.capstan_mu, b.capstan_mu)
    mu = design_capstan_mu(params)
    assert np.all((a.capstan_mu >= 0.7 * mu) & (a.capstan_mu <= 1.3 * mu))
    ratio = a.hinge_friction_nms / np.asarray(a.friction_nms)[:, None, None]
    assert ratio.min() >= 0.9 and ratio.max() <= 1.1


def test_drawn_cables_reach_the_kernel_as_the_same_design_with_another_mu():
    import dataclasses

    params = dataclasses.replace(ring.load_ring(), sections=6, motors=2, grading="capstan")
    env = RingDeployEnv(
        load_case(3),
        8,
        params=params,
        randomization=RingRandomization((0.001, 0.001), 0.0, (0.5, 1.5)),
        nominal_tension_n=0.25,
    )
    # every ring's cable is the design's graded cable with its own real mu_p, within +-50 % of 0.01
    mu = env.capstan_mu.numpy()
    assert np.all((mu >= 0.005) & (mu <= 0.015)) and np.ptp(mu) > 0
    expected = ring.cable_terms(params, mu)
    assert np.allclose(env.cable_terms.double().numpy(), expected, rtol=1e-6, atol=0)
    assert not np.allclose(expected[0], expected[1])


# --- the action and the reward --------------------------------------------------------------------
def test_the_action_is_the_log_of_the_tension_over_the_nominal_one():
    import dataclasses

    params = dataclasses.replace(ring.load_ring(), sections=6, motors=3)
    env = RingDeployEnv(load_case(3), 4, params=params, nominal_tension_n=0.25)
    env.step(torch.tensor([[0.0, -1.0, 1.0], [-30.0, 100.0, 0.5], [0.0] * 3, [0.0] * 3]))
    t_max = params.tension_max_n
    expected = 0.25 * torch.tensor(
        [[1.0, math.exp(-1.0), math.exp(1.0)], [math.exp(-30.0), t_max / 0.25, math.exp(0.5)]], dtype=torch.float64
    )
    assert torch.allclose(env.command[:2].double(), expected / t_max, rtol=1e-5)
    assert bool(torch.all(env.command[1] > 0))  # never a zero tension, where the policy would have no gradient
    assert env.get_observations()["policy"].shape == (4, 2 * 6 + 1)  # every section and t


def test_a_ppo_table_replaces_train_toml_keys_and_is_checked(tmp_path):
    c = load_ring_control(write(tmp_path, MINIMAL + "[ppo]\ngamma = 0.998\n"))
    assert c.ppo == {"gamma": 0.998}
    with pytest.raises(ConfigError) as err:
        load_ring_control(write(tmp_path, MINIMAL + "[ppo]\ngamma = 2.0\n"))
    assert "ppo.gamma" in str(err.value)


def test_the_latch_charge_saturates_but_keeps_a_gradient():
    r = RingReward(latch_velocity_cap_rad_s=5.0)
    v = torch.tensor([0.01, 0.1, 1.0, 5.0, 20.0, 6e4], requires_grad=True)
    seen = r.charged_velocity(v)
    s = seen.detach()
    assert torch.allclose(s[:2], v[:2].detach(), rtol=1e-3)  # slow latches are charged as they are
    assert float(s.max()) <= 5.0 and bool(torch.all(s[1:] >= s[:-1]))  # bounded, never decreasing
    seen.sum().backward()
    assert bool(torch.all(v.grad[:5] > 0))
    assert torch.equal(RingReward().charged_velocity(v.detach()), v.detach())


def test_the_latch_time_charge_saturates_at_its_cap():
    dt = torch.tensor([-3.0, -0.1, 0.0, 0.1, 0.5, 3.0, 30.0])
    assert torch.equal(RingReward().charged_lateness_sq(dt), dt**2)  # no cap: (t_latch - t_d)^2
    seen = RingReward(latch_time_cap_s=1.0).charged_lateness_sq(dt)
    assert torch.allclose(seen[1:5], dt[1:5] ** 2, rtol=0.15)  # near t_d as it was
    assert float(seen.max()) <= 1.0 and seen[0] == seen[5]  # bounded, early and late alike
    assert bool(torch.all(seen[4:] >= seen[3:-1]))  # never less for a later latch


def test_latch_times_and_the_spread_are_charged_once_per_ring():
    import dataclasses

    params = dataclasses.replace(ring.load_ring(), sections=6)
    env = RingDeployEnv(
        load_case(3),
        2,
        params=params,
        nominal_tension_n=0.25,
        ring_reward=RingReward(latch_time_weight=1.0, spread_weight=2.0),
    )
    t_d = env.geometry.deploy_time_s
    env.episode_length_buf[:] = 210  # t = 10.5 s
    env.t_latch[:] = torch.tensor([[t_d] * 6, [t_d - 1.0] * 3 + [t_d] * 3], dtype=env.t_latch.dtype)
    all_latched = torch.ones(2, 6, dtype=torch.bool)
    just = torch.ones(2, 6, dtype=torch.bool)
    no_end = torch.zeros(2, dtype=torch.bool)
    first = env._ring_figure_terms(just, all_latched, no_end)
    assert first[0].item() == pytest.approx(0.0)
    assert first[1].item() == pytest.approx(-(3 * 1.0) / 6 - 2.0 * 1.0)
    again = env._ring_figure_terms(torch.zeros_like(just), all_latched, no_end)
    assert torch.all(again == 0)  # nothing new latched, the spread was charged already


# --- end to end ---------------------------------------------------------------------------------
def test_a_ring_controller_trains_exports_and_is_judged_on_an_ensemble(tmp_path):
    design = tmp_path / "m3.toml"
    design.write_text(
        (RING_CONTROL_DIR / "m2-capstan.toml")
        .read_text()
        .replace("motors = 2", "motors = 3")
        .replace("rings_per_friction = 8", "rings_per_friction = 2")
    )

    def train(out, iterations, *extra):
        cmd = [
            sys.executable,
            "-m",
            "train.commands.truss_train",
            "--structure",
            "ring",
            "--sections",
            "6",
            "--ring-control",  # the file defines the controller: no --case
            str(design),
            "--num-envs",
            "16",
            "--iterations",
            str(iterations),
            "--out",
            str(out),
            "--quiet",
            *extra,
        ]
        return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)

    run = tmp_path / "run"
    done = train(run, 2)
    assert done.returncode == 0, done.stderr[-2000:]
    meta = json.loads((run / "exported" / "policy.json").read_text())
    assert meta["controller"] == "mlp" and meta["motors"] == 3 and meta["ring_params"]["grading"] == "capstan"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["test"]["ensemble"]["rings"] == 2 * 3
    assert json.loads((run / "run.json").read_text())["rsl_rl"]["algorithm"]["gamma"] == 0.998  # the file's [ppo]
    # fine-tuning starts from a ring-control checkpoint of the same ring, and refuses another kind;
    # a setting on the command line wins over the file's
    done = train(tmp_path / "ft", 1, "--init-from", str(run / "model_best.pt"), "--set", "ppo.gamma=0.99")
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads((tmp_path / "ft" / "run.json").read_text())["rsl_rl"]["algorithm"]["gamma"] == 0.99
    done = train(tmp_path / "ft2", 1, "--init-from", str(run / "exported" / "policy.json"))
    assert done.returncode == 2 and done.stderr.strip().splitlines()[-1].startswith("error: --init-from")
    assert not (tmp_path / "ft2").exists()
    out = tmp_path / "eval.json"
    cmd = [
        sys.executable,
        "-m",
        "train.commands.truss_eval",
        "--structure",
        "ring",
        "--sections",
        "6",
        "--policy",
        str(run / "exported" / "policy.pt2"),
        "--rings-per-friction",
        "3",
        "--hinge-scatter",
        "0.1",
        "--capstan-mu-scale",
        "0.7,1.3",
        "--json",
        str(out),
    ]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "ok %" in done.stdout
    doc = json.loads(out.read_text())
    assert doc["ring_params"]["motors"] == 3 and doc["results"]["policy"]["all"]["rings"] == 9
    assert all(math.isfinite(doc["results"]["policy"][c]["mean_motor_work_j"]) for c in ("0.0005", "all"))


def test_a_ring_control_run_takes_its_case_from_the_file_and_refuses_another(tmp_path, capsys):
    from train.commands import truss_train

    base = ["--structure", "ring", "--ring-control", str(RING_CONTROL_DIR / "m4-capstan.toml"), "--num-envs", "4"]
    assert truss_train.main([*base, "--case", "4", "--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --case 4 does not fit --ring-control") and "case 3's" in err
    assert len(err.splitlines()) == 1 and not (tmp_path / "a").exists()
    out = tmp_path / "b"
    assert truss_train.main([*base, "--case", "3", "--iterations", "1", "--quiet", "--out", str(out)]) == 0
    assert json.loads((out / "run.json").read_text())["args"]["case"] == 3


def test_truss_eval_refuses_a_bad_ensemble_in_one_line(tmp_path):
    cmd = [
        sys.executable,
        "-m",
        "train.commands.truss_eval",
        "--structure",
        "ring",
        "--sections",
        "6",
        "--policy",
        str(tmp_path / "none.pt"),
        "--hinge-scatter",
        "1.5",
    ]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines()[-1].startswith("error:")


# --- a residual over the governor --------------------------------------------------------------
def test_a_zero_residual_is_the_governor():
    from envs.controllers.governor import RingGovernor
    from envs.evaluate import run_episodes
    from kernels.geometry import load_section

    g = load_section()
    params = dataclasses.replace(ring.load_ring(), motors=24, capstan_mu=0.0)
    frictions = [0.001, 0.0015]
    env = RingDeployEnv(load_case(3), 2, params=params, friction_nms=frictions, auto_reset=False)
    alone = run_episodes(env, RingGovernor(g, params, 2), frictions, 3, g.deploy_time_s)
    env = RingDeployEnv(
        load_case(3), 2, params=params, friction_nms=frictions, auto_reset=False, governor_residual_n=0.05
    )
    zero = run_episodes(env, lambda obs, t_s: torch.zeros(2, 24), frictions, 3, g.deploy_time_s)
    for a, b in zip(alone, zero):
        assert np.array_equal(a.t_latch_s, b.t_latch_s) and np.array_equal(a.command, b.command)
    # a residual moves the tension by residual_n per unit of action, clipped at zero
    env = RingDeployEnv(
        load_case(3), 2, params=params, friction_nms=frictions, auto_reset=False, governor_residual_n=0.05
    )
    env.step(torch.full((2, 24), -1e3))
    assert torch.all(env.motor_tension == 0)


def test_the_governors_estimate_reads_the_tension_a_residual_applies():
    # a residual's tension is the motors' too: taken for the ring's own drive, 0.01 N on every
    # motor read as a fifth of the friction, and the governor then left the ring unlatched
    from envs.evaluate import run_episodes
    from kernels.geometry import load_section

    g = load_section()
    params = dataclasses.replace(ring.load_ring(), motors=24, capstan_mu=0.0)
    frictions = [0.001, 0.0015]
    env = RingDeployEnv(
        load_case(3), 2, params=params, friction_nms=frictions, auto_reset=False, governor_residual_n=0.05
    )
    deployments = run_episodes(env, lambda obs, t_s: torch.full((2, 24), 0.2), frictions, 3, g.deploy_time_s)
    drive_scale, friction = env.governor.estimates().numpy().T
    assert friction == pytest.approx(frictions, rel=0.01) and drive_scale == pytest.approx([1.0, 1.0], abs=1e-3)
    for d in deployments:  # the added pull latches the ring a little early and harder, not late
        f = d.figures()
        assert f["latched"] and 9.5 <= f["t_latch_s"] < 10.0 and f["latch_velocity_rad_s"] < 0.2, f


def test_a_scaling_residual_moves_the_governors_tension_by_its_fraction_at_most():
    params = dataclasses.replace(ring.load_ring(), sections=6, motors=6)
    frictions = [0.001, 0.0015]

    def env(**residual):
        return RingDeployEnv(load_case(3), 2, params=params, friction_nms=frictions, auto_reset=False, **residual)

    plain = env(governor_residual_n=0.05)
    plain.step(torch.zeros(2, 6))
    governor = plain.motor_tension.clone()  # the governor's own first tensions
    assert bool((governor > 0).all())
    for a, factor in [(0.0, 1.0), (0.5, 1.125), (1.0, 1.25), (1e3, 1.25), (-1.0, 0.75), (-1e3, 0.75)]:
        scaled = env(governor_residual_fraction=0.25)
        scaled.step(torch.full((2, 6), a))
        # T = T_gov (1 + 0.25 clip(a, -1, 1)): never zero where the governor pulls, never more than 1.25 T_gov
        assert torch.allclose(scaled.motor_tension, governor * factor, rtol=1e-6), a
    assert scaled.cfg["governor_residual_fraction"] == 0.25 and "governor_residual_n" not in scaled.cfg
    with pytest.raises(ValueError, match="not both"):
        env(governor_residual_n=0.05, governor_residual_fraction=0.25)
    with pytest.raises(ValueError, match=r"governor_residual_fraction must lie in \(0, 1\]"):
        env(governor_residual_fraction=0.0)


def test_a_shared_residual_adds_one_tension_to_every_motor():
    params = dataclasses.replace(ring.load_ring(), sections=6, motors=6)
    frictions = [0.001, 0.0015]

    def env(outputs):
        return RingDeployEnv(
            load_case(3),
            2,
            params=params,
            friction_nms=frictions,
            auto_reset=False,
            governor_residual_n=0.05,
            residual_outputs=outputs,
        )

    shared, per_motor = env("shared"), env("per-motor")
    assert shared.num_actions == 1 and per_motor.num_actions == 6
    a = torch.tensor([[0.3], [-0.7]])
    for _ in range(3):
        shared.step(a)
        per_motor.step(a.expand(2, 6))  # the same residual on each motor: the same ring
        assert torch.equal(shared.motor_tension, per_motor.motor_tension)
        assert torch.equal(shared.phi, per_motor.phi)
    with pytest.raises(ValueError, match="give governor_residual_n"):
        RingDeployEnv(load_case(3), 2, params=params, residual_outputs="shared")


# the shipped form end to end; the scaling form's arithmetic is checked in-process above
@pytest.mark.parametrize("form", ["added", pytest.param("scaling", marks=pytest.mark.slow)])
def test_a_residual_controller_trains_from_the_governor_and_is_judged(tmp_path, form):
    design = tmp_path / "m6.toml"
    text = (
        (RING_CONTROL_DIR / "m24-governor.toml")
        .read_text()
        .replace("motors = 24", "motors = 6")
        .replace("rings_per_friction = 8", "rings_per_friction = 1")
        + "\n[governor]\nlead_s = 0.2\n"  # the file's governor, in training and in both evaluations
    )
    if form == "scaling":
        text = text.replace("governor_residual_n = 0.05", "governor_residual_fraction = 0.25")
    design.write_text(text)
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "train.commands.truss_train", "--structure", "ring", "--sections", "6", "--case", "3"]
    cmd += ["--ring-control", str(design), "--num-envs", "8", "--iterations", "1", "--out", str(run), "--quiet"]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    meta = json.loads((run / "exported" / "policy.json").read_text())
    if form == "added":
        assert meta["governor_residual_n"] == 0.05 and meta["governor_residual_fraction"] is None
    else:
        assert meta["governor_residual_fraction"] == 0.25 and meta["governor_residual_n"] is None
        assert "T_governor,m * (1 + governor_residual_fraction * clip(a, -1, 1))" in meta["output"]
    assert meta["nominal_tension_n"] is None
    assert meta["governor"] == dataclasses.asdict(GovernorSettings(lead_s=0.2))
    # the fresh actor's output is zero: its first evaluation is the governor's
    summary = json.loads((run / "summary.json").read_text())
    first = summary["initial_evaluation"]["ensemble"]
    # the start competes for the best policy: the result is never worse than the governor on its ensemble
    assert summary["best"]["score"] <= summary["initial_evaluation"]["score"]
    cmd = [sys.executable, "-m", "train.commands.truss_eval", "--structure", "ring", "--sections", "6", "--governor"]
    cmd += ["--ring-control", str(design), "--friction-nms", "0.0005,0.00075,0.001,0.0015", "--seed", "1234"]
    cmd += ["--rings-per-friction", "1", "--hinge-scatter", "0.1", "--capstan-mu-scale", "0.7,1.3"]
    cmd += ["--json", str(tmp_path / "gov.json")]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    governor = json.loads((tmp_path / "gov.json").read_text())["results"]["all"]
    assert first["worst_latch_velocity_rad_s"] == pytest.approx(governor["worst_latch_velocity_rad_s"], rel=1e-4)
    cmd = [sys.executable, "-m", "train.commands.truss_eval", "--structure", "ring", "--sections", "6"]
    cmd += ["--policy", str(run / "exported" / "policy.pt2"), "--rings-per-friction", "2", "--hinge-scatter", "0.1"]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "ok %" in done.stdout
    # one residual for all motors (the shipped file's): policy.json says so, and a damaged record is refused
    assert meta["residual_outputs"] == "shared" and meta["output_shape"] == [None, 1]
    meta["residual_outputs"] = "both"
    (run / "exported" / "policy.json").write_text(json.dumps(meta))
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode != 0 and "residual_outputs must be one of" in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1
    meta["residual_outputs"], meta["governor"] = "shared", {"lead_s": -1.0}
    (run / "exported" / "policy.json").write_text(json.dumps(meta))
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode != 0 and "policy.json governor: lead_s must lie in [0, 5] s" in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1
    if form == "scaling":
        meta["governor"], meta["governor_residual_fraction"] = None, 2.0
        (run / "exported" / "policy.json").write_text(json.dumps(meta))
        done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
        assert done.returncode != 0 and "governor_residual_fraction must lie in (0, 1], got 2.0" in done.stderr
        assert len(done.stderr.strip().splitlines()) == 1
        meta["governor_residual_fraction"], meta["governor_residual_n"] = 0.25, 0.05
        (run / "exported" / "policy.json").write_text(json.dumps(meta))
        done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
        assert done.returncode != 0 and "a residual has one form" in done.stderr
        assert len(done.stderr.strip().splitlines()) == 1


# --- the shipped drive-per-section residuals (assets/policies/ring-m24-*) ----------------------
SHIPPED_M24 = ROOT / "assets" / "policies" / "ring-m24-residual" / "exported"
SHIPPED_M24_DAMPED = ROOT / "assets" / "policies" / "ring-m24-damped" / "exported"


def shipped_on_random_rings(exported, frictions, tmp_path):
    """truss-eval of a shipped ring policy on 2 random rings of the target per friction (+-10 % per
    hinge, mu_p +-30 %): its metadata, the evaluation's results and the ring design it ran."""
    meta = json.loads((exported / "policy.json").read_text())
    trained_by = load_ring_control(ROOT / meta["ring_control"])
    assert (meta["governor_residual_n"], meta["residual_outputs"], meta["motors"]) == (
        trained_by.governor_residual_n,
        trained_by.residual_outputs,
        24,
    )
    cmd = [
        sys.executable,
        "-m",
        "train.commands.truss_eval",
        "--structure",
        "ring",
        "--policy",
        str(exported / "policy.pt"),
    ]
    cmd += ["--friction-nms", ",".join(frictions), "--rings-per-friction", "2", "--hinge-scatter", "0.1"]
    cmd += ["--capstan-mu-scale", "0.7,1.3", "--json", str(tmp_path / "e.json")]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    doc = json.loads((tmp_path / "e.json").read_text())
    return trained_by, doc["results"]["policy"], doc["ring_params"]


def test_the_shipped_m24_residual_deploys_random_rings_on_time_and_gently(tmp_path):
    """The best residual of m24-governor-feasible.toml (seed 0, docs/results/ring-2026-12.md) on random rings
    of the target at 0.001 and 0.0015 N m s: every section of every ring within 10 +- 0.5 s at
    <= 0.1 rad/s, and at 0.001 gentler than the governor's worst there (0.079 rad/s, 100 rings)."""
    _, results, _ = shipped_on_random_rings(SHIPPED_M24, ("0.001", "0.0015"), tmp_path)
    for friction in ("0.001", "0.0015"):
        assert results[friction]["success_share"] == 1.0, (friction, results[friction])
        assert results[friction]["worst_latch_velocity_rad_s"] <= 0.1
    assert results["0.001"]["worst_latch_velocity_rad_s"] <= 0.07


def test_the_shipped_damped_residual_deploys_the_least_friction_on_time_and_gently(tmp_path):
    """The best residual of m24-damped.toml (seed 0): the design's dampers (0.0003 N m s at every
    hinge) brake what friction cannot, and at 0.0005 N m s, where no undamped pull-only design can
    latch gently by 10.5 s, every section of every ring meets the criterion, as at 0.0015."""
    trained_by, results, design = shipped_on_random_rings(SHIPPED_M24_DAMPED, ("0.0005", "0.0015"), tmp_path)
    assert design["hinge_damper_nms"] == trained_by.design["hinge_damper_nms"] == 0.0003
    for friction in ("0.0005", "0.0015"):
        assert results[friction]["success_share"] == 1.0, (friction, results[friction])
        assert results[friction]["worst_latch_velocity_rad_s"] <= 0.1


def test_a_resumed_run_continues_with_the_ring_control_file_it_recorded(tmp_path, capsys):
    """--resume continues with the settings of run.json, the ring-control file's included: an edit
    of the file after the start (another network, another reward) is not taken silently while
    run.json records the old one, nor blamed on the checkpoint. One note says it was not taken."""
    from train.commands import truss_train

    design = write(tmp_path, MINIMAL + "[reward]\nlatch_time_weight = 1.0\n")
    run = tmp_path / "run"
    argv = ["--structure", "ring", "--sections", "6", "--ring-control", str(design), "--num-envs", "4"]
    assert truss_train.main([*argv, "--steps-per-env", "8", "--iterations", "1", "--out", str(run), "--quiet"]) == 0
    recorded = json.loads((run / "run.json").read_text())["ring_control"]
    design.write_text(MINIMAL + "[reward]\nlatch_time_weight = 500.0\n[policy]\nhidden_dims = [16]\n")
    capsys.readouterr()
    assert truss_train.main(["--resume", str(run), "--iterations", "2", "--quiet"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"note: {design} differs from the run's"), err
    record = json.loads((run / "run.json").read_text())
    assert record["ring_control"] == recorded and record["ring_control"]["reward"]["latch_time_weight"] == 1.0
    assert record["args"]["iterations"] == 2


def test_a_damaged_ring_control_record_is_named_on_resume(tmp_path, capsys):
    from train.commands import truss_train

    design = write(tmp_path, MINIMAL)
    run = tmp_path / "run"
    argv = ["--structure", "ring", "--sections", "6", "--ring-control", str(design), "--num-envs", "4"]
    assert truss_train.main([*argv, "--steps-per-env", "8", "--iterations", "1", "--out", str(run), "--quiet"]) == 0
    record = json.loads((run / "run.json").read_text())
    record["ring_control"]["evaluation"]["friction_nms"] = [0.09]
    (run / "run.json").write_text(json.dumps(record))
    capsys.readouterr()
    assert truss_train.main(["--resume", str(run), "--iterations", "2", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert (
        err.startswith(f"error: --resume: {run / 'run.json'} [ring_control]: evaluation.friction_nms")
        and "\n" not in err
    )
