"""A batch over the local devices: each device runs its own slice.

With several local devices (host devices on a CPU, ``benchtools.use_host_devices``,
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

from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "b"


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
