"""The run directory one truss-train run owns: created (or taken empty), locked for the run's life,
and removed again when the run ends before its first checkpoint."""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
from pathlib import Path

from train.cli import LockHeld, UsageError, lock_exclusively


class RunDir:
    """The run directory one run owns: created (or taken empty) and locked for the run's life."""

    LOCK = ".truss-train.lock"

    def __init__(self, path: Path, created: list[Path], fresh: bool, fd: int):
        self.path, self.created, self.fresh, self.fd = path, created, fresh, fd

    @classmethod
    def claim(cls, out: str | Path | None, default: Path, fresh: bool) -> RunDir:
        """--out (made if missing, else it must be empty unless resuming), or a new directory
        named after `default` (-2, -3, ... when another run took that name in the same second)."""
        if out is None:
            for n in range(1, 10_000):
                path = default if n == 1 else default.with_name(f"{default.name}-{n}")
                created = cls._missing_parents(path)
                try:
                    path.mkdir(parents=True)
                    break
                except FileExistsError:
                    continue
                except OSError as err:
                    raise UsageError(f"cannot create the run directory {path}: {err.strerror}") from None
        else:
            path = Path(out)
            created = cls._missing_parents(path)
            try:
                path.mkdir(parents=True)
            except FileExistsError:
                created = []
                if not path.is_dir():
                    raise UsageError(f"--out is not a directory: {out}") from None
            except OSError as err:
                raise UsageError(f"--out {out}: cannot create the run directory: {err.strerror}") from None
        fd = cls._lock(path, "--out" if fresh else "--resume")
        run = cls(path, created, fresh, fd)
        if fresh and any(p.name != cls.LOCK for p in path.iterdir()):
            run.release()
            raise UsageError(f"--out directory is not empty: {path} (use --resume to continue a run)")
        return run

    @staticmethod
    def _missing_parents(path: Path) -> list[Path]:
        """path and those of its parents that do not exist yet (innermost first)."""
        missing = []
        for p in (path, *path.parents):
            if p.exists() or p == Path(p.anchor) or str(p) == ".":
                break
            missing.append(p)
        return missing

    @classmethod
    def _lock(cls, path: Path, flag: str) -> int:
        try:
            fd = lock_exclusively(path / cls.LOCK)
        except LockHeld as held:
            raise UsageError(
                f"{flag} {path}: the run directory is in use by another truss-train (process {held.holder})"
            ) from None
        except OSError as err:
            raise UsageError(f"{flag} {path}: cannot write in the run directory: {err.strerror}") from None
        if fd is None:
            raise UsageError(f"{flag} {path}: could not lock the run directory")
        return fd

    @classmethod
    def holder(cls, path: Path) -> str | None:
        """The process id of the truss-train that holds path's lock, or None."""
        try:
            fd = os.open(Path(path) / cls.LOCK, os.O_RDONLY)
        except OSError:
            return None
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
            return None
        except OSError:
            return os.read(fd, 32).decode(errors="replace").strip() or "?"
        finally:
            os.close(fd)

    def has_checkpoint(self) -> bool:
        return (self.path / "checkpoint_latest.pt").is_file()

    def abandon(self) -> bool:
        """A new run that ends before its first checkpoint leaves nothing: what it created goes.
        Returns whether the directory was cleared."""
        if not self.fresh or self.has_checkpoint():
            return False
        if self.created:
            shutil.rmtree(self.path, ignore_errors=True)
            for parent in self.created[1:]:  # parents made for it, while no other run uses them
                with contextlib.suppress(OSError):
                    parent.rmdir()
        else:  # an empty directory the user gave: empty again
            for p in self.path.iterdir():
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    with contextlib.suppress(FileNotFoundError):
                        p.unlink()
        self.fresh = False
        self.release()
        return True

    def release(self) -> None:
        if self.fd is None:
            return
        with contextlib.suppress(FileNotFoundError):
            (self.path / self.LOCK).unlink()
        os.close(self.fd)
        self.fd = None
