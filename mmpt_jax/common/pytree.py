"""The one way records are declared: a frozen dataclass registered as a JAX pytree.

Every field is a leaf (traced) unless it is declared with :func:`static`, whose
value is part of the program (a change recompiles) and must be hashable::

    @pytree
    class CondensedMPC:
        P: jax.Array
        n_steps: int = static()
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax


def pytree(cls: type) -> type:
    """``cls`` as a frozen dataclass and a pytree; fields marked :func:`static`
    are its static (auxiliary) data, the others its leaves, in field order."""
    return jax.tree_util.register_dataclass(dataclasses.dataclass(frozen=True)(cls))


def static(default: Any = dataclasses.MISSING, **kwargs: Any) -> Any:
    """A static field (``dataclasses.field`` arguments pass through, and any
    ``metadata`` is kept beside the static mark)."""
    metadata = {**kwargs.pop("metadata", {}), "static": True}
    return dataclasses.field(default=default, metadata=metadata, **kwargs)
