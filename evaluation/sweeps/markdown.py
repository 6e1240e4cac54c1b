"""The sweep's ``report.md``: the factor, the protocol, RMSE tables, claims at each value, C4."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from .data import SPLIT
from .factors import SweepKind
from .model import METRICS, SweepResult
from .options import DEEP_METHOD

__all__ = ["render_markdown", "interval_lines"]

#: the metrics given with their interval, and the section's title
INTERVAL_METRICS = ("translation_mm", "rotation_deg")
INTERVAL_TITLE = "## With 95 % intervals"


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.3g}"


def render_markdown(result: SweepResult, figure: str | None) -> str:
    f = result.factor
    head = [f"{f.display(v):g}" for v in result.values]
    lines = [f"# {result.kind.value} sweep: {f.label}", "",
             f"Varied: {f.description}. Values in {f.display_unit}.", "",
             f"Data per value: `{result.protocol['preset']['name']}` "
             f"({result.protocol['preset']['description']}), seed {result.protocol['seed']}; "
             f"split `{SPLIT}`. Classical methods: {result.protocol['classical']}."]
    deep_methods = result.protocol.get("deep_methods") or (
        {DEEP_METHOD: result.protocol["deep"]} if result.protocol.get("deep") else {})
    for name, facts in deep_methods.items():
        lines += ["", f"Deep method `{name}`: {facts['note']}."]
    if "noise_target" in result.protocol:
        lines += ["", f"Noise scaled on: {result.protocol['noise_target']}."]
    for metric in METRICS:
        series = result.series(metric)
        if not any(v is not None for row in series.values() for v in row):
            continue
        lines += ["", f"## {METRICS[metric]}", "",
                  "| method | " + " | ".join(head) + " |",
                  "|---|" + "---:|" * len(head)]
        for m, row in series.items():
            lines.append(f"| {m} | " + " | ".join(_fmt(v) for v in row) + " |")
    lines += interval_lines(result.to_dict()["points"], head)
    problems = [(m, i, s) for m, row in result.statuses().items()
                for i, s in enumerate(row) if s not in ("ok",)]
    if problems:
        lines += ["", "## Methods not ok", ""]
        errs = result.errors()
        for m, i, s in problems:
            lines.append(f"- {m} at {head[i]} {f.display_unit}: {s}"
                         + (f" ({errs[m][i]})" if errs[m][i] else ""))
    lines += ["", "## Claims at each value", "", "| claim | " + " | ".join(head) + " |",
              "|---|" + "---|" * len(head)]
    for cid, verdicts in result.claims_by_value().items():
        lines.append(f"| {cid} | " + " | ".join(verdicts) + " |")
    if result.kind is SweepKind.OFFSET:
        c4 = result.c4()
        if c4 is not None:
            lines += ["", f"**C4 by this sweep: {c4.verdict.value}.**", ""]
            lines += [f"- {c.what}: {c.numbers}" for c in c4.checks]
            lines += [f"- {n}" for n in c4.notes]
    if figure:
        lines += ["", f"![RMSE against the {f.label}]({figure})"]
    if result.notes:
        lines += ["", "## Notes", "", *[f"- {n}" for n in result.notes]]
    how = ("one Ray task per value" if result.backend == "ray"
           else "the values one after the other")
    lines += ["", f"Run time {result.wall_time_s:.0f} s ({how}). All numbers: `results.json`.",
              ""]
    return "\n".join(lines)


def _recording_interval(method: Mapping[str, Any], metric: str) -> Any:
    """Pooled RMSE of one method at one value with its 95 % bootstrap interval over the test
    recordings (``evaluation.stats.bootstrap_rmse``, one seed: the recordings resampled), from
    its per-recording RMSE and frame counts; None without a number."""
    from ..stats import bootstrap_rmse

    if method.get("status") not in ("ok", "partial"):
        return None
    ss, nn = [], []
    for r in method.get("recordings") or ():
        m = r.get(metric)
        if not m or m.get("rmse") is None or not m.get("n"):
            continue
        ss.append(float(m["rmse"]) ** 2 * float(m["n"]))
        nn.append(float(m["n"]))
    if not nn:
        return None
    return bootstrap_rmse([ss], [nn])


def interval_lines(points: Sequence[Mapping[str, Any]], head: Sequence[str]) -> list[str]:
    """The section of translation and rotation RMSE with their 95 % intervals over the test
    recordings, per method and value, from a sweep's ``results.json`` points (the same numbers
    as the tables above, each on the method's own valid frames)."""
    names: list[str] = []
    for p in points:
        for m in p["methods"]:
            if m["name"] not in names:
                names.append(m["name"])
    n_rec = max((len(m.get("recordings") or ()) for p in points for m in p["methods"]),
                default=0)
    lines = ["", INTERVAL_TITLE, "",
             f"Each value's pooled RMSE with its 95 % bootstrap interval over the {n_rec} test "
             "recordings of that value's dataset (one seed: the interval is the recordings' "
             "spread, not the seeds')."]
    for metric in INTERVAL_METRICS:
        rows = []
        for name in names:
            cells = []
            for p in points:
                m = next((x for x in p["methods"] if x["name"] == name), None)
                iv = None if m is None else _recording_interval(m, metric)
                cells.append("-" if iv is None else
                             f"{iv.value:.3g} [{iv.low:.3g}, {iv.high:.3g}]")
            if any(c != "-" for c in cells):
                rows.append(f"| {name} | " + " | ".join(cells) + " |")
        if rows:
            lines += ["", f"### {METRICS[metric]}", "", "| method | " + " | ".join(head) + " |",
                      "|---|" + "---:|" * len(head), *rows]
    return lines
