"""Atomic file writes: the one helper every writer of the package uses.

:func:`atomic_path` yields a temporary name in the target's folder,
``.<name>.<pid>-<random>.part<suffix>`` (unique per process and call; it
keeps the target's suffix, so writers that pick a format from the name, such
as NumPy's ``savez``, Pillow's GIF writer or ffmpeg, still do), and on
success flushes the file to disk (``fsync``) and renames it over the target
with ``os.replace``; if the write fails the temporary file is removed. A
reader therefore sees the old file or the new one, never half of one, and a
process killed mid-write leaves at most a hidden ``.part`` file, which
:func:`temp_target` recognises. :func:`write_text_atomic` and
:func:`write_bytes_atomic` are the plain cases.
"""

from __future__ import annotations

import contextlib
import os
import re
import secrets
from collections.abc import Iterator
from pathlib import Path

_TEMP = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)-[0-9a-f]+\.part(\.[^.]*)?$")


def temp_name(path: Path) -> Path:
    """A fresh temporary name beside ``path`` (see the module docstring)."""
    return path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.part{path.suffix}")


def temp_target(name: str) -> str | None:
    """The target's file name if ``name`` is a temporary name of :func:`atomic_path`, else None."""
    m = _TEMP.match(name)
    return m["name"] if m else None


def writer_running(name: str) -> bool:
    """Whether the process that is writing temporary file ``name`` (its pid is
    in the name) still runs on this machine: then the file is a write in
    progress, not the leftover of a killed one."""
    m = _TEMP.match(name)
    if m is None:
        return False
    pid = int(m["pid"])
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it runs, as another user
        return True
    except (OverflowError, ValueError):  # not a pid this system can have
        return False
    return True


def _fsync(path: Path, directory: bool = False) -> None:
    fd = os.open(path, os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if directory else 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; write it in the ``with`` body.

    On success the file is fsynced and moved onto ``path`` (``os.replace``;
    the folder is created if needed and fsynced after the rename where the
    system allows); on any exception the temporary file is removed and the
    exception propagates. Permissions follow the umask, as for a plain write.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:  # reserve a name no other process or call holds
        tmp = temp_name(path)
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            break
        except FileExistsError:
            continue
    try:
        yield tmp
        _fsync(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    with contextlib.suppress(OSError):  # the rename itself, durable where supported
        _fsync(path.parent, directory=True)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (:func:`atomic_path`)."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically (:func:`atomic_path`)."""
    write_bytes_atomic(path, text.encode("utf-8"))
