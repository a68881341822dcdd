"""``mmpt bench qp``: our batched ADMM (``mmpt_jax.solver.qp``) against OSQP, side by side.

Builds the two QP families of the planner (docs/model.md: the DVB MPC with H = 12,
i.e. N = 13 controls; the formation MPC with H_r = 5, N = 6 controls and
two two-sided regional rows per step), solves them with OSQP in a loop (set up
once, update q/l/u (and A), warm start) and with ``qp.solve`` jitted and vmapped,
and writes ``results/bench_qp.json`` and ``results/bench_qp.md``. The family
builders and both solvers on them are in :mod:`mmpt_jax.experiments.bench.qp_families`
(the tests use the same instances), the planner's own QPs in
:mod:`mmpt_jax.experiments.bench.planner_dump`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mmpt_jax.common import clitext, outdir
from mmpt_jax.common.atomic import write_text_atomic
from mmpt_jax.common.tables import markdown_lines
from mmpt_jax.common.timing import machine
from mmpt_jax.experiments.bench import peers
from mmpt_jax.experiments.bench.planner_dump import planner_qps
from mmpt_jax.experiments.bench.qp_families import (
    DVB,
    FORMATION,
    Family,
    accuracy,
    as_qp,
    batched_solver,
    dvb_family,
    family_settings,
    flops_per_solve,
    formation_family,
    osqp_reference,
    osqp_solve,
    qp_axes,
)
from mmpt_jax.planner import step as planner
from mmpt_jax.planner.params import Params
from mmpt_jax.solver.mpc import row_rho
from mmpt_jax.solver.qp import Settings, Solution, solve
from mmpt_jax.solver.status import Status


def _time(fn, *args, repeats: int = 5) -> float:
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - start)
    return best


def _compile_and_time(fam: Family, settings, batch: int):
    sub = as_qp(fam.take(batch))
    fn = batched_solver(fam, settings)
    start = time.perf_counter()
    jax.block_until_ready(fn(sub))
    compile_s = time.perf_counter() - start
    run_s = _time(fn, sub, repeats=10 if batch > 64 else 100)
    return compile_s, run_s, fn(sub)


def matmul_peak() -> float:
    """GFLOP/s of a 1024² float32 matmul in this process."""
    a = jnp.asarray(np.random.default_rng(0).normal(size=(1024, 1024)), jnp.float32)
    mm = jax.jit(lambda a: a @ a)
    return 2 * 1024**3 / _time(mm, a, repeats=10) / 1e9


def _sharded_solver(fam: Family, settings):
    """The batch split over all host devices (pmap), one vmap per device."""
    ndev = jax.device_count()
    axes = qp_axes(fam)
    inner = jax.vmap(lambda p: solve(p, settings), in_axes=(axes,))
    fn = jax.pmap(inner, in_axes=(axes,))

    def put(qp):
        split = lambda a, ax: a if ax is None else a.reshape((ndev, -1) + a.shape[1:])
        return jax.tree_util.tree_map(split, qp, axes, is_leaf=lambda v: v is None)

    return fn, put


# ----------------------------------------------------------------------------- report


def _sweep_rho(fam: Family, rho_a: float, rho_b: float):
    """ρ of a sweep point: (control, state) rows for the DVB family, (control
    and state, half-plane) rows for the formation family."""
    if fam.name == "dvb":
        return row_rho(DVB["n_steps"], control=rho_a, state=rho_b)
    N = FORMATION["n_steps"]
    return row_rho(N, control=rho_a, state=rho_a, halfplane=rho_b, halfplanes_per_step=2)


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
            row.update(solved=float(np.mean(status == Status.SOLVED)))
            row.update(
                infeasible_ref=int(np.sum(ref[1] == Status.PRIMAL_INFEASIBLE)),
                infeasible_found=int(
                    np.sum(
                        (status == Status.PRIMAL_INFEASIBLE) & (ref[1] == Status.PRIMAL_INFEASIBLE)
                    )
                ),
                false_infeasible=int(
                    np.sum((status == Status.PRIMAL_INFEASIBLE) & (ref[1] == Status.SOLVED))
                ),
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
        row.update(accuracy(fam, x, *ref), solved=float(np.mean(runs[0][1] == Status.SOLVED)))
        rate = rate or row["solves_per_s"]  # the eps = 1e-3 loop is the baseline
        rows.append(row)
    for row in rows:
        row["ratio_to_osqp"] = row["solves_per_s"] / rate
    return rows, rate


def _peer_rows(fam: Family, ref, osqp_rate: float, found: dict) -> list[dict]:
    """The installed peers on the whole family (``peers``): ProxQP's parallel
    dense solver at eps 1e-3 on every core this process may use, qpax vmapped
    at its own default tolerance, both compared with OSQP at eps 1e-9."""
    rows = []
    if "proxsuite" in found:
        threads = len(os.sched_getaffinity(0))
        runs = [peers.proxsuite_solve(fam, 1e-3, threads) for _ in range(3)]
        x, solved = runs[0][:2]
        acc = accuracy(fam, x, *ref) | dict(solved=float(np.mean(solved)))
        name = f"proxsuite eps=0.001, {threads} threads"
        for what, seconds in (
            ("", min(r[2] for r in runs)),
            (", solve only", min(r[3] for r in runs)),
        ):
            row = dict(family=fam.name, solver=name + what, batch=fam.size)
            row.update(solves_per_s=fam.size / seconds, latency_ms=seconds * 1e3)
            rows.append(row | dict(ratio_to_osqp=fam.size / seconds / osqp_rate) | acc)
    if "qpax" in found:
        fn, args = peers.qpax_solver(fam, peers.QPAX_TOL)
        start = time.perf_counter()
        x, converged = jax.block_until_ready(fn(*args))
        compile_s = time.perf_counter() - start
        seconds = _time(fn, *args, repeats=5)
        row = dict(family=fam.name, solver="qpax (vmap, float32)", batch=fam.size)
        row.update(solves_per_s=fam.size / seconds, latency_ms=seconds * 1e3, compile_s=compile_s)
        row.update(ratio_to_osqp=fam.size / seconds / osqp_rate)
        row.update(solved=float(np.mean(np.asarray(converged))))
        rows.append(row | accuracy(fam, np.asarray(x), *ref))
    return rows


def _quiet(fn, *args, **kw):
    """Call fn with the C-level stdout (OSQP's polishing chatter) silenced."""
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
            start = Solution(*w, None)
            return solve(replace(problem, blocks=2), settings, warm_start=start)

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
                row.update(
                    infeasible_ref=int(np.sum(status == Status.PRIMAL_INFEASIBLE)),
                    instances=fam.size,
                )
            rows.append(row)
    return rows


def _format_rows(rows, cols) -> list[str]:
    """Markdown lines of ``rows`` with ``(key, format)`` columns (blank if missing)."""
    cells = [[f.format(row[c]) if c in row else "" for c, f in cols] for row in rows]
    return markdown_lines([c for c, _ in cols], cells, spaced_rule=True)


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
        ("solved", "{:.3f}"),
    ]
    lines = _format_rows(report["speed"], cols)
    out = [f"# QP benchmark ({report['machine']})", "", *lines, ""]
    out.append(f"Dense matmul peak in this run: {report['matmul_gflops']:.0f} GFLOP/s.")
    out.append("Ratios are to the OSQP loop at eps 1e-3 of the same family, in this process.")
    out.append(
        "Errors are max |x − x_OSQP| against OSQP at eps 1e-9 (polished) over the instances it"
    )
    out.append("solves; `solved` is the share each solver itself reports solved.")
    out += ["", _peers_line(report["peers"])]
    for name, text in report["settings"].items():
        out += ["", f"Settings ({name}): `{text}`"]
    out += ["", "## ρ / iteration sweep (batch = family size)", ""]
    out += ["ρ_a: control rows (DVB), control and state rows (formation); ρ_b: state"]
    out += ["rows (DVB), the cell's half-plane rows (formation). The family's other settings.", ""]
    keys = ["family", "rho_a", "rho_b", "iters", "max_err", "p999_err", "frac_err_le_1e4"]
    keys.append("max_violation")
    cells = [[_sweep_cell(row, k) for k in keys] for row in report["sweep"]]
    out += markdown_lines(keys, cells, spaced_rule=True)
    out += ["", "## Ill-conditioned DVB weights (Ω_u = 0.05, Ω_x = 10)", ""]
    keys = ["scaling", "iters", "max_err", "p999_err", "frac_err_le_1e4"]
    cells = [
        [f"{row[k]:.2e}" if isinstance(row[k], float) else str(row[k]) for k in keys]
        for row in report["ill_conditioned"]
    ]
    out += markdown_lines(keys, cells, spaced_rule=True)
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
    return "\n".join(out) + "\n"


def _peers_line(found: dict) -> str:
    """What the peers' rows are, or which peers are missing."""
    what = {
        "proxsuite": "ProxQP's dense solver over the batch in threads (`solve_in_parallel`, "
        "float64), timed with each instance's set-up (a Python loop of `init`, which "
        "factorises) and without it (`solve only`)",
        "qpax": "qpax's interior point, `jit(vmap(solve_qp))` in float32",
    }
    parts = [f"{name} {found[name]}: {what[name]}" for name in peers.PEERS if name in found]
    missing = [name for name in peers.PEERS if name not in found]
    if missing:
        parts.append(f"not installed, so not measured: {', '.join(missing)} (the `peers` extra)")
    return "Peers: " + "; ".join(parts) + "."


def run(quick: bool = False) -> dict:
    """The whole benchmark; returns the report dictionary."""
    count = 256 if quick else 4096
    batches = [1, 64, count] if quick else [1, 64, 1024, 4096]
    report = dict(machine=machine())
    report.update(devices=jax.device_count(), peers=peers.available(), settings={})
    report["matmul_gflops"] = matmul_peak()
    speed, sweep = [], []
    for fam in (dvb_family(count), formation_family(count)):
        settings = family_settings(fam.name)
        report["settings"][fam.name] = _settings_text(settings)
        ref = _quiet(osqp_reference, fam)
        osqp_rows, rate = _osqp_rows(fam, ref)
        speed += osqp_rows + _bench_family(fam, ref, settings, batches, rate)
        # The general-purpose defaults, for comparison (full batch only).
        default = _bench_family(fam, ref, Settings(), [count], rate)[0]
        speed.append(dict(default, solver="ours, Settings() defaults"))
        speed += _peer_rows(fam, ref, rate, report["peers"])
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
    p = Params().as_arrays()
    return dict(dvb=planner.dvb_settings(p), formation=planner.formation_settings(p))


def _ill_conditioned(count: int, settings, quick: bool) -> list[dict]:
    fam = dvb_family(count, w_u=0.05, w_x=10.0)
    ref = _quiet(osqp_reference, fam)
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
