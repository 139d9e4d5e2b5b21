"""Nothing a user does may cost results: interruption and resume, kill -9, determinism, NaNs."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from train.commands import truss_train
from train.ppo.trainer import Trainer
from train.structures.section import SECTION

BASE = ["--case", "3", "--num-envs", "64", "--steps-per-env", "8", "--seed", "5", "--checkpoint-interval", "2"]


def train_cmd(out, iterations, *extra):
    return [
        sys.executable,
        "-m",
        "train.commands.truss_train",
        *BASE,
        "--iterations",
        str(iterations),
        "--out",
        str(out),
        *extra,
    ]


def actor_state(path):
    return torch.load(path, weights_only=False)["actor_state_dict"]


def assert_same_state(a, b):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "run"
    assert truss_train.main(BASE + ["--iterations", "12", "--out", str(out), "--quiet"]) == 0
    return out


def test_same_seed_same_command_same_policy_bitwise(uninterrupted, tmp_path):
    """On the CPU every step is deterministic: the same seed gives the same bits."""
    assert truss_train.main(BASE + ["--iterations", "12", "--out", str(tmp_path / "again"), "--quiet"]) == 0
    assert_same_state(
        actor_state(uninterrupted / "checkpoint_latest.pt"), actor_state(tmp_path / "again" / "checkpoint_latest.pt")
    )


def wait_for_iteration(proc, n, timeout_s=120):
    """Read progress lines until iteration n has finished."""
    t0 = time.time()
    for line in proc.stdout:
        if line.startswith(f"it {n}/"):
            return
        assert time.time() - t0 < timeout_s, "training made no progress"
    raise AssertionError("training ended before the iteration was reached")


# SIGTERM's own stop (143, what it saves) is checked in test_train_robustness and test_fuzz_train
@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), pytest.param(signal.SIGTERM, 143, marks=pytest.mark.slow)])
def test_signal_then_resume_ends_with_the_uninterrupted_policy(uninterrupted, tmp_path, sig, code):
    out = tmp_path / "run"
    proc = subprocess.Popen(
        train_cmd(out, 12),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    wait_for_iteration(proc, 5)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == code
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "interrupted" in lines[0] and "--resume" in lines[0], err
    stopped = torch.load(out / "checkpoint_latest.pt", weights_only=False)["iter"]
    assert 5 <= stopped < 12
    # TensorBoard's event file was closed and reads back
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(out))
    events.Reload()
    assert len(events.Scalars("Loss/learning_rate")) == stopped
    resumed = subprocess.run(
        [sys.executable, "-m", "train.commands.truss_train", "--resume", str(out), "--quiet"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert resumed.returncode == 0, resumed.stderr
    assert torch.load(out / "checkpoint_latest.pt", weights_only=False)["iter"] == 12
    assert_same_state(actor_state(uninterrupted / "checkpoint_latest.pt"), actor_state(out / "checkpoint_latest.pt"))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["iterations"] == 12 and (out / "exported" / "policy.pt").is_file()


def test_kill_9_loses_at_most_the_iterations_since_the_last_checkpoint(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen(
        train_cmd(out, 24),
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    wait_for_iteration(proc, 7)
    proc.kill()
    proc.wait()
    saved = torch.load(out / "checkpoint_latest.pt", weights_only=False)  # never a torn file
    assert saved["iter"] >= 7 - 2  # --checkpoint-interval 2
    resumed = subprocess.run(
        [sys.executable, "-m", "train.commands.truss_train", "--resume", str(out), "--quiet"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert resumed.returncode == 0, resumed.stderr
    rows = (out / "history.csv").read_text().splitlines()[1:]
    assert [int(r.split(",")[0]) for r in rows] == list(range(1, 25))


def test_a_nan_stops_the_run_naming_env_step_and_value(tmp_path, capsys):
    args = truss_train.build_parser().parse_args(BASE + ["--iterations", "3", "--out", str(tmp_path / "r"), "--quiet"])
    trainer = Trainer(SECTION, args)
    trainer.env.friction[5] = float("nan")  # a corrupt per-env parameter turns env 5's state into NaN
    with pytest.raises(ValueError, match=r"non-finite .* in env 5 at iteration 0, step 0"):
        trainer.run(3)
