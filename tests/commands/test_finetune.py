"""Fine-tuning on one real structure (docs/robustness.md, the section of that name): a [mismatch] table that
pins every parameter, trained on and judged on by truss-train's evaluation; --until-success stops
at the first success; the pinned keys are read and bad values refused in one line."""

import dataclasses
import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
import torch

from envs import mismatch as mm
from envs.cases import ConfigError, load_case, load_case_file
from envs.evaluate import evaluate, evaluate_draws
from envs.score import deployment_score
from envs.section_env import SectionDeployEnv
from kernels import section
from kernels.geometry import load_section
from train import robustness
from train.commands import truss_train
from train.policy_io import load_policy
from train.structures.base import Training

G = load_section()
CASE3 = open("assets/cases/case3.toml").read()
# one structure: heavier rods, a stiffer diagonal hinge, a weak drive, every hinge near 0.0015 N m s
PINNED = """
[mismatch]
rod_mass_factors = [1.1, 1.1, 1.05, 1.05, 1.05, 1.05, 0.95, 0.95]
phi0_deg = [8.0, 8.0]
friction_nms = [0.0015, 0.0015]
hinge_friction_factors = [0.9, 1.4, 1.1]
phi_noise_rad = 4.428e-4
phidot_noise_rad_s = 0.01252
delay_probability = 1.0
torque_limit_factor = 0.7
"""


def write_case(tmp_path, table: str, name="case.toml", test_frictions="[0.0015]"):
    text = CASE3.replace("test_friction_nms = [0.001]", f"test_friction_nms = {test_frictions}")
    assert text != CASE3
    path = tmp_path / name
    path.write_text(text + "\n" + table)
    return path


# --- the schema -----------------------------------------------------------------------------------
def test_pinned_keys_are_read(tmp_path):
    m = load_case_file(write_case(tmp_path, PINNED)).mismatch
    assert m.rod_mass_factors == (1.1, 1.1, 1.05, 1.05, 1.05, 1.05, 0.95, 0.95)
    assert m.hinge_friction_factors == (0.9, 1.4, 1.1) and m.torque_limit_factor == 0.7
    assert m.per_rod and m.per_hinge and m.friction_nms == (0.0015, 0.0015)
    assert mm.from_table(m.as_dict()) == m  # as_dict writes a table that reads back


@pytest.mark.parametrize(
    "table, message",
    [
        ("rod_mass_factors = [1.0, 1.0]", r"rod_mass_factors must be 8 factors in \[0.5, 1.5\]"),
        ("rod_mass_factors = [1, 1, 1, 1, 1, 1, 1, 2]", "rod_mass_factors must be 8 factors"),
        ("rod_mass_factors = 1.0", "rod_mass_factors must be a list of finite numbers"),
        ("hinge_friction_factors = [1.0, 1.0, 0.0]", r"hinge_friction_factors must be 3 factors in \[0.1, 1.9\]"),
        ("hinge_friction_factors = [1.0, 1.0, 1.0, 1.0]", "hinge_friction_factors must be 3 factors"),
        ("torque_limit_factor = 0.2", "torque_limit_factor must be >= 0.5"),
        ("torque_limit_factor = [1.0]", "torque_limit_factor must be a number"),
        ("rod_mass_frac = 0.1\nrod_mass_factors = [1, 1, 1, 1, 1, 1, 1, 1]", "pins what mismatch.rod_mass_frac"),
        ("hinge_friction_frac = 0.5\nhinge_friction_factors = [1, 1, 1]", "pins what mismatch.hinge_friction_frac"),
        ("torque_limit_frac = 0.1\ntorque_limit_factor = 1.0", "pins what mismatch.torque_limit_frac"),
    ],
)
def test_bad_pinned_values_are_one_clear_error(tmp_path, table, message):
    with pytest.raises(ConfigError, match=message):
        load_case_file(write_case(tmp_path, "[mismatch]\n" + table))


def test_bad_pinned_value_is_one_line_from_truss_train(tmp_path, capsys):
    path = write_case(tmp_path, "[mismatch]\nhinge_friction_factors = [1.0, 1.0]\n")
    assert truss_train.main(["--case-file", str(path), "--num-envs", "4", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "hinge_friction_factors" in err[0]


def assert_pins_one_draw(case):
    """A fine-tuning structure: every range of its [mismatch] table a single value, the friction
    also the one its evaluation runs at."""
    m = case.mismatch
    assert m.friction_nms[0] == m.friction_nms[1] and case.test_friction_nms == [m.friction_nms[0]]
    assert not (m.rod_mass_frac or m.hinge_friction_frac or m.torque_limit_frac)
    assert m.delay_probability in (0.0, 1.0) and (m.phi0_deg is None or m.phi0_deg[0] == m.phi0_deg[1])


@pytest.mark.parametrize("path", sorted(__import__("glob").glob("assets/finetune/*.toml")))
def test_the_shipped_structures_are_single_draws_of_the_robust_case(path):
    case, robust = load_case_file(path), load_case_file("assets/curriculum/case3-robust.toml")
    assert (case.actor, case.observation, case.reward) == (robust.actor, robust.observation, robust.reward)
    assert case.friction_nms == robust.friction_nms
    assert_pins_one_draw(case)


# --- the env --------------------------------------------------------------------------------------
def test_a_pinned_structure_is_the_same_in_every_env_episode_and_seed():
    m = load_case_file("assets/finetune/all-455.toml").mismatch
    a, b = (SectionDeployEnv(load_case(3), 5, mismatch=m, seed=s) for s in (0, 1))
    for env in (a, b):
        np.testing.assert_array_equal(env.draws.rod_mass_factors.numpy(), np.tile(m.rod_mass_factors, (5, 1)))
        np.testing.assert_array_equal(env.draws.hinge_factors.numpy(), np.tile(m.hinge_friction_factors, (5, 1)))
        assert torch.all(env.draws.torque_scale == np.float32(m.torque_limit_factor)) and env.draws.delayed.all()
        np.testing.assert_allclose(env.friction_base.numpy(), m.friction_nms[0], rtol=1e-6)
        np.testing.assert_allclose(np.degrees(env.phi0.numpy()), m.phi0_deg[0], rtol=1e-6)
        m0 = section.inertia_coefficients(G, np.tile(m.rod_mass_factors, (5, 1)))[0]
        np.testing.assert_allclose(env.inertia_views[0].numpy(), m0, rtol=1e-6)
    for _ in range(a.max_episode_length):  # a new episode: the same structure again
        a.step(torch.zeros(5, 1))
    np.testing.assert_array_equal(a.draws.rod_mass_factors.numpy(), np.tile(m.rod_mass_factors, (5, 1)))


def constant(fraction):
    return lambda obs: torch.full((obs.shape[0],), fraction * G.u_max_nm)


def test_a_failing_draw_pinned_runs_as_it_did_among_the_draws():
    # every axis but the noise (whose realization depends on the batch): the pinned draw is that draw
    m = dataclasses.replace(mm.axis("all"), phi_noise_rad=0.0, phidot_noise_rad_s=0.0)
    draws = evaluate_draws(constant(0.2), load_case(3), m, draws=40, seed=0)
    failing = robustness.failing_draws(draws, 10.0, 3)
    assert len(failing) == 3 and not draws.success()[[f["index"] for f in failing]].any()
    scores = robustness.draw_scores(draws, 10.0)
    assert [scores[f["index"]] for f in failing] == sorted(scores[~draws.success()], reverse=True)[:3]
    for f in failing:
        table = mm.from_table(f["mismatch"])
        assert table.rod_mass_factors is not None and table.friction_nms[0] == table.friction_nms[1]
        one = evaluate_draws(constant(0.2), load_case(3), table, draws=1, seed=5)
        assert one.t_latch_s[0] == pytest.approx(draws.t_latch_s[f["index"]], abs=2e-3)
    text = robustness.toml_table(failing[0]["mismatch"])
    assert text.startswith("[mismatch]\n") and mm.from_table(tomllib.loads(text)["mismatch"]) == mm.from_table(
        failing[0]["mismatch"]
    )


def test_a_pinned_draw_keeps_whether_its_sensors_were_noisy():
    m = mm.Mismatch(phi_noise_rad=1e-3, phidot_noise_rad_s=0.02, noise_probability=0.5)
    draws = evaluate_draws(constant(0.2), load_case(3), m, draws=40, seed=0)
    noisy = draws.parameters["noisy"]
    assert noisy.any() and not noisy.all()
    for i in range(40):
        table = mm.from_table(robustness.pinned_table(draws, i))
        assert table.noise_probability == (1.0 if noisy[i] else 0.0)
        assert (table.phi_noise_rad, table.phidot_noise_rad_s) == (1e-3, 0.02)


def test_truss_eval_lists_failing_draws_as_tables(tmp_path, capsys):
    from train.commands import truss_eval

    path = tmp_path / "f.json"
    argv = ["--baseline", "open-loop", "--mismatch", "friction", "--draws", "20", "--failing", "2", "--json", str(path)]
    assert truss_eval.main(argv) == 0
    out = capsys.readouterr().out
    assert out.count("[mismatch]\nfriction_nms = [") == 2
    listed = json.loads(path.read_text())["axes"]["friction"]["failing_draws"]
    assert len(listed) == 2 and all(
        d["mismatch"]["friction_nms"][0] == d["mismatch"]["friction_nms"][1] for d in listed
    )
    assert truss_eval.main(["--baseline", "open-loop", "--mismatch", "friction", "--failing", "-1"]) == 2


# --- fine-tuning end to end -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_policy(tmp_path_factory):
    """A section policy of case 3 after a short training (what fine-tuning starts from)."""
    out = tmp_path_factory.mktemp("small") / "run"
    argv = ["--case", "3", "--num-envs", "16", "--steps-per-env", "16", "--iterations", "3", "--seed", "1"]
    assert truss_train.main(argv + ["--out", str(out), "--quiet"]) == 0
    return out


def test_fine_tuning_trains_and_judges_on_the_pinned_structure_and_stops_at_the_first_success(
    small_policy, tmp_path, monkeypatch
):
    module, _ = load_policy(str(small_policy / "exported" / "policy.pt"), "cpu")
    policy = lambda obs, t_s: module(obs["policy"])  # noqa: E731
    path = write_case(tmp_path, PINNED)
    pinned = load_case_file(path)
    on_structure = evaluate(policy, pinned, [0.0015])[0]
    again = evaluate(policy, pinned, [0.0015])[0]
    nominal = evaluate(policy, load_case(3), [0.0015])[0]
    assert on_structure.latched.all() and nominal.latched.all()
    assert on_structure.t_latch_s[0] == again.t_latch_s[0]  # the noise is seeded: one verdict per policy
    # a weaker drive (0.7 u_max) and heavier rods at the same friction: later
    assert on_structure.t_latch_s[0] > nominal.t_latch_s[0] + 0.3

    # success declared at the second iteration's evaluation: the run stops there
    judged = []
    real = Training.judge

    def judge(self, t, deployments):
        verdict = real(self, t, deployments)
        judged.append([d.friction_nms for d in deployments])
        return {**verdict, "success": len(judged) == 3}  # 1: before training, 2-3: iterations 1-2

    monkeypatch.setattr(Training, "judge", judge)
    out = tmp_path / "ft"
    argv = ["--case-file", str(path), "--init-from", str(small_policy / "model_best.pt"), "--until-success"]
    argv += ["--num-envs", "4", "--steps-per-env", "8", "--iterations", "50", "--out", str(out), "--quiet"]
    argv += ["--set", "runner.eval_worker_iterations=0"]  # the patched judge runs in this process
    assert truss_train.main(argv) == 0
    summary = json.loads((out / "summary.json").read_text())
    first = summary["initial_evaluation"]["deployments"]
    assert [d["friction_nms"] for d in first] == [0.0015]
    assert first[0]["t_latch_s"] == pytest.approx(float(on_structure.t_latch_s[0]), abs=1e-9)
    assert summary["iterations"] == 2 and summary["first_success"]["iteration"] == 2
    assert summary["first_success"]["episodes"] == pytest.approx(2 * 4 * 8 / 300)
    history = (out / "history.csv").read_text().splitlines()
    assert len(history) == 3 and history[-1].split(",")[1] == f"{2 * 4 * 8 / 300:.6g}"
    assert all(f == [0.0015] for f in judged)
    # the training env is the pinned structure too
    run = json.loads((out / "run.json").read_text())
    assert run["case"]["mismatch"]["torque_limit_factor"] == 0.7
    assert math.isfinite(summary["test"]["deployments"][0]["t_latch_s"])


def test_a_mismatch_friction_range_is_evaluated_at_its_ends_and_middle(tmp_path):
    from train.ppo.trainer import Trainer

    path = write_case(tmp_path, "[mismatch]\nfriction_nms = [0.0004, 0.0016]\nrod_mass_frac = 0.05\n")
    args = truss_train.build_parser().parse_args(
        ["--case-file", str(path), "--num-envs", "4", "--steps-per-env", "4", "--out", str(tmp_path / "r")]
    )
    truss_train.get_structure("section").check_training_args(args)
    t = Trainer(truss_train.get_structure("section"), args)
    try:
        assert t.eval_frictions == [0.0004, 0.001, 0.0016]
        deployments = t.evaluate_current()["deployments"]
        assert [d["friction_nms"] for d in deployments] == [0.0004, 0.001, 0.0016]
        # each env ran at its labelled friction: a lower friction latches sooner under the same policy
        times = [d["t_latch_s"] for d in deployments if d["latched"]]
        assert times == sorted(times)
    finally:
        t.run_dir.abandon()
        t.run_dir.release()


# --- the shipped robust policy (assets/policies/case3-robust) -------------------------------------
ROBUST = "assets/policies/case3-robust"
# the structures of assets/finetune/ that the shipped policy fails (docs/robustness.md, "Fine-tuning on one real
# structure")
FAILED_BY_ROBUST = ["all-139", "all-214", "all-253", "all-424", "all-455", "all-883", "all-930", "friction-0.002"]


def shipped_policy(directory: str):
    """A shipped policy's exported TorchScript as an evaluation controller, and its metadata."""
    module, meta = load_policy(f"{directory}/exported/policy.pt", "cpu")
    return (lambda obs, t_s: module(obs["policy"])), meta


def test_the_shipped_robust_policy_meets_the_criterion_on_the_model_and_fails_the_shipped_structures():
    policy, meta = shipped_policy(ROBUST)
    robust = load_case_file("assets/curriculum/case3-robust.toml")
    assert meta["case_file"] == "assets/curriculum/case3-robust.toml"
    on_model = evaluate(policy, robust, [0.0005, 0.001, 0.0015])
    assert [deployment_score(d, 3, G.deploy_time_s) <= 1.0 for d in on_model] == [True] * 3
    structures = sorted(p.stem for p in Path("assets/finetune").glob("*.toml"))
    assert set(FAILED_BY_ROBUST) < set(structures)
    for name in structures:  # it fails the listed ones and succeeds on the others
        case = load_case_file(f"assets/finetune/{name}.toml")
        d = evaluate(policy, case, case.test_friction_nms)[0]
        assert (deployment_score(d, 3, G.deploy_time_s) > 1.0) == (name in FAILED_BY_ROBUST), name


def assert_fine_tuning_starts_from_the_exported_policy(policy, shipped: str, structure: str, out: Path):
    """One iteration of fine-tuning from the shipped checkpoint: its first evaluation on the
    structure is the exported policy's deployment there."""
    case = load_case_file(structure)
    exported = evaluate(policy, case, case.test_friction_nms)[0]
    argv = ["--case-file", structure, "--init-from", f"{shipped}/model_best.pt"]
    argv += ["--num-envs", "4", "--steps-per-env", "8", "--iterations", "1", "--out", str(out), "--quiet"]
    assert truss_train.main(argv) == 0
    first = json.loads((out / "summary.json").read_text())["initial_evaluation"]["deployments"][0]
    assert first["t_latch_s"] == pytest.approx(float(exported.t_latch_s[0]), abs=1e-6)
    assert first["latch_velocity_rad_s"] == pytest.approx(float(exported.latch_velocity_rad_s[0]), abs=1e-6)


def test_fine_tuning_starts_from_the_shipped_checkpoint_as_from_its_exported_policy(tmp_path):
    policy, _ = shipped_policy(ROBUST)
    assert_fine_tuning_starts_from_the_exported_policy(policy, ROBUST, "assets/finetune/all-455.toml", tmp_path / "ft")


# --- the shipped residual policy (assets/policies/case3-tracking-mismatch) ------------------------
RESIDUAL = "assets/policies/case3-tracking-mismatch"
RESIDUAL_CASE = "assets/curriculum/case3-tracking-mismatch.toml"
# the draws of `truss-eval --mismatch all` that it fails on truss-train's evaluation of the draw
RESIDUAL_STRUCTURES = sorted(Path("assets/finetune/residual").glob("*.toml"))


@pytest.mark.parametrize("path", RESIDUAL_STRUCTURES, ids=lambda p: p.stem)
def test_the_residual_structures_are_single_draws_of_the_residual_case(path):
    case, residual = load_case_file(path), load_case_file(RESIDUAL_CASE)
    assert (case.actor, case.observation, case.reward) == (residual.actor, residual.observation, residual.reward)
    assert case.tracking == residual.tracking and case.tracking.enabled
    assert case.mismatch.phi0_deg is not None
    assert_pins_one_draw(case)


def test_the_shipped_residual_policy_meets_the_criterion_on_the_model_and_fails_its_structures():
    policy, meta = shipped_policy(RESIDUAL)
    assert meta["case_file"] == RESIDUAL_CASE and meta["tracking"]["residual"] == 0.1
    on_model = dataclasses.replace(load_case_file(RESIDUAL_CASE), mismatch=mm.Mismatch())
    assert all(deployment_score(d, 3, G.deploy_time_s) <= 1.0 for d in evaluate(policy, on_model, [0.0005, 0.0015]))
    assert [p.stem for p in RESIDUAL_STRUCTURES] == ["all-139", "all-214", "all-424", "all-930"]
    for path in RESIDUAL_STRUCTURES:
        case = load_case_file(path)
        d = evaluate(policy, case, case.test_friction_nms)[0]
        assert deployment_score(d, 3, G.deploy_time_s) > 1.0, path


def test_the_residual_checkpoint_fine_tunes_as_a_residual_from_its_exported_policy(tmp_path, capsys):
    policy, _ = shipped_policy(RESIDUAL)
    structure = "assets/finetune/residual/all-930.toml"
    assert_fine_tuning_starts_from_the_exported_policy(policy, RESIDUAL, structure, tmp_path / "ft")
    # a structure of the plain policy commands the torque itself: the residual is refused there
    argv = ["--case-file", "assets/finetune/all-930.toml", "--init-from", f"{RESIDUAL}/model_best.pt"]
    capsys.readouterr()
    assert truss_train.main(argv + ["--num-envs", "4", "--out", str(tmp_path / "plain"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "residual over the tracking law" in err[0], err
