"""A batch split over the host devices (mmpt_jax.common.devices): the same answers
as one device, and no device computes another's slice."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmpt_jax.common import devices
from mmpt_jax.solver import qp
from mmpt_jax.solver.status import Status

# The QP solver's batch rule tiles a batch above batch_tile with a lax.map:
# the construct that a NamedSharding jit spread onto every device in full.
SETTINGS = qp.Settings(
    iters=100, rho=1.0, row_rho=False, check_every=100, reduced=True, batch_tile=64
)


def _family(batch: int, seed: int = 0):
    """Shared P, A (a box on x and on two sums of x), per-instance q, l, u."""
    rng = np.random.default_rng(seed)
    n = 4
    M = rng.normal(size=(n, n))
    P = M @ M.T + n * np.eye(n)
    A = np.vstack([np.eye(n), np.tril(np.ones((n, n)))[1:3]])
    q = rng.normal(size=(batch, n))
    lo = -rng.uniform(0.1, 1.0, size=(batch, A.shape[0]))
    hi = rng.uniform(0.1, 1.0, size=(batch, A.shape[0]))
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    return f32(P), f32(A), f32(q), f32(lo), f32(hi)


def _solve(P, A, q, lo, hi):
    return jax.vmap(lambda q, l, u: qp.solve(qp.QP(P, q, A, l, u), SETTINGS))(q, lo, hi)


def test_two_host_devices_are_there():
    # conftest asks for two; without them the tests below test nothing.
    assert jax.local_device_count() == 2


def test_per_device_equals_one_device_and_needs_no_collectives():
    batch = 256  # 128 per device: two tiles each
    args = _family(batch)
    one = jax.jit(_solve)(*args)
    split = jax.jit(devices.per_device(_solve, (False, False, True, True, True), batch))
    placed = (*args[:2], *devices.place(args[2:], batch))
    text = split.lower(*placed).compile().as_text()
    for op in ("all-gather", "all-reduce", "all-to-all", "collective-permute"):
        assert op not in text, op
    out = split(*placed)
    assert {d.id for d in out.x.sharding.device_set} == {0, 1}
    for a, b in zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(out), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-6)
    assert np.all(np.asarray(out.info.status) == Status.SOLVED)


@pytest.mark.parametrize("batch", [1, 7, 255])
def test_a_batch_that_does_not_divide_runs_on_one_device(batch):
    assert devices.splits(batch) == 1
    tree = _family(batch)
    assert devices.place(tree, batch) is tree
    assert devices.per_device(_solve, (False,) * 5, batch) is _solve


def test_an_even_batch_is_placed_one_slice_per_device():
    q = jnp.arange(12.0).reshape(6, 2)
    placed = devices.place(q, 6)
    shards = sorted(placed.addressable_shards, key=lambda s: s.device.id)
    assert [s.data.shape for s in shards] == [(3, 2), (3, 2)]
    np.testing.assert_array_equal(np.asarray(shards[1].data), np.asarray(q[3:]))
