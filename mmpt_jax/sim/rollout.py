"""The closed loop (docs/model.md, "The closed loop"): the planner drives the world, the world is
judged by its geometry.

One rollout is a ``lax.scan`` of (perceive, plan, world update, metrics) over a
fixed number of steps; a batch of rollouts is a ``vmap`` of it, split over
every local JAX device when there are several (:mod:`mmpt_jax.common.devices`).
Everything random comes from one explicit PRNG key per environment, so the
same seed gives the same run.

The carry is ``(planner State, World)``. Per step the scan emits the executed
state, the ground-truth metrics (:mod:`mmpt_jax.sim.metrics`) and, when asked for,
the planner's full record (for pictures; it is large).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mmpt_jax.common import devices, memory
from mmpt_jax.common.pytree import pytree
from mmpt_jax.planner import step as planner
from mmpt_jax.planner.params import Params
from mmpt_jax.planner.realtime import RealtimeStep
from mmpt_jax.planner.system import make_system
from mmpt_jax.planner.types import Env, State
from mmpt_jax.sim import metrics, world

Array = Any


@pytree
class Trace:
    """What one rollout emits per step (leading axis T; B before it in a batch).

    | field   | type              | meaning                                    |
    |---------|-------------------|--------------------------------------------|
    | state   | State (T, ...)    | executed planner state after each step     |
    | world   | World (T, ...)    | ground truth after each step               |
    | metrics | Metrics (T, ...)  | ground-truth metrics of each step          |
    | record  | Record or None    | the planner's record (``records=True``)    |
    """

    state: Any
    world: Any
    metrics: Any
    record: Any


def closed_loop_step(params: Params, env0: Env, carry, key, records: bool):
    """One step: perceive, plan, move the world, judge the executed geometry."""
    state, w = carry
    env = world.perceive(w, env0)
    new, record = planner.plan_step(params, env, state)
    w_new = world.world_step(w, key, new.x_B, params.dt)
    truth = world.perceive(w_new, env0)
    system = make_system(params, env0.robot_mask)
    m = metrics.step_metrics(params, system, truth, state, new, record)
    out = Trace(new, w_new, m, record if records else None)
    return (new, w_new), out


def rollout(
    params: Params,
    env0: Env,
    world0,
    state0: State,
    key,
    steps: int,
    records=False,
    emit: Callable | None = None,
    start=0,
):
    """``steps`` closed-loop steps from (state0, world0); returns (carry, Trace).

    Step ``i`` (counted from ``start``, which may be traced) draws its world
    noise from ``fold_in(key, i)``, so a run cut into chunks is the same run.
    ``emit``, if given, maps each step's :class:`Trace` to what the scan keeps
    (a sweep keeps metrics and a compact trajectory, not the warm starts)."""
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(start + jnp.arange(steps))

    def body(c, k):
        c, out = closed_loop_step(params, env0, c, k, records)
        return c, (out if emit is None else emit(out))

    return jax.lax.scan(body, (state0, world0), keys)


def start(params: Params, env0: Env, world0, x_B0, psi_B0) -> State:
    """The initial planner state, seeing the world as it is at t = 0."""
    return planner.initial_state(params, world.perceive(world0, env0), x_B0, psi_B0)


def _batch_axes(params_batched: bool):
    return (0 if params_batched else None, 0, 0, 0, 0, None)


class Runner:
    """Compiled closed-loop runs, chunked so that progress can be reported.

    ``run(init, keys, steps, records, progress, emit, phase)`` runs one environment (init
    unbatched, ``keys`` one key) or a batch (init with a leading axis B, ``keys``
    (B,)). Parameters may be shared (unbatched) or per environment. A batch is
    split over all local devices when B divides evenly, one program per
    device on its slice (:mod:`mmpt_jax.common.devices`). Each program is
    compiled once (ahead of time, so ``compile_s`` is measured apart from the
    run) and reused for every chunk of the same length.
    """

    def __init__(self, chunk: int = 50):
        self.chunk = chunk
        self.compile_s = 0.0
        self._compiled: dict = {}

    def _program(self, key, args, steps: int, records: bool, emit: Callable | None):
        if key not in self._compiled:
            batched, params_batched = key[:2]

            def one(p, e, w, s, k, start):
                return rollout(p, e, w, s, k, steps, records, emit, start)

            f = one
            if batched:
                axes = _batch_axes(params_batched)
                f = devices.per_device(
                    jax.vmap(one, in_axes=axes), [a == 0 for a in axes], jnp.shape(args[4])[0]
                )
            t0 = time.perf_counter()
            self._compiled[key] = jax.jit(f).lower(*args).compile()
            self.compile_s += time.perf_counter() - t0
        return self._compiled[key]

    def run(
        self,
        init,
        keys,
        steps: int,
        records=False,
        progress: Callable | None = None,
        emit: Callable | None = None,
        phase: Callable[[str], None] | None = None,
    ):
        params, env0, w, x_B0, psi_B0 = init
        batched, params_batched = batching(init)
        if batched:
            p_axis = 0 if params_batched else None
            start_b = jax.vmap(start, in_axes=(p_axis, 0, 0, 0, 0))
            state = jax.jit(start_b)(params, env0, w, x_B0, psi_B0)
            n = psi_B0.shape[0]
            env0, w, state, keys = devices.place((env0, w, state, keys), n)
            if params_batched:
                params = devices.place(params, n)
        else:
            state = jax.jit(start)(params, env0, w, x_B0, psi_B0)
        trace, done = None, 0
        axis = 1 if batched else 0
        while done < steps:
            n = min(self.chunk, steps - done)
            args = (params, env0, w, state, keys, np.int32(done))
            leaves, treedef = jax.tree_util.tree_flatten(args)
            sig = (treedef, tuple((jnp.shape(x), jnp.result_type(x)) for x in leaves))
            key = (batched, params_batched, n, records, emit, sig)
            if phase is not None:  # say so while a program compiles (a progress bar's note)
                phase("compiling" if key not in self._compiled else "")
            program = self._program(key, args, n, records, emit)
            if phase is not None:
                phase("")
            (state, w), part = program(*args)
            part = jax.device_get(part)
            if trace is None:  # the whole run's arrays, filled chunk by chunk (held once)
                trace = jax.tree_util.tree_map(lambda x: _empty_run(x, axis, steps), part)
            at = (slice(None),) * axis + (slice(done, done + n),)
            jax.tree_util.tree_map(lambda whole, x, at=at: whole.__setitem__(at, x), trace, part)
            done += n
            if progress is not None:
                progress(n)
        return trace

    def host_bytes(
        self, init, steps: int, records=False, emit: Callable | None = None, environments=None
    ) -> int:
        """About the memory :meth:`run` holds for these arguments: the whole
        run's trace, one chunk's output besides it and the carry (from the
        shapes of one environment's step, :func:`step_bytes`, times the
        batch, or times ``environments`` where ``init`` is one of them)."""
        per_step, carry = step_bytes(init, records, emit)
        n = environments or environment_count(init)
        return n * (per_step * (steps + min(self.chunk, steps)) + 2 * carry)

    def memory_problem(
        self, init, steps: int, records=False, emit=None, environments=None, extra: int = 0
    ) -> str | None:
        """A one-line refusal if :meth:`host_bytes` (plus ``extra`` bytes held
        besides) exceeds the memory available (:mod:`mmpt_jax.common.memory`), else None."""
        per_step, _ = step_bytes(init, records, emit)
        n = environments or environment_count(init)
        need = self.host_bytes(init, steps, records, emit, n) + extra
        what = (
            f"its trace ({memory.human(per_step)} per environment and step × {steps:,} steps "
            f"× {n:,} environment{'s' if n > 1 else ''})"
        )
        return memory.too_large(need, what)


def batching(init) -> tuple[bool, bool]:
    """(a batch of environments, parameters per environment) for ``init``
    ``(params, env0, world0, x_B0, psi_B0)``: a batch has one heading per environment."""
    batched = np.ndim(init[4]) == 1
    return batched, batched and np.ndim(init[0].dt) == 1


def environment_count(init) -> int:
    return np.shape(init[4])[0] if batching(init)[0] else 1


def _empty_run(x: np.ndarray, axis: int, steps: int) -> np.ndarray:
    shape = list(np.shape(x))
    shape[axis] = steps
    return np.empty(shape, np.asarray(x).dtype)


_STEP_BYTES: dict = {}


def step_bytes(init, records=False, emit: Callable | None = None) -> tuple[int, int]:
    """(bytes one environment's closed-loop step emits, bytes of its carry)
    for ``init`` (one environment or a batch, whose first environment's shapes
    are used), from the shapes JAX infers without running anything; cached
    per shape signature, so a run pays one trace (about a second) per size."""
    batched, params_batched = batching(init)

    def one(x, axis0: bool):
        return jax.ShapeDtypeStruct(np.shape(x)[1:] if axis0 else np.shape(x), x.dtype)

    params, env0, w, x_B0, psi_B0 = init
    params = jax.tree_util.tree_map(lambda x: one(x, params_batched), params)
    rest = jax.tree_util.tree_map(lambda x: one(x, batched), (env0, w, x_B0, psi_B0))
    leaves, treedef = jax.tree_util.tree_flatten((params, rest))
    sig = (records, emit, treedef, tuple((x.shape, str(x.dtype)) for x in leaves))
    if sig not in _STEP_BYTES:

        def f(params, env0, w, x_B0, psi_B0):
            state = start(params, env0, w, x_B0, psi_B0)
            carry, out = closed_loop_step(params, env0, (state, w), jax.random.key(0), records)
            return carry, (out if emit is None else emit(out))

        carry, out = jax.eval_shape(f, params, *rest)
        size = lambda t: sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(t))
        _STEP_BYTES[sig] = (size(out), size(carry))
    return _STEP_BYTES[sig]


def plan_latency_ms(params: Params, env0: Env, trace: Trace, samples: int = 200) -> np.ndarray:
    """Wall-clock latency of the jitted single-environment planning step (ms),
    measured on states and worlds taken from an unbatched trace. The step is
    called as a controller calls it (:class:`mmpt_jax.planner.realtime.RealtimeStep`,
    packed buffers), its inputs on the device before the clock starts."""
    T = np.asarray(trace.state.step).shape[0]
    idx = np.linspace(0, T - 1, min(samples, T)).astype(int)
    take = lambda tree, i: jax.tree_util.tree_map(lambda x: jnp.asarray(x[i]), tree)
    s0, w0 = take(trace.state, idx[0]), take(trace.world, idx[0])
    rt = RealtimeStep(params, world.perceive(w0, env0), s0)
    p = rt.pack_params(params)
    out = []
    for i in idx:
        s, w = take(trace.state, i), take(trace.world, i)
        s_b, e_b = rt.pack_state(s), rt.pack_env(world.perceive(w, env0))
        jax.block_until_ready((s_b, e_b))
        t0 = time.perf_counter()
        jax.block_until_ready(rt(p, e_b, s_b)[0])
        out.append((time.perf_counter() - t0) * 1e3)
    return np.asarray(out)
