"""Atomic file writes: write a temporary file beside the target, then ``os.replace``.

Readers never see a half-written file and a failing writer leaves an existing file as
it was. The temporary file lives in the target's directory (so the rename stays on one
file system) and keeps the target's suffix (so writers that pick a format from the file
name, such as matplotlib's animation writers, still work).
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Callable, TypeVar

__all__ = ["atomic_write", "atomic_write_bytes", "atomic_write_text"]

T = TypeVar("T")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path: str | os.PathLike, writer_fn: Callable[[Path], T], *, fsync: bool = True) -> T:
    """Call ``writer_fn(tmp_path)`` and move ``tmp_path`` onto ``path`` when it returns.

    ``writer_fn`` gets the path of an empty temporary file in the same directory, named
    ``.<name>.<random>.tmp<suffix>``; it may write it, or replace it, by any means. If it
    raises, the temporary file is removed, ``path`` is untouched and the error propagates.
    Parent directories are created. The file gets the usual ``0o666 & ~umask`` mode.
    ``fsync`` (default) syncs the file to disk before the rename, so that it survives a power
    loss too; without it the rename still never exposes a partial file to other processes.
    Returns what ``writer_fn`` returns.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp" + path.suffix)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        result = writer_fn(tmp)
        if not tmp.exists():
            raise RuntimeError(f"atomic_write: the writer for {path} removed its temporary file {tmp}")
        os.chmod(tmp, 0o666 & ~_umask())
        if fsync:
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return result


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Atomically write ``data`` to ``path``."""
    atomic_write(path, lambda tmp: tmp.write_bytes(data))


def atomic_write_text(path: str | os.PathLike, text: str, *, encoding: str = "utf-8", fsync: bool = True) -> None:
    """Atomically write ``text`` to ``path`` (``fsync``: as :func:`atomic_write`)."""
    atomic_write(path, lambda tmp: tmp.write_text(text, encoding=encoding), fsync=fsync)
