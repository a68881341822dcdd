"""mmpt_jax.common.folding: materialise is the identity, and keeps its conditional;
folded gives the plain nested vmap's answers and gradients."""

import jax
import jax.numpy as jnp
import numpy as np

from mmpt_jax.common.folding import folded, materialise


def test_materialise_is_the_identity_nan_and_inf_included():
    tree = {
        "a": jnp.array([1.0, jnp.nan, -jnp.inf, 0.0, -0.0]),
        "b": (jnp.arange(3), jnp.array([True, False])),
        "empty": jnp.zeros((0, 2)),
    }
    for arg in (tree, {"nan_first": jnp.array([jnp.nan, 2.0])}):
        out = jax.jit(materialise)(arg)
        leaves = jax.tree_util.tree_leaves
        for x, y in zip(leaves(arg), leaves(out), strict=True):
            assert x.dtype == y.dtype and x.shape == y.shape
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert materialise({}) == {}
    # Under a vmap the predicate is batched: the same values (a select).
    x = jnp.array([[1.0, jnp.nan], [3.0, 4.0]])
    np.testing.assert_array_equal(np.asarray(jax.vmap(materialise)(x)), np.asarray(x))


def test_materialise_survives_compilation():
    """The conditional is what keeps the buffers; XLA must not remove it."""
    f = jax.jit(lambda x: materialise(jnp.sin(x) * 2.0) + 1.0)
    hlo = f.lower(jnp.ones(8)).compile().as_text()
    assert "conditional" in hlo


def _one(x, w, k):
    return jnp.sin(x) * w + k, jnp.cumsum(x * w)


def test_folded_equals_nested_vmap_and_differentiates():
    rng = np.random.default_rng(3)
    V, N, D = 4, 6, 3
    x = jnp.asarray(rng.normal(size=(V, N, D)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(N,)), jnp.float32)  # unbatched over V
    k = jnp.arange(N)  # integer leaves pass through
    fast, plain = folded(_one), jax.vmap(_one)
    nest = lambda fn: jax.vmap(lambda xx: fn(xx, w, k))
    got, want = jax.jit(nest(fast))(x), jax.jit(nest(plain))(x)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)
    assert f"f32[{V * N},{D}]" in str(jax.make_jaxpr(nest(fast))(x))  # folded into one axis

    loss = lambda fn: lambda xx: sum(jnp.sum(o**2) for o in nest(fn)(xx))
    g_got, g_want = jax.grad(loss(fast))(x), jax.grad(loss(plain))(x)
    np.testing.assert_allclose(np.asarray(g_got), np.asarray(g_want), rtol=1e-5, atol=1e-5)
    # Without a vmap around it, the plain function.
    np.testing.assert_allclose(np.asarray(fast(x[0], w, k)[0]), np.asarray(plain(x[0], w, k)[0]))
