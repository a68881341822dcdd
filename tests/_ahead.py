"""Run one test module's ``AHEAD`` setup in a process of its own (tests/conftest.py).

Usage: ``python tests/_ahead.py MODULE_FILE FUNCTION TMP_DIR``. The setup
compiles its programs into the session's persistent compilation cache (the
environment names it) and, where its result pickles, leaves it in
``TMP_DIR/result.pkl``. The process runs at a lower CPU priority than the
tests, so it only uses what they leave idle.
"""

from __future__ import annotations

import importlib.util
import os
import pickle
import sys
from pathlib import Path


def main(module_file: str, name: str, tmp: str) -> None:
    os.nice(10)
    here = Path(module_file).resolve().parent
    sys.path[:0] = [str(here), str(here.parent)]
    from mmpt_jax.common.devices import use_host_devices

    use_host_devices(2)  # the same device set as the tests (tests/conftest.py)
    spec = importlib.util.spec_from_file_location(Path(module_file).stem, module_file)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    result = getattr(module, name)(Path(tmp))
    try:
        data = pickle.dumps(result)
    except Exception:  # noqa: BLE001 - an unpicklable result is recomputed by the tests
        return
    part = Path(tmp) / "result.pkl.part"
    part.write_bytes(data)
    part.rename(Path(tmp) / "result.pkl")


if __name__ == "__main__":
    main(*sys.argv[1:4])
