"""Sweeps: the varied factor reaches the simulator, a tiny sweep runs end to end, bad input fails.

Everything runs on the ``sweep-tiny`` data (1 stomach x 2 cameras x 300 frames) with cheap
methods (magnetic-only and the harness's test fakes), in-process (``workers=1``).
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from evaluation.claims import OffsetSweep, Verdict
from evaluation.harness import MethodEntry
from evaluation.sweeps import (
    DEEP_METHOD,
    FACTORS,
    DeepTraining,
    NoiseTarget,
    SweepKind,
    SweepOptions,
    check_values,
    read_offset_sweep,
    read_sweep,
    run_sweep,
    simulate_sweep_dataset,
    sweep_config,
)
from evaluation.testing import DeadReckoning, Failing
from fusionlab.errors import ConfigError
from fusionlab.sim.simulate import SimConfig, draw_lab

TINY = "sweep-tiny"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _angle_deg(pose) -> float:
    return math.degrees(float(np.linalg.norm(pose.rotation.as_rotvec())))


# ------------------------------------------------------------------------------------------------
# the factor reaches the simulator
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("offset_s", [0.0, 0.15, -0.05])
def test_offset_is_every_recordings_clock_offset(offset_s: float) -> None:
    ds = simulate_sweep_dataset("offset", offset_s, preset=TINY, seed=3)
    offsets = [r.truth.clock_offset_s for r in ds.recordings.values()]
    assert len(offsets) == 2
    assert offsets == pytest.approx([offset_s] * 2, abs=1e-15)


def test_offset_sweep_changes_only_the_clock() -> None:
    a = simulate_sweep_dataset("offset", 0.0, preset=TINY, seed=0)
    b = simulate_sweep_dataset("offset", 0.2, preset=TINY, seed=0)
    lab = draw_lab(SimConfig(), 0)  # the lab simulate_preset(..., seed=0) draws: the benchmark's
    for name, ra in a.recordings.items():
        rb = b.recordings[name]
        np.testing.assert_array_equal(ra.gt.positions_m, rb.gt.positions_m)  # same motions
        np.testing.assert_array_equal(ra.evo.values, rb.evo.values)  # same EVO
        np.testing.assert_allclose(rb.truth.T_WS.translation, lab.T_WS.translation, atol=0)
        # the magnetic clock reads t0 at camera time 0: its timestamps are t0 ahead
        assert rb.mag.t[0] - ra.mag.t[0] == pytest.approx(0.2, abs=2e-3)


def test_misalignment_zero_is_identity_and_level_is_exact() -> None:
    zero = simulate_sweep_dataset("calibration", 0.0, preset=TINY, seed=1)
    for r in zero.recordings.values():
        assert _angle_deg(r.truth.T_BC) == 0.0
        np.testing.assert_array_equal(r.truth.T_BC.translation, np.zeros(3))
        assert _angle_deg(r.truth.T_WS) == 0.0
        np.testing.assert_array_equal(r.truth.T_WS.translation, np.zeros(3))
    axes = {}
    for level in (2.5, 7.5):
        ds = simulate_sweep_dataset("calibration", level, preset=TINY, seed=1)
        for name, r in ds.recordings.items():
            for what, pose in (("T_BC", r.truth.T_BC), ("T_WS", r.truth.T_WS)):
                assert _angle_deg(pose) == pytest.approx(level, rel=1e-9)
                assert 1e3 * np.linalg.norm(pose.translation) == pytest.approx(level, rel=1e-9)
                rv = pose.rotation.as_rotvec()
                axes.setdefault((name, what), []).append(rv / np.linalg.norm(rv))
        # the magnet keeps its default misalignment at every level
        r0 = next(iter(zero.recordings.values()))
        r1 = next(iter(ds.recordings.values()))
        np.testing.assert_array_equal(r0.truth.p_BM_m, r1.truth.p_BM_m)
        np.testing.assert_array_equal(r0.truth.m_B, r1.truth.m_B)
    for a, b in axes.values():  # same axes at every level: only the magnitude changes
        np.testing.assert_allclose(a, b, atol=1e-12)


def test_noise_factor_scales_random_errors_only() -> None:
    base = SimConfig()
    both = sweep_config("noise", 2.0, base)
    assert both.magnetic.array.noise_T == 2.0 * base.magnetic.array.noise_T
    assert both.magnetic.array.gain_std == base.magnetic.array.gain_std  # systematic: kept
    for c0, c1 in zip(base.cameras, both.cameras, strict=True):
        assert c1.rot_noise_rad == 2.0 * c0.rot_noise_rad
        assert c1.trans_bias_walk_per_sqrt_m == 2.0 * c0.trans_bias_walk_per_sqrt_m
        assert c1.scale == c0.scale and c1.outlier_prob == c0.outlier_prob
    hall = sweep_config("noise", 3.0, base, noise_target=NoiseTarget.HALL)
    assert hall.cameras == base.cameras
    assert hall.magnetic.array.noise_T == 3.0 * base.magnetic.array.noise_T
    evo = sweep_config("noise", 3.0, base, noise_target="evo")
    assert evo.magnetic == base.magnetic
    # the lab set-up is the same at every noise level (noise is not drawn with the lab)
    ds = simulate_sweep_dataset("noise", 4.0, preset=TINY, seed=0)
    lab = draw_lab(SimConfig(), 0)
    r = next(iter(ds.recordings.values()))
    np.testing.assert_array_equal(r.truth.T_WS.translation, lab.T_WS.translation)


# ------------------------------------------------------------------------------------------------
# bad input
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("kind", "values"), [
    ("bogus", None), ("offset", [0.0, 2.0]), ("offset", [0.1, 0.1]), ("offset", []),
    ("calibration", [-1.0]), ("noise", [0.0]), ("noise", [math.nan]), ("noise", "1,2"),
    ("offset", ["x"]),
])
def test_bad_kind_or_values_are_config_errors(kind: str, values: object) -> None:
    with pytest.raises(ConfigError):
        check_values(kind, values)  # type: ignore[arg-type]
    with pytest.raises(ConfigError):
        run_sweep(kind, values, ["magnetic-only"], preset=TINY)  # type: ignore[arg-type]


def test_bad_sweep_arguments_are_config_errors(tmp_path: Path) -> None:
    bad_calls = [
        dict(methods=["no-such-method"]),
        dict(methods=["magnetic-only", "magnetic-only"]),
        dict(methods=[]),
        dict(preset="no-such-preset"),
        dict(seed=-1),
        dict(workers=0),
        dict(options=SweepOptions(deep_checkpoint=tmp_path / "missing.pt")),
    ]
    for kw in bad_calls:
        with pytest.raises(ConfigError):
            run_sweep("offset", [0.0], **{"methods": ["magnetic-only"], "preset": TINY, **kw})
    with pytest.raises(ConfigError):  # a model trained once knows one lab; this sweep changes it
        run_sweep("calibration", [0.0], [DEEP_METHOD], preset=TINY,
                  options=SweepOptions(deep_training=DeepTraining.ONCE))
    with pytest.raises(ConfigError):
        SweepOptions(deep_budget_s=-5)
    with pytest.raises(ConfigError):
        SweepOptions(noise_target="loud")
    assert not any(tmp_path.iterdir())  # nothing written


def test_cli_rejects_bad_kind_and_values(tmp_path: Path) -> None:
    from fusionlab_cli.sweep import parse_values, sweep_command

    with pytest.raises(ConfigError):
        sweep_command("bogus", out=tmp_path / "x")
    with pytest.raises(ConfigError):
        sweep_command("offset", values="0,5000", methods="magnetic-only", out=tmp_path / "x",
                      quiet=True)
    with pytest.raises(ConfigError):
        parse_values("a,b", "offset")
    assert parse_values("0,50,200", "offset") == pytest.approx([0.0, 0.05, 0.2])
    assert parse_values("1,2.5", "calibration") == [1.0, 2.5]
    assert not (tmp_path / "x").exists()


# ------------------------------------------------------------------------------------------------
# end to end
# ------------------------------------------------------------------------------------------------
def test_tiny_offset_sweep_end_to_end(tmp_path: Path) -> None:
    fake_deep = MethodEntry.from_fuser(DeadReckoning(), "fake-deep", group="deep")
    failing = MethodEntry.from_fuser(Failing(stage="fit"), "broken")
    out = tmp_path / "offset"
    result = run_sweep("offset", [0.1, 0.0], ["magnetic-only", fake_deep, failing],
                       preset=TINY, seed=0, out_dir=out, backend="serial",
                       workers=1)
    assert result.values == (0.0, 0.1)  # sorted
    assert result.methods == ("magnetic-only", "fake-deep", "broken")
    assert result.statuses() == {"magnetic-only": ["ok", "ok"], "fake-deep": ["ok", "ok"],
                                 "broken": ["failed", "failed"]}
    assert "deliberate failure" in (result.errors()["broken"][0] or "")
    t = result.series("translation_mm")
    assert all(v is not None and v > 0 for v in t["magnetic-only"] + t["fake-deep"])
    assert t["broken"] == [None, None]
    assert result.series("rotation_deg")["magnetic-only"] == [None, None]  # 5-DoF
    for p, v in zip(result.points, result.values, strict=True):
        assert {x["clock_offset_s"] for x in p.truth.values()} == {v}

    # the files
    assert set(result.files) == {"json", "report", "figure"}
    png = out / "rmse_vs_offset.png"
    assert png.read_bytes()[:8] == PNG_MAGIC
    assert "rmse_vs_offset.png" in (out / "report.md").read_text()
    d = json.loads((out / "results.json").read_text())
    assert d == read_sweep(out)
    assert d["format"] == "fusionlab-sweep" and d["kind"] == "offset"
    assert d["values"] == [0.0, 0.1] and d["values_display"] == [0.0, 100.0]
    assert d["series"]["translation_mm"]["magnetic-only"] == t["magnetic-only"]
    assert d["groups"]["fake-deep"]["group"] == "deep"
    assert len(d["points"]) == 2 and d["points"][1]["dataset"]["attrs"]["sweep_value"] == 0.1
    # the intervals: their point estimate, pooled from the per-recording numbers, is the
    # series' (two paths to the same RMSE), and the interval holds it; failed methods get none
    from evaluation.sweeps.markdown import INTERVAL_TITLE, _recording_interval

    for p, i in zip(d["points"], range(2), strict=True):
        for m in p["methods"]:
            iv = _recording_interval(m, "translation_mm")
            if m["name"] == "broken":
                assert iv is None
                continue
            assert iv.value == pytest.approx(t[m["name"]][i], rel=1e-9)
            assert iv.low <= iv.value <= iv.high and iv.n_units == len(m["recordings"])
    assert INTERVAL_TITLE in (out / "report.md").read_text()

    # what claim C4 reads: an OffsetSweep, and the verdict it gives
    sweep = read_offset_sweep(out)
    assert isinstance(sweep, OffsetSweep)
    assert sweep.offsets_s == (0.0, 0.1)
    assert sweep.translation_mm["fake-deep"] == pytest.approx(t["fake-deep"])
    assert OffsetSweep.from_dict(d["offset_sweep"]) == sweep
    c4 = result.c4()
    assert c4 is not None and c4.source == "clock-offset sweep"
    # dead reckoning never reads the magnetic clock: same error at every offset -> C4 holds
    assert c4.verdict is Verdict.HOLDS
    assert d["c4"]["verdict"] == "holds"


def test_missing_deep_package_is_reported_and_others_run(monkeypatch: pytest.MonkeyPatch
                                                         ) -> None:
    from fusionlab import registry

    spec = registry.METHODS[DEEP_METHOD]
    monkeypatch.setitem(registry.METHODS, DEEP_METHOD,
                        replace(spec, target="deep._no_such_module:EndoVMFuseNet"))
    for training in DeepTraining:
        result = run_sweep("offset", [0.05], [DEEP_METHOD, DeadReckoning()], preset=TINY,
                           backend="serial", workers=1, options=SweepOptions(deep_training=training,
                                                           deep_budget_s=1.0))
        status = result.statuses()
        assert status == {DEEP_METHOD: ["unavailable"], "test-dead-reckoning": ["ok"]}
        assert "_no_such_module" in (result.errors()[DEEP_METHOD][0] or "")
        assert result.points[0].scores[DEEP_METHOD].group == "deep"
        assert result.protocol["deep"]["training"] == training.value


def test_every_deep_method_gets_its_own_plan(monkeypatch: pytest.MonkeyPatch) -> None:
    # two deep registry names: each is planned (here: found unavailable), recorded as group
    # 'deep' and listed in the protocol; the defaults add the anchored one to offset and noise
    from evaluation.sweeps import EXTRA_DEEP_METHODS, default_methods
    from fusionlab import registry

    assert set(EXTRA_DEEP_METHODS) <= set(default_methods("offset"))
    assert set(EXTRA_DEEP_METHODS) <= set(default_methods("noise"))
    assert not set(EXTRA_DEEP_METHODS) & set(default_methods("calibration"))
    names = [DEEP_METHOD, *EXTRA_DEEP_METHODS]
    for n in names:
        monkeypatch.setitem(registry.METHODS, n, replace(
            registry.METHODS[n], target=f"deep._no_such_module:{n.replace('-', '_')}"))
    result = run_sweep("offset", [0.05], [*names, DeadReckoning()], preset=TINY,
                       backend="serial", workers=1,
                       options=SweepOptions(deep_training="once", deep_budget_s=1.0))
    status = result.statuses()
    assert status == {**{n: ["unavailable"] for n in names}, "test-dead-reckoning": ["ok"]}
    assert all(result.points[0].scores[n].group == "deep" for n in names)
    assert set(result.protocol["deep_methods"]) == set(names)
    assert result.protocol["deep"] == result.protocol["deep_methods"][DEEP_METHOD]


def test_cli_end_to_end(tmp_path: Path) -> None:
    import typer
    from typer.testing import CliRunner

    from fusionlab_cli.sweep import sweep_command

    app = typer.Typer()
    app.command("sweep")(sweep_command)
    app.command("noop")(lambda: None)  # two commands: 'sweep' stays a sub-command
    out = tmp_path / "noise"
    res = CliRunner().invoke(app, ["sweep", "noise", "--values", "1,3", "--methods",
                                   "magnetic-only", "--preset", TINY, "--out", str(out),
                                   "--backend", "serial", "--workers", "1", "--noise-target",
                                   "hall", "--quiet"])
    assert res.exit_code == 0, res.output
    assert "magnetic-only" in res.output
    d = read_sweep(out)
    assert d["kind"] == "noise" and d["values"] == [1.0, 3.0]
    assert d["protocol"]["noise_target"] == "hall"
    assert (out / "rmse_vs_noise.png").read_bytes()[:8] == PNG_MAGIC
    assert FACTORS[SweepKind.NOISE].display(3.0) == 3.0


def test_a_sweep_of_another_network_under_the_same_name_is_stale() -> None:
    from evaluation.sweeps.io import stale_deep_methods

    def proto(name: str, checkpoint: str) -> dict:
        return {name: {"source": "shipped checkpoint", "checkpoint": f"/x/{checkpoint}"}}

    from deep.variants import VARIANTS

    v = VARIANTS["endo-vmfusenet"]
    assert stale_deep_methods({"protocol": {"deep_methods": proto(v.name, v.shipped)}}) == []
    assert stale_deep_methods({"protocol": {"deep_methods": proto(v.name, "other.pt")}}) == \
        [v.name]
    assert stale_deep_methods({"protocol": {"deep_methods": proto("gone", "g.pt")}}) == ["gone"]


# ------------------------------------------------------------------------------------------------
# the engine: one task per value, on Ray or serially (evaluation/engine.py)
# ------------------------------------------------------------------------------------------------
#: what measures the run, not the methods (as tools/check-reference ignores them)
_RUN_KEYS = {"wall_time_s", "fit_time_s", "cpu_time_s", "runtime_s", "frames_per_s",
             "ms_per_frame", "traceback"}


def _numbers(d: object) -> object:
    if isinstance(d, dict):
        return {k: _numbers(v) for k, v in d.items() if k not in _RUN_KEYS and k != "run"}
    if isinstance(d, list):
        return [_numbers(v) for v in d]
    return d


def test_ray_and_serial_sweeps_give_the_same_results() -> None:
    pytest.importorskip("ray")
    runs, seen = {}, []
    for backend in ("serial", "ray"):
        runs[backend] = run_sweep("offset", [0.0, 0.1], ["evo-only", "ekf"], preset="smoke",
                                  backend=backend, workers=1 if backend == "serial" else 2,
                                  progress=lambda d, n, w, b=backend: seen.append((b, d, n, w)))
    serial, ray = runs["serial"], runs["ray"]
    assert serial.backend == "serial" and ray.backend == "ray"
    a, b = serial.to_dict(), ray.to_dict()
    assert a["run"]["backend"] == "serial" and b["run"]["backend"] == "ray"
    assert json.dumps(_numbers(a), sort_keys=True) == json.dumps(_numbers(b), sort_keys=True)
    assert all(v is not None for row in a["series"]["translation_mm"].values() for v in row)
    # progress per task: Ray reports each value as it finishes, the count going up to 2
    on_ray = [(d, n, w) for b_, d, n, w in seen if b_ == "ray"]
    assert (0, 2, "2 values submitted to Ray") in on_ray
    done = sorted((d, w) for d, n, w in on_ray if w.endswith(": done"))
    assert [d for d, _ in done] == [1, 2]
    assert {w for _, w in done} == {"0 ms: done", "100 ms: done"}
    # serially, what happens inside each value is heard too
    assert any(w.startswith("100 ms: ") and "ekf" in w for b_, _, _, w in seen if b_ == "serial")


def test_per_value_deep_training_happens_in_each_ray_task() -> None:
    pytest.importorskip("ray")
    pytest.importorskip("torch")
    result = run_sweep("offset", [0.0, 0.1], [DEEP_METHOD, "magnetic-only"], preset=TINY,
                       backend="ray", workers=2,
                       options=SweepOptions(deep_training="per-value", deep_budget_s=1.0))
    assert result.statuses() == {DEEP_METHOD: ["ok", "ok"], "magnetic-only": ["ok", "ok"]}
    assert result.protocol["deep"]["training"] == "per-value"
    for p in result.points:  # each value's network was trained on that value's training part
        m = next(m for m in p.methods if m["name"] == DEEP_METHOD)
        assert m["group"] == "deep" and m["fit_time_s"] > 0
        assert any("trained on each value's training part" in n for n in m["notes"])


def test_an_epoch_cap_replaces_the_time_cap_and_makes_per_value_training_reproducible() -> None:
    pytest.importorskip("torch")
    with pytest.raises(ConfigError):
        SweepOptions(deep_epochs=0)
    with pytest.raises(ConfigError):
        SweepOptions(deep_epochs=2.5)  # type: ignore[arg-type]
    options = SweepOptions(deep_training="per-value", deep_epochs=2)
    assert options.budget_for(DeepTraining.PER_VALUE) is None  # no time cap left
    assert SweepOptions(deep_epochs=2, deep_budget_s=9.0).budget_for(DeepTraining.ONCE) == 9.0

    def deep_rows(result: object) -> list[tuple[float, dict]]:
        rows = []
        for p in result.points:  # type: ignore[attr-defined]
            m = next(m for m in p.methods if m["name"] == DEEP_METHOD)
            rows.append((m["pooled"]["translation_mm"], m["training"]))
        return rows

    runs = [run_sweep("offset", [0.0, 0.1], [DEEP_METHOD], preset=TINY, backend="serial",
                      workers=1, options=options) for _ in range(2)]
    first, again = (deep_rows(r) for r in runs)
    assert runs[0].protocol["deep"]["epochs_cap"] == 2
    assert runs[0].protocol["deep"]["budget_s"] is None
    assert "2 epochs each" in runs[0].protocol["deep"]["note"]
    for (rmse, training), (rmse2, _) in zip(first, again, strict=True):
        assert 1 <= training["epochs_run"] <= 2 and not training.get("stopped_by_time_budget")
        assert rmse == rmse2  # the same network at each value, whatever the machine's load
    # the two values' networks differ: each was trained on its own value's training part
    assert first[0][0] != first[1][0]


def test_a_values_claims_are_decided_as_compare_decides_them_on_the_same_data() -> None:
    """Two paths: the claims at a sweep value and those of ``compare`` (its results' own
    evaluation, on the per-recording tables) on the same simulated data and methods, the
    network retrained by each the same way (one epoch, one thread: deterministic), are the
    same, number for number, paired tests included; before, a sweep judged on pooled values
    alone (no paired tests, no tracked-frame rule for a sensor under the coverage rule)."""
    pytest.importorskip("torch")
    from evaluation.harness import CompareOptions, DeepPolicy, compare
    from evaluation.sweeps.data import SPLIT, resolve_preset, simulate_sweep_dataset
    from evaluation.sweeps.deep_plan import _deep_entry, _plan_deep

    classical = ["evo-only", "magnetic-only", "ekf", "ekf-uncalibrated"]
    options = SweepOptions(deep_training="per-value", deep_epochs=1)
    result = run_sweep("offset", [0.05], [DEEP_METHOD, *classical], preset=TINY,
                       backend="serial", workers=1, options=options)
    ds = simulate_sweep_dataset(SweepKind.OFFSET, 0.05, preset=TINY, seed=0)
    plan = _plan_deep(SweepKind.OFFSET, options, resolve_preset(TINY), 0)
    direct = compare(ds, [_deep_entry(plan, DEEP_METHOD), *classical], SPLIT, workers=1,
                     options=CompareOptions(deep=DeepPolicy.RETRAIN)).to_dict()["claims"]
    swept = [c.to_dict() for c in result.points[0].claims]
    assert swept == direct
    c1 = next(c for c in swept if c["id"] == "C1")
    numbers = [ch["numbers"] or "" for ch in c1["checks"]]
    assert any("p = " in n and "better on" in n for n in numbers), numbers


def test_a_sweep_without_ray_runs_serially_unless_ray_is_asked_for(no_ray: None,
                                                                   tmp_path: Path) -> None:
    result = run_sweep("offset", [0.0], ["magnetic-only"], preset=TINY, workers=1)
    assert result.backend == "serial" and result.statuses() == {"magnetic-only": ["ok"]}
    assert any("Ray is not installed" in n and "fusionlab[ray]" in n for n in result.notes)
    with pytest.raises(ConfigError, match=r"pip install 'fusionlab\[ray\]'"):
        run_sweep("offset", [0.0], ["magnetic-only"], preset=TINY, backend="ray",
                  out_dir=tmp_path / "out")
    assert not any(tmp_path.iterdir())  # refused before anything ran


def test_the_sweep_command_without_ray(no_ray: None, tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    from fusionlab_cli import main

    args = ["sweep", "offset", "--values", "0", "--methods", "magnetic-only", "--preset", TINY,
            "--workers", "1", "--quiet"]
    # asked for: one line naming the extra, exit 2, nothing written
    assert main([*args, "--backend", "ray", "--out", str(tmp_path / "ray")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "pip install 'fusionlab[ray]'" in err, err
    assert not (tmp_path / "ray").exists()
    # not asked for: the values run one after the other, and the note says why
    assert main([*args, "--out", str(tmp_path / "auto")]) == 0
    out = capsys.readouterr().out
    assert "note: Ray is not installed" in out
    assert read_sweep(tmp_path / "auto")["run"]["backend"] == "serial"


# --- the realism factors (#16 item 3) ----------------------------------------------------------
def test_realism_factors_change_what_they_name_and_nothing_else() -> None:
    import math as _math

    from evaluation.sweeps import sweep_config
    from evaluation.sweeps.options import SweepOptions
    from fusionlab.errors import ConfigError as _ConfigError
    from fusionlab.sim.presets import PRESETS
    from fusionlab.sim.simulate import draw_lab

    base = PRESETS["realistic"].config
    losses = sweep_config("evo-losses", 2.0, base)
    assert [c.loss_rate_per_min for c in losses.cameras] == \
        [2.0 * c.loss_rate_per_min for c in base.cameras]
    assert losses.magnetic == base.magnetic
    drift = sweep_config("evo-drift", 3.0, base)
    assert [c.trans_bias_walk_per_sqrt_m for c in drift.cameras] == \
        [3.0 * c.trans_bias_walk_per_sqrt_m for c in base.cameras]
    assert [c.trans_noise_frac for c in drift.cameras] == [c.trans_noise_frac for c in base.cameras]
    assert all(c.noise_dof == 0.0 for c in sweep_config("tails", 0.0, base).cameras)
    assert all(c.noise_dof == 3.0 for c in sweep_config("tails", 3.0, base).cameras)
    with pytest.raises(_ConfigError, match="0 \\(Gaussian\\) or > 2"):
        sweep_config("tails", 2.0, base)
    mag = sweep_config("mag-axis", 2.0, base)
    assert mag.magnetic.iron_plane_coupling == 2.0 * base.magnetic.iron_plane_coupling
    assert mag.magnetic.coils.core_hysteresis_A == 2.0 * base.magnetic.coils.core_hysteresis_A
    with pytest.raises(_ConfigError, match="coupling"):
        sweep_config("mag-axis", 3.0, base)
    # the magnetization's deviation scales with the same draws (common random numbers)
    dev = [float(_math.degrees(_math.acos(min(1.0, float(lab.m_geo_B @ lab.m_B)))))
           for lab in (draw_lab(sweep_config("mag-axis", f, base), 0) for f in (0.5, 1.0))]
    assert dev[1] == pytest.approx(2 * dev[0], rel=1e-3)
    assert draw_lab(sweep_config("mag-axis", 0.0, base), 0).m_geo_B is None  # no deviation
    # the deep methods are retrained at every value by default
    for kind in ("evo-losses", "evo-drift", "tails", "mag-axis"):
        assert SweepOptions().training_for(SweepKind(kind)).value == "per-value"
        assert check_values(kind) == FACTORS[SweepKind(kind)].defaults
