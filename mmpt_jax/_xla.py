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
        from jax._src import xla_bridge

        return bool(xla_bridge._backends)  # noqa: SLF001 - no public query exists
    except Exception:  # pragma: no cover - JAX internals moved
        return True


def configure_cpu() -> bool:
    """Disable YNNPACK fusions (module docstring); returns whether the flag is set."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_experimental_ynn_fusion_type" in flags:
        return YNN_FLAG in flags.split()
    if _jaxlib_version() < _MIN_JAXLIB or backend_started():
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {YNN_FLAG}".strip()
    return True
