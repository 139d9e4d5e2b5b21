"""What every command shares: one-line errors instead of tracebacks, checks of devices, numbers and
output paths before any work, atomic output files with the user's normal permissions.

check_device imports Warp and torch only when a device must be probed: every other helper
here runs without them.
"""

from __future__ import annotations

import atexit
import contextlib
import csv
import fcntl
import json
import math
import os
import re
import signal
import stat
import sys
import tempfile
import threading
import weakref
from pathlib import Path

from kernels.configfile import ConfigError


class UsageError(ConfigError):
    """A bad command-line value."""


class Terminated(KeyboardInterrupt):
    """SIGTERM (what a scheduler or `kill` sends), raised where Ctrl-C raises KeyboardInterrupt:
    a command stops as on SIGINT (what it keeps or writes when interrupted, it keeps or writes:
    truss-search its best profile so far, a logging command its MCAP so far) and exits 143."""


def _on_sigterm(signum, frame):
    raise Terminated()


def run_main(body, argv=None) -> int:
    """Run a command's body; bad input ends it with 'error: ...' on stderr and exit status 2;
    SIGINT ends it with 130 and SIGTERM with 143, each as KeyboardInterrupt through the body."""
    old_term = None
    if threading.current_thread() is threading.main_thread():
        # a process started in the background inherits SIGINT ignored; Ctrl-C must still stop it
        signal.signal(signal.SIGINT, signal.default_int_handler)
        old_term = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        body(argv)
    except (ConfigError, ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as stop:
        terminated = isinstance(stop, Terminated)
        print("interrupted by SIGTERM" if terminated else "interrupted", file=sys.stderr)
        return 143 if terminated else 130
    finally:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
    return 0


# --- flags -----------------------------------------------------------------------------------
def check_flags_apply(parser, args, reads: dict[str, set[str]], mode: str, mode_names: dict[str, str]) -> None:
    """UsageError naming the first flag set away from its default that `mode` does not read.

    reads: per mode, the dests of the mode-specific flags it reads; a dest in none of them is
    shared by every mode and not checked. A flag that changes nothing is refused, not ignored."""
    for dest, value in vars(args).items():
        if dest in reads[mode] or not any(dest in r for r in reads.values()):
            continue
        if value != parser.get_default(dest):
            names = [mode_names[m] for m in reads if dest in reads[m]]
            # "--structure ring" already says "--structure ring --mismatch"
            where = " or ".join(n for n in names if not any(n != o and n.startswith(o + " ") for o in names))
            flag = "--" + dest.replace("_", "-")
            raise UsageError(f"{flag} is not read with {mode_names[mode]} (it goes with {where})")


# --- numbers ---------------------------------------------------------------------------------
# What float() takes beyond a plain decimal: "0_002" (PEP 515 digit grouping) reads as 2.0, a typo
# of 0.002 a thousand times too large; such a cell is refused rather than read.
_NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?|[+-]?(nan|inf|infinity)", re.IGNORECASE)


def parse_float(text: str, name: str) -> float:
    """A decimal number (no '_' digit groups, no hex); UsageError naming `name` otherwise.
    Not-finite values (nan, inf) are returned: the caller's range check names them."""
    s = str(text).strip()
    if not _NUMBER.fullmatch(s):
        raise UsageError(f"{name} must be a number, got {text!r}")
    return float(s)


def parse_float_list(text: str, name: str) -> list[float]:
    items = [v for v in str(text).split(",") if v.strip()]
    if not all(_NUMBER.fullmatch(v.strip()) for v in items):
        raise UsageError(f"{name} must be comma-separated numbers, got {text!r}")
    values = [float(v) for v in items]
    if not values:
        raise UsageError(f"{name} is empty")
    for v in values:
        if not math.isfinite(v):
            raise UsageError(f"{name} must be finite, got {v!r}")
    return values


def parse_int_list(text: str, name: str, low: int | None = None, high: int | None = None) -> list[int]:
    """Comma-separated whole numbers (no '1.5', no '1e3'), each in [low, high] where given."""
    items = [v.strip() for v in str(text).split(",") if v.strip()]
    if not items:
        raise UsageError(f"{name} is empty")
    values = []
    for v in items:
        if not re.fullmatch(r"[+-]?\d+", v):
            raise UsageError(f"{name} must be comma-separated whole numbers, got {v!r}")
        values.append(int(v))
    for v in values:
        if (low is not None and v < low) or (high is not None and v > high):
            raise UsageError(f"{name} must lie in [{low}, {high}], got {v}")
    return values


def parse_env_ids(text: str, num_envs: int, name: str = "--mcap-envs", what: str | None = None) -> list[int]:
    """Comma-separated env indices, each in [0, num_envs), no repeats; UsageError naming the bad one.

    what: how the error describes the envs there are (default: "N env(s), indices 0..N-1")."""
    what = what or f"{num_envs} env(s), indices 0..{num_envs - 1}"
    ids = []
    for item in (v.strip() for v in str(text).split(",")):
        if not item:
            continue
        try:
            i = int(item)
        except ValueError:
            raise UsageError(f"{name} must be comma-separated integers, got {item!r}") from None
        if not 0 <= i < num_envs:
            raise UsageError(f"{name} index {i} out of range: {what}")
        if i in ids:
            raise UsageError(f"{name} lists env {i} twice")
        ids.append(i)
    if not ids:
        raise UsageError(f"{name} is empty")
    return ids


# --- devices ---------------------------------------------------------------------------------
# what Warp writes where CUDA is absent: no driver, or a driver and no device (CUDA_VISIBLE_DEVICES
# empty, as for the evaluation worker of train.ppo.evaluation_worker)
_NO_CUDA_LINES = ("Could not find or load the NVIDIA CUDA driver", "no CUDA-capable device is detected")


_warp_cleanup_registered = False


def _remove_warp_header_dirs() -> None:
    """Warp (1.20) keeps a temporary directory per compiling thread for its precompiled headers
    and leaves it to the interpreter's shutdown, which reports each one as a ResourceWarning
    (shown under -W default); removed at exit instead, where this Warp has them."""
    runtime = getattr(sys.modules.get("warp._src.context"), "runtime", None)
    for directory in list(getattr(runtime, "_pch_dirs", {}).values()):
        with contextlib.suppress(Exception):
            directory.cleanup()


def init_warp() -> None:
    """Initialize Warp once, without its line that CUDA is absent ('Could not find or load the
    NVIDIA CUDA driver' on a machine without a GPU, 'no CUDA-capable device is detected' where no
    device is visible; the native library writes it to fd 2 itself, so the fd is redirected for
    the call); anything else it writes there is passed on."""
    import warp as wp

    from kernels import quiet_warp

    quiet_warp()

    global _warp_cleanup_registered
    if not _warp_cleanup_registered:
        # The directories' own finalizers run in weakref's exit hook; a finalizer made here makes
        # sure that hook is registered first, so this cleanup, registered after it, runs before it.
        weakref.finalize(_remove_warp_header_dirs, lambda: None)
        atexit.register(_remove_warp_header_dirs)
        _warp_cleanup_registered = True

    sys.stderr.flush()  # wp.init() is a no-op once Warp runs: calling it again costs nothing
    try:
        saved = os.dup(2)
    except OSError:  # no fd 2 (a daemon): nothing to hide it from
        wp.init()
        return
    with tempfile.TemporaryFile(mode="w+b") as captured:
        try:
            os.dup2(captured.fileno(), 2)
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        captured.seek(0)
        text = captured.read().decode(errors="replace")
    rest = [line for line in text.splitlines(keepends=True) if not any(s in line for s in _NO_CUDA_LINES)]
    if rest:
        sys.stderr.write("".join(rest))


def check_device_name(value: str, flag: str = "--device") -> str:
    """`cpu`, `cuda` or `cuda:N` (the name alone: no Warp, no torch); UsageError otherwise."""
    text = str(value).strip()
    if not re.fullmatch(r"cpu|cuda(?::(\d+))?", text):
        raise UsageError(f"{flag} must be cpu, cuda or cuda:N, got {value!r}")
    return text


def check_device(value: str, flag: str = "--device", *, need_warp: bool = True, need_torch: bool = True) -> str:
    """`cpu`, `cuda` or `cuda:N`, checked against what this machine has (Warp's CUDA devices, and
    torch's where the command runs torch there); UsageError in one line otherwise. Call it before
    any output exists, after the checks that need neither (the device is probed by loading
    them). Returns the value (stripped)."""
    text = check_device_name(value, flag)
    m = re.fullmatch(r"cpu|cuda(?::(\d+))?", text)
    if need_warp:
        init_warp()
    if text == "cpu":
        return text
    index = int(m.group(1)) if m.group(1) is not None else 0
    counts = []
    if need_warp:
        import warp as wp

        counts.append(wp.get_cuda_device_count() if wp.is_cuda_available() else 0)
    if need_torch:
        import torch

        counts.append(torch.cuda.device_count() if torch.cuda.is_available() else 0)
    seen = min(counts) if counts else 0
    if seen == 0:
        raise UsageError(f"{flag} {text}: no CUDA GPU is available here (use --device cpu)")
    if index >= seen:
        raise UsageError(f"{flag} {text}: this machine has {seen} CUDA device(s), cuda:0..cuda:{seen - 1}")
    return text


# --- output paths ------------------------------------------------------------------------------
def _probe_dir(directory: Path, name: str) -> None:
    """Create and remove a file in `directory`: the only test that holds for root, read-only
    mounts and /proc or /sys alike (os.access says yes to root almost everywhere)."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=".truss-probe.", dir=directory)
    except OSError as err:  # the message names the directory, never the probe's own name
        raise UsageError(f"{name}: cannot write in {directory} ({err.strerror or type(err).__name__})") from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(tmp)


def _existing_ancestor(path: Path) -> Path:
    p = path.parent if str(path.parent) else Path(".")
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def check_writable(path: str | Path, name: str = "output") -> Path:
    """Fail now, before any work, if the file `path` cannot be written: a directory there, a
    device or pipe there, a missing or unwritable directory. Creates nothing."""
    path = Path(path)
    if str(path) == "":
        raise UsageError(f"{name} is empty")
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise UsageError(f"{name} path is a directory: {path}")
    if path.exists() and not path.is_file():
        raise UsageError(f"{name} exists and is not a regular file: {path}")
    if not parent.exists():
        raise UsageError(f"{name} directory does not exist: {parent}")
    if not parent.is_dir():
        raise UsageError(f"{name} directory is not a directory: {parent}")
    _probe_dir(parent, name)
    return path


def check_output_dir(path: str | Path, name: str = "output directory") -> Path:
    """Fail now if the directory `path` cannot be made and written: a file there, or the nearest
    existing directory above it unwritable. Creates nothing (a refused command leaves no empty
    directory); the caller makes it when it writes."""
    path = Path(path)
    if str(path) == "":
        raise UsageError(f"{name} is empty")
    if path.exists():
        if not path.is_dir():
            raise UsageError(f"{name} is a file, not a directory: {path}")
        _probe_dir(path, name)
        return path
    ancestor = _existing_ancestor(path)
    if not ancestor.is_dir():
        raise UsageError(f"{name}: {ancestor} is a file, not a directory (in {path})")
    _probe_dir(ancestor, name)
    return path


def _same(a: Path, b: Path) -> bool:
    with contextlib.suppress(OSError):
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    return os.path.realpath(a) == os.path.realpath(b)


def check_distinct(outputs: dict, inputs: dict | None = None) -> None:
    """{flag: path or None} of outputs, {flag: path or None} of inputs: no output is an input
    or another output; UsageError naming both flags."""
    outs = [(f, Path(p)) for f, p in outputs.items() if p]
    ins = [(f, Path(p)) for f, p in (inputs or {}).items() if p]
    for i, (flag, path) in enumerate(outs):
        for in_flag, in_path in ins:
            if _same(path, in_path):
                raise UsageError(f"{flag} {path} is the input {in_flag}: it would be overwritten")
        for other_flag, other in outs[:i]:
            if _same(path, other):
                raise UsageError(f"{flag} {path} is the same file as {other_flag}")


def default_input(flag: str, given, default) -> dict:
    """{label: path} of an input flag: the path given, else the default file it reads (labelled
    so), for check_distinct: an output naming the default file would overwrite it too."""
    return {flag: given} if given else {f"{flag} (default {default})": default}


@contextlib.contextmanager
def claim_outputs(outputs: dict, command: str):
    """{flag: path or None} of output files, held for the command's work: a second command that
    would write one of them meanwhile refuses in one line (its results and this one's would mix:
    one's JSON replaying the other's table). The claim is an flock on a lock file beside each output
    (`.NAME.lock`, removed at the end; a killed holder's lock is free again), taken after every
    check passed (a refused command leaves no lock file)."""
    held = []
    try:
        for flag, path in outputs.items():
            if path:
                held.append(_lock_output(Path(path), flag, command))
        yield
    finally:
        for lock, fd in reversed(held):
            with contextlib.suppress(FileNotFoundError):
                lock.unlink()
            os.close(fd)


class LockHeld(Exception):
    """Another process holds the lock; `holder` is the pid it wrote there (or "?")."""

    def __init__(self, holder: str):
        super().__init__(holder)
        self.holder = holder


def lock_exclusively(lock: Path) -> int | None:
    """An exclusive flock on the file `lock` (created if absent), this process's pid written in
    it: its fd; None where the file kept being replaced under us. OSError where it cannot be
    opened, LockHeld where another process holds it (the output locks, the run directory's)."""
    for _ in range(10):
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.read(fd, 32).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise LockHeld(holder) from None
        try:  # the holder before us may have removed the file: lock the one at the path
            same = os.fstat(fd).st_ino == os.stat(lock).st_ino
        except FileNotFoundError:
            same = False
        if same:
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
            return fd
        os.close(fd)
    return None


def _lock_output(path: Path, flag: str, command: str) -> tuple[Path, int]:
    lock = path.with_name(f".{path.name}.lock")
    try:
        fd = lock_exclusively(lock)
    except LockHeld as held:
        raise UsageError(
            f"{flag} {path} is being written by another {command} (process {held.holder}): give another path"
        ) from None
    except OSError as err:
        raise UsageError(f"{flag}: cannot write in {path.parent} ({err.strerror})") from None
    if fd is None:
        raise UsageError(f"{flag} {path}: could not lock the output")
    return lock, fd


# --- reading -----------------------------------------------------------------------------------
def read_csv_rows(path: str | Path) -> list[list[str]]:
    """The rows of a CSV file, a UTF-8 byte-order mark (what spreadsheet programs write) dropped;
    ConfigError naming the file if it is not UTF-8 text or not CSV."""
    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8-sig") as f:
            return list(csv.reader(f))
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: not a readable CSV (not UTF-8 text: byte {err.start})") from None
    except csv.Error as err:
        raise ConfigError(f"{path}: not a readable CSV ({err})") from None
    except OSError as err:
        raise ConfigError(f"{path}: cannot be read ({err.strerror or type(err).__name__})") from None


def read_json(path: str | Path, what: str = "JSON file"):
    """A JSON document; ConfigError naming the file if it is missing, not UTF-8 or malformed."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise ConfigError(f"{what} not found: {path}") from None
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: {what} is not UTF-8 text (byte {err.start})") from None
    except OSError as err:
        raise ConfigError(f"{path}: {what} cannot be read ({err.strerror or type(err).__name__})") from None
    try:
        return json.loads(text)
    except (json.JSONDecodeError, RecursionError) as err:
        where = f" (line {err.lineno}: {err.msg})" if isinstance(err, json.JSONDecodeError) else ""
        raise ConfigError(f"{path}: {what} is not valid JSON{where}") from None


# --- writing -----------------------------------------------------------------------------------
def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: str = "w"):
    """Write to a temporary file beside `path` and rename it over `path` only on success.

    The file gets the permissions a plain open() would give (0666 less the umask; an existing
    file keeps its own), not mkstemp's 0600."""
    path = Path(path)
    try:
        perms = stat.S_IMODE(path.stat().st_mode)
    except OSError:
        perms = 0o666 & ~_umask()
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent or ".")
    try:
        os.fchmod(fd, perms)
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def removed_on_error(path):
    """A log that the command fails to finish (bad input found late) is removed; one cut short by
    Ctrl-C stays (it holds the run up to the interruption)."""
    try:
        yield
    except KeyboardInterrupt:
        raise
    except BaseException:
        if path:
            with contextlib.suppress(OSError):
                os.unlink(path)
        raise
