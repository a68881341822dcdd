"""The package's layering (README, "Where things are"): each folder may import
only the layers above it, checked on every module's imports (parsed with
``ast``, so nothing is imported). One assertion per rule."""

from __future__ import annotations

import ast
import importlib
import re
import subprocess
import sys
from functools import cache
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "mmpt_jax"
LAYERS = ("common", "solver", "planner", "sim", "reference", "viz", "experiments")
# What each layer may import from the package (besides itself).
ALLOWED = {
    "common": set(),
    "solver": {"common"},
    "planner": {"common", "solver"},
    "sim": {"common", "solver", "planner"},
    "viz": {"common", "planner", "sim"},
    "experiments": {"common", "solver", "planner", "sim", "reference", "viz"},
}
REFERENCE_MAY_IMPORT = {"mmpt_jax.planner.params", "mmpt_jax.planner.types"}
EXPERIMENT_GROUPS = ("sweep", "tune", "bench")
MAX_LINES = 600
MAX_LONG_MODULES = 2


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


@cache
def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


@cache
def imports(name: str) -> tuple[tuple[str, tuple[str, ...]], ...]:
    """``(module, names)`` of every import statement in module ``name``, top
    level and inside functions alike (``names`` empty for ``import x``)."""
    tree = ast.parse(modules()[name].read_text())
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(a.name, ()) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{name}: relative import"
            found.append((node.module, tuple(a.name for a in node.names)))
    return tuple(found)


def package_imports(name: str) -> set[str]:
    """The package modules ``name`` imports (``from mmpt_jax.x import y``
    counts ``mmpt_jax.x.y`` when that is a module, else ``mmpt_jax.x``)."""
    out = set()
    for module, names in imports(name):
        if not module.startswith("mmpt_jax"):
            continue
        subs = [f"{module}.{n}" for n in names if f"{module}.{n}" in modules()]
        out |= set(subs) if subs else {module}
    return out - {name}


def layer(name: str) -> str:
    parts = name.split(".")
    return parts[1] if len(parts) > 1 else ""


def third_party(name: str) -> set[str]:
    return {
        m.split(".")[0]
        for m, _ in imports(name)
        if m.split(".")[0] not in sys.stdlib_module_names and not m.startswith("mmpt_jax")
    }


def in_layer(layer_name: str) -> list[str]:
    return [m for m in modules() if layer(m) == layer_name]


def test_every_module_sits_in_a_layer():
    loose = [m for m in modules() if layer(m) not in (*LAYERS, "cli", "")]
    assert not loose, f"modules outside the layers: {loose}"


@pytest.mark.parametrize("layer_name", list(ALLOWED))
def test_a_layer_imports_only_the_layers_above_it(layer_name):
    allowed = ALLOWED[layer_name] | {layer_name}
    bad = [
        f"{m} imports {dep}"
        for m in in_layer(layer_name)
        for dep in sorted(package_imports(m))
        if dep != "mmpt_jax" and layer(dep) not in allowed
    ]
    assert not bad, bad


def test_common_imports_only_the_standard_library_numpy_and_jax():
    bad = {m: third_party(m) - {"numpy", "jax"} for m in in_layer("common")}
    assert not any(bad.values()), bad


def test_the_reference_shares_nothing_but_parameters_and_types():
    bad = [
        f"{m} imports {dep}"
        for m in in_layer("reference")
        for dep in sorted(package_imports(m))
        if layer(dep) != "reference" and dep not in REFERENCE_MAY_IMPORT
    ]
    assert not bad, bad
    libraries = {m: third_party(m) - {"numpy", "scipy", "osqp"} for m in in_layer("reference")}
    assert not any(libraries.values()), libraries


def test_only_viz_imports_matplotlib():
    bad = [m for m in modules() if layer(m) != "viz" and "matplotlib" in third_party(m)]
    assert not bad, bad


def test_sweep_tune_and_bench_do_not_import_each_other():
    def group(m: str) -> str | None:
        parts = m.split(".")
        return parts[2] if len(parts) > 3 and parts[1] == "experiments" else None

    bad = [
        f"{m} imports {dep}"
        for m in modules()
        if group(m) in EXPERIMENT_GROUPS
        for dep in sorted(package_imports(m))
        if group(dep) in EXPERIMENT_GROUPS and group(dep) != group(m)
    ]
    assert not bad, bad


def test_the_command_line_only_dispatches():
    bad = [
        dep
        for dep in package_imports("mmpt_jax.cli")
        if layer(dep) not in ("experiments", "common", "")
    ]
    assert not bad, bad


def test_no_import_loop():
    graph = {m: package_imports(m) & set(modules()) for m in modules()}
    state: dict[str, int] = {}
    loops = []

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for dep in sorted(graph[m]):
            if dep == "mmpt_jax" or dep == m.rsplit(".", 1)[0]:
                continue  # a package's __init__ holds no code that imports back
            if state.get(dep) == 1:
                loops.append(path[path.index(dep) :] + [dep] if dep in path else [m, dep])
            elif dep not in state:
                visit(dep, [*path, dep])
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m, [m])
    assert not loops, loops


def test_no_private_name_crosses_a_module_boundary():
    bad = [
        f"{m} imports {module}.{n}"
        for m in modules()
        for module, names in imports(m)
        if module.startswith("mmpt_jax")
        for n in names
        if n.startswith("_") and n != "__version__"
    ]
    assert not bad, bad
    noqa = [m for m, p in modules().items() if "noqa: SLF001" in p.read_text()]
    assert not noqa, f"private attributes used across modules in {noqa}"


def test_modules_stay_small_enough_to_hold_in_ones_head():
    lengths = {m: len(p.read_text().splitlines()) for m, p in modules().items()}
    long = {m: n for m, n in lengths.items() if n > MAX_LINES}
    assert len(long) <= MAX_LONG_MODULES, long


def test_importing_any_module_leaves_the_backend_unstarted():
    """Every import can sit at the top of a module: none starts JAX's backend,
    so the host-device count (``common.devices.use_host_devices``) can still be
    set after all of them (a fresh process: this one's backend runs)."""
    code = (
        "import importlib, pkgutil, mmpt_jax\n"
        "from mmpt_jax.common.xla import backend_started\n"
        "for m in pkgutil.walk_packages(mmpt_jax.__path__, 'mmpt_jax.'):\n"
        "    importlib.import_module(m.name)\n"
        "    assert not backend_started(), m.name\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]


# The API the README shows, importable from its place.
PUBLIC = {
    "mmpt_jax.planner.step": ("plan_step", "initial_state", "Record"),
    "mmpt_jax.planner.realtime": ("RealtimeStep",),
    "mmpt_jax.planner.params": ("Params", "Dims"),
    "mmpt_jax.planner.types": ("Env", "State", "make_env"),
    "mmpt_jax.solver.qp": ("solve", "QP", "Settings", "Solution", "Info"),
    "mmpt_jax.solver.status": ("Status", "INFEASIBLE", "NOT_CONVERGED"),
    "mmpt_jax.sim.rollout": ("Runner",),
}


@pytest.mark.parametrize("module", list(PUBLIC))
def test_the_public_api_imports_from_its_place(module):
    names = PUBLIC[module]
    found = importlib.import_module(module)
    assert all(hasattr(found, n) for n in names), [n for n in names if not hasattr(found, n)]


def readme_table() -> list[tuple[str, list[str]]]:
    """``(folder, files)`` of each row of the README's "Where things are" table
    whose first cell names a package folder: `` `mmpt_jax/x/`: `a.py`, `b.py` ``."""
    text = (PACKAGE.parent / "README.md").read_text()
    table = text.split("## Where things are", 1)[1].split("\n## ", 1)[0]
    rows = []
    for line in table.splitlines():
        cells = line.split("|")
        if len(cells) < 3 or "`mmpt_jax/" not in cells[1]:
            continue
        names = re.findall(r"`([^`]+)`", cells[1])
        rows.append((names[0], names[1:]))
    return rows


def test_the_readme_table_names_every_module_and_nothing_else():
    named = set()
    for folder, files in readme_table():
        base = PACKAGE.parent / folder
        assert base.exists(), folder
        if base.is_file():
            named.add(base.resolve())
        for f in files:
            assert (base / f).exists(), f"{folder}{f}"
            named.add((base / f).resolve())
    modules_ = {p.resolve() for p in modules().values() if p.name != "__init__.py"}
    missing = sorted(str(p.relative_to(PACKAGE.parent)) for p in modules_ - named)
    assert not missing, f"modules the README's table does not name: {missing}"


def test_records_are_declared_one_way():
    """Pytrees are declared with ``common.pytree.pytree`` only (static fields by
    ``common.pytree.static``), never registered by hand."""
    by_hand = ("register_dataclass", "register_pytree_node", "register_pytree_with_keys")
    bad = [
        m
        for m, p in modules().items()
        if m != "mmpt_jax.common.pytree" and any(f in p.read_text() for f in by_hand)
    ]
    assert not bad, bad
