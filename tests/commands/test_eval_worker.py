"""The evaluation after each iteration in a worker process (train/ppo/evaluation_worker.py): the same
run as evaluating in the trainer, its errors raised in the trainer, and no process left behind."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from envs.cases import load_case
from kernels.configfile import ASSETS_DIR
from kernels.geometry import load_section
from train.commands import truss_train
from train.ppo.evaluation_worker import EvaluationWorker
from train.structures.base import EvalContext
from train.structures.section import SECTION, SectionTraining

WORKER = ["--set", "runner.eval_worker_iterations=1"]  # every run evaluates in a worker
IN_TRAINER = ["--set", "runner.eval_worker_iterations=0"]
BASE = ["--case", "3", "--num-envs", "64", "--steps-per-env", "8", "--seed", "2", "--checkpoint-interval", "4"]


def history_rows(out: Path) -> list[dict]:
    """history.csv without its one timing column."""
    lines = (out / "history.csv").read_text().splitlines()
    names = lines[0].split(",")
    return [{k: v for k, v in zip(names, ln.split(",")) if k != "train_time_s"} for ln in lines[1:]]


def actor(path: Path) -> dict:
    return torch.load(path, weights_only=False)["actor_state_dict"]


def same_state(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def children(pid: int) -> list[int]:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(p) for p in path.read_text().split()] if path.exists() else []


def ended(pid: int) -> bool:
    """Gone, or a zombie nobody has reaped yet (a container's init may not)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except (FileNotFoundError, ProcessLookupError):
        return True


def wait_until(condition, timeout_s: float) -> bool:
    t0 = time.time()
    while time.time() - t0 < timeout_s:
        if condition():
            return True
        time.sleep(0.05)
    return condition()


@pytest.fixture(scope="module")
def in_trainer(tmp_path_factory):
    out = tmp_path_factory.mktemp("inline") / "run"
    assert truss_train.main(BASE + ["--iterations", "10", "--out", str(out), "--quiet"] + IN_TRAINER) == 0
    return out


def without_clock(record):
    """A summary record without the wall-clock times (the one thing a worker may change)."""
    if isinstance(record, dict):
        return {k: without_clock(v) for k, v in record.items() if k != "wall_clock_s"}
    return record


def test_a_run_evaluated_in_the_worker_is_the_run_evaluated_in_the_trainer(in_trainer, tmp_path):
    out = tmp_path / "worker"
    assert truss_train.main(BASE + ["--iterations", "10", "--out", str(out), "--quiet"] + WORKER) == 0
    assert history_rows(out) == history_rows(in_trainer)  # every iteration's verdict, in order
    a, b = (json.loads((d / "summary.json").read_text()) for d in (out, in_trainer))
    for key in ("iterations", "best", "first_deadline", "initial_evaluation", "test"):
        assert json.dumps(without_clock(a[key]), sort_keys=True) == json.dumps(without_clock(b[key]), sort_keys=True)
    # the best policy was saved from its own iteration, not from the one training when its verdict came
    assert same_state(actor(out / "model_best.pt"), actor(in_trainer / "model_best.pt"))
    assert same_state(actor(out / "checkpoint_latest.pt"), actor(in_trainer / "checkpoint_latest.pt"))


RING = ["--structure", "ring", "--sections", "6", "--case", "3", "--num-envs", "8", "--steps-per-env", "8"]


@pytest.mark.parametrize("kind", ["section policy on the ring", "ring controller"])
def test_the_ring_structures_evaluate_in_the_worker_as_in_the_trainer(tmp_path, kind):
    """The ring's specs (the section actor on the ring, a design's whole-ring controller with its
    ensemble of rings) travel to the worker and judge as they do in the trainer."""
    extra = (
        ["--ring-control", str(ASSETS_DIR / "ring-control" / "m2-capstan.toml")] if kind == "ring controller" else []
    )
    runs = {}
    for name, where in (("worker", WORKER), ("trainer", IN_TRAINER)):
        runs[name] = tmp_path / name
        argv = RING + extra + ["--iterations", "3", "--seed", "4", "--out", str(runs[name]), "--quiet"] + where
        assert truss_train.main(argv) == 0
    assert history_rows(runs["worker"]) == history_rows(runs["trainer"])
    a, b = (json.loads((runs[n] / "summary.json").read_text()) for n in ("worker", "trainer"))
    assert json.dumps(without_clock(a["best"]), sort_keys=True) == json.dumps(without_clock(b["best"]), sort_keys=True)
    assert same_state(actor(runs["worker"] / "model_best.pt"), actor(runs["trainer"] / "model_best.pt"))


class SuccessAtScore(SectionTraining):
    """The section's training with success declared at a score: a verdict that is a function of
    the policy, as the real one is, but reached within a few iterations."""

    def __init__(self, success_score: float):
        self.success_score = success_score

    def judge(self, ctx, deployments):
        verdict = super().judge(ctx, deployments)
        return {**verdict, "success": verdict["score"] <= self.success_score}


def importable_here(monkeypatch, cls) -> None:
    """Let the worker process import `cls` by its module name, as pytest imported it."""
    module = sys.modules[cls.__module__]
    root = Path(module.__file__).resolve().parents[cls.__module__.count(".")]
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")]))


@pytest.mark.parametrize("where,late", [(WORKER, 1), (IN_TRAINER, 0)])
def test_until_success_stops_one_iteration_after_the_verdict_that_the_worker_sends(
    in_trainer, tmp_path, monkeypatch, where, late
):
    """Iteration k's verdict arrives while k + 1 trains: the run stops after k + 1, always (not
    whenever the answer happens to come), and the first success is k's."""
    scores = [float(r["eval_score"]) for r in history_rows(in_trainer)]
    k = next(i for i in range(2, len(scores)) if scores[i - 1] < min(scores[: i - 1]))  # a new best, 1-based
    importable_here(monkeypatch, SuccessAtScore)
    monkeypatch.setattr(SECTION, "training", lambda args, run_settings: SuccessAtScore(scores[k - 1]))
    out = tmp_path / "until"
    assert truss_train.main(BASE + ["--iterations", "10", "--out", str(out), "--quiet", "--until-success"] + where) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["first_success"]["iteration"] == k
    assert summary["iterations"] == k + late
    unjudged = lambda rows: [{c: v for c, v in r.items() if c != "eval_success"} for r in rows]  # noqa: E731
    assert unjudged(history_rows(out)) == unjudged(history_rows(in_trainer))[: k + late]


def test_the_worker_answers_as_the_trainer_would_and_raises_its_errors():
    spec, case = SectionTraining(), load_case(3)
    ctx = EvalContext(case, load_section(), (0.001,))
    torch.manual_seed(0)
    policy = torch.nn.Sequential(torch.nn.Linear(2, 1), torch.nn.Sigmoid()).eval()
    worker = EvaluationWorker(spec, ctx)
    try:
        worker.submit(policy, [0.001, 0.0015])
        worker.submit(torch.nn.Identity(), [0.001])  # two outputs for one command: it raises
        worker.submit(policy, [0.0005])
        assert worker.outstanding == 3
        here = spec.run_evaluation(ctx, policy, [0.001, 0.0015])
        assert json.dumps(worker.result()[1], sort_keys=True) == json.dumps(here, sort_keys=True)
        with pytest.raises(RuntimeError) as raised:
            worker.result()
        with pytest.raises(RuntimeError) as expected:
            spec.run_evaluation(ctx, torch.nn.Identity(), [0.001])
        assert str(raised.value) == str(expected.value)
        later = spec.run_evaluation(ctx, policy, [0.0005])
        assert json.dumps(worker.result()[1], sort_keys=True) == json.dumps(later, sort_keys=True)
        assert worker.outstanding == 0
    finally:
        worker.close()
    assert worker._process.poll() is not None


def run_with_worker(out: Path, iterations: int):
    cmd = [
        sys.executable,
        "-m",
        "train.commands.truss_train",
        *BASE,
        "--iterations",
        str(iterations),
        "--out",
        str(out),
    ] + WORKER
    return subprocess.Popen(  # a process group of its own, as a terminal's foreground job has
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        process_group=0,
    )


def wait_for_line(proc, prefix: str, timeout_s: float = 120.0) -> None:
    t0 = time.time()
    for line in proc.stdout:
        if line.startswith(prefix):
            return
        assert time.time() - t0 < timeout_s, "training made no progress"
    raise AssertionError(f"no line {prefix!r}")


def test_a_killed_trainer_leaves_no_worker_behind(tmp_path):
    proc = run_with_worker(tmp_path / "run", 500)
    try:
        wait_for_line(proc, "it 3/")
        workers = children(proc.pid)
        assert len(workers) == 1
        proc.kill()  # kill -9: no chance to end the worker itself
        proc.wait()
        assert wait_until(lambda: ended(workers[0]), 30.0), "the worker outlived its trainer"
    finally:
        proc.kill()
        proc.communicate()


def test_a_ctrl_c_stops_at_a_safe_point_and_resume_ends_with_the_uninterrupted_run(tmp_path):
    """A terminal's Ctrl-C goes to the trainer's process group; the worker has a session of its
    own, so it cannot die first and leave the trainer waiting. The checkpoint holds every
    iteration's verdict up to it, and --resume (with a worker again) ends where a run never
    interrupted, evaluating in the trainer, ends."""
    reference = tmp_path / "reference"
    assert truss_train.main(BASE + ["--iterations", "20", "--out", str(reference), "--quiet"] + IN_TRAINER) == 0
    out = tmp_path / "run"
    proc = run_with_worker(out, 20)
    try:
        wait_for_line(proc, "it 3/")
        (worker,) = children(proc.pid)
        os.killpg(os.getpgid(proc.pid), signal.SIGINT)
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 130, err
        lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
        assert len(lines) == 1 and "--resume" in lines[0], err
        assert "Traceback" not in err
        assert wait_until(lambda: ended(worker), 30.0)
    finally:
        proc.kill()
    saved = torch.load(out / "checkpoint_latest.pt", weights_only=False)
    assert 3 <= saved["iter"] < 20
    rows = history_rows(out)
    assert [int(r["iteration"]) for r in rows] == list(range(1, saved["iter"] + 1))  # nothing left pending
    resumed = subprocess.run(
        [sys.executable, "-m", "train.commands.truss_train", "--resume", str(out), "--quiet"],
        capture_output=True,
        text=True,
    )
    assert resumed.returncode == 0, resumed.stderr
    assert history_rows(out) == history_rows(reference)
    assert same_state(actor(out / "model_best.pt"), actor(reference / "model_best.pt"))
    assert same_state(actor(out / "checkpoint_latest.pt"), actor(reference / "checkpoint_latest.pt"))


def test_a_worker_that_dies_is_replaced_by_evaluating_in_the_trainer(in_trainer, tmp_path):
    out = tmp_path / "run"
    proc = run_with_worker(out, 10)
    try:
        wait_for_line(proc, "it 2/")
        (worker,) = children(proc.pid)
        os.kill(worker, signal.SIGKILL)
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
        warnings = [ln for ln in err.splitlines() if "evaluation worker" in ln]
        assert len(warnings) == 1 and warnings[0].startswith("warning:"), err
        assert history_rows(out) == history_rows(in_trainer)
    finally:
        proc.kill()
