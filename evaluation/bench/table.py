"""The benchmark's rows and its plain-text table."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["BenchRow", "format_table"]


@dataclass(frozen=True)
class BenchRow:
    """One measured figure, its reference and their ratio (figure / reference, 'x faster')."""

    component: str
    figure: str
    value: float
    unit: str
    reference: str = ""
    reference_value: float | None = None
    ratio: float | None = None
    aim: str = ""
    note: str = ""


def _fmt(x: float | None) -> str:
    if x is None:
        return ""
    if x == 0 or 1e-3 <= abs(x) < 1e6:
        return f"{x:.4g}"
    return f"{x:.3e}"


def format_table(rows: list[BenchRow], failures: dict[str, str]) -> str:
    """A plain-text table: one row per figure, with its reference and ratio."""
    head = ("component", "figure", "value", "unit", "reference", "ref value", "ratio", "aim")
    body = [(r.component, r.figure, _fmt(r.value), r.unit, r.reference,
             _fmt(r.reference_value), (_fmt(r.ratio) + "x") if r.ratio is not None else "",
             r.aim) for r in rows]
    widths = [max(len(str(x)) for x in col) for col in zip(head, *body, strict=True)]
    lines = ["  ".join(str(x).ljust(w) for x, w in zip(line, widths, strict=True)).rstrip()
             for line in (head, *body)]
    lines.insert(1, "-" * len(lines[0]))
    notes = [f"  [{i + 1}] {r.component}: {r.note}" for i, r in enumerate(rows) if r.note]
    if notes:
        lines += ["", "notes (row number):", *notes]
    for name, err in failures.items():
        lines.append(f"{name}: not measured ({err})")
    return "\n".join(lines)
