"""torchrun: one process per GPU in production; here 2 CPU processes over gloo, the same code path."""

import json
import os
import re
import shutil
import subprocess

import pytest

TORCHRUN = shutil.which("torchrun")


@pytest.mark.skipif(TORCHRUN is None, reason="torchrun not on PATH")
@pytest.mark.parametrize("worker", [0, 1], ids=["evaluated by rank 0", "evaluated by rank 0's worker"])
def test_two_process_run_keeps_ranks_identical_and_only_rank_0_writes(tmp_path, worker):
    out = tmp_path / "run"
    cmd = [
        TORCHRUN,
        "--nproc_per_node=2",
        f"--master_port={29517 + worker}",
        "-m",
        "train.commands.truss_train",
        "--case",
        "3",
        "--num-envs",
        "32",
        "--iterations",
        "4",
        "--steps-per-env",
        "8",
        "--out",
        str(out),
        "--quiet",
        "--set",
        f"runner.eval_worker_iterations={worker}",
    ]
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    found = re.findall(r"rank (\d)/2: parameters (\w+) at the (start|end)", done.stdout)
    digests = {(rank, when): digest for rank, digest, when in found}
    assert len(digests) == 4, done.stdout
    assert digests[("0", "start")] == digests[("1", "start")]
    assert digests[("0", "end")] == digests[("1", "end")]
    assert digests[("0", "start")] != digests[("0", "end")], "training changed the parameters"
    assert len(list(out.glob("events.out.tfevents.*"))) == 1, "one TensorBoard writer: rank 0's"
    assert done.stdout.count("it 4/4") == 0  # --quiet
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"], "rank 1 writes nothing anywhere"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["env_steps"] == 2 * 32 * 8 * 4  # both processes' envs count
