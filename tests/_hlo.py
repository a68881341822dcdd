"""Reading lowered programs (StableHLO text) in tests."""

from __future__ import annotations

import re


def lapack_calls(text: str) -> list[tuple[str, int]]:
    """(kernel, number of batch dimensions) of every LAPACK custom call in a
    lowered program's StableHLO text (docs/solver.md, "LAPACK calls")."""
    calls = []
    for line in text.splitlines():
        hit = re.search(r"custom_call @(lapack_\w+)", line)
        if hit:
            batch = re.search(r'num_batch_dims = "(\d+)"', line)
            calls.append((hit.group(1), int(batch.group(1)) if batch else -1))
    return calls
