"""The ``mmpt`` command line.

Every sub-command turns bad input into one clear line on stderr and exit
status 2; no traceback reaches the user for a usage error.
"""

from __future__ import annotations

import argparse
import sys


class UsageError(Exception):
    """A problem with the user's input: printed as one line, exit status 2."""


BENCHMARKS = {
    "qp": "our batched ADMM against OSQP on the planner's QP families",
    "step": "the planning step's speed: latency, batched throughput, scaling",
}


def _bench_help() -> str:
    rows = "\n".join(f"  {k:6s}{v}" for k, v in BENCHMARKS.items())
    return (
        "usage: mmpt bench {qp,step} [options]\n\nbenchmarks, each printing ratios "
        f"against a baseline run in the same process:\n{rows}\n\n"
        "run 'mmpt bench qp --help' or 'mmpt bench step --help' for their options"
    )


# Each subcommand's module is imported when it runs, not at the top: importing
# them all would load JAX, matplotlib and pandas for every `mmpt --help`.


def _bench(args: argparse.Namespace, rest: list[str]) -> int:
    if args.what is None:
        if any(a in ("-h", "--help") for a in rest):
            print(_bench_help())
            return 0
        raise UsageError("bench: choose a benchmark, qp or step (mmpt bench --help)")
    if args.what == "qp":
        from mmpt_jax.experiments.bench import qp as bench_qp

        return bench_qp.main(rest)
    if args.what == "step":
        from mmpt_jax.experiments.bench import step as bench_step

        return bench_step.main(rest)
    raise UsageError(f"unknown benchmark {args.what!r} (choose qp or step)")


def _simulate(args: argparse.Namespace, rest: list[str]) -> int:
    from mmpt_jax.experiments import simulate

    return simulate.main(rest)


def _sweep(args: argparse.Namespace, rest: list[str]) -> int:
    from mmpt_jax.experiments.sweep import run as sweep

    return sweep.main(rest)


def _report(args: argparse.Namespace, rest: list[str]) -> int:
    from mmpt_jax.experiments.sweep import report

    return report.main(rest)


def _tune(args: argparse.Namespace, rest: list[str]) -> int:
    from mmpt_jax.experiments.tune import run as tune

    return tune.main(rest)


def _fidelity(args: argparse.Namespace, rest: list[str]) -> int:
    from mmpt_jax.experiments.fidelity import page as fidelity

    return fidelity.main(rest)


SUBCOMMANDS = {
    "simulate": (
        _simulate,
        "run a scenario in closed loop and write summary, trajectory and pictures",
    ),
    "sweep": (_sweep, "run a parameter sweep (SWEEP.toml) over randomised environments"),
    "report": (_report, "rebuild a sweep's report.md and plots from its stored cells"),
    "tune": (_tune, "tune the planner's weights by gradient descent through the closed loop"),
    "fidelity": (_fidelity, "the paper's claims beside one simulate run, as docs/fidelity.md"),
}


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("mmpt_jax")
    except PackageNotFoundError:  # run from a source tree that is not installed
        from mmpt_jax import __version__

        return __version__


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="mmpt",
        description="Batch planner for multi-mobile-manipulator payload transport "
        "(Tallamraju et al., CASE 2019), in JAX.",
    )
    p.add_argument("--version", action="version", version=f"mmpt {_version()}")
    sub = p.add_subparsers(dest="command", required=True)
    b = sub.add_parser(
        "bench",
        help="benchmarks: 'qp' (ADMM vs OSQP) or 'step' (planning step); "
        "run 'mmpt bench qp --help' for options",
        add_help=False,
    )
    b.add_argument("what", nargs="?", choices=list(BENCHMARKS))
    b.set_defaults(func=_bench)
    for name, (func, text) in SUBCOMMANDS.items():
        s = sub.add_parser(
            name, help=f"{text}; run 'mmpt {name} --help' for options", add_help=False
        )
        s.set_defaults(func=func)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args, rest = parser.parse_known_args(argv)
    try:
        return int(args.func(args, rest) or 0)
    except UsageError as e:
        print(f"mmpt: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("mmpt: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader went away (`mmpt report DIR | head`): no traceback
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
