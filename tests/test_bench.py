"""``fusionlab bench``'s package: the components, the table, failures reported, JSON written."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from evaluation import bench
from evaluation.bench import COMPONENTS, BenchRow, format_table, run_bench
from fusionlab.errors import ConfigError


def test_the_components_and_their_order() -> None:
    assert list(COMPONENTS) == ["simulation", "magnetic solver", "filters", "graph", "tight",
                               "deep"]


def test_table_has_one_line_per_row_its_notes_and_failures() -> None:
    rows = [BenchRow("a", "fig 1", 1234.5, "x/s", "ref", 10.0, 123.45, "aim 1", "note 1"),
            BenchRow("b", "fig 2", 1e-5, "s")]
    text = format_table(rows, {"c": "module nope not available"})
    lines = text.splitlines()
    assert lines[0].split() == ["component", "figure", "value", "unit", "reference", "ref",
                                "value", "ratio", "aim"]
    assert set(lines[1]) == {"-"} and len(lines[1]) == len(lines[0])
    assert "1234" in lines[2] and "123.5x" in lines[2] and lines[3].split()[-2:] == ["1.000e-05",
                                                                                     "s"]
    assert "  [1] a: note 1" in lines and lines[-1] == "c: not measured (module nope not available)"


def test_run_bench_reports_a_failing_component_and_runs_the_others(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    def missing(quick: bool) -> list[BenchRow]:
        raise ModuleNotFoundError("no", name="no_such_module")

    def broken(quick: bool) -> list[BenchRow]:
        raise RuntimeError("deliberate")

    monkeypatch.setitem(bench.COMPONENTS, "missing", missing)
    monkeypatch.setitem(bench.COMPONENTS, "broken", broken)
    out = tmp_path / "bench.json"
    rows, failures = run_bench(quick=True, out=out,
                               components=["missing", "magnetic solver", "broken"])
    assert [r.component for r in rows] == ["magnetic solver"] * 2
    assert rows[0].unit == "solves/s" and rows[0].value > 0 and rows[0].ratio > 0
    assert failures == {"missing": "module no_such_module not available",
                        "broken": "RuntimeError: deliberate"}
    d = json.loads(out.read_text())
    assert d["failures"] == failures and d["rows"][0]["figure"] == "batched LM, 1000 samples"
    assert "magnetic solver: not measured" not in capsys.readouterr().out
    with pytest.raises(ConfigError, match="unknown benchmark component"):
        run_bench(components=["nope"])


def test_graph_rows_on_the_quick_recording() -> None:
    pytest.importorskip("gtsam")
    from evaluation.bench.graph import bench_rows

    rows = bench_rows(quick=True)
    assert [r.figure.split(" (")[0] for r in rows] == [
        "graph-batch per recording", "graph-isam2 update per frame",
        "graph-isam2 streaming per frame", "graph-batch-selfcal on 240 frames",
        "graph-batch-selfcal lab fit on 360 frames"]
    assert rows[0].figure.startswith("graph-batch per recording (600 frames, ")
    # references: the recording's span and its camera frame period (25 Hz camera 0)
    assert rows[1].reference_value == pytest.approx(40.0, rel=1e-6)
    assert rows[0].reference_value == pytest.approx(599 * 0.04, rel=1e-6)
    assert all(r.value > 0 and r.ratio > 0 for r in rows)
