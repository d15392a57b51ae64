"""Atomic file writes (torch-free, so that plotting stays light): a file is either its old
content or its new one, never half of each."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import BinaryIO, Callable, Iterator

LOCK_NAME = ".lock"
"""The lock file a trainer holds in its run folder (and a sweep in its sweep folder)."""

CONFIG_NAME = "config.json"
"""A run folder's resolved config (what marks a folder as a run); here so that the torch-free
plotting code and the trainer name it once."""


def read_text(path: Path) -> str:
    """A file's text; a ValueError naming the file if it cannot be read or decoded."""
    try:
        return Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path} is not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except OSError as exc:
        raise ValueError(f"cannot read {path}: {exc.strerror or exc}") from None


def check_run_config(raw: object, path: Path) -> dict:
    """`raw`, a run's config.json, if it has the shape `iu train` writes (an object with the
    run's task names and intentional index); else a ValueError naming the file and the field."""
    if not isinstance(raw, dict):
        raise ValueError(f"{path} is not a run's config (a JSON object), got {type(raw).__name__}")
    names = raw.get("task_names")
    if not isinstance(names, list) or not names or not all(isinstance(n, str) and n for n in names):
        raise ValueError(f"{path}: task_names must be a non-empty list of task strings")
    index = raw.get("intentional_index")
    if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < len(names):
        raise ValueError(f"{path}: intentional_index must be an index into task_names, got {index!r}")
    for key, kind in (("experiment", str), ("tasks", int), ("seed", int), ("steps", int)):
        if key in raw and (isinstance(raw[key], bool) or not isinstance(raw[key], kind)):
            raise ValueError(f"{path}: {key} must be {kind.__name__}, got {raw[key]!r}")
    if "agent" in raw and not isinstance(raw["agent"], dict):
        raise ValueError(f"{path}: agent must be an object, got {raw['agent']!r}")
    return raw


def atomic_write(path: Path, write: Callable[[BinaryIO], object]) -> None:
    """Call `write(handle)` on a temp file beside `path`, fsync it, then rename it over `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp's 0600 is not what the user's umask asks
        with os.fdopen(fd, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` atomically."""
    atomic_write(path, lambda handle: handle.write(data))


def print_table(text: str, out: Path | None = None) -> None:
    """Print a report's text (the scripts' tables) and, with `out`, write the same text there
    atomically."""
    print(text, end="")
    if out:
        atomic_write_bytes(Path(out), text.encode())


@contextlib.contextmanager
def exclusive_lock(path: Path, what: str) -> Iterator[None]:
    """Hold an exclusive advisory lock on `path` (created if missing) for the block; a
    ValueError naming `what` and the holder's pid at once if another process holds it. The
    lock goes with the process (a killed holder leaves no stale lock). Where the platform has
    no `fcntl` (Windows), no lock is taken."""
    try:
        import fcntl
    except ImportError:
        yield
        return
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip()
            raise ValueError(f"{what} is in use by another process (pid {holder or '?'}); wait "
                             "for it to end or stop it first") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the lock
