"""``mmpt bench qp``: our batched ADMM (``mmpt_jax.solver.qp``) against OSQP, side by side.

Builds the two QP families of the planner (docs/model.md: the DVB MPC with H = 12,
i.e. N = 13 controls; the formation MPC with H_r = 5, N = 6 controls and
two two-sided regional rows per step), solves them with OSQP in a loop (set up
once, update q/l/u (and A), warm start) and with ``qp.solve`` jitted and vmapped,
and writes ``results/bench_qp.json`` and ``results/bench_qp.md``. The family
builders are public: the tests use the same instances.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from mmpt_jax.common import clitext, outdir
from mmpt_jax.common.atomic import write_text_atomic
from mmpt_jax.common.timing import machine

DVB = dict(n_steps=13, dt=0.1, w_u=0.5, w_x=1.0, u_max=2.0, x_max=30.0, f_max=2.5)
FORMATION = dict(n_steps=6, dt=0.1, w_u=0.1, w_x=5.0, u_max=4.0, x_max=30.0)


@dataclass(frozen=True)
class Family:
    """A batch of QPs: ``P`` (n,n) shared, ``q`` (B,n), ``A`` (m,n) or (B,m,n), ``l, u`` (B,m)."""

    name: str
    P: np.ndarray
    q: np.ndarray
    A: np.ndarray
    l: np.ndarray
    u: np.ndarray
    blocks: int = 1  # qp.QP.blocks: 2 where the axes are independent (no half-planes)

    @property
    def size(self) -> int:
        return self.q.shape[0]

    @property
    def shared_A(self) -> bool:
        return self.A.ndim == 2

    def take(self, count: int) -> Family:
        A = self.A if self.shared_A else self.A[:count]
        return replace(self, q=self.q[:count], A=A, l=self.l[:count], u=self.u[:count])

    def instance(self, i: int):
        A = self.A if self.shared_A else self.A[i]
        return self.P, self.q[i], A, self.l[i], self.u[i]


def _to_family(name: str, qps, blocks: int | None = None) -> Family:
    arr = lambda a: np.asarray(a, np.float32)
    A = arr(qps.A)
    if np.all(A == A[:1]):
        A = A[0]
    blocks = getattr(qps, "blocks", 1) if blocks is None else blocks
    return Family(name, arr(qps.P[0]), arr(qps.q), A, arr(qps.l), arr(qps.u), blocks)


def dvb_family(count: int, seed: int = 0, w_u: float | None = None, w_x: float | None = None):
    """DVB MPC instances: start anywhere in the workspace, goal up to 8 m away
    (controls saturate), field up to F_max (state bounds active near walls;
    some instances are infeasible: the field beats the controls at a wall)."""
    import jax

    from mmpt_jax.solver import mpc as M

    c = DVB
    rng = np.random.default_rng(seed)
    N = c["n_steps"]
    mpc = M.condensed_mpc(N, c["dt"], w_u or c["w_u"], w_x or c["w_x"])
    x0 = rng.uniform(-c["x_max"] + 0.2, c["x_max"] - 0.2, (count, 2))
    goal = np.clip(x0 + rng.uniform(-8.0, 8.0, (count, 2)), -c["x_max"], c["x_max"])
    x_ref = np.repeat(goal[:, None, :], N, axis=1)
    f = rng.normal(size=(count, 1, 2)) + 0.3 * rng.normal(size=(count, N, 2))
    norm = np.linalg.norm(f, axis=-1, keepdims=True)
    f = f * np.minimum(1.0, rng.uniform(0, c["f_max"], (count, 1, 1)) / np.maximum(norm, 1e-9))
    b = c["u_max"], c["x_max"]
    build = jax.vmap(lambda a, r, g: M.mpc_qp(mpc, a, r, g, -b[0], b[0], -b[1], b[1]))
    return _to_family("dvb", build(*(np.float32(v) for v in (x0, x_ref, f))))


def formation_family(count: int, seed: int = 1):
    """Formation MPC instances: a rotated rectangular cell per step (four
    half-planes as two two-sided rows along its axes), reference its centre,
    start in or just outside the cell; controls halved where the field is nonzero."""
    import jax

    from mmpt_jax.solver import mpc as M

    c = FORMATION
    rng = np.random.default_rng(seed)
    N = c["n_steps"]
    mpc = M.condensed_mpc(N, c["dt"], c["w_u"], c["w_x"])
    centre0 = rng.uniform(-25, 25, (count, 1, 2))
    drift = rng.uniform(-0.4, 0.4, (count, 1, 2)) * np.arange(1, N + 1)[None, :, None] * c["dt"]
    centre = centre0 + drift
    yaw = rng.uniform(-np.pi, np.pi, count)
    axes = np.stack([np.cos(yaw), np.sin(yaw), -np.sin(yaw), np.cos(yaw)], -1).reshape(count, 2, 2)
    normals = np.repeat(axes[:, None], N, axis=1)  # (B, N, 2 rows, 2)
    half = rng.uniform(0.2, 0.8, (count, 1, 2))
    mid = np.einsum("bnra,bna->bnr", normals, centre)
    lo, hi = mid - half, mid + half
    # start in the cell or up to 5 cm outside it (one step covers 0.2-0.4 m)
    local = rng.uniform(-1.0, 1.0, (count, 2)) * (half[:, 0] + 0.05)
    x0 = centre0[:, 0] + np.einsum("bra,br->ba", axes, local)
    f = np.where(rng.uniform(size=(count, 1, 1)) < 0.5, 0.0, 1.0) * rng.uniform(
        -1, 1, (count, 1, 2)
    )
    f = np.repeat(f, N, axis=1)
    u_max = np.where(np.any(f[:, 0] != 0, axis=-1), 0.5, 1.0)[:, None] * c["u_max"]
    x_max = c["x_max"]

    def one(a, r, g, um, nr, lo_, hi_):
        return M.mpc_qp(mpc, a, r, g, -um, um, -x_max, x_max, halfplanes=(nr, lo_, hi_))

    args = (x0, centre, f, u_max, normals, lo, hi)
    return _to_family("formation", jax.vmap(one)(*(np.float32(v) for v in args)))


# ----------------------------------------------------------------------------- OSQP


def _csc_pattern(A: np.ndarray):
    """CSC of the union sparsity pattern of A (m,n) or (B,m,n), and its gather index."""
    from scipy import sparse

    mask = np.any(A != 0, axis=0) if A.ndim == 3 else A != 0
    pattern = sparse.csc_matrix(mask.astype(float))
    rows = pattern.indices
    cols = np.repeat(np.arange(mask.shape[1]), np.diff(pattern.indptr))
    return pattern, rows, cols


def osqp_solve(fam: Family, eps: float, polish: bool = False, max_iter: int = 100_000):
    """OSQP in a loop (set up once, update, warm start). Returns x, status, seconds."""
    import osqp
    from scipy import sparse

    pattern, rows, cols = _csc_pattern(fam.A)
    A0 = fam.A if fam.shared_A else fam.A[0]
    A_csc = sparse.csc_matrix((A0[rows, cols].astype(float), pattern.indices, pattern.indptr))
    solver = osqp.OSQP()
    solver.setup(
        P=sparse.csc_matrix(np.triu(fam.P.astype(float))),
        q=fam.q[0].astype(float),
        A=A_csc,
        l=fam.l[0].astype(float),
        u=fam.u[0].astype(float),
        eps_abs=eps,
        eps_rel=eps,
        polishing=polish,
        verbose=False,
        max_iter=max_iter,
    )
    xs, status = np.zeros(fam.q.shape), np.zeros(fam.size, np.int32)
    start = time.perf_counter()
    for i in range(fam.size):
        upd = dict(q=fam.q[i].astype(float), l=fam.l[i].astype(float), u=fam.u[i].astype(float))
        if not fam.shared_A:
            upd["Ax"] = fam.A[i][rows, cols].astype(float)
        solver.update(**upd)
        res = solver.solve(raise_error=False)
        xs[i], status[i] = res.x, res.info.status_val
    return xs, status, time.perf_counter() - start


def osqp_reference(fam: Family):
    """High-accuracy reference: eps 1e-9 with polishing (x, status)."""
    x, status, _ = osqp_solve(fam, 1e-9, polish=True)
    return x, status


# ----------------------------------------------------------------------------- ours


def qp_axes(fam: Family):
    from mmpt_jax.solver.qp import QP

    return QP(P=None, q=0, A=None if fam.shared_A else 0, l=0, u=0, blocks=fam.blocks)


def batched_solver(fam: Family, settings):
    """jit(vmap(solve)) over the family's batched fields."""
    import jax

    from mmpt_jax.solver import qp as Q

    return jax.jit(jax.vmap(lambda p: Q.solve(p, settings), in_axes=(qp_axes(fam),)))


def as_qp(fam: Family):
    import jax.numpy as jnp

    from mmpt_jax.solver.qp import QP

    return QP(*(jnp.asarray(v) for v in (fam.P, fam.q, fam.A, fam.l, fam.u)), blocks=fam.blocks)


def accuracy(fam: Family, x: np.ndarray, x_ref: np.ndarray, ref_status: np.ndarray) -> dict:
    """max|u − u_ref| over instances OSQP solved, and our constraint violation."""
    ok = ref_status == 1
    err = np.max(np.abs(x[ok].astype(float) - x_ref[ok]), axis=1)
    A = fam.A.astype(float)
    Ax = x.astype(float) @ A.T if fam.shared_A else np.einsum("bmn,bn->bm", A, x)
    viol = np.maximum(np.maximum(Ax - fam.u, fam.l - Ax), 0.0)[ok].max(axis=1)
    return dict(
        max_err=float(err.max()),
        p999_err=float(np.quantile(err, 0.999)),
        frac_err_le_1e3=float(np.mean(err <= 1e-3)),
        frac_err_le_1e4=float(np.mean(err <= 1e-4)),
        max_violation=float(viol.max()),
    )


def _time(fn, *args, repeats: int = 5) -> float:
    import jax

    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - start)
    return best


def _compile_and_time(fam: Family, settings, batch: int):
    import jax

    sub = as_qp(fam.take(batch))
    fn = batched_solver(fam, settings)
    start = time.perf_counter()
    jax.block_until_ready(fn(sub))
    compile_s = time.perf_counter() - start
    run_s = _time(fn, sub, repeats=10 if batch > 64 else 100)
    return compile_s, run_s, fn(sub)


def flops_per_solve(fam: Family, settings) -> float:
    """Dense flops of one solve: per iteration one (n+m)² product (qp._admm_step)
    or, reduced, one m² product (qp._reduced_step); per check A·, P·, Aᵀ· (and,
    reduced, the x recovery K⁻¹Aᵀ·); per sub-problem when the family has blocks."""
    b = fam.blocks
    n, m = fam.P.shape[0] // b, fam.l.shape[1] // b
    checks = max(settings.iters // settings.check_every, 1) + 1
    per_iter = 2 * m * m if settings.reduced else 2 * (n + m) ** 2
    per_check = 2 * n * n + 4 * m * n + (2 * n * m if settings.reduced else 0)
    return b * (settings.iters * per_iter + checks * per_check)


def family_settings(name: str):
    """The benchmark's hand-tuned settings for each family, chosen from its
    sweep (docs/solver.md, "Hand-tuned settings"): a fixed ρ per row type
    (``mpc.row_rho``, ``rho_rule="fixed"``, one stage, no polishing), the
    reduced iteration, 40 iterations, tolerances tested once at the end,
    tiles of 512 sub-problems. ``Settings()`` needs none of this."""
    from mmpt_jax.solver import mpc as M
    from mmpt_jax.solver.qp import Settings

    N = DVB["n_steps"] if name == "dvb" else FORMATION["n_steps"]
    if name == "dvb":
        rho = M.row_rho(N, control=2.0, state=10.0)
    else:  # state rows inactive (the ±30 m box), the cell's rows tight
        rho = M.row_rho(N, control=1.0, state=1.0, halfplane=10.0, halfplanes_per_step=2)
    it = 40
    return Settings(
        rho=rho,
        rho_rule="fixed",
        rho_schedule=(1.0,),
        polish=False,
        iters=it,
        row_rho=False,
        check_every=it,
        reduced=True,
        batch_tile=512,
    )


def matmul_peak() -> float:
    """GFLOP/s of a 1024² float32 matmul in this process."""
    import jax
    import jax.numpy as jnp

    a = jnp.asarray(np.random.default_rng(0).normal(size=(1024, 1024)), jnp.float32)
    mm = jax.jit(lambda a: a @ a)
    return 2 * 1024**3 / _time(mm, a, repeats=10) / 1e9


def _sharded_solver(fam: Family, settings):
    """The batch split over all host devices (pmap), one vmap per device."""
    import jax

    from mmpt_jax.solver import qp as Q

    ndev = jax.device_count()
    axes = qp_axes(fam)
    inner = jax.vmap(lambda p: Q.solve(p, settings), in_axes=(axes,))
    fn = jax.pmap(inner, in_axes=(axes,))

    def put(qp):
        split = lambda a, ax: a if ax is None else a.reshape((ndev, -1) + a.shape[1:])
        return jax.tree_util.tree_map(split, qp, axes, is_leaf=lambda v: v is None)

    return fn, put


# ----------------------------------------------------------------------------- planner QPs


@dataclass(frozen=True)
class PlannerQPs:
    """QPs dumped from real planning steps, with the planner's warm starts and answers.

    ``family`` holds the instances (shared P and A); ``warm`` the warm start
    ``(x, z, y)`` the planner passed, each (B, ·); ``u`` (B, n) the planner's own
    answer (the clipped solution, in the QP's variables); ``step`` (B,) the
    planning step each came from.
    """

    family: Family
    warm: tuple
    u: np.ndarray
    step: np.ndarray


def _planner_qp_builders():
    """jit(vmap) builders of the DVB and formation QPs exactly as plan_step makes them."""
    import jax

    from mmpt_jax.planner import dvb, formation
    from mmpt_jax.planner.system import make_system, rot2

    def dvb_one(p, env, st, rec):
        sys = make_system(p, env.robot_mask)
        box = (rec.dvb.box_lo, rec.dvb.box_hi)
        problem = dvb.dvb_qp(p, p.dims.horizon, st.x_B, rec.dvb.x_ref, rec.dvb.f, sys.r_max, box)
        return problem, (st.dvb_warm.x, st.dvb_warm.z, st.dvb_warm.y), rec.dvb.u.reshape(-1)

    def form_one(p, env, st, rec):
        n = p.dims.formation_horizon + 1
        x_B, psi = rec.dvb.x[1 : n + 1], rec.dvb.psi[1 : n + 1]
        R1 = rot2(psi[0])

        def robot(x0, fk, active, reg, u_max, u_world):
            ref, lo, hi = formation.body_frame_bounds(x_B, psi, reg, psi[0])
            problem = formation.formation_qp(p, n, R1.T @ x0, R1.T @ fk, ref, lo, hi, u_max, active)
            return problem, (u_world @ R1).reshape(-1)

        problems, u = jax.vmap(robot)(
            st.x_k, rec.f_k, env.robot_mask, rec.regions, rec.u_max_k, rec.u_k
        )
        w = st.form_warm
        return problems, (w.x, w.z, w.y), u

    axes = (None, 0, 0, 0)
    return jax.jit(jax.vmap(dvb_one, in_axes=axes)), jax.jit(jax.vmap(form_one, in_axes=axes))


def planner_qps(count: int = 64, steps: int = 20, seed: int = 0, params=None, k_range=(2, None)):
    """Run ``planner.plan_step`` on ``count`` random environments for ``steps``
    steps and dump every DVB QP and every present robot's formation QP as the
    planner built them, with its warm starts and answers: ``(dvb, formation)``
    as :class:`PlannerQPs`."""
    import jax
    import jax.numpy as jnp

    from mmpt_jax.planner import step as planner
    from mmpt_jax.planner.params import Params
    from mmpt_jax.solver.qp import QP

    p = params if params is not None else Params().as_arrays()
    from mmpt_jax.experiments.bench.workload import random_envs

    envs, starts = random_envs(count, p.dims, seed, k_range)
    env = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *envs)
    init = jax.jit(jax.vmap(planner.initial_state, in_axes=(None, 0, None, 0)))
    state = init(p, env, jnp.zeros(2), jnp.asarray(starts))
    step = jax.jit(jax.vmap(planner.plan_step, in_axes=(None, 0, 0)))
    build_dvb, build_form = _planner_qp_builders()
    dumps = {"dvb": [], "formation": []}
    mask = np.asarray(env.robot_mask)
    for k in range(steps):
        new, rec = step(p, env, state)
        for name, build in (("dvb", build_dvb), ("formation", build_form)):
            problem, warm, u = jax.tree_util.tree_map(np.asarray, build(p, env, state, rec))
            if name == "formation":  # present robots only: (B, K, ...) -> (b, ...)
                problem, warm, u = jax.tree_util.tree_map(lambda a: a[mask], (problem, warm, u))
            dumps[name].append((problem, warm, u, np.full(u.shape[0], k)))
        state = new

    def gather(parts):
        cat = lambda *a: np.concatenate(a)
        problem, warm, u, k = jax.tree_util.tree_map(cat, *parts)
        fam = _to_family("planner", QP(*(problem.P, problem.q, problem.A, problem.l, problem.u)))
        return PlannerQPs(fam, tuple(np.float32(w) for w in warm), np.float32(u), k)

    return gather(dumps["dvb"]), gather(dumps["formation"])


def solve_dumped(dump: PlannerQPs, settings, warm: bool = True, blocks: int = 2):
    """Re-solve dumped instances with ``settings`` (vmapped, shared P and A;
    ``blocks`` as ``mpc.mpc_qp`` sets it: 2, one 1-D problem per axis)."""
    import jax
    import jax.numpy as jnp

    from mmpt_jax.solver import qp as Q

    fam = dump.family

    def one(problem, w):
        start = Q.Solution(*w, None) if warm else None
        return Q.solve(replace(problem, blocks=blocks), settings, warm_start=start)

    fn = jax.jit(jax.vmap(one, in_axes=(qp_axes(fam), 0)))
    return fn(as_qp(fam), tuple(jnp.asarray(w) for w in dump.warm))


def violation(fam: Family, x: np.ndarray) -> np.ndarray:
    """Per-instance max constraint violation of x."""
    A = fam.A.astype(float)
    Ax = x.astype(float) @ A.T if fam.shared_A else np.einsum("bmn,bn->bm", A, x)
    finite = lambda b: np.where(np.abs(b) >= 1e19, np.sign(b) * np.inf, b)
    return np.maximum(np.maximum(Ax - finite(fam.u), finite(fam.l) - Ax), 0.0).max(axis=1)


# ----------------------------------------------------------------------------- report


def _peers() -> list[str]:
    found = []
    for name in ("jaxopt", "qpax"):
        try:
            __import__(name)
            found.append(name)
        except ImportError:
            pass
    return found


def _sweep_rho(fam: Family, rho_a: float, rho_b: float):
    """ρ of a sweep point: (control, state) rows for the DVB family, (control
    and state, half-plane) rows for the formation family."""
    from mmpt_jax.solver import mpc as M

    if fam.name == "dvb":
        return M.row_rho(DVB["n_steps"], control=rho_a, state=rho_b)
    N = FORMATION["n_steps"]
    return M.row_rho(N, control=rho_a, state=rho_a, halfplane=rho_b, halfplanes_per_step=2)


def _sweep(fam: Family, ref, settings, grid) -> list[dict]:
    """Accuracy over (ρ_a, ρ_b, iterations) at the family's other settings."""
    rows = []
    for rho_a, rho_b, iters in grid:
        s = replace(settings, rho=_sweep_rho(fam, rho_a, rho_b), iters=iters, check_every=iters)
        sol = batched_solver(fam, s)(as_qp(fam))
        acc = accuracy(fam, np.asarray(sol.x), *ref)
        rows.append(dict(family=fam.name, rho_a=rho_a, rho_b=rho_b, iters=iters, **acc))
    return rows


def _bench_family(fam: Family, ref, settings, batches, osqp_rate) -> list[dict]:
    rows = []
    peak_flops = flops_per_solve(fam, settings)
    for batch in batches:
        compile_s, run_s, sol = _compile_and_time(fam, settings, batch)
        row = dict(family=fam.name, solver="ours", batch=batch, compile_s=compile_s)
        row.update(solves_per_s=batch / run_s, latency_ms=run_s * 1e3)
        row.update(ratio_to_osqp=row["solves_per_s"] / osqp_rate)
        row.update(gflops=peak_flops * batch / run_s / 1e9)
        if batch == fam.size:
            row.update(accuracy(fam, np.asarray(sol.x), *ref))
            status = np.asarray(sol.info.status)
            row.update(
                infeasible_ref=int(np.sum(ref[1] == 3)),
                infeasible_found=int(np.sum((status == 3) & (ref[1] == 3))),
                false_infeasible=int(np.sum((status == 3) & (ref[1] == 1))),
            )
        rows.append(row)
    return rows


def _osqp_rows(fam: Family, ref) -> tuple[list[dict], float]:
    rows, rate = [], 0.0
    for eps in (1e-3, 1e-5):
        # Best of three passes, like every timing here (this VM's noise only slows).
        runs = [osqp_solve(fam, eps) for _ in range(3)]
        x, seconds = runs[0][0], min(r[2] for r in runs)
        row = dict(family=fam.name, solver=f"osqp eps={eps:g}", batch=1)
        row.update(solves_per_s=fam.size / seconds, latency_ms=seconds / fam.size * 1e3)
        row.update(accuracy(fam, x, *ref))
        rate = rate or row["solves_per_s"]  # the eps = 1e-3 loop is the baseline
        rows.append(row)
    for row in rows:
        row["ratio_to_osqp"] = row["solves_per_s"] / rate
    return rows, rate


def _quiet(fn, *args, **kw):
    """Call fn with the C-level stdout (OSQP's polishing chatter) silenced."""
    import sys

    sys.stdout.flush()
    saved, null = os.dup(1), os.open(os.devnull, os.O_WRONLY)
    os.dup2(null, 1)
    try:
        return fn(*args, **kw)
    finally:
        os.dup2(saved, 1)
        os.close(null)
        os.close(saved)


def _planner_rows(quick: bool) -> list[dict]:
    """The planner's own QPs (dumped from real steps, its settings and warm
    starts): OSQP's loop against ours batched over the whole dump and at batch 1."""
    import jax
    import jax.numpy as jnp

    from mmpt_jax.planner import step as planner
    from mmpt_jax.planner.params import Params
    from mmpt_jax.solver import qp as Q

    p = Params().as_arrays()
    count, steps = (16, 8) if quick else (128, 32)
    dumps = planner_qps(count=count, steps=steps, seed=0, params=p)
    rows = []
    for name, dump, settings in zip(
        ("planner dvb", "planner formation"),
        dumps,
        (planner.dvb_settings(p), planner.formation_settings(p)),
        strict=True,
    ):
        fam = dump.family
        x_ref, status = _quiet(osqp_solve, fam, 1e-6, polish=True)[:2]
        _, _, seconds = _quiet(osqp_solve, fam, 1e-3)
        rate = fam.size / seconds
        rows.append(
            dict(
                family=name,
                solver="osqp eps=0.001",
                batch=1,
                solves_per_s=rate,
                ratio_to_osqp=1.0,
                latency_ms=seconds / fam.size * 1e3,
            )
        )

        def one(problem, w, settings=settings):
            start = Q.Solution(*w, None)
            return Q.solve(replace(problem, blocks=2), settings, warm_start=start)

        for batch in (1, fam.size):
            sub = fam.take(batch)
            qp, warm = as_qp(sub), tuple(jnp.asarray(w[:batch]) for w in dump.warm)
            fn = jax.jit(jax.vmap(one, in_axes=(qp_axes(sub), 0)))
            start = time.perf_counter()
            jax.block_until_ready(fn(qp, warm))
            compile_s = time.perf_counter() - start
            run_s = _time(fn, qp, warm, repeats=20 if batch == 1 else 5)
            row = dict(
                family=name,
                solver="ours (planner settings)",
                batch=batch,
                compile_s=compile_s,
                solves_per_s=batch / run_s,
                ratio_to_osqp=batch / run_s / rate,
                latency_ms=run_s * 1e3,
            )
            if batch == fam.size:  # the planner's own answers against OSQP
                row.update(accuracy(fam, dump.u, x_ref, status))
                row.update(infeasible_ref=int(np.sum(status == 3)), instances=fam.size)
            rows.append(row)
    return rows


def _format_rows(rows, cols) -> list[str]:
    """Markdown lines of ``rows`` with ``(key, format)`` columns (blank if missing)."""
    lines = ["| " + " | ".join(c for c, _ in cols) + " |", "|" + " --- |" * len(cols)]
    for row in rows:
        lines.append(
            "| " + " | ".join(f.format(row[c]) if c in row else "" for c, f in cols) + " |"
        )
    return lines


def _sweep_cell(row: dict, key: str) -> str:
    value = row[key]
    return f"{value:.2e}" if isinstance(value, float) and not key.startswith("rho") else str(value)


def _markdown(report: dict) -> str:
    cols = [
        ("family", "{}"),
        ("solver", "{}"),
        ("batch", "{}"),
        ("solves_per_s", "{:,.0f}"),
        ("ratio_to_osqp", "{:.1f}×"),
        ("latency_ms", "{:.3f}"),
        ("compile_s", "{:.2f}"),
        ("gflops", "{:.1f}"),
        ("max_err", "{:.1e}"),
        ("p999_err", "{:.1e}"),
        ("max_violation", "{:.1e}"),
    ]
    lines = _format_rows(report["speed"], cols)
    out = [f"# QP benchmark ({report['machine']})", "", *lines, ""]
    out.append(f"Dense matmul peak in this run: {report['matmul_gflops']:.0f} GFLOP/s.")
    out.append("Ratios are to the OSQP loop at eps 1e-3 of the same family, in this process.")
    for name, text in report["settings"].items():
        out += ["", f"Settings ({name}): `{text}`"]
    out += ["", "## ρ / iteration sweep (batch = family size)", ""]
    out += ["ρ_a: control rows (DVB), control and state rows (formation); ρ_b: state"]
    out += ["rows (DVB), the cell's half-plane rows (formation). The family's other settings.", ""]
    keys = ["family", "rho_a", "rho_b", "iters", "max_err", "p999_err", "frac_err_le_1e4"]
    keys.append("max_violation")
    out += ["| " + " | ".join(keys) + " |", "|" + " --- |" * len(keys)]
    for row in report["sweep"]:
        cells = [_sweep_cell(row, k) for k in keys]
        out.append("| " + " | ".join(cells) + " |")
    out += ["", "## Ill-conditioned DVB weights (Ω_u = 0.05, Ω_x = 10)", ""]
    keys = ["scaling", "iters", "max_err", "p999_err", "frac_err_le_1e4"]
    out += ["| " + " | ".join(keys) + " |", "|" + " --- |" * len(keys)]
    for row in report["ill_conditioned"]:
        cells = [f"{row[k]:.2e}" if isinstance(row[k], float) else str(row[k]) for k in keys]
        out.append("| " + " | ".join(cells) + " |")
    out += ["", "## The planner's own QPs (dumped from real planning steps)", ""]
    out += ["Instances from `planner.plan_step` on random environments, the planner's"]
    out += ["settings and warm starts; accuracy of the planner's own answers against"]
    out += ["OSQP (eps 1e-6, polished) on the instances OSQP solves.", ""]
    keys = [
        ("family", "{}"),
        ("solver", "{}"),
        ("batch", "{}"),
        ("solves_per_s", "{:,.0f}"),
        ("ratio_to_osqp", "{:.1f}×"),
        ("latency_ms", "{:.3f}"),
        ("max_err", "{:.1e}"),
        ("p999_err", "{:.1e}"),
        ("frac_err_le_1e3", "{:.4f}"),
        ("max_violation", "{:.1e}"),
        ("infeasible_ref", "{}"),
    ]
    out += _format_rows(report.get("planner", []), keys)
    for name, text in report.get("planner_settings", {}).items():
        out += ["", f"{name}: `{text}`"]
    if report["peers"]:
        out += ["", f"Peers importable: {', '.join(report['peers'])} (not benchmarked here)."]
    return "\n".join(out) + "\n"


def run(quick: bool = False) -> dict:
    """The whole benchmark; returns the report dictionary."""
    import jax

    from mmpt_jax.solver.qp import Settings

    count = 256 if quick else 4096
    batches = [1, 64, count] if quick else [1, 64, 1024, 4096]
    report = dict(machine=machine())
    report.update(devices=jax.device_count(), peers=_peers(), settings={})
    report["matmul_gflops"] = matmul_peak()
    speed, sweep = [], []
    for fam in (dvb_family(count), formation_family(count)):
        settings = family_settings(fam.name)
        report["settings"][fam.name] = _settings_text(settings)
        ref = osqp_reference(fam)
        osqp_rows, rate = _osqp_rows(fam, ref)
        speed += osqp_rows + _bench_family(fam, ref, settings, batches, rate)
        # The general-purpose defaults, for comparison (full batch only).
        default = _bench_family(fam, ref, Settings(), [count], rate)[0]
        speed.append(dict(default, solver="ours, Settings() defaults"))
        # Sharded over the host devices only where P and A are shared (the
        # formation family factorises per instance: looped LAPACK calls,
        # docs/solver.md "LAPACK calls"; not measured sharded).
        if jax.device_count() > 1 and fam.shared_A:
            fn, put = _sharded_solver(fam, settings)
            qps = put(as_qp(fam))
            jax.block_until_ready(fn(qps))
            seconds = _time(fn, qps, repeats=10)
            speed.append(
                dict(
                    family=fam.name,
                    solver=f"ours, {jax.device_count()} devices",
                    batch=count,
                    solves_per_s=count / seconds,
                    latency_ms=seconds * 1e3,
                    ratio_to_osqp=count / seconds / rate,
                    gflops=flops_per_solve(fam, settings) * count / seconds / 1e9,
                )
            )
        pairs = [(1.0, 1.0), (2.0, 2.0), (4.0, 4.0), (1.0, 10.0), (2.0, 10.0), (2.0, 20.0)]
        grid = (
            [(2.0, 10.0, 25), (2.0, 10.0, 40)]
            if quick
            else [(a, b, i) for a, b in pairs for i in (25, 40, 60, 100)]
        )
        sweep += _sweep(fam, ref, settings, grid)
    dvb_settings = family_settings("dvb")
    report.update(
        speed=speed, sweep=sweep, ill_conditioned=_ill_conditioned(count, dvb_settings, quick)
    )
    report["planner"] = _planner_rows(quick)
    report["planner_settings"] = {k: _settings_text(v) for k, v in _planner_settings().items()}
    return report


def _settings_text(s) -> str:
    """repr of Settings with a per-row ρ written as runs ``value×count``."""
    rho = np.asarray(s.rho)
    if rho.ndim == 0:
        return repr(s)
    runs, start = [], 0
    for i in range(1, rho.size + 1):
        if i == rho.size or rho[i] != rho[start]:
            runs.append(f"{rho[start]:g}×{i - start}")
            start = i
    return repr(replace(s, rho=0.0)).replace("rho=0.0", f"rho=[{', '.join(runs)}]")


def _planner_settings() -> dict:
    from mmpt_jax.planner import step as planner
    from mmpt_jax.planner.params import Params

    p = Params().as_arrays()
    return dict(dvb=planner.dvb_settings(p), formation=planner.formation_settings(p))


def _ill_conditioned(count: int, settings, quick: bool) -> list[dict]:
    fam = dvb_family(count, w_u=0.05, w_x=10.0)
    ref = osqp_reference(fam)
    rows = []
    for scaling in (0, 10):
        for mult in (1, 4):
            s = replace(settings, scaling=scaling, iters=settings.iters * mult)
            sol = batched_solver(fam, s)(as_qp(fam))
            rows.append(
                dict(scaling=scaling, iters=s.iters, **accuracy(fam, np.asarray(sol.x), *ref))
            )
    return rows


def main(argv: list[str] | None = None) -> int:
    """``mmpt bench qp [--quick] [--out DIR]``."""
    parser = argparse.ArgumentParser(prog="mmpt bench qp", description=clitext.description(__doc__))
    parser.add_argument("--quick", action="store_true", help="small sizes, a smoke run")
    parser.add_argument("--out", default="results", help="output folder (default results/)")
    args = parser.parse_args(argv)
    problem = outdir.not_a_folder(Path(args.out))
    if problem:  # refused before any work
        print(f"mmpt bench qp: error: {problem}", file=sys.stderr)
        return 2
    flags = os.environ.get("XLA_FLAGS")
    if "device_count" not in (flags or "") and not args.quick:
        # Two host devices beat one device with two threads (takes effect only
        # when the XLA backend has not started yet).
        os.environ["XLA_FLAGS"] = f"{flags or ''} --xla_force_host_platform_device_count=2"
    try:
        report = run(quick=args.quick)
    finally:
        if flags is None:
            os.environ.pop("XLA_FLAGS", None)
        else:
            os.environ["XLA_FLAGS"] = flags
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    text = _markdown(report)
    write_text_atomic(out / "bench_qp.json", json.dumps(report, indent=2))
    write_text_atomic(out / "bench_qp.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
