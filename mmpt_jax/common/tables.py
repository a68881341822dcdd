"""Text tables: the Markdown tables of the benchmark, sweep, tuning and fidelity reports."""

from __future__ import annotations

from collections.abc import Sequence


def markdown_lines(
    header: Sequence[str], rows: Sequence[Sequence[str]], spaced_rule: bool = False
) -> list[str]:
    """The lines of a Markdown table of already formatted cells: the header, the
    rule (``|---|---|``, or ``| --- | --- |`` with ``spaced_rule``), the rows."""
    rule = (
        "|" + " --- |" * len(header) if spaced_rule else "|" + "|".join("---" for _ in header) + "|"
    )
    return [
        "| " + " | ".join(header) + " |",
        rule,
        *("| " + " | ".join(row) + " |" for row in rows),
    ]


def markdown_table(rows: list[dict], columns: list[tuple[str, str]]) -> str:
    """A markdown table of ``rows`` with ``(key, header)`` columns, numbers
    formatted to three significant digits (thousands separated from 100 up)."""

    def fmt(v):
        if v is None:
            return ""
        if isinstance(v, float):
            return f"{v:,.0f}" if abs(v) >= 100 else f"{v:.3g}"
        return str(v)

    header = [h for _, h in columns]
    return "\n".join(markdown_lines(header, [[fmt(r.get(k)) for k, _ in columns] for r in rows]))
