"""The planner's own QPs, dumped from real planning steps, against OSQP.

``planner_dump.planner_qps`` runs ``planner.plan_step`` (batched, the planner's
settings and warm starts) on random environments and rebuilds every DVB QP and
every present robot's formation QP exactly as the step built them
(``dvb.dvb_qp``, ``formation.formation_qp``), together with the answer the
planner used. Those answers are compared with OSQP (eps 1e-6, polishing) on
the instances OSQP solves; infeasible ones (the planner keeps the clamped
least-violation answer there) are counted, not compared.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from mmpt_jax.experiments.bench import planner_dump, qp_families
from mmpt_jax.planner import step as planner
from mmpt_jax.planner.params import Params
from mmpt_jax.solver.status import Status

ENVS, STEPS = 64, 20  # 1280 DVB and ~5000 formation instances
# The iteration counts docs/solver.md recommends (Dims defaults once adopted).


def _params():
    return Params().as_arrays()


def _osqp_quiet(fam):
    """OSQP at eps 1e-6 with polishing, its C-level chatter silenced."""
    saved = os.dup(1)
    null = os.open(os.devnull, os.O_WRONLY)
    os.dup2(null, 1)
    try:
        x, status, _ = qp_families.osqp_solve(fam, 1e-6, polish=True)
    finally:
        os.dup2(saved, 1)
        os.close(null)
        os.close(saved)
    return x, status


@pytest.fixture(scope="module")
def dumped():
    dvb, form = planner_dump.planner_qps(count=ENVS, steps=STEPS, seed=0, params=_params())
    return {name: (d, *_osqp_quiet(d.family)) for name, d in (("dvb", dvb), ("formation", form))}


@pytest.fixture(scope="module")
def ours(dumped):
    """The dumped QPs re-solved at the planner's settings and warm starts (the
    planner's answers, test_dump_reproduces_the_planner): (x clipped to the
    control box, status) per layer."""
    p = _params()
    out = {}
    for name, settings in (
        ("dvb", planner.dvb_settings(p)),
        ("formation", planner.formation_settings(p)),
    ):
        dump = dumped[name][0]
        sol = planner_dump.solve_dumped(dump, settings, blocks=2)
        n, fam = dump.family.P.shape[0], dump.family
        x = np.clip(np.asarray(sol.x), fam.l[:, :n], fam.u[:, :n])  # the control box
        out[name] = (x, np.asarray(sol.info.status))
    return out


def _solved_answers_are_accurate(dump, x_ref, status, ours_status, tol):
    """Where our status is SOLVED, OSQP solves the instance too and our answer
    is within ``tol`` of OSQP's and inside the bounds (1e-4): the status is
    not a label on whatever the iterations reached."""
    solved = ours_status == Status.SOLVED
    assert solved.sum() >= 1000
    assert np.all(status[solved] == Status.SOLVED), "SOLVED where OSQP does not solve"
    err = np.abs(dump.u.astype(float) - x_ref).max(axis=1)[solved]
    viol = qp_families.violation(dump.family, dump.u)[solved]
    print(dict(solved=int(solved.sum()), max_err=float(err.max()), max_viol=float(viol.max())))
    assert err.max() <= tol
    assert viol.max() <= 1e-4


def _compare(dump, x_ref, status):
    ok = status == Status.SOLVED
    err = np.abs(dump.u.astype(float) - x_ref).max(axis=1)[ok]
    viol = qp_families.violation(dump.family, dump.u)[ok]
    summary = dict(
        instances=dump.family.size,
        solved_by_osqp=int(ok.sum()),
        infeasible=int(np.sum(status == Status.PRIMAL_INFEASIBLE)),
        max_err=float(err.max()),
        p999_err=float(np.quantile(err, 0.999)),
        frac_err_le_1e3=float(np.mean(err <= 1e-3)),
        frac_err_le_1e4=float(np.mean(err <= 1e-4)),
        max_violation=float(viol.max()),
        frac_violation_le_1e4=float(np.mean(viol <= 1e-4)),
    )
    print(summary)
    return err, viol, summary


def test_dvb_qps_match_osqp(dumped):
    dump, x_ref, status = dumped["dvb"]
    err, viol, s = _compare(dump, x_ref, status)
    assert s["solved_by_osqp"] >= 1000
    assert s["frac_err_le_1e3"] >= 0.999, s
    assert s["max_err"] <= 5e-3, s
    assert s["max_violation"] <= 1e-4, s


def test_dvb_solved_answers_are_accurate(dumped, ours):
    """Measured: 1.2e-6 at most (the DVB QPs are polished)."""
    _solved_answers_are_accurate(*dumped["dvb"], ours["dvb"][1], 1e-4)


def test_formation_solved_answers_are_accurate(dumped, ours):
    """The 0.1 m/s of test_formation_qps_match_osqp covers the answers our
    solver does not call SOLVED (SOLVED_INACCURATE, MAX_ITER_REACHED: up to
    about 1 cm/s measured); a SOLVED one must be within 1e-3 of OSQP
    (measured: 3.4e-4 at most, the tolerances being 1e-4 on the residuals)."""
    _solved_answers_are_accurate(*dumped["formation"], ours["formation"][1], 1e-3)


def test_formation_qps_match_osqp(dumped):
    """The tight-region formation QPs (regions down to zero width, the first
    step's region often barely reachable) converge slowly for ADMM: at the
    planner's 50 cold-started iterations with the ρ rule about 99.9 % are
    within 1e-3 of OSQP (docs/solver.md, "The planner's QPs"); the rest are
    degenerate instances with errors up to about 1 cm/s."""
    dump, x_ref, status = dumped["formation"]
    err, viol, s = _compare(dump, x_ref, status)
    assert s["solved_by_osqp"] >= 1000
    assert s["frac_err_le_1e3"] >= 0.995, s
    assert s["frac_err_le_1e4"] >= 0.98, s
    assert s["max_err"] <= 0.1, s
    assert s["frac_violation_le_1e4"] >= 0.998, s
    assert s["max_violation"] <= 1e-2, s


def test_dump_reproduces_the_planner(dumped, ours):
    """The rebuilt QPs are the planner's: re-solving them at the planner's
    settings and warm starts gives the planner's answers."""
    for name in ("dvb", "formation"):
        e = np.abs(ours[name][0] - dumped[name][0].u).max(axis=1)
        assert np.quantile(e, 0.99) <= 1e-4, name
