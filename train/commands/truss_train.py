"""truss-train: PPO training of a structure's controller (the section or the ring).

The command line and its checks are train/ppo/run_config.py's (truss-train --help), the run
directory train/ppo/rundir.py's, the training loop train/ppo/trainer.py's, and what differs between the
section and the ring each structure's training hooks (train/structures/).
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from pathlib import Path

from train.cli import UsageError, run_main
from train.ppo.run_config import RESUME_FLAGS, build_parser, given_flags, read_run_record, resumed_run
from train.ppo.rundir import RunDir
from train.structures import get_structure


def structure_of(args):
    """The structure a run trains: --structure, or the resumed run's own (run.json)."""
    structure = get_structure(args.structure)  # one line for an unknown name
    if args.resume is not None:
        return get_structure("ring" if read_run_record(args.resume)["args"].get("structure") == "ring" else "section")
    return structure


def resume(structure, args, given=frozenset(("resume",))) -> dict:
    """--resume RUNDIR: the run's own arguments, case and settings (run.json), from its last
    checkpoint; --iterations sets a new total (to extend the run), --quiet silences it."""
    extra = sorted(set(given) - set(RESUME_FLAGS))
    if extra:
        flags = ", ".join("--" + f.replace("_", "-") for f in extra)
        raise UsageError(
            f"--resume continues a run with the settings of its run.json and takes only --iterations "
            f"and --quiet; got {flags}"
        )
    rundir = Path(args.resume)
    record = read_run_record(rundir)
    run_dir = None
    if int(os.environ.get("RANK", "0")) == 0:  # under torchrun, rank 0 alone writes in the run
        run_dir = RunDir.claim(rundir, rundir, fresh=False)  # no other truss-train may write in it meanwhile
    try:
        resumed, checkpoint = resumed_run(args, given, rundir, record)
    except BaseException:
        if run_dir is not None:
            run_dir.release()
        raise
    return start(structure, resumed, run_settings=record, rundir=run_dir, checkpoint=checkpoint)


@contextlib.contextmanager
def stop_on_signals(interrupted):
    """While a run starts (before its own handlers): SIGINT or SIGTERM stop it at once, cleanly
    (a start that stops leaves no run directory)."""

    def handler(signum, _frame):
        raise interrupted(signum, "the start")

    if threading.current_thread() is threading.main_thread():
        old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    else:
        old = {}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def start(structure, args, **resumed) -> dict:
    """Build the trainer (it claims the run directory) and train. A signal while it starts ends
    it with one line and no directory left; later ones stop it at the next safe point."""
    # deferred: the trainer loads torch and rsl-rl, after every flag was checked without them
    from train.ppo.runner import Interrupted
    from train.ppo.trainer import Trainer

    with stop_on_signals(Interrupted):
        try:
            trainer = Trainer(structure, args, **resumed)
        except Interrupted as stop:
            kept = "the run is as its last checkpoint left it" if resumed else "nothing was saved"
            print(f"error: interrupted by {stop} during {stop.phase}; {kept}", file=sys.stderr, flush=True)
            raise SystemExit(130 if stop.signum == signal.SIGINT else 143) from None
        try:
            return trainer.run(args.iterations)
        except Interrupted as stop:
            print(trainer.interrupted_message(stop), file=sys.stderr, flush=True)
            raise SystemExit(130 if stop.signum == signal.SIGINT else 143) from None


def _body(argv):
    args = build_parser().parse_args(argv)
    structure = structure_of(args)
    if args.resume is not None:
        return resume(structure, args, given_flags(argv))
    structure.check_training_args(args)  # every flag, before any work
    return start(structure, args)


def main(argv=None) -> int:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    return run_main(_body, argv)


if __name__ == "__main__":
    raise SystemExit(main())
