"""The benchmark's peers (mmpt_jax.experiments.bench.peers): ProxQP and qpax get
the same QPs as OSQP and ours, checked against OSQP at eps 1e-9."""

from __future__ import annotations

import os
from dataclasses import replace

import numpy as np
import pytest

from mmpt_jax.experiments.bench import peers
from mmpt_jax.experiments.bench import qp as bench_qp
from mmpt_jax.experiments.bench import qp_families as qf
from mmpt_jax.solver.qp import INF

COUNT = 32


@pytest.fixture(scope="module", params=["dvb", "formation"])
def family(request):
    """A small family (shared A for the DVB, per-instance A for the formation)
    and OSQP's answers at eps 1e-9."""
    make = qf.dvb_family if request.param == "dvb" else qf.formation_family
    fam = make(COUNT)
    return fam, bench_qp._quiet(qf.osqp_reference, fam)


def test_both_peers_are_installed_with_the_test_extra():
    assert set(peers.available()) == set(peers.PEERS)


def test_proxsuite_matches_osqp(family):
    fam, ref = family
    x, solved, seconds, solve_seconds = peers.proxsuite_solve(fam, 1e-9, threads=2)
    assert solved.all() and seconds > solve_seconds > 0
    acc = qf.accuracy(fam, x, *ref)
    assert acc["max_err"] < 1e-6 and acc["max_violation"] < 1e-6


def test_qpax_matches_osqp_in_float32(family):
    fam, ref = family
    fn, args = peers.qpax_solver(fam, peers.QPAX_TOL)
    x, converged = fn(*args)
    acc = qf.accuracy(fam, np.asarray(x), *ref)
    assert acc["max_err"] < 1e-3 and acc["max_violation"] < 1e-4
    assert np.asarray(converged).shape == (COUNT,)


def test_qpax_rows_drop_infinite_sides_and_bound_the_rest():
    fam = qf.dvb_family(4)
    l, u = fam.l.copy(), fam.u.copy()
    u[:, 0] = INF  # row 0 has no upper side anywhere: dropped
    l[1:, 1] = -INF  # row 1's lower side is infinite in some instances: kept, far
    G, h = peers.qpax_inequalities(replace(fam, l=l, u=u))
    m = fam.l.shape[1]
    assert G.shape == (2 * m - 1, fam.P.shape[0]) and h.shape == (4, 2 * m - 1)
    assert np.all(np.isfinite(h)) and np.all(h[1:, m] == peers._QPAX_FAR)
    np.testing.assert_array_equal(G[: m - 1], fam.A[1:])
    np.testing.assert_array_equal(G[m - 1 :], -fam.A)


def test_benchmark_rows_of_the_peers(family):
    """The benchmark's rows for each peer carry its speed, accuracy and solved
    share; a peer that is not installed is named as missing."""
    fam, ref = family
    rows = bench_qp._peer_rows(fam, ref, osqp_rate=1.0, found=peers.available())
    name = f"proxsuite eps=0.001, {len(os.sched_getaffinity(0))} threads"
    solvers = [r["solver"] for r in rows]
    assert solvers == [name, name + ", solve only", "qpax (vmap, float32)"]
    for row in rows:
        assert row["batch"] == COUNT and row["solves_per_s"] > 0 and 0 <= row["solved"] <= 1
        assert row["max_err"] < 1e-2
    assert "not installed, so not measured: qpax" in bench_qp._peers_line({"proxsuite": "0.8"})
    assert "not installed" not in bench_qp._peers_line(peers.available())
