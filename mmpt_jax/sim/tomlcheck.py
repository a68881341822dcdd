"""The checks every TOML input shares: scenario, sweep, tuning and parameter files.

Each check takes a parsed TOML value and the dotted key it came from, and
either returns the value in the type the code uses or raises
:class:`ScenarioError`, whose message is one line naming the key (the
loaders add the file). Nothing here lets a value through that would later
overflow, turn into NaN in float32, exhaust memory, or escape an output
folder; the limits are documented in ``docs/model.md`` ("Valid input").
"""

from __future__ import annotations

import argparse
import difflib
import math
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mmpt_jax.planner.params import Dims, Params

# Magnitude beyond which no number in any input file means anything physical
# (metres, seconds, m/s, weights); refused before it can overflow float32.
MAX_MAGNITUDE = 1e9
# Seeds: integers in [0, 2**32 - 1], the world keys' seed type (jax.random.key
# without x64 keeps 32 bits). Environment e of a run seeded s (a sweep, a
# tuning split) has seed s * SEED_STRIDE + e, which must stay in that range
# too (run_seed; docs/model.md, "Valid input").
SEED_STRIDE = 1_000_000
SEED_MAX = 2**32 - 1
# Sizes no run on one machine can hold (docs/model.md, "Valid input").
MAX_STEPS = 100_000
MAX_ROBOTS = 64
MAX_OBSTACLES = 64
MAX_ENVIRONMENTS = 100_000


class ScenarioError(ValueError):
    """An input that cannot run; the message is one line naming the key."""

    def __init__(self, key: str, problem: str, source: str | None = None):
        self.key, self.problem = key, problem
        parts = [x for x in (source, key, problem) if x]
        super().__init__(" ".join(": ".join(parts).split()))


def fail(key: str, problem: str):
    raise ScenarioError(key, problem)


def _show(v: Any) -> str:
    """``repr`` of a value, shortened (a 400-digit number in a message is noise)."""
    text = repr(v)
    return text if len(text) <= 40 else f"{text[:20]}…{text[-8:]} ({len(text)} characters)"


def number(
    v: Any,
    key: str,
    positive: bool = False,
    nonneg: bool = False,
) -> float:
    """A finite real number within ``MAX_MAGNITUDE`` (planner parameters: :func:`parameter`)."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        fail(key, f"must be a number, got {type(v).__name__} {_show(v)}")
    if isinstance(v, int) and abs(v) > MAX_MAGNITUDE:
        fail(key, f"must be at most {MAX_MAGNITUDE:g} in magnitude, got {_show(v)}")
    if not math.isfinite(v):
        fail(key, f"must be finite, got {v!r}")
    if abs(v) > MAX_MAGNITUDE:
        fail(key, f"must be at most {MAX_MAGNITUDE:g} in magnitude, got {v!r}")
    if positive and v <= 0:
        fail(key, f"must be positive, got {v!r}")
    if nonneg and v < 0:
        fail(key, f"must not be negative, got {v!r}")
    return float(v)


def integer(v: Any, key: str, minimum: int | None = None, maximum: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        fail(key, f"must be an integer, got {type(v).__name__} {_show(v)}")
    if minimum is not None and v < minimum:
        fail(key, f"must be at least {minimum}, got {_show(v)}")
    if maximum is not None and v > maximum:
        fail(key, f"must be at most {maximum}, got {_show(v)}")
    return int(v)


def seed(v: Any, key: str) -> int:
    """A PRNG seed: an integer in ``[0, SEED_MAX]``."""
    return integer(v, key, minimum=0, maximum=SEED_MAX)


def run_seed(v: Any, key: str, last_offset: int) -> int:
    """The seed ``s`` of a run whose environments have the seeds
    ``s·SEED_STRIDE + o`` for offsets ``o`` up to ``last_offset``: every one of
    them must be a seed too (at most ``SEED_MAX``)."""
    s = seed(v, key)
    top = (SEED_MAX - last_offset) // SEED_STRIDE
    if s > top:
        fail(
            key,
            f"must be at most {top} here, so that the environment seeds "
            f"seed * {SEED_STRIDE} + {last_offset} stay below 2**32, got {_show(s)}",
        )
    return s


def vector(v: Any, key: str, n: int, **kw) -> tuple[float, ...]:
    if not isinstance(v, list) or len(v) != n:
        fail(key, f"must be a list of {n} numbers, got {_show(v)}")
    return tuple(number(x, f"{key}[{i}]", **kw) for i, x in enumerate(v))


def boolean(v: Any, key: str) -> bool:
    """``true`` or ``false`` (an integer is refused, not read as a truth value)."""
    if not isinstance(v, bool):
        fail(key, f"must be true or false, got {v!r}")
    return v


def string(v: Any, key: str) -> str:
    if not isinstance(v, str):
        fail(key, f"must be a string, got {type(v).__name__} {_show(v)}")
    return v


def name(v: Any, key: str = "name") -> str:
    """A run's name, used as a folder name: no path separator, not ``.``/``..``."""
    text = string(v, key)
    if not text or text in (".", "..") or any(c in text for c in "/\\\0"):
        fail(key, f"must be a plain folder name (no '/', '\\\\', '.' or '..'), got {text!r}")
    if any(not c.isprintable() for c in text):
        fail(key, f"must be printable, got {text!r}")
    return text


def choice(v: Any, key: str, options: Sequence[str]) -> str:
    """One of ``options`` (a string: a list or table is refused, not hashed)."""
    if not isinstance(v, str) or v not in options:
        fail(key, f"must be one of {', '.join(options)}, got {_show(v)}")
    return v


def table(v: Any, key: str, allowed: Sequence[str], required: Sequence[str] = ()) -> dict:
    if not isinstance(v, dict):
        fail(key, f"must be a table, got {type(v).__name__} {_show(v)}")
    prefix = f"{key}." if key else ""
    for k in v:
        if k not in allowed:
            fail(f"{prefix}{k}", f"unknown key ({suggest(k, allowed)})")
    for k in required:
        if k not in v:
            fail(f"{prefix}{k}", "missing (required)")
    return v


def suggest(k: str, allowed: Sequence[str]) -> str:
    close = difflib.get_close_matches(k, allowed, n=3)
    if close:
        return "did you mean " + " or ".join(repr(c) for c in close) + "?"
    if len(allowed) > 8:
        return "see Params.names() and docs/model.md"
    return "allowed: " + ", ".join(allowed)


def array_of_tables(v: Any, key: str, maximum: int | None = None) -> list:
    if not isinstance(v, list) or not all(isinstance(x, dict) for x in v):
        fail(key, f"must be an array of tables ([[{key}]])")
    if maximum is not None and len(v) > maximum:
        fail(key, f"at most {maximum} entries, got {len(v)}")
    return v


def read_toml(path: str | Path, what: str) -> dict:
    """A TOML file's contents; ScenarioError naming the file if it is missing,
    a folder, unreadable, not UTF-8 or not TOML (``what``: "sweep file", ...)."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ScenarioError("", f"{what} not found", str(path)) from None
    except IsADirectoryError:
        raise ScenarioError("", f"a folder, not a {what}", str(path)) from None
    except OSError as e:
        raise ScenarioError("", f"cannot read: {e.strerror or e}", str(path)) from None
    except UnicodeDecodeError as e:
        raise ScenarioError("", f"not UTF-8 text (byte {e.start})", str(path)) from None
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError("", f"not valid TOML: {e}", str(path)) from None


# --- planner tables ---------------------------------------------------------------

DIMS_KEYS = tuple(
    "horizon payload_horizon formation_horizon dvb_iters formation_iters roll_iters"
    " safe_directions".split()
)
SET_ELSEWHERE = {
    "k_max": "set by system.robots",
    "n_static": "set by the number of static_obstacles",
    "n_dynamic": "set by the number of dynamic_obstacles",
    "dt": "set it at the top level (dt = ...)",
    "payload_length": "set system.payload_size",
    "payload_width": "set system.payload_size",
    "payload_thickness": "set system.payload_size",
    "payload_height": "set system.payload_height",
}


def parameter(k: str, v: Any, key: str) -> float:
    """A planner parameter's value, within its documented range (``Params.valid_range``)."""
    x = number(v, key)
    problem = Params.range_problem(k, x)
    if problem:
        fail(key, problem)
    return x


def dimension(k: str, v: Any, key: str) -> int:
    """A static dimension (horizon, iteration count) within ``Dims.LIMITS``."""
    n = integer(v, key, minimum=1, maximum=Dims.LIMITS[k])
    if k == "safe_directions" and n % 2:
        fail(key, f"must be even (2 = a box, 4 = an octagon), got {n}")
    return n


def planner_table(v: Any) -> dict[str, float]:
    """A ``[planner]`` table: parameter names with values in range, and dimensions."""
    allowed = sorted(set(Params.names()) | set(DIMS_KEYS) | set(SET_ELSEWHERE))
    t = table(v, "planner", allowed)
    out: dict[str, float] = {}
    for k, x in t.items():
        key = f"planner.{k}"
        if k in SET_ELSEWHERE:
            fail(key, f"not a planner override: {SET_ELSEWHERE[k]}")
        elif k in DIMS_KEYS:
            out[k] = dimension(k, x, key)
        else:
            out[k] = parameter(k, x, key)
    return out


# --- command-line integers ----------------------------------------------------------

MAX_BATCH = 4096  # `mmpt simulate --batch`: environments in one vmapped batch


def int_argument(lo: int, hi: int):
    """An ``argparse`` type: an integer in ``[lo, hi]`` (argparse prints the one line)."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"expected an integer in [{lo}, {hi}], got {text}")
        return v

    return parse
