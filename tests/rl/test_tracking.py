"""The section's tracking law (envs/controllers/tracking.py) and a learned residual over it.

The law is the classical baseline (envs.controllers.section_baselines.Tracking) in torch; a case's [tracking] table
makes the actor's command a residual over it: an actor at a = 0.5 applies the law exactly, a = 1
and a = 0 move the torque by +-residual u_max. A policy trained so records the law in its
policy.json, and every evaluation (truss-eval at frictions, over mismatch draws) deploys the law
plus the residual; a section policy of that kind does not drive the ring.
"""

import json

import numpy as np
import pytest
import torch
import warp as wp

from envs import mismatch as mm
from envs.cases import ConfigError, load_case, load_case_file
from envs.controllers import section_baselines as baselines
from envs.controllers.tracking import TrackingLaw, TrackingSettings, residual_command
from envs.evaluate import evaluate, evaluate_draws
from envs.section_env import SectionDeployEnv
from kernels import section
from kernels.geometry import load_section
from train.commands import truss_eval, truss_train
from train.policy_io import load_policy, policy_case

G = load_section()
RECIPE = "assets/curriculum/case3-tracking.toml"


def test_the_torch_law_has_the_kernels_inertia_terms():
    law = TrackingLaw(G, 1, TrackingSettings(residual=0.1))
    phi = np.linspace(0.05, G.phi_latch_rad, 257)
    want = section.inertia_terms(section.make_model(G, 1, 0.0, dtype=wp.float64), phi)
    got = law.inertia_terms(torch.from_numpy(phi))
    for k in range(3):
        np.testing.assert_allclose(got[k].numpy(), want[:, k], rtol=1e-12, atol=1e-18)


def test_the_residual_moves_the_law_by_its_range_and_stays_a_command():
    law_n = torch.tensor([0.3, 0.3, 0.3, 0.05, 0.98], dtype=torch.float64)
    a = torch.tensor([0.5, 1.0, 0.0, 0.0, 2.0], dtype=torch.float64)
    u = residual_command(law_n, a, 0.1)
    assert torch.allclose(u, torch.tensor([0.3, 0.4, 0.2, 0.0, 1.0], dtype=torch.float64))


def test_an_actor_at_one_half_is_the_tracking_baseline():
    case = load_case_file(RECIPE)
    assert case.tracking.enabled and case.tracking.residual == 0.1
    frictions = [0.0005, 0.001, 0.0015]
    residual = evaluate(lambda obs, t_s: torch.full((3, 1), 0.5), case, frictions)
    for c, d in zip(frictions, residual):
        base = evaluate_draws(baselines.Tracking(G, friction=0.001), load_case(3), mm.Mismatch(friction_nms=(c, c)), 1)
        assert d.latched.all() and base.latched[0]
        assert d.t_latch_s[0] == pytest.approx(base.t_latch_s[0], abs=1e-6)
        assert d.latch_velocity_rad_s[0] == pytest.approx(base.latch_velocity_rad_s[0], abs=1e-6)


def test_the_env_applies_law_plus_residual_from_the_measured_start():
    case = load_case_file(RECIPE)
    env = SectionDeployEnv(case, 3, friction_nms=[0.001] * 3, auto_reset=False)
    law = TrackingLaw(G, 3, case.tracking)
    law.start(env.phi)
    u_law = law.torque_nm(env.phi, env.phidot, env.t_s)
    env.step(torch.tensor([[0.5], [1.0], [0.0]]))
    shift = torch.tensor([0.0, 1.0, -1.0], dtype=torch.float64) * 0.1 * G.u_max_nm
    want = torch.clamp(u_law + shift, 0.0, G.u_max_nm).float()
    assert torch.allclose(env.torque, want, rtol=1e-6, atol=0.0)


def test_a_checkpointed_env_goes_on_with_the_same_profile():
    case = load_case_file(RECIPE)
    kw = dict(friction_nms=[0.001] * 4, desync=True, seed=3)
    env = SectionDeployEnv(case, 4, **kw)
    a = torch.full((4, 1), 0.6)
    for _ in range(40):
        env.step(a)
    saved = env.state_dict()
    other = SectionDeployEnv(case, 4, **{**kw, "seed": 9})
    other.load_state_dict(saved)
    for _ in range(30):
        env.step(a)
        other.step(a)
    assert torch.equal(env.phi, other.phi) and torch.equal(env.tracking_law.t_end, other.tracking_law.t_end)


@pytest.mark.parametrize(
    "table, message",
    [
        ("[tracking]\nomega_rad_s = 8.0\n", "needs tracking.residual"),
        ("[tracking]\nresidual = 1.5\n", "tracking.residual"),
        ("[tracking]\nresidual = 0.1\ngain = 3\n", "unknown key tracking.gain"),
        ("[tracking]\nresidual = 0.1\nfriction_nms = -0.001\n", "tracking.friction_nms"),
    ],
)
def test_a_bad_tracking_table_is_one_clear_error(tmp_path, table, message):
    path = tmp_path / "case.toml"
    path.write_text(open("assets/cases/case3.toml").read() + "\n" + table)
    with pytest.raises(ConfigError, match=message):
        load_case_file(path)


@pytest.fixture(scope="module")
def residual_policy(tmp_path_factory):
    out = tmp_path_factory.mktemp("residual") / "run"
    argv = ["--case-file", RECIPE, "--num-envs", "8", "--steps-per-env", "16", "--iterations", "2", "--seed", "1"]
    assert truss_train.main(argv + ["--out", str(out), "--quiet"]) == 0
    return out


def test_a_residual_policy_records_its_law_and_truss_eval_deploys_law_plus_residual(residual_policy, tmp_path):
    policy = residual_policy / "exported" / "policy.pt"
    meta = json.loads(policy.with_name("policy.json").read_text())
    assert meta["tracking"] == TrackingSettings(residual=0.1).as_dict()
    out = tmp_path / "eval.json"
    assert truss_eval.main(["--policy", str(policy), "--friction-nms", "0.001", "--json", str(out)]) == 0
    reported = json.loads(out.read_text())["deployments"][0]
    module, meta = load_policy(policy)
    actor = lambda obs, t_s: module(obs["policy"])  # noqa: E731
    composed = evaluate(actor, policy_case(meta), [0.001])[0]
    alone = evaluate(actor, load_case_file("assets/curriculum/case3-robust.toml"), [0.001])[0]
    assert reported["t_latch_s"] == pytest.approx(float(composed.t_latch_s[0]), abs=1e-9)
    assert not reported["t_latch_s"] == pytest.approx(float(alone.t_latch_s[0]), abs=1e-3)  # the law is there


def test_the_mismatch_evaluation_deploys_the_law_too(residual_policy, tmp_path):
    policy = residual_policy / "exported" / "policy.pt"
    out = tmp_path / "draws.json"
    argv = ["--policy", str(policy), "--mismatch", "nominal", "--draws", "1", "--json", str(out)]
    assert truss_eval.main(argv) == 0
    axes = json.loads(out.read_text())["axes"]
    nominal = axes["nominal"]
    module, meta = load_policy(policy)
    composed = evaluate(lambda obs, t_s: module(obs["policy"]), policy_case(meta), [0.001])[0]
    assert nominal["worst_t_latch_s"] == pytest.approx(float(composed.t_latch_s[0]), abs=1e-5)


def test_a_damaged_tracking_record_and_a_residual_on_the_ring_are_refused(residual_policy, tmp_path, capsys):
    src = residual_policy / "exported"
    for name in ("policy.pt", "policy.json"):
        (tmp_path / name).write_bytes((src / name).read_bytes())
    meta = json.loads((tmp_path / "policy.json").read_text())
    (tmp_path / "policy.json").write_text(json.dumps({**meta, "tracking": {"residual": "big"}}))
    assert truss_eval.main(["--policy", str(tmp_path / "policy.pt"), "--friction-nms", "0.001"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "tracking.residual" in err
    ring = ["--structure", "ring", "--sections", "6", "--policy", str(src / "policy.pt"), "--friction-nms", "0.001"]
    assert truss_eval.main(ring) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "tracking law" in err


def test_fine_tuning_keeps_a_residual_a_residual(residual_policy, tmp_path, capsys):
    best = str(residual_policy / "model_best.pt")
    argv = ["--num-envs", "4", "--iterations", "1", "--init-from", best, "--out", str(tmp_path / "r")]
    assert truss_train.main(["--case-file", "assets/curriculum/case3-robust.toml"] + argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "residual over the tracking law" in err
