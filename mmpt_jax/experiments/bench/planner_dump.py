"""The planner's own QPs for ``mmpt bench qp``: every DVB and formation QP
that ``planner.plan_step`` builds on random environments, dumped with the
planner's warm starts and answers, and re-solved (docs/solver.md, "The
planner's QPs").
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import jax
import jax.numpy as jnp
import numpy as np

from mmpt_jax.experiments.bench.qp_families import Family, as_qp, qp_axes, to_family
from mmpt_jax.experiments.bench.workload import random_envs
from mmpt_jax.planner import dvb, formation
from mmpt_jax.planner import step as planner
from mmpt_jax.planner.params import Params
from mmpt_jax.planner.system import make_system, rot2
from mmpt_jax.solver.qp import QP, Solution, solve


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


def _builders():
    """jit(vmap) builders of the DVB and formation QPs exactly as plan_step makes them."""

    def dvb_one(p, env, st, rec):
        system = make_system(p, env.robot_mask)
        box = (rec.dvb.box_lo, rec.dvb.box_hi)
        problem = dvb.dvb_qp(
            p, p.dims.horizon, st.x_B, rec.dvb.x_ref, rec.dvb.f, st.v_B, system.r_max, box
        )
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
    p = params if params is not None else Params().as_arrays()
    envs, starts = random_envs(count, p.dims, seed, k_range)
    env = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *envs)
    init = jax.jit(jax.vmap(planner.initial_state, in_axes=(None, 0, None, 0)))
    state = init(p, env, jnp.zeros(2), jnp.asarray(starts))
    step = jax.jit(jax.vmap(planner.plan_step, in_axes=(None, 0, 0)))
    build_dvb, build_form = _builders()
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
        fam = to_family("planner", QP(*(problem.P, problem.q, problem.A, problem.l, problem.u)))
        return PlannerQPs(fam, tuple(np.float32(w) for w in warm), np.float32(u), k)

    return gather(dumps["dvb"]), gather(dumps["formation"])


def solve_dumped(dump: PlannerQPs, settings, warm: bool = True, blocks: int = 2):
    """Re-solve dumped instances with ``settings`` (vmapped, shared P and A;
    ``blocks`` as ``mpc.mpc_qp`` sets it: 2, one 1-D problem per axis)."""
    fam = dump.family

    def one(problem, w):
        start = Solution(*w, None) if warm else None
        return solve(replace(problem, blocks=blocks), settings, warm_start=start)

    fn = jax.jit(jax.vmap(one, in_axes=(qp_axes(fam), 0)))
    return fn(as_qp(fam), tuple(jnp.asarray(w) for w in dump.warm))
