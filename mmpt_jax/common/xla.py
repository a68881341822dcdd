"""XLA:CPU settings the planner's tiny problems want, set before JAX starts.

Recent XLA:CPU (jaxlib ≥ 0.10) hands matrix products to the YNNPACK library
("ynn fusions"). For the planner's products (matrices of 2 to 52 rows and
columns) a YNNPACK call costs about 2 µs where XLA's own kernel costs 0.6 µs,
and one planning step makes about a hundred of them: disabling them makes the
single-environment step about 10 % faster and leaves batched throughput
unchanged (``docs/performance.md``). :func:`configure_cpu` adds
``--xla_cpu_experimental_ynn_fusion_type=`` (no fusion types) to
``XLA_FLAGS`` when JAX has not started its backend yet and the user's
``XLA_FLAGS`` say nothing about it; importing :mod:`mmpt_jax` calls it. Older
jaxlibs, which do not know the flag (XLA aborts on an unknown flag), are left
alone.

A single environment's products are small in another sense: XLA:CPU runs
each on Eigen's intra-op thread pool, and handing a 26 × 26 by 26 × 2 product
to the pool and waiting for it costs about 1.5 µs where the product itself
takes 0.5 µs on the calling thread (``docs/performance.md``). A planning step
makes about a hundred such products, so the single-environment step compiles
with ``xla_cpu_multi_thread_eigen`` off (:func:`single_env_options`, used by
:class:`mmpt_jax.planner.realtime.RealtimeStep`). Batched steps keep the pool: their
products are large, and one device's batch may use both cores.
"""

from __future__ import annotations

import os

YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type="
_MIN_JAXLIB = (0, 10)


def _jaxlib_version() -> tuple[int, ...]:
    from importlib.metadata import PackageNotFoundError, version

    try:
        v = version("jaxlib")
    except PackageNotFoundError:  # pragma: no cover - jax always brings jaxlib
        return (0,)
    parts = []
    for p in v.split(".")[:3]:
        digits = "".join(c for c in p if c.isdigit())
        parts.append(int(digits) if digits else 0)
    return tuple(parts)


def backend_started() -> bool:
    """Whether JAX has started a backend (then XLA_FLAGS no longer matter)."""
    try:
        # JAX has no public query; its bridge module's own one, imported lazily so
        # that importing this module never imports JAX (it runs before the backend).
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except Exception:  # pragma: no cover - JAX internals moved
        return True


def single_env_options(backend: str | None = None) -> dict[str, bool]:
    """Compiler options for a single environment's step (module docstring):
    Eigen's products on the calling thread, on the CPU backend and unless the
    user's ``XLA_FLAGS`` choose ``xla_cpu_multi_thread_eigen`` themselves."""
    import jax

    if (backend or jax.default_backend()) != "cpu":
        return {}
    if "xla_cpu_multi_thread_eigen" in os.environ.get("XLA_FLAGS", ""):
        return {}
    return {"xla_cpu_multi_thread_eigen": False}


def configure_cpu() -> bool:
    """Disable YNNPACK fusions (module docstring); returns whether the flag is set."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_experimental_ynn_fusion_type" in flags:
        return YNN_FLAG in flags.split()
    if _jaxlib_version() < _MIN_JAXLIB or backend_started():
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {YNN_FLAG}".strip()
    return True
