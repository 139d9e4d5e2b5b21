"""truss-train end to end on the CPU: a real short run, the best-policy rule, the exports, the cases."""

import json
import math
import shutil

import numpy as np
import pytest
import torch

from envs.cases import CASE_NUMBERS, ConfigError, check_train_settings, load_case, load_case_file, load_train_settings
from kernels.configfile import ASSETS_DIR
from train.commands import truss_eval, truss_train
from train.policy_io import load_policy
from train.ppo import run_config
from train.ppo.trainer import Trainer
from train.structures.section import SECTION

ROBUST = ASSETS_DIR / "curriculum" / "case3-robust.toml"


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """Case 3 (the working form), 256 envs, a few dozen iterations: about half a minute here."""
    out = tmp_path_factory.mktemp("run") / "case3"
    argv = ["--case", "3", "--num-envs", "256", "--iterations", "40", "--seed", "1", "--out", str(out), "--quiet"]
    assert truss_train.main(argv) == 0
    return out, json.loads((out / "summary.json").read_text())


def history(out):
    data = np.genfromtxt(out / "history.csv", delimiter=",", names=True)
    return data


def test_short_training_improves_reward_and_latch_timing(short_run):
    out, summary = short_run
    h = history(out)
    returns = h["mean_return"][~np.isnan(h["mean_return"])]
    assert returns[-5:].mean() > returns[:5].mean() + 50, "the mean episode return must rise"
    before = summary["initial_evaluation"]["deployments"][0]
    after = summary["best"]["deployments"][0]
    # the untrained actor (mid-range command) latches far too early; training moves it toward 10 s
    assert before["latched"] and before["t_latch_s"] < 5.0
    assert after["latched"] and abs(after["t_latch_s"] - 10.0) < abs(before["t_latch_s"] - 10.0) - 2.0
    assert after["latch_velocity_rad_s"] < before["latch_velocity_rad_s"]


def test_best_policy_is_kept_by_deterministic_evaluation(short_run):
    out, summary = short_run
    h = history(out)
    best_row = int(np.nanargmin(h["eval_score"]))
    assert summary["best"]["iteration"] == int(h["iteration"][best_row])
    assert summary["best"]["score"] == pytest.approx(h["eval_score"][best_row], rel=1e-5)
    # the exported policy, run by truss-eval, deploys exactly as the evaluation that chose it
    policy, _ = load_policy(out / "exported" / "policy.pt")
    from envs.evaluate import evaluate

    d = evaluate(lambda obs, t_s: policy(obs["policy"]), load_case(3), [0.001])[0]
    assert d.t_latch_s[0] == pytest.approx(summary["best"]["deployments"][0]["t_latch_s"], abs=1e-5)


def test_exported_torchscript_and_onnx_match_the_runner_policy(short_run):
    import onnx
    from onnx.reference import ReferenceEvaluator

    out, _ = short_run
    meta = json.loads((out / "exported" / "policy.json").read_text())
    assert meta["inputs"] == ["phi_rad", "phidot_rad_s"] and meta["u_max_nm"] == 0.002
    best = torch.load(out / "model_best.pt", weights_only=False)
    from tensordict import TensorDict

    from envs.actor import PaperActor

    obs = torch.stack([torch.linspace(0.17, math.pi, 64), torch.linspace(0.0, 0.8, 64)], dim=-1)
    td = TensorDict({"policy": obs}, batch_size=[64])
    case = load_case(3)
    actor = PaperActor(td, {"actor": ["policy"]}, "actor", 1, **{k: v for k, v in case.actor.items() if v is not None})
    actor.load_state_dict(best["actor_state_dict"])
    actor.eval()
    expected = actor(td).detach().numpy()
    scripted = torch.jit.load(str(out / "exported" / "policy.pt"))(obs).detach().numpy()
    np.testing.assert_allclose(scripted, expected, rtol=1e-6, atol=1e-7)
    session = ReferenceEvaluator(onnx.load(str(out / "exported" / "policy.onnx")))
    (onnx_out,) = session.run(None, {"obs": obs.numpy()})
    np.testing.assert_allclose(onnx_out, expected, rtol=1e-5, atol=1e-6)
    assert np.all((expected > 0) & (expected < 1)), "tanh + scaling(0.5) keeps the command in (0, 1)"


def test_truss_eval_reports_and_plots(short_run, tmp_path, capsys):
    out, _ = short_run
    js, plots = tmp_path / "eval.json", tmp_path / "plots"
    argv = [
        "--policy",
        str(out / "exported" / "policy.pt"),
        "--friction-nms",
        "0.0005,0.001,0.0015",
        "--json",
        str(js),
        "--plots",
        str(plots),
    ]
    assert truss_eval.main(argv) == 0
    result = json.loads(js.read_text())
    assert [d["friction_nms"] for d in result["deployments"]] == [0.0005, 0.001, 0.0015]
    text = capsys.readouterr().out
    assert "latch s" in text and "peak torque" in text
    assert sorted(p.name for p in plots.iterdir()) == ["case3_state_torque.png", "reward_vs_episode.png"]
    # less friction deploys faster: the paper's case 4 against case 5
    t = [d["t_latch_s"] for d in result["deployments"] if d["latched"]]
    assert t == sorted(t)


def test_truss_eval_feeds_time_to_a_policy_whose_case_file_added_it(tmp_path):
    """policy.json, not the case number, says what the policy observes."""
    case_file = tmp_path / "case3_time.toml"
    case_file.write_text(open(load_case(3).source).read() + "\n[variant.observation]\nactor_time = true\n")
    out = tmp_path / "run"
    assert (
        truss_train.main(
            ["--case-file", str(case_file), "--num-envs", "16", "--iterations", "2", "--out", str(out), "--quiet"]
        )
        == 0
    )
    meta = json.loads((out / "exported" / "policy.json").read_text())
    assert meta["inputs"] == ["phi_rad", "phidot_rad_s", "t_s"] and meta["case_file"] == str(case_file.resolve())
    js = tmp_path / "eval.json"
    assert (
        truss_eval.main(["--policy", str(out / "exported" / "policy.pt"), "--friction-nms", "0.001", "--json", str(js)])
        == 0
    )
    evaluated = json.loads(js.read_text())["deployments"][0]
    kept = json.loads((out / "summary.json").read_text())["best"]["deployments"][0]
    assert evaluated["latched"] == kept["latched"]
    if kept["latched"]:
        assert abs(evaluated["t_latch_s"] - kept["t_latch_s"]) < 1e-3


@pytest.mark.parametrize("paper_form", [False, True])
@pytest.mark.parametrize("number", CASE_NUMBERS)
def test_every_case_loads_and_trains_one_iteration(tmp_path, number, paper_form):
    case = load_case(number, paper_form=paper_form)
    assert case.number == number and case.paper_form == (paper_form or case.variant_note is None)
    trainer = Trainer(
        SECTION,
        truss_train.build_parser().parse_args(
            [
                "--case",
                str(number),
                "--num-envs",
                "8",
                "--iterations",
                "1",
                "--steps-per-env",
                "4",
                "--out",
                str(tmp_path / "run"),
                "--quiet",
            ]
            + (["--paper-form"] if paper_form else [])
        ),
    )
    trainer.runner.learn(1)
    assert trainer.runner.current_learning_iteration == 1
    assert (tmp_path / "run" / "model_best.pt").is_file()


def test_paper_form_and_variant_differ_only_where_documented():
    paper, variant = load_case(3, paper_form=True), load_case(3)
    assert paper.reward["constant"] == "one" and variant.reward["constant"] == "indicator"
    assert paper.reward["latch_velocity_weight"] == 0 and variant.reward["latch_velocity_weight"] == 200
    assert variant.variant_note and "indicator" in variant.variant_note and "v_latch" in variant.variant_note
    changed = ("constant", "latch_velocity_weight")
    assert {k: v for k, v in paper.reward.items() if k not in changed} == {
        k: v for k, v in variant.reward.items() if k not in changed
    }
    assert paper.actor == variant.actor and paper.friction_nms == variant.friction_nms


def test_the_robust_curriculum_case_is_case_3_printed_with_its_documented_variant():
    robust = load_case_file(ROBUST)
    printed = load_case_file(ROBUST, paper_form=True)
    assert printed.reward == load_case(3, paper_form=True).reward and printed.actor == load_case(3).actor
    assert robust.observation["actor_time"] and robust.actor["std_scale"] == 0.05
    assert robust.reward["latch_velocity_weight"] == 1000 and robust.reward["constant"] == "indicator"
    assert robust.test_friction_nms == [0.0005, 0.001, 0.0015]
    for word in ("time", "std", "1000"):
        assert word in robust.variant_note


@pytest.mark.parametrize(
    "path", sorted((ASSETS_DIR.parent / "docs" / "curriculum-variants").glob("*.toml")), ids=lambda p: p.stem
)
def test_the_curriculum_variants_of_the_docs_load(path):
    case = load_case_file(path)
    assert case.number == 3 and case.variant_note and case.reward["constant"] == "indicator"


@pytest.mark.parametrize(
    "argv,message",
    [
        (["--case", "12", "--num-envs", "8"], "unknown case 12"),
        (["--num-envs", "8"], "--case is required"),
        (["--case", "3", "--num-envs", "0"], "--num-envs must be >= 1, got 0"),
        (["--case", "3", "--num-envs", "-5"], "--num-envs must be >= 1, got -5"),
        (["--case", "3", "--num-envs", "8", "--init-from", "nope.pt"], "--init-from checkpoint not found: nope.pt"),
        (["--case", "3", "--num-envs", "8", "--set", "ppo.learning_rat=0.1"], "unknown key ppo.learning_rat"),
        (["--case", "3", "--num-envs", "8", "--set", "ppo.gamma=2"], "ppo.gamma must be <= 1"),
        (["--case", "3", "--num-envs", "8", "--friction-curriculum", "0.002,0.001"], "--friction-curriculum"),
        (
            ["--case", "3", "--num-envs", "8", "--friction-nms", "-1"],
            "--friction-nms must be finite and in [0, 0.005604] N m s, got -1.0",
        ),
    ],
)
def test_bad_input_fails_before_any_work(tmp_path, capsys, monkeypatch, argv, message):
    monkeypatch.chdir(tmp_path)
    assert truss_train.main(argv + ["--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and message in err[0], err
    assert not (tmp_path / "run").exists() and not (tmp_path / "runs").exists()


def test_case_file_with_unknown_key_is_refused(tmp_path, capsys):
    src = load_case(3).source
    bad = tmp_path / "mycase.toml"
    bad.write_text(open(src).read().replace("[reward]", "[reward]\nq3 = [1.0, 1.0]"))
    with pytest.raises(ConfigError, match=r"unknown key reward.q3"):
        load_case_file(bad)
    assert truss_train.main(["--case-file", str(bad), "--num-envs", "8", "--out", str(tmp_path / "r")]) == 2
    assert "unknown key reward.q3" in capsys.readouterr().err
    typo = tmp_path / "typo.toml"
    typo.write_text(open(src).read().replace("cost = 3", "cost = 4"))
    with pytest.raises(ConfigError, match=r"case.cost must be one of 1, 2, 3, got 4"):
        load_case_file(typo)
    shutil.rmtree(tmp_path)


def case_with(tmp_path, name: str, tables: str):
    """Case 3's file with `tables` (TOML) appended."""
    path = tmp_path / name
    path.write_text(open(load_case(3).source).read() + "\n" + tables)
    return path


def test_case_file_ppo_and_runner_tables_override_train_toml(tmp_path, capsys):
    path = case_with(tmp_path, "gamma.toml", "[ppo]\ngamma = 0.995\n\n[runner]\nnum_steps_per_env = 12\n")
    case = load_case_file(path)
    assert case.train_settings == {"ppo": {"gamma": 0.995}, "runner": {"num_steps_per_env": 12}}
    out = tmp_path / "run"
    argv = ["--case-file", str(path), "--num-envs", "8", "--iterations", "1", "--out", str(out), "--quiet"]
    assert truss_train.main(argv) == 0
    record = json.loads((out / "run.json").read_text())
    # the rsl-rl config the trainer built and trained with
    assert record["rsl_rl"]["algorithm"]["gamma"] == 0.995 and record["rsl_rl"]["num_steps_per_env"] == 12
    assert record["rsl_rl"]["algorithm"]["lam"] == 0.95, "the keys the case does not set stay train.toml's"
    # --set overrides the case file's table
    args = truss_train.build_parser().parse_args(
        ["--case-file", str(path), "--num-envs", "8", "--set", "ppo.gamma=0.98", "--out", str(tmp_path / "r2")]
    )
    case, settings = run_config.validate_args(args)
    assert run_config.rsl_rl_config(case, settings, None)["algorithm"]["gamma"] == 0.98
    plain = run_config.rsl_rl_config(load_case(3), load_train_settings(case=load_case(3)), None)
    assert plain["algorithm"]["gamma"] == 0.99, "a case without the tables trains with train.toml's"


def test_episode_end_setting_reaches_the_env_and_old_runs_keep_time_outs(tmp_path, monkeypatch, capsys):
    """train.toml's runner.episode_end is what the training env reports at a full episode's end; a
    run.json written before the key existed trained (and so resumes) with every end a time-out."""
    from envs.section_env import SectionDeployEnv

    built = []
    init = SectionDeployEnv.__init__

    def spy(self, *a, **kw):
        built.append(kw.get("episode_end"))
        init(self, *a, **kw)

    monkeypatch.setattr(SectionDeployEnv, "__init__", spy)
    base = ["--case", "3", "--num-envs", "8", "--iterations", "1", "--quiet"]
    for given, want in ((None, "time_out"), ('"terminal"', "terminal")):
        out = tmp_path / f"run-{want}"
        extra = [] if given is None else ["--set", f"runner.episode_end={given}"]
        assert truss_train.main(base + extra + ["--out", str(out)]) == 0
        record = json.loads((out / "run.json").read_text())
        assert record["settings"]["runner"]["episode_end"] == want
        assert built[0] == want, "the training env (built first) reports episode ends as set"
        built.clear()
    old = load_train_settings(overrides={"runner": {"episode_end": "terminal"}})
    del old["runner"]["episode_end"]
    assert check_train_settings(old, "run.json")["runner"]["episode_end"] == "time_out"
    assert truss_train.main(base + ["--set", 'runner.episode_end="never"', "--out", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [err[0]] and "runner.episode_end must be one of time_out, terminal, got 'never'" in err[0]
    assert not (tmp_path / "bad").exists()


@pytest.mark.parametrize(
    "tables,message",
    [
        ("[ppo]\ngama = 0.995\n", "unknown key ppo.gama (known: learning_rate,"),
        ("[runner]\ncurriculum = 1\n", "unknown key runner.curriculum (known: num_steps_per_env,"),
        ("[ppo]\ngamma = 2.0\n", "ppo.gamma must be <= 1, got 2.0"),
        ("[runner]\ncritic_hidden_dims = [0]\n", "runner.critic_hidden_dims must be 1 to 16 integers"),
    ],
)
def test_case_file_train_tables_are_refused_in_one_line(tmp_path, capsys, tables, message):
    path = case_with(tmp_path, "bad.toml", tables)
    assert truss_train.main(["--case-file", str(path), "--num-envs", "8", "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {path}: ") and message in err[0], err
    assert not (tmp_path / "run").exists()
