"""The deterministic evaluations of a training run in a CPU process of their own.

The evaluation after each iteration is a few envs stepped through one whole episode on the CPU
(envs.evaluate.run_episodes): hundreds of small steps whose cost, run in the training process,
adds to every iteration. In a worker process it runs while the next iteration trains (on the
GPU, or on the CPU's other core). The worker gets the structure's evaluation (picklable: the
Training spec and its EvalContext) once, then one policy at a time, and answers each with the
verdict the trainer would have computed itself: the same numbers, one iteration later (an
evaluation that raises is raised again in the trainer).

Signals are the training process's business: the worker runs in a session of its own (a Ctrl-C
at the terminal does not reach it) and ends when the trainer closes its socket or is gone.
"""

from __future__ import annotations

import io
import os
import socket
import subprocess
import sys
from collections import deque
from multiprocessing.connection import Connection
from pathlib import Path

# the worker imports the trainer's packages from where the trainer has them
_ROOT = Path(__file__).resolve().parents[2]

# how often a wait for an answer checks that the worker is still alive [s]
_POLL_S = 1.0


class EvaluationError(RuntimeError):
    """The worker died, or its evaluation raised an exception that could not be sent back."""


def pack_policy(policy) -> bytes:
    """A CPU policy module as bytes (the state at this moment: later updates do not reach it)."""
    import torch

    buffer = io.BytesIO()
    torch.save(policy, buffer)
    return buffer.getvalue()


def unpack_policy(data: bytes):
    import torch

    return torch.load(io.BytesIO(data), weights_only=False)


def _serve(conn) -> None:
    """The worker's loop: the (spec, ctx) first, then (policy bytes, frictions) in, ("ok",
    verdict) or ("error", exception) out; it ends at None or when the trainer is gone."""
    import torch

    from train.cli import init_warp
    from train.ppo.checkpoints import first_line

    torch.set_num_threads(1)  # the trainer's own threads keep the other cores
    try:
        spec, ctx = conn.recv()
    except (EOFError, OSError):
        return
    init_warp()
    conn.send(("ready", None))
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):  # the trainer is gone
            return
        if job is None:
            return
        try:
            policy, frictions = unpack_policy(job[0]), job[1]
            answer = ("ok", spec.run_evaluation(ctx, policy, frictions))
        except Exception as err:  # noqa: BLE001 (raised again in the trainer, as if it had run there)
            answer = ("error", err)
        try:
            conn.send(answer)
        except (BrokenPipeError, OSError):
            return
        except Exception:  # noqa: BLE001 (an exception that does not pickle: its line instead)
            conn.send(("error", EvaluationError(f"{type(answer[1]).__name__}: {first_line(answer[1])}")))


class EvaluationWorker:
    """A process that runs `spec.run_evaluation(ctx, policy, frictions)` for the trainer, in the
    order submitted; `result()` gives the oldest outstanding answer."""

    def __init__(self, spec, ctx):
        # a fresh interpreter running this module (not multiprocessing's spawn, which would run
        # the caller's main script again), in a session of its own: a Ctrl-C at the terminal
        # reaches the trainer alone, which stops at a safe point and ends the worker
        ours, theirs = socket.socketpair()
        env = {
            **os.environ,
            "PYTHONPATH": os.pathsep.join(filter(None, [str(_ROOT), os.environ.get("PYTHONPATH")])),
            "CUDA_VISIBLE_DEVICES": "",  # the evaluation runs on the CPU: no CUDA context, no GPU memory
        }
        self._process = subprocess.Popen(
            [sys.executable, "-m", "train.ppo.evaluation_worker", str(theirs.fileno())],
            pass_fds=(theirs.fileno(),),
            start_new_session=True,
            env=env,
        )
        theirs.close()
        self._conn = Connection(ours.detach())
        self._conn.send((spec, ctx))
        self._outstanding = deque()
        self._ready = False

    @property
    def ready(self) -> bool:
        """Whether the worker has started (imports, Warp) and takes evaluations; never waits."""
        if not self._ready and self._conn.poll(0):
            self._receive()
            self._ready = True
        return self._ready

    @property
    def outstanding(self) -> int:
        return len(self._outstanding)

    def submit(self, policy, frictions, tag=None) -> None:
        """Evaluate `policy` (a module, or pack_policy's bytes of one) at `frictions`."""
        packed = policy if isinstance(policy, bytes) else pack_policy(policy)
        self._conn.send((packed, [float(c) for c in frictions]))
        self._outstanding.append(tag)

    def result(self):
        """(tag, verdict) of the oldest submission, waiting for it."""
        if not self._outstanding:
            raise EvaluationError("no evaluation is outstanding")
        if not self._ready:  # submitted before it was known to be ready: the "ready" comes first
            self._receive()
            self._ready = True
        status, value = self._receive()
        tag = self._outstanding.popleft()
        if status != "ok":
            raise value
        return tag, value

    def _receive(self):
        while not self._conn.poll(_POLL_S):
            if self._process.poll() is not None:
                raise EvaluationError(f"the evaluation worker died (exit code {self._process.returncode})")
        try:
            return self._conn.recv()
        except (EOFError, OSError):
            raise EvaluationError("the evaluation worker died") from None

    def close(self) -> None:
        """End the worker at once (it holds nothing worth waiting for; outstanding answers are
        dropped)."""
        self._conn.close()
        self._process.kill()
        self._process.wait()
        self._outstanding.clear()


if __name__ == "__main__":
    _serve(Connection(int(sys.argv[1])))
