"""Suite-wide setup: one persistent XLA compilation cache for the session, and
expensive module setups started ahead, each in a process of its own.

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
  module is collected, each is started in module order (those a module also
  lists in ``AHEAD_FIRST``, the longest, before all others), one at a time, in a
  process of its own at a lower CPU priority (``tests/_ahead.py``), so that
  its compilations overlap with the tests of earlier modules (the main
  process seldom keeps both cores busy) and land in the persistent cache.
  The module's fixtures get the results with the ``ahead`` fixture:
  ``ahead(fn)`` waits for that process, then takes its pickled result or, if
  the result does not pickle, runs ``fn`` itself (its programs then load
  from the cache); when the process has not started yet, it is cancelled and
  ``fn`` runs in the tests' process. The tests see the same values; only the
  wall time differs. A pickled ``jax.Array`` comes back on one device, so a
  setup that placed arrays on the host devices has them placed again by its
  fixture (tests/test_tune.py): otherwise the tests compile other programs
  than the ones the setup left in the cache. No JAX computation ever runs beside the tests in their
  own process (one execution at a time, as a user's process has it).
"""

from __future__ import annotations

import concurrent.futures
import os
import pickle
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

# Single-threaded Eigen, as the README's test command and .ci/run set it in
# the environment (setting it here comes too late for this process, whose
# backend the import below starts; it reaches the subprocesses).
os.environ["XLA_FLAGS"] = " ".join(
    filter(None, [os.environ.get("XLA_FLAGS", ""), "--xla_cpu_multi_thread_eigen=false"])
)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import pytest

from mmpt_jax.common.devices import use_host_devices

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


_POOL = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="ahead")
_FUTURES: dict = {}
_WORKER = Path(__file__).with_name("_ahead.py")


_RUNNING: list[subprocess.Popen] = []


def _run_ahead(module_file: str, name: str, tmp: Path) -> Path:
    """One setup in its own process (tests/_ahead.py); its folder, for the result."""
    proc = subprocess.Popen(
        [sys.executable, str(_WORKER), module_file, name, str(tmp)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    _RUNNING.append(proc)
    proc.wait()
    return tmp


def pytest_collection_finish(session):
    """Start the collected modules' ``AHEAD`` setups, in the order the modules run."""
    if session.config.option.collectonly:
        return
    modules = []
    for item in session.items:
        module = getattr(item, "module", None)
        if module is not None and module not in modules:
            modules.append(module)
    setups = [(module, fn) for module in modules for fn in getattr(module, "AHEAD", ())]
    # the longest setups first (``AHEAD_FIRST``), then in module order
    first = lambda pair: pair[1] not in getattr(pair[0], "AHEAD_FIRST", ())
    for module, fn in sorted(setups, key=first):
        tmp = Path(tempfile.mkdtemp(prefix=f"{fn.__name__}-", dir=_ROOT))
        _FUTURES[fn] = _POOL.submit(_run_ahead, module.__file__, fn.__name__, tmp)


@pytest.fixture(scope="session")
def ahead(tmp_path_factory):
    """``ahead(fn)``: the result of an ``AHEAD`` setup (see the module docstring)."""

    results = {}

    def get(fn):
        if fn not in results:
            future = _FUTURES.pop(fn, None)
            done = None
            if future is not None and not future.cancel():
                done = future.result() / "result.pkl"
            if done is not None and done.exists():
                results[fn] = pickle.loads(done.read_bytes())
            else:
                results[fn] = fn(tmp_path_factory.mktemp(fn.__name__))
        return results[fn]

    return get


def pytest_sessionfinish(session):
    """Stop setups still running (their tests did not run, e.g. after ``-x`` or
    ``-k``), then remove the temporary files."""
    for future in _FUTURES.values():
        future.cancel()
    for proc in _RUNNING:
        proc.kill()
    _POOL.shutdown(wait=True)
    shutil.rmtree(_ROOT, ignore_errors=True)
