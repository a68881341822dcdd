"""The rules for output folders (``--out``), shared by the commands.

* ``--out`` must name a folder, or a path that does not exist yet below a
  folder it can be created in; an existing file, a path below a file or
  below a folder that is not writable is refused before any work
  (:func:`not_a_folder`).
* A command that owns its folder (``mmpt simulate``, ``mmpt sweep``) writes
  only into an empty folder or one that holds nothing but its own outputs
  (:func:`foreign`), and removes only files it writes itself
  (:func:`remove_stale`): a user's files are never deleted.

Each function returns or raises nothing the user cannot read in one line; the
commands turn the messages into their own error (exit status 2).
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

from mmpt_jax.common.atomic import temp_target


def not_a_folder(out: Path) -> str | None:
    """A one-line problem if ``out`` is not a folder that exists or can be made,
    else None: ``out`` exists and is not a folder, or its nearest existing
    parent is a file or a folder this process cannot write into."""
    out = Path(out)
    if out.exists():
        return None if out.is_dir() else f"--out {out}: exists and is not a folder"
    parent = out.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        return f"--out {out}: {parent} is a file, not a folder"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"--out {out}: cannot create it, {parent} is not writable"
    return None


def own_temp(name: str, known: Iterable[str] | None = None) -> bool:
    """Whether ``name`` is a temporary file of an atomic write (of a ``known`` name)."""
    target = temp_target(name)
    return target is not None and (known is None or target in set(known))


def foreign(out: Path, known: Iterable[str]) -> list[str]:
    """The entries of folder ``out`` that are neither a ``known`` file (a plain
    file of one of those names) nor a temporary file of one; [] if ``out`` is
    absent."""
    out, known = Path(out), set(known)
    if not out.is_dir():
        return []
    return sorted(
        p.name
        for p in out.iterdir()
        if not ((p.name in known and p.is_file() and not p.is_symlink()) or own_temp(p.name, known))
    )


def is_empty(out: Path) -> bool:
    """Whether folder ``out`` is absent or holds nothing but temporary files of atomic writes."""
    out = Path(out)
    return not out.is_dir() or all(own_temp(p.name) for p in out.iterdir())


def remove_stale(out: Path, known: Iterable[str], keep: Iterable[str]) -> list[Path]:
    """Remove the ``known`` files of ``out`` not named in ``keep``, and every
    temporary file of a known name; returns what was removed."""
    out, known, keep = Path(out), set(known), set(keep)
    gone = []
    for p in sorted(out.iterdir()) if out.is_dir() else []:
        stale = p.name in known and p.name not in keep and p.is_file() and not p.is_symlink()
        if stale or own_temp(p.name, known):
            p.unlink(missing_ok=True)
            gone.append(p)
    return gone
