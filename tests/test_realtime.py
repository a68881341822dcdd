"""The packed single-environment step (mmpt_jax.planner.realtime) and the XLA:CPU
settings (mmpt_jax.common.xla)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmpt_jax.common import xla as _xla
from mmpt_jax.planner import step as planner
from mmpt_jax.planner.params import Params
from mmpt_jax.planner.realtime import Layout, RealtimeStep
from mmpt_jax.planner.types import make_env

STEP_1 = jax.jit(planner.plan_step)  # tests/test_planner.py compiles the same program
# The options RealtimeStep compiles with (Eigen's products on the calling thread).
STEP_1_SINGLE = jax.jit(planner.plan_step, compiler_options=_xla.single_env_options())


def _leaves_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    for x, y in zip(la, lb, strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape and x.dtype == y.dtype
        np.testing.assert_array_equal(x, y)


def _case_inputs():
    """Paper parameters, a 4-robot environment in a 6-robot padding (masked
    robots), a static and a moving obstacle."""
    params = Params().as_arrays()
    env = make_env(
        params.dims, (6.0, 2.0), 4, [((3.0, 3.5), 0.5)], [((4.0, -1.0), (-0.3, 0.2), 0.4)]
    )
    return params, env, planner.initial_state(params, env, jnp.zeros(2), 0.3)


def _compile_option_programs(tmp):
    """Compile RealtimeStep and STEP_1_SINGLE for the case (an AHEAD setup: the
    session's persistent compilation cache then holds both programs)."""
    params, env, state = _case_inputs()
    RealtimeStep(params, env, state)
    STEP_1_SINGLE.lower(params, env, state).compile()
    return True


@pytest.fixture(scope="module")
def case(ahead):
    """The case's inputs and its compiled RealtimeStep."""
    ahead(_compile_option_programs)
    params, env, state = _case_inputs()
    return params, env, state, RealtimeStep(params, env, state)


def _leaves_close(a, b):
    """Float leaves within float rounding of products summed in another order
    (the QPs' residuals and duals move most, ~5e-4 relative); others equal."""
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        x, y = np.asarray(x), np.asarray(y)
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(x, y, rtol=2e-3, atol=1e-4)
        else:
            np.testing.assert_array_equal(x, y)


def test_realtime_step_equals_plan_step_over_a_closed_loop(case):
    """Bitwise plan_step compiled with RealtimeStep's options; within float
    rounding plan_step with the default options."""
    params, env, state, rt = case
    assert rt.compiler_options == _xla.single_env_options()
    p, s_b = rt.pack_params(params), rt.pack_state(state)
    s = s_default = state
    differs, leaves = False, jax.tree_util.tree_leaves
    for _ in range(4):  # the packed state feeds the next call, as in a controller
        s, rec = STEP_1_SINGLE(params, env, s)
        s_default, rec_default = STEP_1(params, env, s_default)
        s_b, r_b = rt(p, rt.pack_env(env), s_b)
        _leaves_equal(rt.state(s_b), s)
        _leaves_equal(rt.record(r_b), rec)
        _leaves_close(rt.state(s_b), s_default)
        _leaves_close(rt.record(r_b), rec_default)
        pairs = zip(leaves(rec), leaves(rec_default), strict=True)
        differs = differs or not all(np.array_equal(x, y) for x, y in pairs)
    # The options reach the compiler: the products' rounding differs somewhere
    # (within a few more steps of the two plan_step programs where not yet).
    for _ in range(40):
        if differs or not rt.compiler_options:
            break
        s, rec = STEP_1_SINGLE(params, env, s)
        s_default, rec_default = STEP_1(params, env, s)
        pairs = zip(leaves(rec), leaves(rec_default), strict=True)
        differs = not all(np.array_equal(x, y) for x, y in pairs)
    assert differs or not rt.compiler_options
    assert isinstance(rt.record(r_b), planner.Record)
    assert int(rt.state(s_b).step) == 4


def test_buffers_are_one_per_dtype(case):
    params, env, state, rt = case
    assert rt.params_layout.dtypes == ("float32",)
    assert rt.env_layout.dtypes == ("float32", "bool")
    assert rt.record_layout.dtypes == ("float32", "int32", "bool")
    n_out = len(jax.tree_util.tree_leaves(jax.eval_shape(planner.plan_step, params, env, state)))
    assert n_out == 71 and len(rt.state_layout.dtypes) + len(rt.record_layout.dtypes) == 5
    sizes = dict(zip(rt.env_layout.dtypes, rt.env_layout.sizes, strict=True))
    d = params.dims
    assert sizes["bool"] == d.n_static + d.n_dynamic + d.k_max
    assert sizes["float32"] == 3 * d.n_static + 5 * d.n_dynamic + 2


def test_layout_round_trips_on_the_host_and_in_jit():
    tree = {
        "a": np.arange(6, dtype=np.float32).reshape(2, 3),
        "b": np.array([True, False]),
        "c": np.int32(7),
        "d": np.float32(-1.5),
        "e": np.zeros((0, 2), np.float32),
    }
    lay = Layout.of(tree)
    assert lay.dtypes == ("float32", "int32", "bool") and lay.sizes == (7, 1, 2)
    bufs = lay.pack_host(tree)
    np.testing.assert_array_equal(bufs[0], [0, 1, 2, 3, 4, 5, -1.5])
    _leaves_equal(lay.view(bufs), tree)
    back = jax.jit(lambda b: lay.pack(lay.unpack(b)))(bufs)
    for x, y in zip(back, bufs, strict=True):
        np.testing.assert_array_equal(np.asarray(x), y)
    # float64 and Python numbers cast within their kind
    loose = dict(tree, a=tree["a"].astype(np.float64), d=-1.5)
    np.testing.assert_array_equal(lay.pack_host(loose)[0], bufs[0])


def test_layout_rejects_bad_input_naming_the_leaf(case):
    params, env, state, rt = case
    with pytest.raises(ValueError, match=r"env\.target: shape \(3,\), expected \(2,\)"):
        rt.pack_env(env.replace(target=jnp.zeros(3)))
    with pytest.raises(ValueError, match=r"env\.robot_mask: dtype float32, expected bool"):
        rt.pack_env(env.replace(robot_mask=jnp.ones(6)))
    with pytest.raises(ValueError, match=r"state\.step: dtype float32, expected int32"):
        rt.pack_state(state.replace(step=jnp.float32(0.0)))
    with pytest.raises(ValueError, match=r"^env: not the structure"):
        rt.pack_env((env.target,))
    with pytest.raises(ValueError, match="unsupported dtype complex64"):
        Layout.of({"z": np.zeros(2, np.complex64)})


def test_ynn_fusions_are_off_in_this_process():
    """mmpt_jax's import set the flag (tests/conftest.py imports it before JAX
    starts): the planner's small products are XLA's own kernels."""
    f = jax.jit(lambda m, x: m @ x)
    hlo = f.lower(jnp.ones((26, 26)), jnp.ones((26, 2))).compile().as_text()
    if _xla._jaxlib_version() >= _xla._MIN_JAXLIB:
        assert "__ynn_fusion" not in hlo  # the fusion kind YNNPACK's calls have


def test_single_env_options_run_products_on_the_calling_thread(monkeypatch):
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    assert _xla.single_env_options("cpu") == {"xla_cpu_multi_thread_eigen": False}
    assert _xla.single_env_options("gpu") == {}  # a CPU setting only
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=true")
    assert _xla.single_env_options("cpu") == {}  # the user's own choice stays


def test_configure_cpu_respects_the_user_and_old_jaxlibs(monkeypatch):
    monkeypatch.setattr(_xla, "backend_started", lambda: False)
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_experimental_ynn_fusion_type=dot")
    assert not _xla.configure_cpu()  # the user's own choice stays
    assert _xla.os.environ["XLA_FLAGS"] == "--xla_cpu_experimental_ynn_fusion_type=dot"
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    monkeypatch.setattr(_xla, "_jaxlib_version", lambda: (0, 9, 0))
    assert not _xla.configure_cpu()  # a jaxlib that may not know the flag
    assert _xla.os.environ["XLA_FLAGS"] == "--xla_force_host_platform_device_count=2"
    monkeypatch.setattr(_xla, "_jaxlib_version", lambda: (0, 10, 2))
    assert _xla.configure_cpu()
    assert _xla.os.environ["XLA_FLAGS"].split() == [
        "--xla_force_host_platform_device_count=2",
        _xla.YNN_FLAG,
    ]
    monkeypatch.setattr(_xla, "backend_started", lambda: True)
    monkeypatch.delenv("XLA_FLAGS")
    assert not _xla.configure_cpu()  # too late: the backend has read its flags


def _pinned_worker_run(tmp):
    """`mmpt bench step`'s pinned worker, 5 calls of each kind (an AHEAD setup:
    tests/conftest.py starts it in a process of its own while earlier modules run)."""
    from mmpt_jax.experiments.bench import step as bench_step

    return bench_step.latency_pinned(calls=5)


AHEAD = (_compile_option_programs, _pinned_worker_run)


def test_bench_step_times_both_calls_in_a_pinned_process(ahead):
    """A fresh process on one core times plan_step and RealtimeStep (a smoke
    run: no timing is judged); a CPU that does not exist is refused."""
    from mmpt_jax.experiments.bench import step as bench_step

    out = ahead(_pinned_worker_run)
    assert out is not None and set(out) == {"plan_step", "realtime", "cpu"}
    for row in (out["plan_step"], out["realtime"]):
        assert row["calls"] == 5 and 0 < row["p50_ms"] <= row["p99_ms"]
    assert bench_step.latency_worker(10**6, 5) == 2  # no such CPU
