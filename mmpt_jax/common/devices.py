"""A batch over the local devices: each device runs its own slice.

With several local devices (host devices on a CPU, :func:`use_host_devices`,
or GPUs) a batched program is split along its leading batch axis with
``shard_map``: every device compiles the per-device program for its own
slice and runs it on its own, with no communication. The obvious
alternative, a ``jit`` of the vmapped function on inputs placed with a
``NamedSharding``, leaves the split to XLA's sharding propagation, and that
does not split the QP solvers: their batch is folded and cut into tiles
that a ``lax.map`` visits one after another (``qp._shared_bl``), and the
partitioner gathers the tiles onto every device, so each device solves every
environment's QPs. On this 2-core VM that made two host devices barely
faster than one (docs/performance.md, "Devices").

``place`` puts a batch on the devices (the slices each device will read);
``per_device`` wraps a batched function. Both do nothing on one device or
when the batch does not divide evenly (``splits``).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from mmpt_jax.common.xla import backend_started

AXIS = "b"


def default_devices() -> int:
    """Host devices to split a batch over by default: the cores this process
    may run on (``os.sched_getaffinity`` where the platform has it)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def use_host_devices(n: int = 2) -> bool:
    """Ask XLA for ``n`` host (CPU) devices, if no backend has started yet.

    On a small CPU, splitting a batch over two host devices beats one device
    with two threads (XLA's threading of tiny ops is erratic). Returns whether
    the flag took effect (it cannot once JAX has initialised its backend).
    """
    if backend_started():
        return jax.local_device_count() >= n
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()
    return True


def splits(batch: int) -> int:
    """How many devices a batch of ``batch`` runs on: all local devices when
    they divide it evenly, else one."""
    n = jax.local_device_count()
    return n if n > 1 and batch % n == 0 else 1


def _mesh() -> Mesh:
    return Mesh(np.array(jax.local_devices()), (AXIS,))


def place(tree: Any, batch: int) -> Any:
    """Put a batched pytree (leading axis ``batch``) on the devices, one slice each."""
    if splits(batch) == 1:
        return tree
    return jax.device_put(tree, NamedSharding(_mesh(), PartitionSpec(AXIS)))


def _shard_map(f: Callable, in_specs, out_specs) -> Callable:
    mesh = _mesh()
    if hasattr(jax, "shard_map"):  # jax >= 0.7
        return jax.shard_map(f, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False)
    from jax.experimental.shard_map import shard_map

    return shard_map(f, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_rep=False)


def per_device(f: Callable, batched: Sequence[bool], batch: int) -> Callable:
    """``f`` (a batched function, every output batched along axis 0) run as
    one program per device on its slice of the batch.

    ``batched[i]`` says whether positional argument ``i`` (a whole pytree)
    has the batch as its leading axis; the others (shared parameters, a
    start index) are replicated. Returns ``f`` itself when the batch runs on
    one device. The result is not jitted; ``jax.jit`` it as ``f`` would be.
    """
    if splits(batch) == 1:
        return f
    specs = tuple(PartitionSpec(AXIS) if b else PartitionSpec() for b in batched)
    return _shard_map(f, specs, PartitionSpec(AXIS))
