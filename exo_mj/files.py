"""File helpers shared by every writer: atomic replacement and conversion to JSON types.

A reader of an output file (a user's script, a resumed sweep) must never see it half
written, even if the process is killed mid-write: files are written to a temporary file in
the same directory, flushed to disk and then renamed over the old one (``os.replace`` is
atomic on POSIX and Windows within one file system).
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Mapping
from dataclasses import fields, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np


def _default_mode() -> int:
    """The permissions ``open(path, "w")`` gives a new file: 0o666 less the process umask."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def _fsync_dir(directory: Path) -> None:
    """Make a rename in ``directory`` durable (best effort: not every platform can open a directory)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Replace ``path`` with ``data`` atomically: a temporary file in the same directory,
    fsync'ed, then renamed over ``path``; on any error the old file stays and no temporary
    file is left behind. The new file gets the permissions an ordinary ``open()`` would."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, _default_mode())  # mkstemp creates the file with mode 0o600
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def atomic_write_text(path: str | Path, text: str, encoding: str = "utf-8") -> None:
    """:func:`atomic_write_bytes` of ``text`` encoded (no newline translation)."""
    atomic_write_bytes(path, text.encode(encoding))


def to_json_types(value: Any) -> Any:
    """``value`` as plain JSON types, recursively.

    * mappings become dicts with string keys; tuples, lists and numpy arrays become lists;
    * numpy scalars become the Python scalar; non-finite floats become None (JSON has no NaN);
    * paths become strings;
    * dataclass instances become a dict of their init fields (derived fields are left out);
    * other callables (functions, classes) become their qualified name.

    Anything else is returned as it is, so that ``json.dumps`` names the type it cannot write.
    """
    if isinstance(value, Mapping):
        return {str(k): to_json_types(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return to_json_types(value.tolist())
    if isinstance(value, (list, tuple)):
        return [to_json_types(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if value is None or isinstance(value, (str, int)):
        return value
    if isinstance(value, Path):
        return str(value)
    if is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_json_types(getattr(value, f.name)) for f in fields(value) if f.init}
    if callable(value):
        name = getattr(value, "__qualname__", None)
        return f"{value.__module__}.{name}" if name else repr(value)
    return value


def temp_sibling(path: str | Path) -> Path:
    """A new, empty temporary file beside ``path`` (same directory, so same file system) whose
    name starts with a dot and ends in ``.tmp``: never mistaken for ``path`` itself."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    return Path(tmp)


def move_into_place(tmp: str | Path, path: str | Path) -> None:
    """Rename the complete file ``tmp`` over ``path`` (atomic), with an ordinary file's
    permissions, and make the rename durable."""
    os.chmod(tmp, _default_mode())
    os.replace(tmp, path)
    _fsync_dir(Path(path).parent)


LOCK_NAME = ".exo_mj.lock"


class DirLockedError(OSError):
    """Another exo-mj process holds the directory's lock."""


class DirLock:
    """An exclusive, non-blocking ``flock`` on ``DIR/.exo_mj.lock`` for as long as the block runs.

    Every command that writes into a directory (run, replay, table1, sweep, identify, a sweep's
    saved run) takes it, so two of them can never write into one directory at once.  The
    kernel drops the lock when the process dies, however it dies; the file itself stays (an
    unlinked lock file could be locked twice).
    """

    def __init__(self, directory: str | Path) -> None:
        self.path = Path(directory) / LOCK_NAME
        self._fd: int | None = None

    def __enter__(self) -> DirLock:
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, _default_mode())
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX
            return self
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(self._fd)
            self._fd = None
            raise DirLockedError(
                f"another exo-mj command is writing to {self.path.parent} (it holds {self.path}); "
                "wait for it or choose another --out"
            ) from None
        return self

    def __exit__(self, *exc) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
