"""The planning step as a real-time controller calls it: one environment, its
inputs and outputs in a few flat buffers.

:func:`mmpt_jax.planner.step.plan_step` takes and returns pytrees: with the
paper's settings 65 input arrays (parameters, environment, state) and 64
output arrays (the new state and the record). For one environment the step's
arithmetic is small, and the runtime's per-array costs are a large share of
its latency: each output is a buffer of its own that the runtime allocates
and hands back, usually written by a kernel of its own, and each input is a
buffer to check and pass. :class:`RealtimeStep` runs the same ``plan_step``
with each of the four pytrees (parameters, environment, state, record)
packed into one flat buffer per dtype (float32, int32, bool): three or fewer
arrays in and out per pytree. Unpacking is slicing inside the compiled
program, so it fuses into the consumers; packing the outputs is one
concatenation per dtype. The step compiles with Eigen's matrix products on
the calling thread (:func:`mmpt_jax.common.xla.single_env_options`): for one
environment they are too small for a thread pool.

Nothing else changes: the step computes exactly what ``plan_step`` computes
when compiled with the same options (tests/test_realtime.py compares the two
bitwise, and with the default options within float rounding), and
:meth:`RealtimeStep.record` gives the record back as a
:class:`~mmpt_jax.planner.step.Record` of NumPy views of the returned buffers.
``mmpt bench step`` times both calls side by side (``docs/performance.md``).

Typical use::

    rt = RealtimeStep(params, env, state)         # fixes the layouts, compiles
    p, s = rt.pack_params(params), rt.pack_state(state)
    for env in perception():                      # a new Env each step
        s, r = rt(p, rt.pack_env(env), s)
        record = rt.record(r)                     # NumPy views
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mmpt_jax.common import xla as _xla
from mmpt_jax.planner import step as planner

Array = Any

# Buffer order of a layout: one buffer per dtype present, in this order.
_DTYPES = ("float32", "float64", "int32", "int64", "bool")


@dataclass(frozen=True)
class Layout:
    """Where every leaf of a pytree sits in one flat buffer per dtype.

    | field   | meaning                                                       |
    |---------|---------------------------------------------------------------|
    | treedef | the pytree's structure (for a Params: also its static Dims)   |
    | leaves  | per leaf: (dtype name, offset, size, shape), in leaf order     |
    | dtypes  | the buffers' dtypes, in buffer order                          |
    | sizes   | the buffers' lengths, in buffer order                         |
    """

    treedef: Any
    leaves: tuple[tuple[str, int, int, tuple[int, ...]], ...]
    dtypes: tuple[str, ...]
    sizes: tuple[int, ...]

    @staticmethod
    def of(tree) -> Layout:
        """The layout of ``tree`` (arrays or ShapeDtypeStructs)."""
        leaves, treedef = jax.tree_util.tree_flatten(tree)
        offsets: dict[str, int] = {}
        spec = []
        for leaf in leaves:
            name = np.dtype(leaf.dtype).name
            if name not in _DTYPES:
                raise ValueError(f"Layout: unsupported dtype {name}")
            size = int(np.prod(np.shape(leaf), dtype=np.int64))
            spec.append((name, offsets.get(name, 0), size, tuple(np.shape(leaf))))
            offsets[name] = offsets.get(name, 0) + size
        dtypes = tuple(d for d in _DTYPES if d in offsets)
        return Layout(treedef, tuple(spec), dtypes, tuple(offsets[d] for d in dtypes))

    def _by_dtype(self, leaves, concat, ravel):
        groups: dict[str, list] = {d: [] for d in self.dtypes}
        for leaf, (name, *_) in zip(leaves, self.leaves, strict=True):
            groups[name].append(ravel(leaf))
        return tuple(concat(groups[d]) for d in self.dtypes)

    def pack(self, tree) -> tuple[Array, ...]:
        """The buffers of ``tree`` as JAX arrays (traceable: use inside jit)."""
        leaves = self.treedef.flatten_up_to(tree)
        return self._by_dtype(leaves, jnp.concatenate, jnp.ravel)

    def pack_host(self, tree, what: str = "tree") -> tuple[np.ndarray, ...]:
        """The buffers of ``tree`` as NumPy arrays, built on the host.

        Every leaf must have its layout's shape and a dtype that casts to the
        layout's within its kind (float to float, int to int, bool to bool);
        anything else is a ValueError naming the leaf."""
        try:
            leaves = self.treedef.flatten_up_to(tree)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{what}: not the structure this layout was made for ({e})") from None
        out = []
        for i, (leaf, (name, _, _, shape)) in enumerate(zip(leaves, self.leaves, strict=True)):
            a = np.asarray(leaf)
            if a.shape != shape:
                raise ValueError(f"{what}{self._path(tree, i)}: shape {a.shape}, expected {shape}")
            if a.dtype != name and (
                not np.can_cast(a.dtype, name, casting="same_kind")
                or (a.dtype == np.bool_) != (name == "bool")
            ):
                raise ValueError(f"{what}{self._path(tree, i)}: dtype {a.dtype}, expected {name}")
            out.append(a.astype(name, copy=False))
        return self._by_dtype(out, np.concatenate, np.ravel)

    @staticmethod
    def _path(tree, i: int) -> str:
        """The key path of leaf i (for error messages only: it is slow)."""
        path = jax.tree_util.tree_flatten_with_path(tree)[0][i][0]
        return jax.tree_util.keystr(path)

    def unpack(self, buffers):
        """The pytree from its buffers, as slices (traceable: use inside jit)."""
        by = dict(zip(self.dtypes, buffers, strict=True))
        leaves = [by[d][o : o + n].reshape(shape) for d, o, n, shape in self.leaves]
        return jax.tree_util.tree_unflatten(self.treedef, leaves)

    def view(self, buffers):
        """The pytree from its buffers as NumPy views (no copies of the data
        beyond NumPy's own conversion of each buffer)."""
        by = {d: np.asarray(b) for d, b in zip(self.dtypes, buffers, strict=True)}
        leaves = [by[d][o : o + n].reshape(shape) for d, o, n, shape in self.leaves]
        return jax.tree_util.tree_unflatten(self.treedef, leaves)


class RealtimeStep:
    """``plan_step`` for one environment on packed buffers (module docstring).

    The example ``params``, ``env`` and ``state`` fix the layouts (shapes,
    dtypes and the static Dims); the step is compiled here. Call it with the
    buffers of :meth:`pack_params`, :meth:`pack_env` and :meth:`pack_state`;
    it returns the new state's buffers (feed them to the next call) and the
    record's. ``compiler_options`` are the options the step compiled with."""

    def __init__(self, params, env, state):
        self.params_layout = Layout.of(params)
        self.env_layout = Layout.of(env)
        self.state_layout = Layout.of(state)
        new, record = jax.eval_shape(planner.plan_step, params, env, state)
        if Layout.of(new) != self.state_layout:  # pragma: no cover - plan_step's contract
            raise AssertionError("plan_step changed the state's layout")
        self.record_layout = Layout.of(record)
        self.compiler_options = _xla.single_env_options()
        self._step = jax.jit(self._packed, compiler_options=self.compiler_options)
        self._step.lower(
            self.pack_params(params), self.pack_env(env), self.pack_state(state)
        ).compile()

    def _packed(self, params_b, env_b, state_b):
        params = self.params_layout.unpack(params_b)
        env = self.env_layout.unpack(env_b)
        state = self.state_layout.unpack(state_b)
        new, record = planner.plan_step(params, env, state)
        return self.state_layout.pack(new), self.record_layout.pack(record)

    def __call__(self, params_b, env_b, state_b):
        """One planning step: ``(state buffers, record buffers)``."""
        return self._step(params_b, env_b, state_b)

    def pack_params(self, params) -> tuple[Array, ...]:
        """Parameter buffers, on the device (pack once, reuse every step)."""
        return tuple(map(jnp.asarray, self.params_layout.pack_host(params, "params")))

    def pack_env(self, env) -> tuple[Array, ...]:
        """Environment buffers, built on the host from NumPy (or JAX) leaves
        and put on the device."""
        return tuple(map(jnp.asarray, self.env_layout.pack_host(env, "env")))

    def pack_state(self, state) -> tuple[Array, ...]:
        """State buffers, on the device."""
        return tuple(map(jnp.asarray, self.state_layout.pack_host(state, "state")))

    def state(self, buffers):
        """The State of state buffers, as NumPy views."""
        return self.state_layout.view(buffers)

    def record(self, buffers):
        """The Record of record buffers, as NumPy views."""
        return self.record_layout.view(buffers)
