"""Help texts of the command line, in plain words (no reStructuredText markup)."""

from __future__ import annotations

import re

_ROLE = re.compile(r":[a-z]+:`([^`]*)`")  # :mod:`x`, :func:`x`
_LITERAL = re.compile(r"``([^`]*)``")


def plain(text: str) -> str:
    """``text`` without reStructuredText markup: roles and literals become their
    contents, whitespace runs one space."""
    text = _ROLE.sub(r"\1", text)
    text = _LITERAL.sub(r"\1", text)
    return " ".join(text.split())


def description(doc: str | None) -> str:
    """A module docstring's first paragraph as an argparse description."""
    return plain((doc or "").split("\n\n")[0])
