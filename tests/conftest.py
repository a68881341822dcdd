"""Suite-wide setup: one persistent XLA compilation cache for the session, and
expensive module setups started ahead in a background thread.

Compiling (XLA on 2 CPU cores) is most of the suite's time, so:

* **A persistent compilation cache** in a fresh temporary directory (removed at
  the end of the session; nothing carries over, so CI measures the same as a
  fresh clone). JAX keys compiled executables by their HLO, so a program that
  another test (or a fresh ``jax.jit`` of the same function, e.g. inside the
  package) already compiled is loaded instead of compiled again. Subprocesses
  inherit it through the environment.
* **Setups ahead of time.** A test module may list functions in ``AHEAD``:
  pure, deterministic setups (compiling and running fixed programs, reference
  runs in subprocesses), each taking a fresh temporary directory. When the
  module is collected, they are started in module order on one background
  thread at a lower CPU priority, so that they overlap with the tests of earlier
  modules (the main thread seldom keeps both cores busy). The module's fixtures get the results
  with the ``ahead`` fixture: ``ahead(fn)`` waits for the background result, or
  runs ``fn`` itself when the background thread has not started it (once per
  session either way). The tests see the same values; only the wall time
  differs. A module whose tests count compilations must wait for its setups
  before its first test (an autouse fixture), so that no compile overlaps them.
"""

from __future__ import annotations

import concurrent.futures
import os
import shutil
import sys
import tempfile
import threading
from pathlib import Path

# XLA's multi-threaded Eigen pool on the CPU wedged (every thread parked on a
# futex, no progress) in the formation-family solve of test_qp while another
# JAX computation ran beside it (docs/solver.md, "Polishing"). Setting the flag
# here came too late to take effect (the README's test command sets it in the
# environment, as does .ci/run); it stays for subprocesses.
os.environ["XLA_FLAGS"] = " ".join(
    filter(None, [os.environ.get("XLA_FLAGS", ""), "--xla_cpu_multi_thread_eigen=false"])
)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import pytest

from mmpt_jax.benchtools import use_host_devices

# Two host devices, as `mmpt simulate`, `sweep` and `tune` ask for (in-process
# batched runs are sharded over them), set before the backend starts: the same
# for every selection of tests (before, whether the first test's `cli.main`
# started the backend decided it). The backend and its thread pools start here,
# in the main thread (a first compile with a loop also starts XLA's LLVM
# code-generation threads), so that they keep the tests' CPU priority.
use_host_devices(2)
jax.block_until_ready(jax.jit(lambda x: jax.lax.fori_loop(0, 2, lambda i, y: jnp.sin(y), x))(1.0))

_ROOT = Path(tempfile.mkdtemp(prefix="mmpt-jax-tests-"))
_CACHE = _ROOT / "xla-cache"
_CACHE.mkdir()
# Subprocesses (the CLI and sweep tests) inherit the cache through the environment.
os.environ["JAX_COMPILATION_CACHE_DIR"] = str(_CACHE)
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.2"
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)


def _lower_priority():
    """Run the background thread (and the threads and processes it starts) at a
    lower CPU priority than the tests, so that it only uses what they leave idle
    (Linux: the nice value is per thread and inherited)."""
    if sys.platform == "linux":
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)
        except OSError:
            pass


_POOL = concurrent.futures.ThreadPoolExecutor(
    max_workers=1, thread_name_prefix="ahead", initializer=_lower_priority
)
_FUTURES: dict = {}


def pytest_collection_finish(session):
    """Start the collected modules' ``AHEAD`` setups, in the order the modules run."""
    if session.config.option.collectonly:
        return
    modules = []
    for item in session.items:
        module = getattr(item, "module", None)
        if module is not None and module not in modules:
            modules.append(module)
    for module in modules:
        for fn in getattr(module, "AHEAD", ()):
            tmp = Path(tempfile.mkdtemp(prefix=f"{fn.__name__}-", dir=_ROOT))
            _FUTURES[fn] = _POOL.submit(fn, tmp)


@pytest.fixture(scope="session")
def ahead(tmp_path_factory):
    """``ahead(fn)``: the result of an ``AHEAD`` setup (see the module docstring)."""

    results = {}

    def get(fn):
        if fn not in results:
            future = _FUTURES.pop(fn, None)
            if future is not None and not future.cancel():
                results[fn] = future.result()
            else:
                results[fn] = fn(tmp_path_factory.mktemp(fn.__name__))
        return results[fn]

    return get


def pytest_sessionfinish(session):
    """Wait for setups still running (e.g. after ``-x``), then remove the temporary files."""
    for future in _FUTURES.values():
        future.cancel()
    _POOL.shutdown(wait=True)
    shutil.rmtree(_ROOT, ignore_errors=True)
