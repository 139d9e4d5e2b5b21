"""truss-train never leaves a user a dead end: one directory per run, locked; bounded values refused
up front; a failed or stopped start leaves nothing; --init-from and --resume check their files;
--resume takes --iterations and --quiet only; a normal CPU run prints no library noise."""

import dataclasses
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from envs.cases import friction_limit_nms, load_case
from train.commands import truss_train
from train.ppo import memory
from train.ppo.rundir import RunDir
from train.ppo.trainer import Trainer

ROOT = Path(__file__).resolve().parents[2]
TINY = ["--case", "3", "--num-envs", "4", "--steps-per-env", "4", "--seed", "3"]
CASE3 = (ROOT / "assets" / "cases" / "case3.toml").read_text()


def one_error_line(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "Traceback" not in err[0], err
    return err[0]


def train_cmd(*argv):
    return [sys.executable, "-m", "train.commands.truss_train", *argv]


def subprocess_env():
    return {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": str(ROOT)}


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished 2-iteration run (its checkpoint, run.json and exports are what the tests damage)."""
    out = tmp_path_factory.mktemp("finished") / "run"
    assert truss_train.main(TINY + ["--iterations", "2", "--out", str(out), "--quiet"]) == 0
    return out


def copy_run(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


# --- 0. rsl-rl 5.5.1 and 5.5.2 both export the ring policy --------------------------------------
def test_the_ring_actor_exports_for_both_rsl_rl_call_forms():
    """rsl-rl 5.5.1 calls as_onnx(verbose=...), 5.5.2 as_onnx(); the project allows both."""
    from envs.ring_env import RingDeployEnv, RingPolicyOnnx, RingSectionActor, ring_actor_kwargs
    from kernels import ring
    from kernels.geometry import load_section

    params = dataclasses.replace(ring.load_ring(), sections=3)
    env = RingDeployEnv(load_case(3), 2, params=params)
    obs = env.get_observations()
    actor = RingSectionActor(obs, {"actor": ["policy"]}, "actor", 1, **ring_actor_kwargs(load_section(), params))
    x = actor.as_onnx().get_dummy_inputs()[0]
    for exported in (actor.as_onnx(), actor.as_onnx(verbose=False), actor.as_onnx(False)):
        assert isinstance(exported, RingPolicyOnnx)
        assert torch.equal(exported(x), actor.as_onnx()(x))


# --- 1. one run, one directory ---------------------------------------------------------------------
def test_runs_started_in_the_same_second_each_get_their_own_directory(tmp_path):
    default = tmp_path / "runs" / "case3-20261216-101500"
    claims = [RunDir.claim(None, default, fresh=True) for _ in range(3)]
    assert [c.path.name for c in claims] == [
        "case3-20261216-101500",
        "case3-20261216-101500-2",
        "case3-20261216-101500-3",
    ]
    for c in claims:
        c.release()


def test_three_concurrent_runs_without_out_never_share_a_directory(tmp_path):
    procs = [
        subprocess.Popen(
            train_cmd(*TINY, "--iterations", "1", "--quiet"),
            cwd=tmp_path,
            env=subprocess_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(3)
    ]
    results = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0], [r[1] for r in results]
    dirs = sorted((tmp_path / "runs").iterdir())
    assert len(dirs) == 3
    for d in dirs:
        assert (d / "summary.json").is_file() and (d / "exported" / "policy.pt").is_file()
        assert [ln.split(",")[0] for ln in (d / "history.csv").read_text().splitlines()] == ["iteration", "1"]


def test_a_second_run_on_the_same_out_refuses_while_the_first_holds_it(tmp_path, capsys):
    out = tmp_path / "run"
    held = RunDir.claim(out, out, fresh=True)  # as a running truss-train holds it
    try:
        assert truss_train.main(TINY + ["--iterations", "1", "--out", str(out)]) == 2
        assert f"in use by another truss-train (process {os.getpid()})" in one_error_line(capsys)
        assert [p.name for p in out.iterdir()] == [RunDir.LOCK], "the refused run wrote nothing"
    finally:
        held.release()
    assert not (out / RunDir.LOCK).exists()


def test_two_processes_on_one_out_the_second_refuses_and_history_is_one_runs(tmp_path):
    out = tmp_path / "run"
    first = subprocess.Popen(
        train_cmd(*TINY, "--iterations", "12", "--out", str(out)),
        env=subprocess_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    for line in first.stdout:  # the first holds the directory once it prints its first iteration
        if line.startswith("it 1/"):
            break
    second = subprocess.run(
        train_cmd(*TINY, "--iterations", "3", "--out", str(out)),
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    resumed = subprocess.run(
        train_cmd("--resume", str(out)), env=subprocess_env(), capture_output=True, text=True, timeout=300
    )
    first.communicate(timeout=300)
    assert first.returncode == 0
    for refused in (second, resumed):
        lines = refused.stderr.strip().splitlines()
        assert refused.returncode == 2 and len(lines) == 1 and "in use by another truss-train" in lines[0], lines
    rows = [int(r.split(",")[0]) for r in (out / "history.csv").read_text().splitlines()[1:]]
    assert rows == list(range(1, 13))


# --- 2, 7, 9, 10, 11. values that would fail later are refused up front ------------------------
def case_file(tmp_path, name, old, new):
    path = tmp_path / name
    assert old in CASE3
    path.write_text(CASE3.replace(old, new))
    return str(path)


REFUSED = [
    (["--friction-nms", "1e308"], "--friction-nms must be finite and in [0, 0.005604] N m s, got 1e+308"),
    (["--friction-nms", "0.006"], "--friction-nms must be finite and in [0, 0.005604] N m s, got 0.006"),
    (["--control-weight", "1e308"], "--control-weight must be finite and in [0, 1e+06], got 1e+308"),
    (["--set", "ppo.num_mini_batches=1000"], "ppo.num_mini_batches = 1000 is more than the 16 samples"),
    (["--num-envs", "1", "--steps-per-env", "3"], "ppo.num_mini_batches = 4 is more than the 3 samples"),
    (["--friction-curriculum", "0,1e308"], "--friction-curriculum must be LOW,HIGH[,ITERS] with 0 <= LOW <= HIGH"),
    (["--friction-curriculum", "0.0005,0.0015,1e300"], "--friction-curriculum ITERS must be an integer in"),
    (["--set", "runner.critic_hidden_dims=[1e308]"], "runner.critic_hidden_dims must be 1 to 16 integers"),
    (["--set", "ppo.learning_rate=1e308"], "ppo.learning_rate must be <= 1"),
    (["--set", "curriculum.high_nms=1e308"], "curriculum.high_nms must be <= 0.005604 N m s"),
    (["--seed", str(2**70)], f"--seed must lie in [0, {2**32 - 1}], got {2**70}"),
    (["--seed", "-1"], "--seed must lie in"),
    (["--num-envs", "300000000"], "--num-envs 300000000: 300000000 envs with 4 steps per iteration need about"),
    (["--device", "cuda:abc"], "--device must be cpu, cuda or cuda:N, got 'cuda:abc'"),
    (["--iterations", "100000000"], "--iterations must lie in [1, 10000000]"),
]


@pytest.mark.parametrize("extra,message", REFUSED, ids=[" ".join(e)[:40] for e, _ in REFUSED])
def test_values_that_would_fail_later_are_refused_before_any_work(tmp_path, capsys, monkeypatch, extra, message):
    monkeypatch.chdir(tmp_path)
    argv = TINY + ["--iterations", "1", "--out", str(tmp_path / "run")]
    for flag, value in zip(extra[::2], extra[1::2]):  # the extra flag replaces TINY's
        if flag in argv:
            i = argv.index(flag)
            del argv[i : i + 2]
    assert truss_train.main(argv + extra) == 2
    assert message in one_error_line(capsys)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "old,new,message",
    [
        ("scale = 0.1", "scale = 1e308", "reward.scale must be <= 1000, got 1e+308"),
        ("std_scale = 0.1", "std_scale = 1e308", "actor.std_scale must be <= 10, got 1e+308"),
        ("std_scale = 0.1", "std_scale = 0.1\ninit_std = 1e308", "actor.init_std must be <= 10, got 1e+308"),
        ("std_scale = 0.1", "std_scale = 0.1\ninit_std = 0.5", "actor.init_std must lie inside the std head's range"),
        ("friction_nms = 0.001", "friction_nms = 1e308", "case.friction_nms must be <= 0.005604 N m s"),
        ("test_friction_nms = [0.001]", "test_friction_nms = [0.001, 1e308]", "case.test_friction_nms must be"),
        ("r1 = 1.0", "r1 = 1e308", "reward.r1 must be <= 1e+06, got 1e+308"),
        ("q2 = [1.0, 8.0]", "q2 = [1.0, 1e308]", "reward.q2 must be two weights in [0, 1e+06]"),
        # a [mismatch] table meets the integrator's friction bound: its range, and the hinge factors
        # times it or times the case's own frictions (the env would draw unstable hinges)
        (
            "test_friction_nms = [0.001]",
            "test_friction_nms = [0.001]\n[mismatch]\nfriction_nms = [0.001, 0.02]",
            "mismatch.friction_nms must be <= 0.005604",
        ),
        (
            "test_friction_nms = [0.001]",
            "test_friction_nms = [0.001, 0.004]\n[mismatch]\nhinge_friction_frac = 0.9",
            "case.friction_nms and case.test_friction_nms times 1.9 (1 + mismatch.hinge_friction_frac)",
        ),
    ],
)
def test_case_files_with_absurd_values_are_refused_naming_the_key(tmp_path, capsys, old, new, message):
    path = case_file(tmp_path, "mine.toml", old, new)
    argv = ["--case-file", path, "--num-envs", "4", "--iterations", "1", "--out", str(tmp_path / "run")]
    assert truss_train.main(argv) == 2
    line = one_error_line(capsys)
    assert message in line and path in line
    assert not (tmp_path / "run").exists()


def test_a_friction_flag_times_the_cases_hinge_factors_is_held_to_the_bound(tmp_path, capsys):
    """--friction-nms and --friction-curriculum's HIGH are each hinge's friction times the case's
    [mismatch] hinge factors: within the bound alone (0.005), past it times 1.5."""
    old = "test_friction_nms = [0.001]"
    path = case_file(tmp_path, "mine.toml", old, old + "\n[mismatch]\nhinge_friction_frac = 0.5")
    base = ["--case-file", path, "--num-envs", "4", "--iterations", "1", "--out", str(tmp_path / "run")]
    for extra in (["--friction-nms", "0.005"], ["--friction-curriculum", "0.001,0.005"]):
        assert truss_train.main(base + extra) == 2
        line = one_error_line(capsys)
        assert "times 1.5 (1 + mismatch.hinge_friction_frac)" in line and "got 0.0075" in line
    assert not (tmp_path / "run").exists()


def test_case_and_case_file_together_are_refused(tmp_path, capsys):
    path = case_file(tmp_path, "mine.toml", "number = 3", "number = 3")
    assert truss_train.main(["--case", "6", "--case-file", path, "--num-envs", "4", "--out", str(tmp_path / "r")]) == 2
    assert "give --case or --case-file, not both (got --case 6 and --case-file" in one_error_line(capsys)
    assert not (tmp_path / "r").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
def test_cuda_without_a_gpu_is_refused_in_one_line(tmp_path, capsys):
    assert truss_train.main(TINY + ["--device", "cuda", "--out", str(tmp_path / "r")]) == 2
    assert "--device cuda: no CUDA GPU is available here" in one_error_line(capsys)
    assert not (tmp_path / "r").exists()


def test_rings_that_cannot_fit_in_memory_are_refused_before_allocating(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(memory, "available_memory_bytes", lambda device: 2 * 10**9)
    argv = [
        "--structure",
        "ring",
        "--sections",
        "24",
        "--case",
        "3",
        "--num-envs",
        "100000",
        "--out",
        str(tmp_path / "r"),
    ]
    t0 = time.time()
    assert truss_train.main(argv) == 2
    line = one_error_line(capsys)
    assert "100000 rings of 24 sections with 24 steps per iteration need about" in line and "2 GB available" in line
    assert time.time() - t0 < 10 and not (tmp_path / "r").exists()


def test_the_memory_estimate_scales_with_envs_steps_and_sections(monkeypatch):
    seen = {}
    monkeypatch.setattr(memory, "available_memory_bytes", lambda device: seen.setdefault("free", 10**12))
    memory.check_memory(1000, 24, 1, "cpu")
    with pytest.raises(truss_train.UsageError, match="need about"):
        memory.check_memory(10**8, 24, 24, "cpu")
    # a 24-section ring at 24 steps: measured 38 kB (docs/training.md, "Memory"); the estimate is above
    per_ring = memory.BYTES_PER_ENV + 24 * (memory.BYTES_PER_ENV_STEP + 24 * memory.BYTES_PER_SECTION_STEP)
    assert 38e3 < per_ring < 80e3
    per_env = memory.BYTES_PER_ENV + 24 * (memory.BYTES_PER_ENV_STEP + memory.BYTES_PER_SECTION_STEP)
    assert 10.9e3 < per_env < 25e3  # measured 10.9 kB per section env at 24 steps


def test_training_takes_the_integrators_friction_bound(tmp_path, capsys):
    """The bound of kernels.section (docs/integrator-bounds.md), for the flag, the curriculum and a case file."""
    from kernels.geometry import load_section
    from kernels.section import max_friction_nms

    limit = max_friction_nms(load_section())
    assert friction_limit_nms() == limit and 0.0015 < limit < 0.0062
    argv = TINY + ["--iterations", "1", "--out", str(tmp_path / "run"), "--quiet"]
    assert truss_train.main(argv + ["--friction-curriculum", f"0,{limit * 1.01}"]) == 2
    assert "--friction-curriculum must be LOW,HIGH[,ITERS] with 0 <= LOW <= HIGH <= 0.005604" in one_error_line(capsys)
    assert truss_train.main(argv + ["--friction-nms", repr(float(limit))]) == 0  # the bound itself trains


# --- 2. a failed or stopped start leaves no dead end ----------------------------------------------
def test_a_start_that_fails_removes_its_directory_and_the_same_out_works_again(tmp_path, capsys, monkeypatch):
    out = tmp_path / "runs" / "mine"

    def broken(self, frictions=None):
        raise ValueError("evaluation failed")

    with monkeypatch.context() as m:
        m.setattr(Trainer, "evaluate_current", broken)
        assert truss_train.main(TINY + ["--iterations", "1", "--out", str(out), "--quiet"]) == 2
    assert "evaluation failed" in one_error_line(capsys)
    assert not (tmp_path / "runs").exists(), "the directory and the parent made for it are gone"
    assert truss_train.main(TINY + ["--iterations", "1", "--out", str(out), "--quiet"]) == 0


def test_a_failure_before_the_first_checkpoint_empties_a_directory_the_user_made(tmp_path, capsys, monkeypatch):
    out = tmp_path / "mine"
    out.mkdir()
    monkeypatch.setattr(Trainer, "make_env", lambda self: (_ for _ in ()).throw(ValueError("no env")))
    assert truss_train.main(TINY + ["--iterations", "1", "--out", str(out)]) == 2
    assert "no env" in one_error_line(capsys)
    assert out.is_dir() and list(out.iterdir()) == []


def send_during(monkeypatch, name, sig):
    """Let Trainer.<name> deliver `sig` to this process when it starts (as a user's Ctrl-C would)."""
    original = getattr(Trainer, name)

    def wrapped(self, *a, **k):
        os.kill(os.getpid(), sig)
        return original(self, *a, **k)

    monkeypatch.setattr(Trainer, name, wrapped)


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_during_the_first_evaluation_leaves_nothing(tmp_path, capsys, monkeypatch, sig, code):
    out = tmp_path / "run"
    send_during(monkeypatch, "evaluate_current", sig)
    with pytest.raises(SystemExit) as stop:
        truss_train.main(TINY + ["--iterations", "2", "--out", str(out), "--quiet"])
    assert stop.value.code == code
    line = one_error_line(capsys)
    assert "during the first evaluation, before the first checkpoint" in line and "nothing to resume" in line
    assert not out.exists()


def test_a_signal_while_the_run_starts_leaves_nothing(tmp_path, capsys, monkeypatch):
    out = tmp_path / "run"
    send_during(monkeypatch, "make_env", signal.SIGTERM)
    with pytest.raises(SystemExit) as stop:
        truss_train.main(TINY + ["--iterations", "2", "--out", str(out), "--quiet"])
    assert stop.value.code == 143
    assert "interrupted by SIGTERM during the start; nothing was saved" in one_error_line(capsys)
    assert not out.exists()


def test_a_signal_during_the_export_keeps_the_checkpoint_and_resume_exports(tmp_path, capsys, monkeypatch):
    out = tmp_path / "run"
    with monkeypatch.context() as m:
        send_during(m, "export", signal.SIGINT)
        with pytest.raises(SystemExit) as stop:
            truss_train.main(TINY + ["--iterations", "2", "--out", str(out), "--quiet"])
    assert stop.value.code == 130
    line = one_error_line(capsys)
    assert "during the export after iteration 2" in line and f"--resume {out}" in line
    assert not (out / "exported").exists() and not (out / "summary.json").exists()
    assert not [p for p in out.iterdir() if p.name.startswith(".exported")], "no half export left"
    assert truss_train.main(["--resume", str(out), "--quiet"]) == 0
    assert (out / "exported" / "policy.onnx").is_file() and json.loads((out / "summary.json").read_text())[
        "iterations"
    ] == 2


# --- 3. --init-from checks its file ---------------------------------------------------------------
def init_from_files(finished, d):
    """What a user may pass to --init-from by mistake, each with what the message must say."""
    best = torch.load(finished / "model_best.pt", weights_only=False)
    files = {}
    files["policy.pt"] = (finished / "exported" / "policy.pt", "is a TorchScript export")
    ring = {**best, "actor_state_dict": {**best["actor_state_dict"], "context.weight": torch.zeros(32, 4)}}
    torch.save(ring, d / "ring.pt")
    files["ring"] = (d / "ring.pt", "is a ring run's checkpoint")
    (d / "truncated.pt").write_bytes((finished / "model_best.pt").read_bytes()[:2000])
    files["truncated"] = (d / "truncated.pt", "cannot be read as a checkpoint")
    (d / "random.pt").write_bytes(random.Random(0).randbytes(4096))  # seeded: the same bytes every run
    files["random"] = (d / "random.pt", "cannot be read as a checkpoint")
    (d / "empty.pt").write_bytes(b"")
    files["empty"] = (d / "empty.pt", "is empty")
    files["json"] = (finished / "run.json", "cannot be read as a checkpoint")
    torch.save({"weights": torch.zeros(3)}, d / "other.pt")
    files["other"] = (d / "other.pt", "holds no actor_state_dict and critic_state_dict")
    return files


@pytest.mark.parametrize("kind", ["policy.pt", "ring", "truncated", "random", "empty", "json", "other"])
def test_init_from_refuses_what_is_not_a_section_checkpoint(finished, tmp_path, capsys, kind):
    path, message = init_from_files(finished, tmp_path)[kind]
    out = tmp_path / "run"
    assert truss_train.main(TINY + ["--iterations", "1", "--init-from", str(path), "--out", str(out)]) == 2
    line = one_error_line(capsys)
    assert message in line and str(path) in line
    assert not out.exists()


def test_init_from_an_actor_with_other_inputs_is_refused(finished, tmp_path, capsys):
    timed = case_file(tmp_path, "timed.toml", "[actor]", "[observation]\nactor_time = true\n\n[actor]")
    argv = [
        "--case-file",
        timed,
        "--num-envs",
        "4",
        "--steps-per-env",
        "4",
        "--iterations",
        "1",
        "--init-from",
        str(finished / "model_best.pt"),
        "--out",
        str(tmp_path / "run"),
    ]
    assert truss_train.main(argv) == 2
    assert "expected the paper's actor with 3 inputs (the case's), got 2" in one_error_line(capsys)
    assert not (tmp_path / "run").exists()


def test_init_from_a_critic_of_other_inputs_is_refused_and_leaves_no_directory(finished, tmp_path, capsys):
    best = torch.load(finished / "model_best.pt", weights_only=False)
    critic = dict(best["critic_state_dict"])
    critic["mlp.0.weight"] = torch.zeros(20, 4)  # a curriculum critic that also observes the friction
    torch.save({**best, "critic_state_dict": critic}, tmp_path / "wide.pt")
    out = tmp_path / "run"
    assert (
        truss_train.main(TINY + ["--iterations", "1", "--init-from", str(tmp_path / "wide.pt"), "--out", str(out)]) == 2
    )
    assert f"--init-from: {tmp_path / 'wide.pt'} does not fit this case's actor and critic" in one_error_line(capsys)
    assert not out.exists()


# --- 4, 8. --resume -----------------------------------------------------------------------------
def test_resume_extends_a_run_quietly_and_refuses_the_flags_it_would_ignore(finished, tmp_path, capsys):
    run = copy_run(finished, tmp_path / "run")
    assert truss_train.main(["--resume", str(run), "--device", "nonsense", "--case", "99"]) == 2
    assert "takes only --iterations and --quiet; got --case, --device" in one_error_line(capsys)
    assert truss_train.main(["--resume", str(run), "--iterations", "1"]) == 2
    assert "--iterations 1: the run has done 2 iterations already" in one_error_line(capsys)
    assert truss_train.main(["--resume", str(run), "--iterations", "3", "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "iterations 3..3" in printed and not [ln for ln in printed.splitlines() if ln.startswith("it ")]
    assert torch.load(run / "checkpoint_latest.pt", weights_only=False)["iter"] == 3
    assert [r.split(",")[0] for r in (run / "history.csv").read_text().splitlines()[1:]] == ["1", "2", "3"]
    assert json.loads((run / "run.json").read_text())["args"]["iterations"] == 3


def test_resume_from_another_directory_with_relative_case_file_and_init_from(finished, tmp_path, monkeypatch):
    start = tmp_path / "start"
    start.mkdir()
    (start / "mine.toml").write_text(CASE3)
    (start / "init.pt").write_bytes((finished / "model_best.pt").read_bytes())
    monkeypatch.chdir(start)
    argv = [
        "--case-file",
        "mine.toml",
        "--init-from",
        "init.pt",
        "--num-envs",
        "4",
        "--steps-per-env",
        "4",
        "--iterations",
        "1",
        "--out",
        "run",
        "--quiet",
    ]
    assert truss_train.main(argv) == 0
    saved = json.loads((start / "run" / "run.json").read_text())["args"]
    assert saved["case_file"] == str(start / "mine.toml") and saved["init_from"] == str(start / "init.pt")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    (start / "init.pt").unlink()  # the checkpoint holds every weight: --init-from is not read again
    assert truss_train.main(["--resume", str(start / "run"), "--iterations", "2", "--quiet"]) == 0
    assert json.loads((start / "run" / "summary.json").read_text())["iterations"] == 2


def damage(run, kind):
    ckpt, record = run / "checkpoint_latest.pt", run / "run.json"
    if kind == "truncated checkpoint":
        ckpt.write_bytes(ckpt.read_bytes()[:5000])
        return ckpt
    if kind == "empty checkpoint":
        ckpt.write_bytes(b"")
        return ckpt
    if kind == "checkpoint of another kind":
        torch.save({"actor_state_dict": {}, "critic_state_dict": {}}, ckpt)
        return ckpt
    data = json.loads(record.read_text())
    if kind == "run.json missing a key":
        del data["settings"]
        record.write_text(json.dumps(data))
    elif kind == "run.json missing an argument":
        del data["args"]["num_envs"]
        record.write_text(json.dumps(data))
    elif kind == "run.json with a wrong type":
        data["args"]["num_envs"] = "many"
        record.write_text(json.dumps(data))
    elif kind == "run.json with a bad case value":
        data["case"]["reward"]["scale"] = 1e308
        record.write_text(json.dumps(data))
    elif kind == "malformed run.json":
        record.write_text(record.read_text()[:-40])
    elif kind == "run.json a list":
        record.write_text("[]")
    elif kind == "binary run.json":
        record.write_bytes(b"\xff\xfe\x00{" + os.urandom(64))
    elif kind == "UTF-16 history.csv":  # a log saved by an editor: named, not "'utf-8' codec can't decode"
        history = run / "history.csv"
        history.write_text(history.read_text(), encoding="utf-16")
        return history
    return record


@pytest.mark.parametrize(
    "kind",
    [
        "truncated checkpoint",
        "empty checkpoint",
        "checkpoint of another kind",
        "run.json missing a key",
        "run.json missing an argument",
        "run.json with a wrong type",
        "run.json with a bad case value",
        "malformed run.json",
        "run.json a list",
        "binary run.json",
        "UTF-16 history.csv",
    ],
)
def test_resume_names_the_damaged_file_in_one_line_and_changes_nothing(finished, tmp_path, capsys, kind):
    run = copy_run(finished, tmp_path / "run")
    bad = damage(run, kind)
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    assert truss_train.main(["--resume", str(run)]) == 2
    assert str(bad) in one_error_line(capsys)
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before


@pytest.mark.parametrize(
    "content",
    [
        b"\x00\x01\x02binary\xff\xfe",
        "[case]\nnumber = 3\n".encode("utf-16"),
        "[case]\nnumber = 3\n".encode("utf-16-le"),
    ],
    ids=["binary", "utf16", "utf16le"],
)
def test_a_binary_or_utf16_case_file_is_named_in_one_line(tmp_path, capsys, content):
    path = tmp_path / "case.toml"
    path.write_bytes(content)
    assert truss_train.main(["--case-file", str(path), "--num-envs", "4", "--out", str(tmp_path / "r")]) == 2
    line = one_error_line(capsys)
    assert str(path) in line and "codec" not in line.split(str(path))[0]
    assert not (tmp_path / "r").exists()


def test_a_case_file_with_a_byte_order_mark_loads(tmp_path):
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + CASE3.encode())
    from envs.cases import load_case_file

    assert load_case_file(path).reward == load_case(3).reward


# --- 14. a normal CPU run prints its progress and its table, nothing else ---------------------------
def test_a_cpu_run_prints_no_library_noise(tmp_path):
    out = tmp_path / "run"
    done = subprocess.run(
        train_cmd(*TINY, "--iterations", "2", "--out", str(out)),
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert done.stderr == "", done.stderr
    lines = done.stdout.strip().splitlines()
    assert (
        lines[0].startswith("case 3: 4 envs on cpu") and lines[1].startswith("it 1/2") and lines[2].startswith("it 2/2")
    )
    assert lines[3] == "the success criterion was not met" and lines[4].startswith("best policy (iteration")
    assert (out / "exported" / "policy.onnx").is_file()


@pytest.mark.parametrize(
    "extra,saved_at",
    [
        ([], [3]),
        (["--set", "runner.save_interval=1"], [1, 2, 3]),
        (["--set", "runner.save_interval=1", "--checkpoint-interval", "2"], [2, 3]),
    ],
)
def test_save_interval_of_train_toml_sets_the_checkpoint_interval(tmp_path, monkeypatch, extra, saved_at):
    saved = []
    original = Trainer.save_latest
    monkeypatch.setattr(
        Trainer,
        "save_latest",
        lambda self: saved.append(self.runner.current_learning_iteration) or original(self),
    )
    assert truss_train.main(TINY + ["--iterations", "3", "--out", str(tmp_path / "r"), "--quiet"] + extra) == 0
    assert saved == saved_at
