"""Property-based, truss-train end to end: absurd-but-finite numbers, damaged run files, concurrent
claims of a run directory, and signals at any point of a run.

The property everywhere: the command either trains (and leaves a complete run), or refuses in one
`error: ...` line with exit status 2 (130/143 for a signal), never a traceback; a run that ends
before its first checkpoint leaves no directory, one that ends after it can be resumed.
"""

import contextlib
import io
import json
import os
import shutil
import signal
import threading

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from train.cli import UsageError
from train.commands import truss_train
from train.ppo.rundir import RunDir
from train.ppo.trainer import Trainer

FEW = settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
TINY = ["--case", "3", "--num-envs", "4", "--steps-per-env", "4", "--seed", "1"]
CASE3 = open(truss_train.Path(__file__).resolve().parents[2] / "assets" / "cases" / "case3.toml").read()


def run_cli(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = truss_train.main(argv)
        except SystemExit as stop:  # argparse's usage errors, and a signal's stop (130, 143)
            code = stop.code
    return code, out.getvalue(), err.getvalue()


def error_lines(err):
    assert "Traceback" not in err, err
    return [ln for ln in err.strip().splitlines() if "error:" in ln]


def assert_complete_or_resumable(out):
    """A run directory is complete, resumable (a checkpoint), or not there at all."""
    if not out.exists():
        return
    names = {p.name for p in out.iterdir()}
    assert "checkpoint_latest.pt" in names, f"a dead end: {sorted(names)}"
    assert not [n for n in names if n.startswith(".exported")], "a half-written export"


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("finished") / "run"
    assert truss_train.main(TINY + ["--iterations", "2", "--out", str(out), "--quiet"]) == 0
    return out


# --- absurd but finite numbers -------------------------------------------------------------------
absurd = st.sampled_from(
    [
        "1e308",
        "-1e308",
        "1e-308",
        "5e-324",
        "1e30",
        "-1e30",
        "1e-30",
        "0",
        "-0.0",
        str(2**63),
        str(2**64 + 1),
        str(-(2**63)),
        "3",
        "1",
    ]
)
flags = st.sampled_from(
    [
        "--friction-nms",
        "--control-weight",
        "--seed",
        "--num-envs",
        "--steps-per-env",
        "--iterations",
        "--checkpoint-interval",
        "--friction-curriculum",
    ]
)
set_keys = st.sampled_from(
    [
        "ppo.learning_rate",
        "ppo.desired_kl",
        "ppo.num_learning_epochs",
        "ppo.num_mini_batches",
        "ppo.clip_param",
        "ppo.gamma",
        "ppo.lam",
        "ppo.entropy_coef",
        "ppo.value_loss_coef",
        "ppo.max_grad_norm",
        "runner.num_steps_per_env",
        "runner.eval_interval",
        "runner.eval_worker_iterations",
        "runner.save_interval",
        "curriculum.low_nms",
        "curriculum.high_nms",
        "curriculum.widen_iterations",
    ]
)
case_keys = st.sampled_from(
    [
        ("scale = 0.1", "scale"),
        ("r1 = 1.0", "r1"),
        ("r2 = 1.0", "r2"),
        ("friction_nms = 0.001", "friction_nms"),
        ("std_scale = 0.1", "std_scale"),
        ("mean_scale = 0.5", "mean_scale"),
        ("t_switch_s = 8.0", "t_switch_s"),
    ]
)


def argv_with(base, flag, value):
    argv = list(base)
    if flag in argv:
        i = argv.index(flag)
        del argv[i : i + 2]
    if flag == "--friction-curriculum":
        value = f"0,{value}"
    return argv + [flag, value]


@FEW
@given(flag=flags, value=absurd)
def test_absurd_flag_values_train_or_are_refused_in_one_line(tmp_path_factory, flag, value):
    d = tmp_path_factory.mktemp("flag")
    argv = argv_with(TINY + ["--iterations", "1", "--out", str(d / "run"), "--quiet"], flag, value)
    if flag == "--iterations" and value.isdigit() and 1 <= int(value) <= 10**7:
        argv = argv_with(argv, flag, "1")  # a valid count of iterations is only a long run
    code, _, err = run_cli(argv)
    lines = error_lines(err)
    if code == 0:
        summary = json.loads((d / "run" / "summary.json").read_text())
        assert summary["iterations"] >= 1 and (d / "run" / "exported" / "policy.pt").is_file()
    else:
        assert code == 2 and len(lines) == 1, err
        assert_complete_or_resumable(d / "run")


@FEW
@given(key=set_keys, value=absurd)
def test_absurd_training_settings_train_or_are_refused_naming_the_key(tmp_path_factory, key, value):
    d = tmp_path_factory.mktemp("set")
    code, _, err = run_cli(TINY + ["--iterations", "1", "--out", str(d / "run"), "--quiet", "--set", f"{key}={value}"])
    lines = error_lines(err)
    if code != 0:
        assert code == 2 and len(lines) == 1, err
        assert key in lines[0] or "non-finite" in lines[0] or "num_mini_batches" in lines[0], lines[0]
        assert_complete_or_resumable(d / "run")


@FEW
@given(key=case_keys, value=absurd)
def test_absurd_case_values_train_or_are_refused_naming_the_file_and_key(tmp_path_factory, key, value):
    (old, name) = key
    d = tmp_path_factory.mktemp("case")
    path = d / "case.toml"
    path.write_text(CASE3.replace(old, f"{name} = {float(value)!r}"))
    code, _, err = run_cli(
        [
            "--case-file",
            str(path),
            "--num-envs",
            "4",
            "--steps-per-env",
            "4",
            "--iterations",
            "1",
            "--out",
            str(d / "run"),
            "--quiet",
        ]
    )
    lines = error_lines(err)
    if code != 0:
        assert code == 2 and len(lines) == 1, err
        assert (str(path) in lines[0] and name in lines[0]) or "non-finite" in lines[0], lines[0]
        assert_complete_or_resumable(d / "run")


# --- damaged run files ---------------------------------------------------------------------------
@FEW
@given(cut=st.floats(0.0, 1.0), flips=st.lists(st.tuples(st.floats(0.0, 1.0), st.integers(1, 255)), max_size=4))
def test_a_damaged_checkpoint_resumes_or_is_named_in_one_line(finished, tmp_path_factory, cut, flips):
    run = tmp_path_factory.mktemp("ckpt") / "run"
    shutil.copytree(finished, run)
    ckpt = run / "checkpoint_latest.pt"
    data = bytearray(ckpt.read_bytes())
    for where, xor in flips:
        data[min(int(where * len(data)), len(data) - 1)] ^= xor
    ckpt.write_bytes(bytes(data[: max(int(cut * len(data)), 0)] if cut < 0.999 else data))
    code, _, err = run_cli(["--resume", str(run), "--quiet"])
    lines = error_lines(err)
    if code != 0:
        assert code == 2 and len(lines) == 1, err
    assert (run / "run.json").is_file(), "a refused resume keeps the run"


json_values = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**70), 2**70),
    st.floats(allow_nan=False),
    st.text(max_size=5),
    st.lists(st.integers(0, 3), max_size=2),
    st.just({}),
)


def paths_of(record, prefix=()):
    for key, value in record.items():
        yield prefix + (key,)
        if isinstance(value, dict) and prefix[:1] != ("rsl_rl",):
            yield from paths_of(value, prefix + (key,))


@FEW
@given(data=st.data())
def test_a_tampered_run_json_resumes_or_is_refused_in_one_line(finished, tmp_path_factory, data):
    run = tmp_path_factory.mktemp("record") / "run"
    shutil.copytree(finished, run)
    record = json.loads((run / "run.json").read_text())
    path = data.draw(st.sampled_from(sorted(paths_of(record))))
    parent = record
    for key in path[:-1]:
        parent = parent[key]
    if data.draw(st.booleans()):
        del parent[path[-1]]
    else:
        parent[path[-1]] = data.draw(json_values)
    (run / "run.json").write_text(json.dumps(record))
    code, _, err = run_cli(["--resume", str(run), "--quiet"])
    lines = error_lines(err)
    if code != 0:
        assert code == 2 and len(lines) == 1, err


@FEW
@given(data=st.binary(max_size=200), encoding=st.sampled_from([None, "utf-16", "utf-32"]))
def test_any_case_file_bytes_are_read_or_named_in_one_line(tmp_path_factory, data, encoding):
    d = tmp_path_factory.mktemp("bytes")
    path = d / "case.toml"
    path.write_bytes(CASE3.encode(encoding) if encoding and not data else data)
    code, _, err = run_cli(["--case-file", str(path), "--num-envs", "4", "--out", str(d / "run")])
    lines = error_lines(err)
    assert code == 2 and len(lines) == 1 and str(path) in lines[0], err
    assert not (d / "run").exists()


# --- concurrent claims ---------------------------------------------------------------------------
@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(n=st.integers(2, 6), with_out=st.booleans())
def test_concurrent_claims_never_share_a_directory(tmp_path_factory, n, with_out):
    d = tmp_path_factory.mktemp("claims")
    target = d / "runs" / "case3-20261216-120000"
    barrier, claims, refusals = threading.Barrier(n), [], []

    def claim():
        barrier.wait()
        try:
            claims.append(RunDir.claim(target if with_out else None, target, fresh=True))
        except UsageError as err:
            refusals.append(str(err))

    threads = [threading.Thread(target=claim) for _ in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    try:
        paths = [c.path for c in claims]
        assert len(set(paths)) == len(paths)
        if with_out:
            assert len(claims) == 1 and len(refusals) == n - 1
            assert all("in use by another truss-train" in r or "not empty" in r for r in refusals), refusals
        else:
            assert len(claims) == n and not refusals
    finally:
        for c in claims:
            c.release()


# --- a signal at any point -------------------------------------------------------------------------
@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    where=st.sampled_from(
        [
            ("make_env", 1),
            ("evaluate_current", 1),
            ("evaluate_current", 2),
            ("evaluate_current", 3),
            ("save_latest", 1),
            ("export", 1),
        ]
    ),
    sig=st.sampled_from([signal.SIGINT, signal.SIGTERM]),
)
def test_a_signal_anywhere_leaves_nothing_or_a_resumable_run(tmp_path_factory, where, sig):
    name, nth = where
    out = tmp_path_factory.mktemp("signal") / "run"
    original = getattr(Trainer, name)
    calls = []

    def wrapped(self, *a, **k):
        calls.append(1)
        if len(calls) == nth:
            os.kill(os.getpid(), sig)
        return original(self, *a, **k)

    mp = pytest.MonkeyPatch()
    mp.setattr(Trainer, name, wrapped)
    try:
        code, _, err = run_cli(TINY + ["--iterations", "2", "--out", str(out), "--quiet"])
    finally:
        mp.undo()
    lines = error_lines(err)
    assert code == (130 if sig == signal.SIGINT else 143) and len(lines) == 1, err
    assert_complete_or_resumable(out)
    if out.exists():
        assert f"--resume {out}" in lines[0]
        assert truss_train.main(["--resume", str(out), "--quiet"]) == 0
        assert torch.load(out / "checkpoint_latest.pt", weights_only=False)["iter"] == 2
        assert (out / "exported" / "policy.pt").is_file() and (out / "summary.json").is_file()
    else:
        assert "nothing" in lines[0]
