"""truss-mcap: look into a deployment log written by train.mcap (train/mcap/logger.py).

    truss-mcap summary FILE.mcap
    truss-mcap layout FILE.mcap [--out LAYOUT.json]

`summary` prints the channels with their schemas and message counts, the logged duration, the
layout the log carries, and per env (ring: per env and section) the latch time and latch
velocity recomputed from the state time series alone: the control step in which `latched` turns
true is re-run from the state logged at its start (kernels.section / kernels.ring, the dtype
recorded in the file), which gives the simulator's own latch inside the step. The /latch event
messages are not used. A run logged on CUDA is re-run on the CPU here: its figures agree to
float32 rounding, not bit for bit.

`layout` writes the Foxglove layout the log carries (its attachment foxglove-layout.json, a copy
of assets/foxglove/section.json or ring.json as the run found it) to LAYOUT.json, or to stdout
without --out: the file Foxglove's "Import from file" takes (docs/mcap-foxglove.md).

The mcap reader and the kernels are imported where used: --help and bad arguments answer
without them.
"""

from __future__ import annotations

import argparse
import sys

from train.cli import UsageError, atomic_write, check_distinct, check_writable, init_warp, run_main
from train.mcap.reader import format_summary, read_attached_layout, read_log, recompute_latches, short_error


def _parse(argv):
    p = argparse.ArgumentParser(
        prog="truss-mcap", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("summary", help="channels, message counts, duration, latch per env / section")
    s.add_argument("file", help="an MCAP file written by truss-rollout / truss-eval --mcap")
    lay = sub.add_parser("layout", help="write the Foxglove layout the log carries")
    lay.add_argument("file", help="an MCAP file written by truss-rollout / truss-eval --mcap")
    lay.add_argument("--out", default=None, help="the layout JSON file to write (default: stdout)")
    return p.parse_args(argv)


def _layout(args):
    if args.out:
        check_writable(args.out, "--out")
        check_distinct({"--out": args.out}, {"FILE": args.file})
    data = read_attached_layout(args.file)
    if not args.out:
        sys.stdout.write(data.decode("utf-8"))
        return
    with atomic_write(args.out, "wb") as f:
        f.write(data)
    print(f"wrote {args.out}")


def _body(argv):
    args = _parse(argv)
    if args.command == "layout":
        return _layout(args)
    log = read_log(args.file)
    init_warp()  # the latches are re-run by the kernels: Warp without its CUDA-driver line on a CPU machine
    try:
        text = format_summary(log, recompute_latches(log))
    except UsageError:
        raise
    except Exception as err:  # noqa: BLE001  (damaged metadata or state the simulator refuses: the file is at fault)
        raise UsageError(
            f"{log.path}: the logged state cannot be re-run ({type(err).__name__}: {short_error(err)})"
        ) from None
    print(text)


def main(argv=None) -> int:
    return run_main(_body, argv)


if __name__ == "__main__":
    raise SystemExit(main())
