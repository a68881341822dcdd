"""Batching for XLA:CPU: nested vmaps folded into one flat axis (docs/performance.md).

The planner is written for one environment and vmapped over a batch; inside,
per-robot work is vmapped again. XLA:CPU lays such doubly batched values out
as (environments, K) arrays with K = 6 innermost, and its loops over them
barely vectorise. :func:`folded` wraps a function of N items (every leaf with
the item axis first) so that every enclosing vmap is folded into that axis:
the body runs on one flat axis of environments × items, in buffers of its own
(:func:`materialise`). Gradients go through the plain vmap (a ``custom_vjp``,
as ``custom_vmap`` has no transpose rule). The QP solver has its own fold
(``qp._fold_rule``), which also shares one factorisation.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap


def materialise(tree):
    """``tree`` unchanged, written to buffers that XLA:CPU does not fuse through.

    XLA fuses elementwise producers into every consumer. Where the consumers
    read the producer's result through a reshape of a broadcast (a batch
    folded into one axis) or a layout change, each consumer recomputes the
    whole chain element by element with division-and-modulo indexing, and
    the loops no longer vectorise. ``lax.optimization_barrier`` does not stop
    this (XLA:CPU removes barriers before fusion); a conditional's operands
    and results are always materialised, since its branches are separate
    computations. The predicate ``x == x or x != x`` is true for every value,
    NaN included, but XLA cannot prove it and keeps the conditional (with a
    foldable predicate, or two identical branches, XLA removes it and its
    effect). Under a further vmap the predicate is batched and the
    conditional becomes a select: the same values, without the effect.
    """
    leaves = [a for a in jax.tree_util.tree_leaves(tree) if jnp.size(a) > 0]
    if not leaves:
        return tree
    x = jnp.ravel(leaves[0])[0]
    keep = (x == x) | (x != x)
    never = lambda t: jax.tree_util.tree_map(jnp.zeros_like, t)
    return jax.lax.cond(keep, lambda t: t, never, tree)


def folded(one: Callable) -> Callable:
    """``jax.vmap(one)`` over the leading (item) axis of every argument leaf,
    with every enclosing vmap folded into that axis.

    The answers are those of the plain nested vmap (up to float rounding:
    XLA fuses the two programs differently); integer and boolean leaves pass
    through (their cotangents are zero). ``.plain`` is the plain vmap."""
    plain = jax.vmap(one)
    fast = custom_vmap(plain)

    def rule(axis_size: int, in_batched, *args):
        V = axis_size

        def fold(a, batched):
            if not batched:
                a = jnp.broadcast_to(a, (V,) + jnp.shape(a))
            return a.reshape((V * a.shape[1],) + a.shape[2:])

        flat = jax.tree_util.tree_map(fold, args, tuple(in_batched))
        out = materialise(fast(*materialise(flat)))
        out = jax.tree_util.tree_map(lambda o: o.reshape((V, -1) + o.shape[1:]), out)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    fast.def_vmap(rule)

    @jax.custom_vjp
    def call(*args):
        return fast(*args)

    # custom_vmap has no transpose rule: differentiate the plain path instead.
    call.defvjp(lambda *args: jax.vjp(plain, *args), lambda vjp, ct: vjp(ct))
    call.plain = plain  # the same vmap without the fold (a reference for tests)
    return call
