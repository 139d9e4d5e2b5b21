"""What every command shares: one-line errors instead of tracebacks, atomic output files."""

from __future__ import annotations

import contextlib
import math
import os
import signal
import sys
import threading
import tempfile
from pathlib import Path

from kernels.configfile import ConfigError


class UsageError(ConfigError):
    """A bad command-line value."""


def run_main(body, argv=None) -> int:
    """Run a command's body; bad input ends it with 'error: ...' on stderr and exit status 2."""
    if threading.current_thread() is threading.main_thread():
        # a process started in the background inherits SIGINT ignored; Ctrl-C must still stop it
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        body(argv)
    except (ConfigError, ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return 0


def parse_float_list(text: str, name: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise UsageError(f"{name} must be comma-separated numbers, got {text!r}") from None
    if not values:
        raise UsageError(f"{name} is empty")
    for v in values:
        if not math.isfinite(v):
            raise UsageError(f"{name} must be finite, got {v!r}")
    return values


def check_writable(path: str | Path, name: str = "output") -> Path:
    """Fail now, before any work, if `path` cannot be created."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise UsageError(f"{name} path is a directory: {path}")
    if not parent.is_dir():
        raise UsageError(f"{name} directory does not exist: {parent}")
    if not os.access(parent, os.W_OK):
        raise UsageError(f"{name} directory is not writable: {parent}")
    return path


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: str = "w"):
    """Write to a temporary file beside `path` and rename it over `path` only on success."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent or ".")
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
