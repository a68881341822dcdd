"""How much memory a run may take, and a one-line refusal when it needs more.

Each size in an input file has its own limit (docs/model.md, "Valid input"),
but sizes that are each allowed can still multiply past any machine: 64
robots at a horizon of 100 emit 0.7 MB of planner record per step, which
over 100 000 steps is 73 GB. The commands estimate what a run will hold
(:meth:`mmpt_jax.sim.rollout.Runner.host_bytes`, from the shapes JAX infers
for one closed-loop step) and compare it with :func:`available_bytes` before
any work, through :func:`too_large`.

This module only reads the operating system (``/proc/meminfo``, the limits
of the process's own cgroups, which a batch scheduler or a container sets);
it imports nothing of JAX.
"""

from __future__ import annotations

import os
from pathlib import Path

_CGROUP_ROOT = Path("/sys/fs/cgroup")


def _read_int(path: Path) -> int | None:
    try:
        text = path.read_text().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None  # "max": no limit


def _stat(path: Path, key: str) -> int:
    """One field of a cgroup's ``memory.stat`` (0 if absent)."""
    try:
        for line in path.read_text().splitlines():
            name, _, value = line.partition(" ")
            if name == key and value.strip().isdigit():
                return int(value)
    except OSError:
        pass
    return 0


def _own_cgroups() -> list[Path]:
    """This process's memory cgroup folders, from its own up to the root
    (``/proc/self/cgroup``: a v2 line ``0::/path``, a v1 line ``N:memory:/path``)."""
    try:
        lines = Path("/proc/self/cgroup").read_text().splitlines()
    except OSError:
        return []
    for line in lines:
        _, controllers, rel = (line.split(":", 2) + ["", ""])[:3]
        if controllers == "":  # v2, unified
            base, files = _CGROUP_ROOT, ("memory.max", "memory.current", "inactive_file")
        elif "memory" in controllers.split(","):  # v1
            base = _CGROUP_ROOT / "memory"
            files = ("memory.limit_in_bytes", "memory.usage_in_bytes", "total_inactive_file")
        else:
            continue
        if not (base / files[0]).exists() and not (base / rel.lstrip("/") / files[0]).exists():
            continue
        folder, out = base / rel.lstrip("/"), []
        while True:
            out.append((folder, files))
            if folder == base or base not in folder.parents:
                break
            folder = folder.parent
        return out
    return []


def _cgroup_left() -> int | None:
    """The least memory any of this process's cgroups leaves: limit − usage,
    usage without the page cache the kernel would reclaim (inactive files);
    None where no cgroup sets a limit."""
    left = None
    for folder, (limit_name, usage_name, inactive) in _own_cgroups():
        limit, usage = _read_int(folder / limit_name), _read_int(folder / usage_name)
        if limit is None or usage is None or limit >= 2**60:  # v1 writes "no limit" as ~2**63
            continue
        usage -= min(_stat(folder / "memory.stat", inactive), usage)
        left = limit - usage if left is None else min(left, limit - usage)
    return None if left is None else max(left, 0)


def _meminfo_available() -> int | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024  # kB
    except (OSError, ValueError, IndexError):
        return None
    return None


def available_bytes() -> int | None:
    """Memory this process can still take: the kernel's ``MemAvailable``,
    lowered to what the tightest of its cgroups' limits leaves (a batch
    scheduler's job, a container); None where neither can be read (then
    nothing is refused)."""
    known = [c for c in (_meminfo_available(), _cgroup_left()) if c is not None]
    if not known and hasattr(os, "sysconf"):
        try:
            return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError):
            return None
    return min(known) if known else None


def human(n: float) -> str:
    """Bytes as a short number with a unit (1.5 GB, 730 kB; powers of 1000)."""
    for unit, scale in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if float(f"{n:.3g}") >= scale:  # rounded first: 999.6e9 is 1 TB, not 1e+03 GB
            return f"{float(f'{n / scale:.3g}'):g} {unit}"
    return f"{int(n)} B"


def too_large(need: int, what: str, available: int | None = None) -> str | None:
    """A one-line problem if ``need`` bytes exceed what is available, else None.
    ``what`` says what holds them ("the trace: 729 kB per step × ...")."""
    available = available_bytes() if available is None else available
    if available is None or need <= available:
        return None
    return (
        f"this run needs about {human(need)} of memory for {what}, more than the "
        f"{human(available)} this machine has available; run fewer steps or environments, "
        "or smaller sizes"
    )
