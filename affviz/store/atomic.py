"""Atomic file replacement with a one-time backup of each original."""
from __future__ import annotations

import errno
import os
import shutil
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

from affviz.core.errors import ReadOnlyError, WriteError

TMP_MARK = ".affviz-tmp-"


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_error(exc: OSError, path: Path, what: str) -> WriteError | ReadOnlyError:
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return ReadOnlyError(f"read-only: cannot {what} ({exc.strerror})", file=path,
                             fix="make the dataset folder writable, or copy the dataset to a writable place")
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return WriteError(f"cannot {what}: the disk is full", file=path, fix="free some space and save again")
    return WriteError(f"cannot {what}: {exc.strerror or exc}", file=path)


def replace_file(path: Path, write: Callable[[BinaryIO], object]) -> None:  # what write returns is not used
    """Replace ``path`` with what ``write(file)`` writes, atomically.

    Writes a temp file in the same folder, fsyncs it, ``os.replace``s it over ``path`` and fsyncs the folder, so a
    crash at any moment leaves either the old or the new file. On failure the temp file is removed and the original
    is untouched; an OSError becomes a WriteError/ReadOnlyError naming the file.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}{TMP_MARK}{os.getpid()}-{uuid.uuid4().hex[:8]}")
    try:
        with open(tmp, "xb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        if path.exists():
            shutil.copymode(path, tmp)
        os.replace(tmp, path)
        fsync_dir(path.parent)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise _write_error(exc, path, "write") from exc
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes(path: Path, data: bytes) -> None:
    replace_file(path, lambda f: f.write(data))


def remove_stale_temps(folder: Path) -> None:
    """Delete temp files a killed writer left behind. Call only while holding the dataset's write lock."""
    for p in folder.glob(f".*{TMP_MARK}*"):
        p.unlink(missing_ok=True)


def remove_stale_temps_below(root: Path) -> None:
    """``remove_stale_temps`` in every folder below ``root`` (hidden folders skipped, ``.affviz`` included)."""
    for folder, dirs, files in os.walk(root):
        dirs[:] = [d for d in dirs if not d.startswith(".") or d == ".affviz"]
        for name in files:
            if TMP_MARK in name and name.startswith("."):
                try:
                    os.unlink(os.path.join(folder, name))
                except OSError:
                    pass


def backup_once(path: Path, backup: Path) -> None:
    """Copy ``path`` to ``backup`` unless a backup is already there (the original is kept forever)."""
    if backup.exists() or not path.exists():
        return
    try:
        backup.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise _write_error(exc, backup.parent, "create the backup folder") from exc

    def copy(f: BinaryIO) -> None:
        with open(path, "rb") as src:
            shutil.copyfileobj(src, f, 1 << 20)

    replace_file(backup, copy)
    shutil.copystat(path, backup)
